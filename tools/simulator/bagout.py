"""Write PointCloud2 / Imu / NavSatFix messages to a ROS1 bag or a ROS2 bag (sqlite3 or mcap).

Messages are serialised one at a time with rosbags' typestores (ROS1 Noetic, ROS2 Humble) and
written as they come, so memory stays bounded. The caller hands them in record-time order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

FORMATS = ("ros1", "ros2", "mcap")
POINTS_TOPIC, IMU_TOPIC, GPS_TOPIC = "/points_raw", "/imu_raw", "/gps/fix"
IMU_FRAME, GPS_FRAME = "imu_link", "gps_link"


def bag_path(out_dir: Path, fmt: str) -> Path:
    return out_dir / ("sim.bag" if fmt == "ros1" else "sim_ros2")


class BagOut:
    def __init__(self, path: Path, fmt: str, gps: bool, imu: bool = True):
        if fmt not in FORMATS:
            raise ValueError(f"fmt must be one of {FORMATS}, got {fmt!r}")
        self.ros1 = fmt == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:
            self.writer = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
        self.writer.open()
        T = self.ts.types
        self.T = T
        self.conn = {
            "points": self.writer.add_connection(POINTS_TOPIC, "sensor_msgs/msg/PointCloud2", typestore=self.ts)
        }
        if imu:
            self.conn["imu"] = self.writer.add_connection(IMU_TOPIC, "sensor_msgs/msg/Imu", typestore=self.ts)
        if gps:
            self.conn["gps"] = self.writer.add_connection(GPS_TOPIC, "sensor_msgs/msg/NavSatFix", typestore=self.ts)
        self.seq = {k: 0 for k in self.conn}

    def _header(self, kind: str, stamp_ns: int, frame_id: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))
        if self.ros1:
            self.seq[kind] += 1
            return self.T["std_msgs/msg/Header"](seq=self.seq[kind] - 1, stamp=stamp, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def _write(self, kind: str, msg, msgtype: str, record_ns: int) -> None:
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        self.writer.write(self.conn[kind], int(record_ns), data)

    def points(self, stamp_ns: int, record_ns: int, frame_id: str, fields, point_step: int, data: bytes) -> None:
        PF = self.T["sensor_msgs/msg/PointField"]
        n = len(data) // point_step
        msg = self.T["sensor_msgs/msg/PointCloud2"](
            header=self._header("points", stamp_ns, frame_id),
            height=1,
            width=n,
            fields=[PF(name=name, offset=off, datatype=dt, count=1) for name, off, dt in fields],
            is_bigendian=False,
            point_step=point_step,
            row_step=point_step * n,
            data=np.frombuffer(data, dtype=np.uint8),
            is_dense=True,
        )
        self._write("points", msg, "sensor_msgs/msg/PointCloud2", record_ns)

    def imu(
        self, stamp_ns: int, record_ns: int, acc, gyr, quat_xyzw, cov_acc: float, cov_gyr: float, cov_ori: float | None
    ) -> None:
        T = self.T
        if cov_ori is None:  # 6-axis: ROS convention for "no orientation"
            q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=0.0)
            ori_cov = np.zeros(9)
            ori_cov[0] = -1.0
        else:
            q = T["geometry_msgs/msg/Quaternion"](
                x=float(quat_xyzw[0]), y=float(quat_xyzw[1]), z=float(quat_xyzw[2]), w=float(quat_xyzw[3])
            )
            ori_cov = np.diag([cov_ori] * 3).ravel()
        V = T["geometry_msgs/msg/Vector3"]
        msg = T["sensor_msgs/msg/Imu"](
            header=self._header("imu", stamp_ns, IMU_FRAME),
            orientation=q,
            orientation_covariance=ori_cov,
            angular_velocity=V(x=float(gyr[0]), y=float(gyr[1]), z=float(gyr[2])),
            angular_velocity_covariance=np.diag([cov_gyr] * 3).ravel(),
            linear_acceleration=V(x=float(acc[0]), y=float(acc[1]), z=float(acc[2])),
            linear_acceleration_covariance=np.diag([cov_acc] * 3).ravel(),
        )
        self._write("imu", msg, "sensor_msgs/msg/Imu", record_ns)

    def navsat(
        self, stamp_ns: int, record_ns: int, lat: float, lon: float, alt: float, cov9, cov_type: int, status: int
    ) -> None:
        T = self.T
        msg = T["sensor_msgs/msg/NavSatFix"](
            header=self._header("gps", stamp_ns, GPS_FRAME),
            status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=1),  # SERVICE_GPS
            latitude=float(lat),
            longitude=float(lon),
            altitude=float(alt),
            position_covariance=np.asarray(cov9, dtype=np.float64),
            position_covariance_type=cov_type,
        )
        self._write("gps", msg, "sensor_msgs/msg/NavSatFix", record_ns)

    def close(self) -> None:
        self.writer.close()
