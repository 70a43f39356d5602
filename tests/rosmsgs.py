"""Build ROS messages and write bags with rosbags, for tests (no ROS needed).

Messages are built with rosbags' ROS2 Humble typestore; the same objects serialise to ROS1
(``serialize_ros1``) and to CDR, so one message list can be written in all three forms.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_HUMBLE)
_T = TYPESTORE.types

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
ODOMETRY = "nav_msgs/msg/Odometry"

# PointField datatype codes by numpy type.
_PF_CODE = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}

# (name, numpy type, offset), point_step: the layouts drivers publish.
LAYOUTS: dict[str, tuple[list[tuple[str, str, int]], int]] = {
    "velodyne": (
        [
            ("x", "f4", 0),
            ("y", "f4", 4),
            ("z", "f4", 8),
            ("intensity", "f4", 16),
            ("ring", "u2", 20),
            ("time", "f4", 24),
        ],
        32,
    ),
    "ouster": (
        [
            ("x", "f4", 0),
            ("y", "f4", 4),
            ("z", "f4", 8),
            ("intensity", "f4", 16),
            ("t", "u4", 20),
            ("reflectivity", "u2", 24),
            ("ring", "u2", 26),
            ("ambient", "u2", 28),
            ("range", "u4", 32),
        ],
        48,
    ),
    "ouster_u8": (
        [
            ("x", "f4", 0),
            ("y", "f4", 4),
            ("z", "f4", 8),
            ("intensity", "f4", 16),
            ("t", "u4", 20),
            ("reflectivity", "u2", 24),
            ("ring", "u1", 26),
            ("ambient", "u2", 28),
            ("range", "u4", 32),
        ],
        48,
    ),
    "hesai": (
        [
            ("x", "f4", 0),
            ("y", "f4", 4),
            ("z", "f4", 8),
            ("intensity", "f4", 12),
            ("timestamp", "f8", 16),
            ("ring", "u2", 24),
        ],
        32,
    ),
    "robosense": (
        [
            ("x", "f4", 0),
            ("y", "f4", 4),
            ("z", "f4", 8),
            ("intensity", "f4", 12),
            ("ring", "u2", 16),
            ("timestamp", "f8", 24),
        ],
        32,
    ),
    "xyzi": ([("x", "f4", 0), ("y", "f4", 4), ("z", "f4", 8), ("intensity", "f4", 12)], 16),
    "xyz": ([("x", "f4", 0), ("y", "f4", 4), ("z", "f4", 8)], 12),
}


def header(stamp_ns: int, frame_id: str = "lidar"):
    stamp = _T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))
    return _T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)


def make_pointcloud_raw(
    columns: list[tuple[str, str, int]],
    point_step: int,
    values: dict[str, np.ndarray],
    n: int,
    stamp_ns: int = 0,
    height: int = 1,
    row_step: int | None = None,
    frame_id: str = "lidar",
):
    """PointCloud2 from an explicit layout; ``values[name]`` fills each column (zeros if absent)."""
    width = n // height
    row_step = width * point_step if row_step is None else row_step
    rows = np.zeros((height, row_step), dtype=np.uint8)
    dtype = np.dtype(
        {
            "names": [c[0] for c in columns],
            "formats": ["<" + c[1] for c in columns],
            "offsets": [c[2] for c in columns],
            "itemsize": point_step,
        }
    )
    points = np.zeros(n, dtype=dtype)
    for name, _, _ in columns:
        if name in values:
            points[name] = values[name]
    rows[:, : width * point_step] = points.view(np.uint8).reshape(height, width * point_step)
    fields = [
        _T["sensor_msgs/msg/PointField"](name=name, offset=off, datatype=_PF_CODE[typ], count=1)
        for name, typ, off in columns
    ]
    return _T[POINTCLOUD2](
        header=header(stamp_ns, frame_id),
        height=height,
        width=width,
        fields=fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=row_step,
        data=rows.reshape(-1),
        is_dense=False,
    )


def make_pointcloud2(
    xyz: np.ndarray,
    fields: dict[str, np.ndarray] | None = None,
    layout: str = "velodyne",
    stamp_ns: int = 0,
    height: int = 1,
    frame_id: str = "lidar",
):
    """PointCloud2 in a driver's layout; ``fields`` gives intensity/ring/time/t/timestamp values."""
    columns, point_step = LAYOUTS[layout]
    values = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], **(fields or {})}
    return make_pointcloud_raw(columns, point_step, values, len(xyz), stamp_ns, height, frame_id=frame_id)


def make_imu(
    stamp_ns: int,
    acc=(0.0, 0.0, 9.81),
    gyr=(0.0, 0.0, 0.0),
    quat_xyzw=(0.0, 0.0, 0.0, 1.0),
    orientation_cov0: float = 0.0,
    frame_id: str = "imu",
):
    vec = _T["geometry_msgs/msg/Vector3"]
    q = _T["geometry_msgs/msg/Quaternion"](x=quat_xyzw[0], y=quat_xyzw[1], z=quat_xyzw[2], w=quat_xyzw[3])
    ocov = np.zeros(9)
    ocov[0] = orientation_cov0
    return _T[IMU](
        header=header(stamp_ns, frame_id),
        orientation=q,
        orientation_covariance=ocov,
        angular_velocity=vec(x=gyr[0], y=gyr[1], z=gyr[2]),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=vec(x=acc[0], y=acc[1], z=acc[2]),
        linear_acceleration_covariance=np.zeros(9),
    )


