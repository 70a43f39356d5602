"""The reader's scan gate: header stamps are read from the raw bytes, before decoding."""

from __future__ import annotations

import numpy as np
import pytest
from rosmsgs import make_imu, make_pointcloud2, write_bag

from lio.config import Sensor, Topics
from lio.io.bag import BagReader
from lio.io.records import Scan

T0_NS = 1_700_000_000_123_456_789


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "mcap"])
def test_gate_sees_header_stamps_and_skips_unread(tmp_path, fmt):
    rng = np.random.default_rng(0)
    msgs = []
    for k in range(6):
        stamp = T0_NS + k * 100_000_000
        xyz = rng.uniform(-10, 10, (50, 3)).astype(np.float32)
        # record time deliberately later than the header stamp, as drivers publish after the sweep
        msgs.append(
            (
                "/points",
                "sensor_msgs/msg/PointCloud2",
                stamp + 105_000_000,
                make_pointcloud2(xyz, layout="velodyne", stamp_ns=stamp),
            )
        )
        msgs.append(("/imu", "sensor_msgs/msg/Imu", stamp, make_imu(stamp)))
    bag = write_bag(tmp_path / ("b.bag" if fmt == "ros1" else "b"), fmt, sorted(msgs, key=lambda m: m[2]))
    seen = []

    def gate(stamp_ns: int) -> bool:
        seen.append(stamp_ns)
        return (stamp_ns - T0_NS) // 100_000_000 % 2 == 0

    with BagReader(bag, Topics(pointcloud="/points", imu="/imu", gps="none"), Sensor()) as reader:
        scans = [m for m in reader.messages(scan_gate=gate) if isinstance(m, Scan)]
    assert seen == [T0_NS + k * 100_000_000 for k in range(6)]
    assert [s.stamp_ns for s in scans] == [T0_NS + k * 100_000_000 for k in (0, 2, 4)]
