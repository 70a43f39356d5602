"""PointCloud2 decoding for every driver layout, computed ring/time, bad layouts, fuzz."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosmsgs import TYPESTORE, make_pointcloud2, make_pointcloud_raw

from lio.config import Sensor
from lio.errors import LayoutError
from lio.io.pointcloud import decode_pointcloud2

STAMP_NS = 1_700_000_000_123_456_789
SENSOR = Sensor(n_scan=16, vertical_fov_deg=(-15.0, 15.0), scan_period_s=0.1, spin="cw")
AZIMUTH = SENSOR.model_copy(update={"deskew": "azimuth"})  # point times from azimuth: a cloud without a time field


def spinning_scan(n_cols=360, n_rings=16, spin="cw"):
    """Points in firing order: per column all rings, azimuth decreasing (cw) with time."""
    col = np.repeat(np.arange(n_cols), n_rings)
    ring = np.tile(np.arange(n_rings), n_cols)
    t = col / n_cols * 0.1
    az = 1.0 - 2 * np.pi * col / n_cols if spin == "cw" else 1.0 + 2 * np.pi * col / n_cols
    elev = np.radians(-15.0 + 2.0 * ring)
    r = 10.0 + ring * 0.5
    xyz = np.stack([r * np.cos(elev) * np.cos(az), r * np.cos(elev) * np.sin(az), r * np.sin(elev)], axis=1)
    return xyz.astype(np.float32), ring, t


def test_velodyne_layout():
    xyz, ring, t = spinning_scan()
    msg = make_pointcloud2(
        xyz, {"intensity": np.arange(len(xyz)) % 100, "ring": ring, "time": t}, layout="velodyne", stamp_ns=STAMP_NS
    )
    scan = decode_pointcloud2(msg, SENSOR, STAMP_NS)
    assert scan.xyz.dtype == np.float32 and scan.xyz.shape == (len(xyz), 3)
    np.testing.assert_allclose(scan.xyz, xyz, atol=1e-6)
    np.testing.assert_array_equal(scan.ring, ring)
    assert scan.ring.dtype == np.uint16 and scan.t_rel_s.dtype == np.float32
    np.testing.assert_allclose(scan.t_rel_s, t, atol=1e-7)
    np.testing.assert_allclose(scan.intensity, np.arange(len(xyz)) % 100)
    assert scan.filled == () and scan.stamp_ns == STAMP_NS and scan.frame_id == "lidar"


@pytest.mark.parametrize("layout", ["ouster", "ouster_u8"])
def test_ouster_layout_ns_times_and_extra_fields(layout):
    xyz, ring, t = spinning_scan(n_rings=8)
    msg = make_pointcloud2(
        xyz,
        {
            "intensity": np.full(len(xyz), 7.0),
            "ring": ring,
            "t": np.rint(t * 1e9),
            "reflectivity": np.full(len(xyz), 3),
            "range": np.full(len(xyz), 9999),
        },
        layout=layout,
        stamp_ns=STAMP_NS,
    )
    assert msg.point_step == 48
    scan = decode_pointcloud2(msg, SENSOR, STAMP_NS)
    np.testing.assert_allclose(scan.t_rel_s, t, atol=1e-6)
    np.testing.assert_array_equal(scan.ring, ring)
    np.testing.assert_allclose(scan.intensity, 7.0)


@pytest.mark.parametrize("layout", ["hesai", "robosense"])
def test_absolute_f64_timestamps_become_relative(layout):
    xyz, ring, t = spinning_scan(n_rings=4)
    absolute = STAMP_NS * 1e-9 + t
    msg = make_pointcloud2(
        xyz, {"ring": ring, "timestamp": absolute, "intensity": np.ones(len(xyz))}, layout=layout, stamp_ns=STAMP_NS
    )
    scan = decode_pointcloud2(msg, SENSOR, STAMP_NS)
    # float64 absolute seconds near 1.7e9 carry ~0.2 us resolution
    np.testing.assert_allclose(scan.t_rel_s, t, atol=1e-6)


def test_relative_timestamps_in_timestamp_field_are_kept():
    xyz, ring, t = spinning_scan(n_rings=4)
    msg = make_pointcloud2(xyz, {"ring": ring, "timestamp": t - 0.05}, layout="hesai", stamp_ns=STAMP_NS)
    scan = decode_pointcloud2(msg, SENSOR, STAMP_NS)
    np.testing.assert_allclose(scan.t_rel_s, t - 0.05, atol=1e-7)


def test_xyzi_fills_ring_and_time():
    xyz, ring, t = spinning_scan()
    msg = make_pointcloud2(xyz, {"intensity": np.full(len(xyz), 0.5)}, layout="xyzi", stamp_ns=STAMP_NS)
    scan = decode_pointcloud2(msg, AZIMUTH, STAMP_NS)
    assert set(scan.filled) == {"ring", "time"}
    np.testing.assert_array_equal(scan.ring, ring)  # elevations are exactly the 16 beams
    np.testing.assert_allclose(scan.t_rel_s, t, atol=0.1 / 360 + 1e-6)


def test_xyz_fills_intensity_and_ccw_spin():
    xyz, ring, t = spinning_scan(spin="ccw")
    msg = make_pointcloud2(xyz, layout="xyz", stamp_ns=STAMP_NS)
    sensor = AZIMUTH.model_copy(update={"spin": "ccw"})
    scan = decode_pointcloud2(msg, sensor, STAMP_NS)
    assert set(scan.filled) == {"ring", "time", "intensity"}
    np.testing.assert_allclose(scan.intensity, 0.0)
    np.testing.assert_allclose(scan.t_rel_s, t, atol=0.1 / 360 + 1e-6)


def test_time_from_azimuth_for_ring_ordered_cloud():
    """Cloud stored ring by ring: each ring is its own revolution, times must not pile up."""
    xyz, ring, t = spinning_scan()
    order = np.argsort(ring, kind="stable")
    msg = make_pointcloud2(xyz[order], layout="xyz", stamp_ns=STAMP_NS)
    scan = decode_pointcloud2(msg, AZIMUTH, STAMP_NS)
    np.testing.assert_allclose(scan.t_rel_s, t[order], atol=0.1 / 360 + 1e-6)


def test_ring_from_beam_angles():
    angles = [-30.0, -10.0, -5.0, 0.0, 2.0, 4.0, 8.0, 15.0]
    ring = np.repeat(np.arange(8), 10)
    elev = np.radians(np.asarray(angles)[ring] + 0.3)
    az = np.linspace(0, -6, len(ring))
    xyz = np.stack([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)], axis=1) * 20
    sensor = Sensor(n_scan=8, beam_angles_deg=angles)
    scan = decode_pointcloud2(make_pointcloud2(xyz.astype(np.float32), layout="xyz"), sensor, STAMP_NS)
    np.testing.assert_array_equal(scan.ring, ring)


def test_nonfinite_points_dropped_with_attributes():
    xyz, ring, t = spinning_scan(n_cols=10, n_rings=2)
    xyz[3, 0] = np.nan
    xyz[7, 2] = np.inf
    msg = make_pointcloud2(xyz, {"intensity": np.arange(20.0), "ring": ring, "time": t}, stamp_ns=STAMP_NS)
    scan = decode_pointcloud2(msg, SENSOR, STAMP_NS)
    keep = np.setdiff1d(np.arange(20), [3, 7])
    assert len(scan) == 18 and scan.dropped_nonfinite == 2
    np.testing.assert_allclose(scan.intensity, keep)
    np.testing.assert_array_equal(scan.ring, ring[keep])
    np.testing.assert_allclose(scan.t_rel_s, t[keep], atol=1e-7)


def test_organized_cloud_with_row_padding():
    xyz, ring, t = spinning_scan(n_cols=32, n_rings=4)
    order = np.argsort(ring, kind="stable")  # rows = rings, as Ouster publishes
    cols = [("x", "f4", 0), ("y", "f4", 4), ("z", "f4", 8), ("ring", "u2", 12), ("time", "f4", 16)]
    msg = make_pointcloud_raw(
        cols,
        20,
        {"x": xyz[order, 0], "y": xyz[order, 1], "z": xyz[order, 2], "ring": ring[order], "time": t[order]},
        len(xyz),
        height=4,
        row_step=32 * 20 + 12,
    )
    scan = decode_pointcloud2(msg, SENSOR, STAMP_NS)
    np.testing.assert_allclose(scan.xyz, xyz[order], atol=1e-6)
    np.testing.assert_array_equal(scan.ring, ring[order])


def _msg(fields, point_step=16, width=2, height=1, data=None, bigendian=False, row_step=None):
    T = TYPESTORE.types
    pf = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    row_step = width * point_step if row_step is None else row_step
    data = np.zeros(row_step * height, dtype=np.uint8) if data is None else data
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="l")
    return T["sensor_msgs/msg/PointCloud2"](
        header=hdr,
        height=height,
        width=width,
        fields=pf,
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=row_step,
        data=data,
        is_dense=True,
    )


XYZ = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]


@pytest.mark.parametrize(
    "msg, words",
    [
        (_msg(XYZ, bigendian=True), "big-endian"),
        (_msg(XYZ[:2]), "no x, y, z"),
        (_msg([("x", 0, 7), ("y", 4, 7), ("z", 8, 11)]), "datatype"),
        (_msg(XYZ, point_step=10), "point_step"),
        (_msg(XYZ, data=np.zeros(20, dtype=np.uint8)), "data length"),
        (_msg(XYZ, row_step=8), "row_step"),
    ],
)
def test_layout_errors_name_fields_and_sizes(msg, words):
    with pytest.raises(LayoutError) as err:
        decode_pointcloud2(msg, SENSOR, 10**9)
    assert words in str(err.value)
    assert "x:f32@0" in str(err.value) and "point_step=" in str(err.value)


_field = st.tuples(
    st.sampled_from(["x", "y", "z", "intensity", "ring", "time", "t", "timestamp", "foo"]),
    st.integers(-2, 40),
    st.integers(0, 10),
)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fields=st.lists(_field, max_size=8),
    point_step=st.integers(-1, 48),
    width=st.integers(0, 6),
    height=st.integers(0, 3),
    extra=st.integers(-4, 8),
    seed=st.integers(0, 2**16),
    bigendian=st.booleans(),
)
def test_fuzz_decode_ends_in_scan_or_layout_error(fields, point_step, width, height, extra, seed, bigendian):
    size = max(width * max(point_step, 0) * height + extra, 0)
    data = np.random.default_rng(seed).integers(0, 256, size, dtype=np.uint8)
    T = TYPESTORE.types
    pf = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="l")
    msg = T["sensor_msgs/msg/PointCloud2"](
        header=hdr,
        height=height,
        width=width,
        fields=pf,
        is_bigendian=bigendian,
        point_step=point_step,
        row_step=width * point_step + max(extra, 0) // max(height, 1),
        data=data,
        is_dense=False,
    )
    try:
        scan = decode_pointcloud2(msg, SENSOR, 10**9)
    except LayoutError:
        return
    assert scan.xyz.shape == (len(scan), 3) and len(scan.ring) == len(scan.t_rel_s) == len(scan.intensity)
    assert np.isfinite(scan.xyz).all()


def _rings_by_arctangent(xyz, sensor, fov_deg=None):
    """The rule of ``rings_from_elevation`` written out with an arctangent per point."""
    xyz = np.asarray(xyz, dtype=np.float64)
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    if sensor.beam_angles_deg is not None:
        angles = np.asarray(sensor.beam_angles_deg, dtype=np.float64)
        order = np.argsort(angles)
        sorted_angles = angles[order]
        return order[np.searchsorted(0.5 * (sorted_angles[1:] + sorted_angles[:-1]), elev)]
    lo, hi = fov_deg if fov_deg is not None else sensor.vertical_fov_deg
    step = (hi - lo) / max(sensor.n_scan - 1, 1)
    return np.clip(np.rint((elev - lo) / step), 0, sensor.n_scan - 1)


def _points_at_elevations(elev_deg, rng, dtype):
    az = rng.uniform(-np.pi, np.pi, len(elev_deg))
    h = rng.uniform(0.5, 80.0, len(elev_deg))
    xyz = np.column_stack([h * np.cos(az), h * np.sin(az), h * np.tan(np.radians(elev_deg))])
    return xyz.astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize(
    "sensor",
    [
        Sensor(n_scan=16, vertical_fov_deg=(-15.0, 15.0)),
        Sensor(n_scan=64, vertical_fov_deg=(-24.9, 2.0)),
        Sensor(n_scan=1, vertical_fov_deg=(-15.0, 15.0)),
        Sensor(n_scan=8, beam_angles_deg=[4.0, -30.0, -10.0, -5.0, 0.0, 2.0, 8.0, 15.0]),
    ],
)
def test_rings_without_an_arctangent_are_the_arctangents_rings(sensor, dtype):
    """The division and the count of bounds give each point the ring that its elevation in
    degrees gives, also for points on a ring's bound, straight up or down, or at the origin."""
    from lio.io.pointcloud import DecodeStats, rings_from_elevation

    rng = np.random.default_rng(7)
    stats = DecodeStats()
    stats.vertical_fov_deg = sensor.vertical_fov_deg  # as if measured: points far outside stay
    if sensor.beam_angles_deg is not None:
        a = np.sort(sensor.beam_angles_deg)
        bounds = 0.5 * (a[1:] + a[:-1])
    else:
        lo, hi = sensor.vertical_fov_deg
        step = (hi - lo) / max(sensor.n_scan - 1, 1)
        bounds = lo + (np.arange(max(sensor.n_scan - 1, 0)) + 0.5) * step
    elev = np.concatenate(
        [
            rng.uniform(-40.0, 40.0, 20000),
            np.repeat(bounds, 50),  # on the bounds, as near as the dtype can put them
            np.repeat(bounds, 50) + rng.normal(0.0, 1e-6, 50 * len(bounds)),
        ]
    )
    xyz = np.concatenate(
        [_points_at_elevations(elev, rng, dtype), np.array([[0, 0, 5.0], [0, 0, -5.0], [0, 0, 0]], dtype=dtype)]
    )
    rings = rings_from_elevation(xyz, sensor, stats)
    assert rings.dtype == np.uint16
    np.testing.assert_array_equal(rings, _rings_by_arctangent(xyz, sensor))