def make_navsatfix(
    stamp_ns: int,
    lat: float = 48.0,
    lon: float = 11.0,
    alt: float = 500.0,
    status: int = 0,
    cov_diag=(1.0, 1.0, 4.0),
    cov_type: int = 2,
    frame_id: str = "gps",
):
    st = _T["sensor_msgs/msg/NavSatStatus"](status=status, service=1)
    return _T[NAVSATFIX](
        header=header(stamp_ns, frame_id),
        status=st,
        latitude=lat,
        longitude=lon,
        altitude=alt,
        position_covariance=np.diag(cov_diag).reshape(-1).astype(float),
        position_covariance_type=cov_type,
    )


def make_odometry(stamp_ns: int, position=(0.0, 0.0, 0.0), cov_diag=(1.0, 1.0, 1.0), frame_id: str = "odom"):
    T = _T
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=position[0], y=position[1], z=position[2]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    cov = np.zeros((6, 6))
    cov[:3, :3] = np.diag(cov_diag)
    zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
    )
    return T[ODOMETRY](
        header=header(stamp_ns, frame_id),
        child_frame_id="gps",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov.reshape(-1)),
        twist=twist,
    )


def write_bag(
    path: str | Path,
    fmt: str,
    messages: list[tuple[str, str, int, object]],
    chunk_threshold: int | None = None,
    compression: str | None = None,
) -> Path:
    """Write ``(topic, msgtype, record_ns, msg)`` to a ROS1 .bag (fmt 'ros1') or a ROS2 folder
    ('ros2' sqlite3, 'mcap'). Returns the bag path (the .bag file or the folder). ``compression``
    ('bz2', 'lz4'): a ROS1 bag's chunks."""
    path = Path(path)
    if fmt == "ros1":
        writer = Writer1(path)
        if chunk_threshold is not None:
            writer.chunk_threshold = chunk_threshold
        if compression is not None:
            writer.set_compression(Writer1.CompressionFormat[compression.upper()])
        serialize = TYPESTORE.serialize_ros1
    elif fmt in ("ros2", "mcap"):
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=8, storage_plugin=plugin)
        serialize = TYPESTORE.serialize_cdr
    else:
        raise ValueError(f"fmt must be 'ros1', 'ros2' or 'mcap', got {fmt!r}")
    with writer:
        conns = {}
        for topic, msgtype, record_ns, msg in messages:
            if (topic, msgtype) not in conns:
                conns[(topic, msgtype)] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
            writer.write(conns[(topic, msgtype)], int(record_ns), serialize(msg, msgtype))
    return path


# --- raw ROS1 message lists: read a bag, corrupt messages, write it again ----------------------

# The simulated bags are ROS1 (noetic types: Header has seq). The builders above make ROS2
# (humble) messages, whose ROS1 form lacks the seq; every message used here starts with its Header.
NOETIC = get_typestore(Stores.ROS1_NOETIC)


def read_raw(bag: str | Path, seconds: float | None = None) -> list[list]:
    """[topic, msgtype, record_ns, raw ROS1 bytes] of a ROS1 bag's first ``seconds``, in record order."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(bag)]) as reader:
        stop = reader.start_time + int(seconds * 1e9) if seconds is not None else None
        return [[c.topic, c.msgtype, int(t), bytes(raw)] for c, t, raw in reader.messages() if stop is None or t < stop]


def decode(raw: bytes, msgtype: str):
    return NOETIC.deserialize_ros1(raw, msgtype)


def encode(msg, msgtype: str) -> bytes:
    return bytes(NOETIC.serialize_ros1(msg, msgtype))


def encode_humble(msg, msgtype: str) -> bytes:
    """ROS1 bytes of a message built above, with the Header's seq (0) put in front."""
    return b"\0\0\0\0" + bytes(TYPESTORE.serialize_ros1(msg, msgtype))


def write_raw(path: str | Path, msgs, fmt: str = "ros1") -> Path:
    """Write [topic, msgtype, record_ns, raw ROS1 bytes] as a ROS1 bag or a ROS2 sqlite3 folder."""
    path = Path(path)
    if fmt == "ros1":
        writer, store, convert = Writer1(path), NOETIC, lambda raw, typ: raw
    else:  # rosbags' ROS1-to-CDR conversion drops the Header's seq
        writer, store = Writer2(path, version=8, storage_plugin=StoragePlugin.SQLITE3), TYPESTORE
        convert = lambda raw, typ: bytes(TYPESTORE.ros1_to_cdr(raw, typ))  # noqa: E731
    conns = {}
    with writer:
        for topic, typ, record_ns, raw in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typ, typestore=store)
            writer.write(conns[topic], record_ns, convert(raw, typ))
    return path
