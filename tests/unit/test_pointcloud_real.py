"""Decoding quirks of real drivers that a plain LIO-SAM params.yaml does not describe."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosmsgs import make_pointcloud2

from lio.config import Sensor
from lio.io.pointcloud import DecodeStats, decode_pointcloud2

STAMP_NS = 1_700_000_000_000_000_000


def _sweep(elevations_deg, columns=900, r=20.0):
    az = np.linspace(np.pi, -np.pi, columns, endpoint=False)  # clockwise, as fired
    el = np.radians(np.asarray(elevations_deg))
    A, E = np.meshgrid(az, el, indexing="ij")  # firing order: column by column
    xyz = np.stack([r * np.cos(E) * np.cos(A), r * np.cos(E) * np.sin(A), r * np.sin(E)], -1).reshape(-1, 3)
    return xyz.astype(np.float32), np.repeat(np.arange(columns), len(el))


def test_hdl64_without_rings_under_liosam_defaults_gets_its_own_field_of_view():
    beams = np.linspace(-24.8, 2.0, 64)
    xyz, _ = _sweep(beams)
    sensor = Sensor(n_scan=64)  # LIO-SAM params have no field of view: the default is +-15 deg
    stats = DecodeStats()
    scan = decode_pointcloud2(
        make_pointcloud2(xyz, {"intensity": np.ones(len(xyz))}, "xyzi", stamp_ns=STAMP_NS), sensor, STAMP_NS, stats
    )
    assert len(np.unique(scan.ring)) == 64
    lo, hi = stats.vertical_fov_deg  # measured for the run, the config left as it was
    assert abs(lo + 24.8) < 0.3 and abs(hi - 2.0) < 0.3
    assert sensor.vertical_fov_deg == (-15.0, 15.0)
    assert stats.measured()["vertical_fov_deg"] == [round(lo, 3), round(hi, 3)]


def test_absolute_point_times_on_another_clock_are_measured_from_the_first_point():
    xyz, column = _sweep(np.linspace(-15, 15, 16))
    gps_minus_utc_s = 37.0
    t_abs = STAMP_NS * 1e-9 + gps_minus_utc_s + column / 900 * 0.1
    fields = {"intensity": np.ones(len(xyz)), "timestamp": t_abs, "ring": np.tile(np.arange(16), 900)}
    scan = decode_pointcloud2(make_pointcloud2(xyz, fields, "hesai", stamp_ns=STAMP_NS), Sensor(), STAMP_NS)
    assert scan.t_rel_s.min() == 0.0 and 0.09 < scan.t_rel_s.max() <= 0.1


def test_constant_point_times_leave_the_scan_as_it_is_unless_azimuth_is_asked_for():
    xyz, column = _sweep(np.linspace(-15, 15, 16))
    fields = {"intensity": np.ones(len(xyz)), "ring": np.tile(np.arange(16), 900), "time": np.zeros(len(xyz))}
    msg = make_pointcloud2(xyz, fields, "velodyne", stamp_ns=STAMP_NS)
    stats = DecodeStats()
    scan = decode_pointcloud2(msg, Sensor(), STAMP_NS, stats)
    assert "time" in scan.filled and not scan.t_rel_s.any() and stats.counts["scans_not_deskewed"] == 1
    scan = decode_pointcloud2(msg, Sensor(deskew="azimuth"), STAMP_NS)  # clockwise, the configured spin
    np.testing.assert_allclose(scan.t_rel_s, column / 900 * 0.1, atol=2e-4)


KITTI_SCAN = Path(__file__).parents[1] / "data" / "kitti_scan0_every8.npy"  # see tests/data/README.md


def test_a_real_kitti_scan_without_times_is_not_deskewed_and_its_storage_order_is_not_taken_for_the_spin():
    """KITTI stores each ring with its azimuth rising, though an HDL-64E spins clockwise: the
    old rule read that order as a counter-clockwise spin and deskewed every scan backwards."""
    xyz = np.load(KITTI_SCAN)
    msg = make_pointcloud2(xyz, None, "xyz", stamp_ns=STAMP_NS)
    stats = DecodeStats()
    scan = decode_pointcloud2(msg, Sensor(n_scan=64), STAMP_NS, stats)  # LIO-SAM's defaults: deskew auto
    assert not scan.t_rel_s.any()
    used, why = stats.deskew
    assert used == "off" and "no per-point time field" in why and "LIO-SAM" in why
    stats = DecodeStats()
    scan = decode_pointcloud2(msg, Sensor(n_scan=64, deskew="azimuth"), STAMP_NS, stats)
    assert stats.deskew[0] == "azimuth" and scan.t_rel_s.max() > 0.05
    assert any("stored turning counter-clockwise" in w and "sensor.spin is 'cw'" in w for w in stats.warnings)


def test_deskew_time_needs_a_time_field():
    import pytest

    from lio.errors import LayoutError

    msg = make_pointcloud2(np.load(KITTI_SCAN), None, "xyz", stamp_ns=STAMP_NS)
    with pytest.raises(LayoutError, match="sensor.deskew is 'time'"):
        decode_pointcloud2(msg, Sensor(n_scan=64, deskew="time"), STAMP_NS)


def test_zero_points_for_no_return_are_dropped():
    xyz, _ = _sweep(np.linspace(-15, 15, 16), columns=100)
    xyz[::3] = 0.0
    fields = {"intensity": np.ones(len(xyz)), "ring": np.tile(np.arange(16), 100), "time": np.zeros(len(xyz)) + 0.01}
    scan = decode_pointcloud2(make_pointcloud2(xyz, fields, "velodyne", stamp_ns=STAMP_NS), Sensor(), STAMP_NS)
    assert len(scan) == len(xyz) - len(xyz[::3])
    assert np.all(np.linalg.norm(scan.xyz, axis=1) > 1.0)
