"""`lio info`: facts and advice from a bag."""

import numpy as np
import pytest
from rosmsgs import IMU, NAVSATFIX, POINTCLOUD2, make_imu, make_navsatfix, make_pointcloud2, write_bag

from lio.commands.info import bag_info, format_info
from lio.config import Sensor, Topics

T0 = 1_700_000_000 * 10**9


def _bag(path, fmt, layout, acc, quat, n_scans=5):
    xyz = np.random.default_rng(0).normal(size=(200, 3)).astype(np.float32) * 10
    msgs = []
    for k in range(n_scans):
        ts = T0 + k * 10**8
        msgs.append(("/velodyne_points", POINTCLOUD2, ts, make_pointcloud2(xyz, layout=layout, stamp_ns=ts)))
        msgs.append(("/gps/fix", NAVSATFIX, ts, make_navsatfix(ts, status=k % 2, cov_diag=(0.5 + k, 1.0, 2.0))))
    for j in range(n_scans * 20):  # 200 Hz
        ts = T0 + j * 5 * 10**6
        msgs.append(("/imu/data", IMU, ts, make_imu(ts, acc=acc, quat_xyzw=quat)))
    msgs.sort(key=lambda m: m[2])
    return write_bag(path, fmt, msgs)


def test_info_velodyne_9axis(tmp_path):
    bag = _bag(tmp_path / "a.bag", "ros1", "velodyne", (0.1, 0.0, 9.79), (0, 0, 0, 1))
    info = bag_info(bag, Topics(pointcloud="velodyne_points", imu="imu/data", gps="gps/fix"), Sensor())
    rows = {r["name"]: r for r in info["topics"]}
    assert rows["/imu/data"]["count"] == 100 and rows["/imu/data"]["rate_hz"] == pytest.approx(200.0, rel=1e-6)
    assert rows["/velodyne_points"]["rate_hz"] == pytest.approx(10.0, rel=1e-6)
    assert rows["/imu/data"]["span_s"] == pytest.approx(0.495, rel=1e-6)
    pc = info["pointcloud"]
    assert pc["ring_field"] == "ring" and pc["time_field"] == "time" and pc["points"] == 200
    assert "intensity:f32@16" in pc["fields"] and "ring:u16@20" in pc["fields"]
    imu = info["imu"]
    assert imu["orientation"] and imu["acc_unit"] == "m/s^2" and imu["acc_norm"] == pytest.approx(9.7905, abs=1e-3)
    gps = info["gps"]
    assert gps["status_counts"] == {0: 3, 1: 2} and gps["cov_min"] == 0.5 and gps["cov_max"] == 4.5
    assert info["advice"] == []
    text = format_info(info)
    assert "/velodyne_points" in text and "9-axis" in text and "status counts 0: 3, 1: 2" in text


def test_info_kitti_style_6axis_in_g(tmp_path):
    bag = _bag(tmp_path / "k", "ros2", "xyz", (0.0, 0.0, 1.0), (0, 0, 0, 0))
    info = bag_info(bag, None, Sensor(n_scan=64))
    assert info["pointcloud"]["ring_field"] is None and info["pointcloud"]["time_field"] is None
    assert not info["imu"]["orientation"] and info["imu"]["acc_unit"] == "g"
    text = format_info(info)
    for line in (
        "deskew (sensor.deskew auto): off, no per-point time field",
        "no ring field: rings computed from elevation over N_SCAN = 64",
        "IMU has no orientation: roll/pitch will be initialised from gravity at standstill",
        "accelerometer norm ≈ 1: IMU reports g, not m/s²",
    ):
        assert line in text
    assert "6-axis" in text