def test_rings_from_a_measured_field_of_view_are_the_arctangents_rings():
    """An HDL-64E-like spread (-24.8..+2 deg) under LIO-SAM's default +-15 deg: the first scan
    measures the field of view, and the later ones use it."""
    from lio.io.pointcloud import DecodeStats, rings_from_elevation

    rng = np.random.default_rng(3)
    sensor = Sensor(n_scan=64, vertical_fov_deg=(-15.0, 15.0))
    stats = DecodeStats()
    first = _points_at_elevations(rng.uniform(-24.8, 2.0, 30000), rng, np.float32)
    rings = rings_from_elevation(first, sensor, stats)
    assert stats.vertical_fov_deg is not None and stats.vertical_fov_deg[0] < -24.0
    np.testing.assert_array_equal(rings, _rings_by_arctangent(first, sensor, stats.vertical_fov_deg))
    later = _points_at_elevations(rng.uniform(-26.0, 3.0, 30000), rng, np.float32)
    np.testing.assert_array_equal(
        rings_from_elevation(later, sensor, stats), _rings_by_arctangent(later, sensor, stats.vertical_fov_deg)
    )
    # Inside the configured field of view nothing is measured.
    inside = DecodeStats()
    cloud = _points_at_elevations(rng.uniform(-14.0, 14.0, 5000), rng, np.float32)
    np.testing.assert_array_equal(rings_from_elevation(cloud, sensor, inside), _rings_by_arctangent(cloud, sensor))
    assert inside.vertical_fov_deg is None


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_field_of_view_check_counts_points_on_its_band_as_the_arctangent_does(dtype):
    """The check (the share of points beyond the configured field of view and its margin)
    shares its pass with the rings: points on the band's bounds and a hair either side decide
    it as their elevations in degrees do, at the limit share and one point above it, and the
    rings stay the arctangent's (points beyond the band included)."""
    from lio.io.pointcloud import FOV_MARGIN_DEG, FOV_OUTSIDE_MAX, DecodeStats, rings_from_elevation

    def elevation(xyz):
        xyz = xyz.astype(np.float64)
        return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))

    rng = np.random.default_rng(11)
    sensor = Sensor(n_scan=32, vertical_fov_deg=(-25.0, 15.0))
    band = np.array([-25.0 - FOV_MARGIN_DEG, 15.0 + FOV_MARGIN_DEG])
    n = 20000
    edge = _points_at_elevations(np.repeat(band, 100) + rng.normal(0.0, 1e-7, 200), rng, dtype)
    edge = np.concatenate([edge, _points_at_elevations(np.repeat(band, 100), rng, dtype)])
    edge_beyond = int(np.count_nonzero((elevation(edge) < band[0]) | (elevation(edge) > band[1])))
    for extra in (0, 1):  # the share at the limit (not measured), then one point over it
        k = int(round(FOV_OUTSIDE_MAX * n)) + extra - edge_beyond
        beyond = np.concatenate(
            [rng.uniform(-40.0, band[0] - 0.01, k // 2), rng.uniform(band[1] + 0.01, 40.0, k - k // 2)]
        )
        inside = rng.uniform(band[0] + 0.01, band[1] - 0.01, n - len(edge) - k)
        xyz = np.concatenate([edge, _points_at_elevations(np.concatenate([inside, beyond]), rng, dtype)])
        elev = elevation(xyz)
        assert np.count_nonzero((elev < band[0]) | (elev > band[1])) == int(round(FOV_OUTSIDE_MAX * n)) + extra
        stats = DecodeStats()
        rings = rings_from_elevation(xyz, sensor, stats)
        assert (stats.vertical_fov_deg is not None) == bool(extra)
        np.testing.assert_array_equal(rings, _rings_by_arctangent(xyz, sensor, stats.vertical_fov_deg))
