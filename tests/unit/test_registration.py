"""Scan-to-map registration and the keyframe store on synthetic structured scenes.

The scenes are sampled surfaces (ground, walls, boxes) and vertical lines (poles, box edges);
the map and the scan are independent samples of the same geometry, as two real scans are.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.config import Mapping
from lio.geometry import rotation_from_rpy, rpy_from_rotation
from lio.mapping.keyframes import Keyframe, KeyframeStore
from lio.mapping.registration import (
    REASSOCIATE_DISPLACEMENT_M,
    LocalMap,
    RegistrationResult,
    _PointMatches,
    blend_with_imu,
    match_moved,
    register_scan,
)

NOISE_M = 0.01


def make_pose(x=0.0, y=0.0, z=0.0, roll=0.0, pitch=0.0, yaw=0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_from_rpy(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def _rect(rng, origin, u, v, n):
    """n random points on the rectangle origin + a u + b v, a, b in [0, 1]."""
    ab = rng.uniform(0.0, 1.0, (n, 2))
    return np.asarray(origin) + ab[:, :1] * np.asarray(u) + ab[:, 1:] * np.asarray(v)


def _segment(rng, a, b, n):
    s = rng.uniform(0.0, 1.0, (n, 1))
    return np.asarray(a) + s * (np.asarray(b) - np.asarray(a))


def _box(yaw, centre, size):
    """Corners of the bottom face of a box (4,3) and its height."""
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy = size[0] / 2, size[1] / 2
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    xy = local @ np.array([[c, s], [-s, c]]) + centre
    return np.column_stack([xy, np.zeros(4)]), size[2]


BOXES = [
    (0.5, (8.0, 5.0), (3.0, 2.0, 2.5)),
    (0.0, (-10.0, -6.0), (4.0, 4.0, 3.0)),
    (0.3, (12.0, -9.0), (2.0, 5.0, 2.0)),
    (-0.4, (-6.0, 9.0), (3.0, 3.0, 4.0)),
]
POLES = [(3.0, -4.0), (-4.0, 2.0), (15.0, 3.0), (-15.0, -2.0), (5.0, 14.0), (0.0, -14.0)]


def structured_scene(rng, density: float):
    """Map-frame (corner_xyz, surf_xyz) of a yard: ground, four walls, boxes, poles.
    ``density`` scales the number of points (1.0: about a voxelised local map)."""
    n = lambda k: int(k * density)  # noqa: E731
    surf = [
        _rect(rng, (-30, -25, 0), (55, 0, 0), (0, 50, 0), n(20000)),
        _rect(rng, (25, -25, 0), (0, 50, 0), (0, 0, 5), n(3000)),
        _rect(rng, (-30, -25, 0), (55, 0, 0), (0, 0, 5), n(3000)),
        _rect(rng, (-30, 25, 0), (55, 0, 0), (0, 0, 5), n(3000)),
        _rect(rng, (-30, -25, 0), (0, 50, 0), (0, 0, 5), n(3000)),
    ]
    corner = []
    for yaw, centre, size in BOXES:
        base, h = _box(yaw, centre, size)
        for k in range(4):
            a, b = base[k], base[(k + 1) % 4]
            surf.append(_rect(rng, a, b - a, (0, 0, h), n(600)))
            corner.append(_segment(rng, a, a + (0, 0, h), n(60)))
        surf.append(_rect(rng, base[0] + (0, 0, h), base[1] - base[0], base[3] - base[0], n(300)))
    for x, y in POLES:
        corner.append(_segment(rng, (x, y, 0), (x, y, 4), n(60)))
    for x, y in [(25, 25), (25, -25), (-30, 25), (-30, -25)]:  # the yard's inner corners
        corner.append(_segment(rng, (x, y, 0), (x, y, 5), n(80)))
    corner, surf = np.concatenate(corner), np.concatenate(surf)
    return (corner + rng.normal(0, NOISE_M, corner.shape), surf + rng.normal(0, NOISE_M, surf.shape))


def corridor_scene(rng, density: float):
    """Two parallel walls along x and the ground: nothing fixes x. Corners are the two
    wall-ground junctions, which run along x too."""
    n = lambda k: int(k * density)  # noqa: E731
    surf = np.concatenate(
        [
            _rect(rng, (-60, -2, 0), (120, 0, 0), (0, 4, 0), n(12000)),
            _rect(rng, (-60, -2, 0), (120, 0, 0), (0, 0, 3), n(8000)),
            _rect(rng, (-60, 2, 0), (120, 0, 0), (0, 0, 3), n(8000)),
        ]
    )
    corner = np.concatenate(
        [_segment(rng, (-60, -2, 0), (60, -2, 0), n(1500)), _segment(rng, (-60, 2, 0), (60, 2, 0), n(1500))]
    )
    return (corner + rng.normal(0, NOISE_M, corner.shape), surf + rng.normal(0, NOISE_M, surf.shape))


def scan_of(corner_map, surf_map, T_map_lidar, max_range_m=40.0):
    """The scene's points within range, in the LiDAR frame."""
    T_lidar_map = np.linalg.inv(T_map_lidar)
    out = []
    for xyz in (corner_map, surf_map):
        local = xyz @ T_lidar_map[:3, :3].T + T_lidar_map[:3, 3]
        out.append(local[np.linalg.norm(local, axis=1) < max_range_m].astype(np.float32))
    return out


def pose_error(T_a, T_b):
    dT = np.linalg.inv(T_a) @ T_b
    angle = np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1))
    return float(np.linalg.norm(dT[:3, 3])), float(np.rad2deg(angle))


@pytest.fixture(scope="module")
def yard():
    rng = np.random.default_rng(7)
    corner_map, surf_map = structured_scene(rng, 1.0)
    local_map = LocalMap.from_points(corner_map, surf_map)
    T_true = make_pose(2.0, 1.0, 1.8, yaw=np.deg2rad(20))
    corner_scan, surf_scan = scan_of(*structured_scene(rng, 1.0), T_true)
    # VLP-16-sized after downsampling: ~1.5k corner, 5k surface points
    surf_scan = surf_scan[rng.permutation(len(surf_scan))[:5000]]
    return local_map, T_true, corner_scan, surf_scan


# --- registration -----------------------------------------------------------------------


def test_recovers_known_offset(yard):
    local_map, T_true, corner_scan, surf_scan = yard
    offset = make_pose(0.5, 0.3, 0.1, roll=np.deg2rad(1), yaw=np.deg2rad(3))
    T_init = T_true @ offset
    result = register_scan(corner_scan, surf_scan, local_map, T_init)
    assert result.ok and result.converged, result.reason
    assert not result.degenerate
    dt, dr = pose_error(T_true, result.T_map_lidar)
    assert dt < 0.02 and dr < 0.1, (dt, dr)
    assert result.num_corner > 50 and result.num_surf > 500
    # the start was 0.6 m / 3 deg off: the answer moved far from it
    assert pose_error(T_init, result.T_map_lidar)[0] > 0.5


def test_converges_in_few_iterations_from_good_prediction(yard):
    local_map, T_true, corner_scan, surf_scan = yard
    T_init = T_true @ make_pose(0.03, -0.02, 0.01, yaw=np.deg2rad(0.3))
    result = register_scan(corner_scan, surf_scan, local_map, T_init)
    assert result.ok and result.converged
    assert result.iterations <= 8
    dt, dr = pose_error(T_true, result.T_map_lidar)
    assert dt < 0.02 and dr < 0.1, (dt, dr)


def test_corridor_is_degenerate_and_free_direction_stays():
    rng = np.random.default_rng(3)
    corner_map, surf_map = corridor_scene(rng, 1.0)
    local_map = LocalMap.from_points(corner_map, surf_map)
    T_true = make_pose(0.0, 0.5, 1.5)
    corner_scan, surf_scan = scan_of(*corridor_scene(rng, 0.3), T_true)
    T_init = T_true @ make_pose(0.3, -0.2, 0.05, yaw=np.deg2rad(1.0))
    result = register_scan(corner_scan, surf_scan, local_map, T_init)
    assert result.ok and result.degenerate
    assert result.eigenvalues[0] < 100.0 <= result.eigenvalues[1]
    T = result.T_map_lidar
    # constrained: y, z and the rotation come back to the truth
    assert abs(T[1, 3] - T_true[1, 3]) < 0.02 and abs(T[2, 3] - T_true[2, 3]) < 0.02
    assert pose_error(T_true, T)[1] < 0.1
    # free: x (along the corridor, map frame) stays where the prediction put it
    assert abs(T[0, 3] - T_init[0, 3]) < 0.01


def test_too_few_features_keeps_prediction(yard):
    local_map, T_true, corner_scan, surf_scan = yard
    T_init = T_true @ make_pose(0.1)
    result = register_scan(corner_scan[:10], surf_scan, local_map, T_init)  # needs > 10
    assert not result.ok and "too few features" in result.reason
    np.testing.assert_array_equal(result.T_map_lidar, T_init)
    result = register_scan(corner_scan, surf_scan[:100], local_map, T_init)
    assert not result.ok


def test_too_few_correspondences_keeps_prediction(yard):
    local_map, T_true, corner_scan, surf_scan = yard
    T_far = make_pose(500.0, 0.0, 0.0)  # nothing of the map within 1 m of any point
    result = register_scan(corner_scan, surf_scan, local_map, T_far)
    assert not result.ok and "correspondences" in result.reason
    np.testing.assert_array_equal(result.T_map_lidar, T_far)
    empty = LocalMap.from_points(np.empty((0, 3)), np.empty((0, 3)))
    assert not register_scan(corner_scan, surf_scan, empty, T_true).ok


def test_register_scan_is_repeatable_and_converges_from_a_small_offset(yard):
    """VLP-16-sized: ~1.5k corner + ~5k surface points (tools/kernel_benchmark.py times it)."""
    local_map, T_true, corner, surf = yard
    T_init = T_true @ make_pose(0.05, -0.03, 0.02, yaw=np.deg2rad(0.5), roll=np.deg2rad(0.2))
    first = register_scan(corner, surf, local_map, T_init)
    again = register_scan(corner, surf, local_map, T_init)
    assert first.ok and first.converged and pose_error(T_true, first.T_map_lidar)[0] < 0.02
    np.testing.assert_array_equal(first.T_map_lidar, again.T_map_lidar)  # deterministic
    assert first.iterations < 30


def test_only_the_points_the_pose_moved_are_matched_again(yard):
    """A small turn moves the far points more than REASSOCIATE_DISPLACEMENT_M and the near ones
    less: exactly the far ones are queried again, the others keep their lines and planes."""
    local_map, T_true, corner_scan, surf_scan = yard
    corner, surf = corner_scan.astype(np.float64), surf_scan.astype(np.float64)
    lines, planes = _PointMatches(corner), _PointMatches(surf)
    R, t = T_true[:3, :3], T_true[:3, 3]
    match_moved(lines, planes, local_map, R, t, first=True)
    assert len(planes.index) > 1000 and len(lines.index) > 50
    np.testing.assert_allclose(planes.matched_at, surf @ R.T + t)
    before = {name: (m.matched_at.copy(), m.centre.copy(), m.found.copy()) for name, m in (("l", lines), ("p", planes))}

    turn = rotation_from_rpy(0.0, 0.0, np.deg2rad(0.15))  # about the map's z, through the LiDAR
    R2 = turn @ R
    match_moved(lines, planes, local_map, R2, t, first=False)
    for name, m, pts in (("l", lines, corner), ("p", planes, surf)):
        at0, centre0, found0 = before[name]
        moved = np.linalg.norm(pts @ R2.T + t - at0, axis=1) > REASSOCIATE_DISPLACEMENT_M
        assert 0 < moved.sum() < len(pts), (name, moved.sum())
        np.testing.assert_array_equal(m.matched_at[~moved], at0[~moved])  # kept where they were
        np.testing.assert_allclose(m.matched_at[moved], (pts @ R2.T + t)[moved])  # queried again
        np.testing.assert_array_equal(m.centre[~moved], centre0[~moved])
        np.testing.assert_array_equal(m.found[~moved], found0[~moved])
        assert np.array_equal(m.index, np.flatnonzero(m.found))
    # The moved points' new matches are what a fresh query from the new pose gives them.
    fresh_l, fresh_p = _PointMatches(corner), _PointMatches(surf)
    match_moved(fresh_l, fresh_p, local_map, R2, t, first=True)
    moved_p = np.linalg.norm(surf @ R2.T + t - before["p"][0], axis=1) > REASSOCIATE_DISPLACEMENT_M
    np.testing.assert_array_equal(planes.found[moved_p], fresh_p.found[moved_p])
    np.testing.assert_array_equal(planes.centre[moved_p & fresh_p.found], fresh_p.centre[moved_p & fresh_p.found])

    # Nothing moved: nothing is queried (the answers stay the same objects' contents).
    at_before = planes.matched_at.copy()
    match_moved(lines, planes, local_map, R2, t, first=False)
    np.testing.assert_array_equal(planes.matched_at, at_before)


# --- blend_with_imu ---------------------------------------------------------------------


def test_blend_pulls_roll_pitch_toward_imu_and_keeps_yaw():
    T = make_pose(1.0, 2.0, 0.5, roll=0.10, pitch=-0.05, yaw=1.0)
    out = blend_with_imu(T, (0.0, 0.05), rpy_weight=0.5, z_tolerance_m=1000, rotation_tolerance_rad=1000)
    roll, pitch, yaw = rpy_from_rotation(out[:3, :3])
    assert roll == pytest.approx(0.05, abs=1e-9)
    assert pitch == pytest.approx(0.0, abs=1e-9)
    assert yaw == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(out[:3, 3], T[:3, 3])


def test_blend_takes_short_way_round_and_skips_without_imu():
    T = make_pose(roll=np.pi - 0.1)
    out = blend_with_imu(T, (-np.pi + 0.1, 0.0), 0.5, 1000, 1000)
    assert abs(abs(rpy_from_rotation(out[:3, :3])[0]) - np.pi) < 1e-9  # through +-pi, not 0
    T = make_pose(roll=0.1, pitch=0.2, z=0.3)
    np.testing.assert_allclose(blend_with_imu(T, None, 0.5, 1000, 1000), T, atol=1e-12)
    # near gimbal lock the IMU is not trusted (LIO-SAM: |imu pitch| < 1.4)
    np.testing.assert_allclose(blend_with_imu(T, (0.0, 1.45), 0.5, 1000, 1000), T, atol=1e-12)


def test_blend_clamps_roll_pitch_and_z():
    T = make_pose(0.0, 0.0, 3.0, roll=0.3, pitch=-0.4, yaw=0.7)
    out = blend_with_imu(T, None, 0.0, z_tolerance_m=1.0, rotation_tolerance_rad=0.1)
    roll, pitch, yaw = rpy_from_rotation(out[:3, :3])
    assert (roll, pitch) == (pytest.approx(0.1), pytest.approx(-0.1))
    assert yaw == pytest.approx(0.7) and out[2, 3] == pytest.approx(1.0)
    np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-12)


# --- keyframe store ---------------------------------------------------------------------


def _keyframe(index, T, stamp_s, rng, n_corner=300, n_surf=1000):
    return Keyframe(
        index=index,
        stamp_ns=int(round(stamp_s * 1e9)),
        T_map_lidar=T,
        corner_lidar=rng.uniform(-20, 20, (n_corner, 3)).astype(np.float32),
        corner_intensity=np.ones(n_corner, np.float32),
        surf_lidar=rng.uniform(-20, 20, (n_surf, 3)).astype(np.float32),
        surf_intensity=np.ones(n_surf, np.float32),
    )


def test_keyframe_thresholds():
    store = KeyframeStore(Mapping(keyframe_dist_m=1.0, keyframe_angle_rad=0.2))
    T0 = make_pose(5.0, 3.0, 0.0, yaw=0.5)
    assert store.is_keyframe(None, T0)
    assert not store.is_keyframe(T0, T0 @ make_pose(0.99, 0, 0, yaw=0.19, roll=0.19, pitch=-0.19))
    assert store.is_keyframe(T0, T0 @ make_pose(0.6, 0.6, 0.6))  # length 1.04 m
    assert store.is_keyframe(T0, T0 @ make_pose(yaw=-0.2))
    assert store.is_keyframe(T0, T0 @ make_pose(roll=0.21))
    assert store.is_keyframe(T0, T0 @ make_pose(pitch=0.2))


def test_local_map_selection_radius_density_and_recent():
    cfg = Mapping(keyframe_search_radius_m=50.0, keyframe_density_m=2.0, recent_keyframe_s=10.0)
    store = KeyframeStore(cfg)
    rng = np.random.default_rng(1)
    # 0..59 along x every 0.5 m, one per second; then 60..69 jump 100 m away, 0.5 s apart.
    xs = [0.5 * i for i in range(60)] + [130.0 + 0.5 * i for i in range(10)]
    stamps = [float(i) for i in range(60)] + [60.0 + 0.5 * i for i in range(10)]
    for i, (x, s) in enumerate(zip(xs, stamps)):
        store.add(_keyframe(i, make_pose(x, 0.1, 0.0), s, rng, 20, 50))
    assert len(store) == 70 and store.positions().shape == (70, 3)
    sel = store.select_local_keyframes(stamps[-1])
    # the old track is >50 m from the newest keyframe: none of it, even what is recent in time
    assert sel.min() >= 60 and 69 in sel
    # newest 10 are all within 10 s: all present though several share a 2 m density cell
    np.testing.assert_array_equal(sel, np.arange(60, 70))

    store2 = KeyframeStore(cfg)
    for i, (x, s) in enumerate(zip(xs[:60], stamps[:60])):
        store2.add(_keyframe(i, make_pose(x, 0.1, 0.0), s, rng, 20, 50))
    sel = store2.select_local_keyframes(59.0)
    recent = np.arange(50, 60)  # stamps 50..59 are within 10 s of 59
    assert set(recent) <= set(sel)
    old = sel[sel < 50]
    # older ones thinned to about one per 2 m cell (4 keyframes per cell along this track)
    assert 5 <= len(old) <= 14
    assert np.all(np.diff(store2.positions()[old, 0]) >= 1.0)
    # a scan 30 s later: nothing is recent, only the density-thinned set remains
    assert len(store2.select_local_keyframes(89.0)) < len(sel)


def test_local_map_contents_cache_and_invalidation():
    cfg = Mapping(corner_leaf_m=0.2, surf_leaf_m=0.4)
    store = KeyframeStore(cfg)
    rng = np.random.default_rng(2)
    for i in range(3):
        store.add(_keyframe(i, make_pose(0.3 * i, 0, 0), float(i), rng, 50, 100))
    m1 = store.local_map(2.5)
    assert store.local_map_builds == 1
    # features really are in the map frame: each keyframe's points moved by its pose
    assert len(m1.corner_xyz) <= 150 and len(m1.surf_xyz) <= 300
    kf = store[1]
    expected = kf.corner_lidar.astype(float) + kf.T_map_lidar[:3, 3]
    assert np.min(np.linalg.norm(m1.corner_xyz[:, None] - expected[None], axis=2), axis=0).max() < 0.2 * np.sqrt(3)
    assert store.local_map(2.6) is m1 and store.local_map_builds == 1  # nothing changed
    poses = store.poses()
    store.update_poses(poses)  # same poses: still cached
    assert store.local_map(2.6) is m1
    poses[1] = make_pose(0.3, 5.0, 0.0)
    store.update_poses(poses)
    m2 = store.local_map(2.6)
    assert m2 is not m1 and store.local_map_builds == 2
    np.testing.assert_allclose(store[1].T_map_lidar, poses[1])
    moved = store[1].corner_lidar.astype(float) + (0.3, 5.0, 0.0)
    assert np.min(np.linalg.norm(m2.corner_xyz[:, None] - moved[None], axis=2), axis=0).max() < 0.2 * np.sqrt(3)
    store.add(_keyframe(3, make_pose(0.9, 0, 0), 3.0, rng, 50, 100))
    assert store.local_map(3.1) is not m2 and store.local_map_builds == 3
    with pytest.raises(ValueError):
        store.update_poses(poses)  # wrong count


def test_one_pose_updated_is_all_poses_updated_with_one_changed():
    """update_pose(i, T) leaves the store as update_poses would; the pose buffers grow past
    their first capacity without losing a row."""
    stores = [KeyframeStore(Mapping()), KeyframeStore(Mapping())]
    for store in stores:
        for i in range(70):
            store.add(_keyframe(i, make_pose(0.3 * i, 0, 0), float(i), np.random.default_rng(i), 5, 10))
    a, b = stores
    np.testing.assert_array_equal(a.poses()[:, 0, 3], [0.3 * i for i in range(70)])
    np.testing.assert_allclose(a.stamps_s, np.arange(70.0), atol=1e-9)
    a.local_map(69.5), b.local_map(69.5)
    T = make_pose(20.0, 1.0, 0.0, yaw=0.1)
    poses = b.poses()
    poses[68] = T
    a.update_pose(68, T)
    b.update_poses(poses)
    np.testing.assert_array_equal(a.poses(), b.poses())
    np.testing.assert_array_equal(a[68].T_map_lidar, T)
    assert a._pose_rev.tolist() == b._pose_rev.tolist() and a._pose_rev[68] == 1
    a.update_pose(68, T)  # the same pose again: nothing moved
    assert a._pose_rev[68] == 1
    assert a.local_map(69.5).surf_xyz.tobytes() == b.local_map(69.5).surf_xyz.tobytes()
    with pytest.raises(ValueError):
        a.update_pose(70, T)


def test_local_map_of_50_keyframes_is_cached_and_updated():
    """50 VLP-16-sized keyframes (tools/kernel_benchmark.py times it)."""
    store = KeyframeStore(Mapping())
    rng = np.random.default_rng(5)
    corner_map, surf_map = structured_scene(rng, 4.0)
    for i in range(50):  # a 16 m circle, 2 m apart: every keyframe has its own density cell
        a = 2 * np.pi * i / 50
        T = make_pose(16 * np.cos(a) - 2, 16 * np.sin(a), 1.8, yaw=a + np.pi / 2)
        c, s = scan_of(corner_map[rng.random(len(corner_map)) < 0.25], surf_map[rng.random(len(surf_map)) < 0.04], T)
        kf = Keyframe(i, int(i * 1e9), T, c, np.ones(len(c), np.float32), s, np.ones(len(s), np.float32))
        store.add(kf)
    m = store.local_map(49.5)
    builds = store.local_map_builds
    assert len(store.last_selection) >= 45 and len(m.corner_xyz) and len(m.surf_xyz)
    assert store.local_map(49.6) is m and store.local_map_builds == builds  # nothing changed: cached
    poses = store.poses()
    poses[:, 1, 3] += 0.001  # every pose revised by a millimetre (a GPS or loop update): not rebuilt
    store.update_poses(poses)
    full = store.local_map_full_builds
    assert store.local_map(49.5) is m and store.local_map_full_builds == full
    poses[-1, 0, 3] += 0.5  # one keyframe moved enough to matter: the map is built again
    store.update_poses(poses)
    moved = store.local_map(49.5)
    assert moved is not m and store.local_map_builds == builds + 1 and store.local_map_full_builds == full + 1


def test_neighbourhood_fits_agree_with_eigh():
    """The compiled line/plane fits against numpy's eigh on the same 5-point neighbourhoods."""
    from lio.mapping.voxel_map import PLANE_MIN_MID_RATIO, fit_neighbourhoods

    rng = np.random.default_rng(3)
    n = 400
    # Half planes (noisy, random orientation), half lines.
    centres = rng.uniform(-20, 20, (n, 3))
    pts = []
    for i in range(n):
        R = Rotation.random(random_state=i).as_matrix()
        if i % 2 == 0:
            local = np.c_[rng.uniform(-0.5, 0.5, (5, 2)), rng.normal(0, 0.01, 5)]
        else:
            local = np.c_[rng.uniform(-0.8, 0.8, 5), rng.normal(0, 0.02, (5, 2))]
        pts.append(centres[i] + local @ R.T)
    map_xyz = np.concatenate(pts)
    idx = np.arange(5 * n, dtype=np.int64).reshape(n, 5)
    nb = map_xyz[idx]
    cov = np.einsum("mki,mkj->mij", nb - nb.mean(1, keepdims=True), nb - nb.mean(1, keepdims=True)) / 5
    lam, vec = np.linalg.eigh(cov)
    ok_p, centre, normal = fit_neighbourhoods(map_xyz, idx, False, 0.2)
    ok_l, _, direction = fit_neighbourhoods(map_xyz, idx, True, 3.0)
    np.testing.assert_allclose(centre, nb.mean(1), atol=1e-12)
    np.testing.assert_allclose(np.abs(np.einsum("mi,mi->m", normal, vec[:, :, 0])), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.einsum("mi,mi->m", direction, vec[:, :, 2])), 1.0, atol=1e-6)
    dev = np.abs(np.einsum("mki,mi->mk", nb - nb.mean(1, keepdims=True), vec[:, :, 0])).max(1)
    np.testing.assert_array_equal(ok_p, (dev <= 0.2) & (lam[:, 1] > PLANE_MIN_MID_RATIO * lam[:, 2]))
    assert not ok_p[1::2].any() and ok_p[0::2].mean() > 0.8  # lines fit no plane; most patches do
    np.testing.assert_array_equal(ok_l, lam[:, 2] > 3.0 * lam[:, 1])
    assert ok_l[1::2].all() and not ok_l[0::2].all()


def test_keyframe_features_live_in_the_archive_file_and_read_back_exactly(tmp_path):
    store = KeyframeStore(Mapping(), spill_dir=tmp_path)
    rng = np.random.default_rng(7)
    given = [_keyframe(i, make_pose(float(i)), float(i), rng, 30 * i, 100 + i) for i in range(4)]  # 0 corners first
    for kf in given:
        store.add(kf)
    names = ("corner_lidar", "corner_intensity", "surf_lidar", "surf_intensity")
    for kf in given:
        for name in names:
            back = getattr(store[kf.index], name)
            assert back.dtype == np.float32 and back.shape == getattr(kf, name).shape
            assert back.tobytes() == getattr(kf, name).tobytes()
    # The bytes are in the (unnamed) file, not in the store: 16 bytes per point.
    archive = store._archive._file
    assert os.fstat(archive.fileno()).st_size == sum(16 * (len(kf.corner_lidar) + len(kf.surf_lidar)) for kf in given)
    assert list(tmp_path.iterdir()) == []  # nothing left behind in the folder
    held = [name for name in type(store[1]).__slots__ if isinstance(getattr(store[1], name), np.ndarray)]
    assert held == ["T_map_lidar"]
    copy = store[2].surf_lidar
    copy[:] = 0.0  # a read is the caller's own copy
    assert store[2].surf_lidar.tobytes() == given[2].surf_lidar.tobytes()


def test_keyframe_features_stay_in_memory_when_the_archive_cannot_be_written(monkeypatch, caplog):
    store = KeyframeStore(Mapping())
    rng = np.random.default_rng(8)
    first = _keyframe(0, make_pose(), 0.0, rng, 20, 40)
    store.add(first)

    def full_disk(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("lio.mapping.keyframes.os.pwrite", full_disk)
    second = _keyframe(1, make_pose(1.0), 1.0, rng, 20, 40)
    with caplog.at_level("WARNING", logger="lio"):
        store.add(second)
        store.add(_keyframe(2, make_pose(2.0), 2.0, rng, 20, 40))
    assert "kept in memory" in caplog.text and "No space left" in caplog.text
    assert len(store.archive.warnings) == 1 and "keyframe 1 on" in store.archive.warnings[0]  # for report.json
    assert store[0].surf_lidar.tobytes() == first.surf_lidar.tobytes()  # written before the failure
    assert store[1].corner_lidar.tobytes() == second.corner_lidar.tobytes()
    assert len(store[2].surf_intensity) == 40


def test_map_parts_are_the_assembled_map():
    from lio.mapping.keyframes import assemble_map

    store = KeyframeStore(Mapping())
    rng = np.random.default_rng(9)
    given = [_keyframe(i, make_pose(float(i), 2.0, yaw=0.3 * i), float(i), rng, 5 * i, 50) for i in range(5)]
    for kf in given:
        store.add(kf)
    poses = store.poses()
    poses[:, 1, 3] += 3.0  # the optimised poses, not the stored ones
    for kind in ("corner", "surf"):
        parts = store.map_parts(kind, poses)
        xyz, inten = assemble_map(
            poses, [getattr(k, f"{kind}_lidar") for k in given], [getattr(k, f"{kind}_intensity") for k in given]
        )
        whole = parts.whole()
        assert len(parts) == len(xyz) and whole[0].dtype == np.float32
        assert whole[0].tobytes() == xyz.tobytes() and whole[1].tobytes() == inten.tobytes()
        assert parts.whole()[0].tobytes() == xyz.tobytes()  # made again on a second pass
    with pytest.raises(ValueError, match="5 keyframes"):
        store.map_parts("surf", poses[:3])


def test_saved_scans_are_kept_in_the_archive_and_read_back_exactly():
    from lio.mapping.keyframes import SavedScans

    store = KeyframeStore(Mapping())
    scans = SavedScans(store.archive)
    rng = np.random.default_rng(10)
    given = {k: (rng.normal(size=(50 + k, 3)), rng.random(50 + k).astype(np.float32)) for k in (0, 3, 7)}
    for k, (xyz, inten) in given.items():
        scans.add(k, xyz, inten)
    assert sorted(scans) == [0, 3, 7] and len(scans) == 3 and bool(scans)
    for k, (xyz, inten) in given.items():
        back = scans[k]
        assert back[0].dtype == np.float64 and back[0].tobytes() == xyz.tobytes()
        assert back[1].tobytes() == inten.tobytes()
    assert os.fstat(store.archive._file.fileno()).st_size == sum(28 * len(xyz) for xyz, _ in given.values())
    with pytest.raises(KeyError):
        scans[1]


def test_archive_reads_the_same_without_preadv(monkeypatch):
    """macOS has os.pread but not os.preadv."""
    from lio.mapping.keyframes import FeatureArchive

    archive = FeatureArchive()
    xyz = np.random.default_rng(11).normal(size=(300, 3)).astype(np.float32)
    slot = archive.append((xyz, np.zeros(0, np.float32)), "a test array")
    monkeypatch.delattr(os, "preadv")
    back = archive.read(slot, 0)
    assert back.tobytes() == xyz.tobytes() and back.flags.writeable and archive.read(slot, 1).shape == (0,)


def test_pose_changes_is_pose_change_of_each_pair():
    """The local map's moved-keyframe check takes all its keyframes at once: the same numbers as
    one pair at a time, to rounding. Not bit for bit: the batched inverse (einsum) and norm
    reduce in another order than the single pair's, and on an AVX-512 machine the translations
    differ in the last bits (1e-12 relative), which a centimetre threshold cannot see."""
    from lio.geometry import pose_change, pose_changes

    rng = np.random.default_rng(11)
    A = np.tile(np.eye(4), (200, 1, 1))
    A[:, :3, :3], A[:, :3, 3] = Rotation.random(200, random_state=3).as_matrix(), rng.normal(0, 50, (200, 3))
    B = A.copy()
    B[:, :3, :3] = A[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, 1e-3, (200, 3))).as_matrix()
    B[:, :3, 3] += rng.normal(0, 0.02, (200, 3))
    moved_m, moved_rad = pose_changes(A, B)
    one_by_one = np.array([pose_change(a, b) for a, b in zip(A, B)])
    np.testing.assert_allclose(moved_m, one_by_one[:, 0], rtol=1e-10, atol=0.0)
    np.testing.assert_allclose(moved_rad, one_by_one[:, 1], rtol=1e-10, atol=0.0)
    assert moved_m.min() > 0 and moved_rad.min() > 0


def test_points_on_something_that_moved_do_not_pull_the_pose(yard, monkeypatch):
    """A car that was in the map has driven off; the scan sees where it is now, beside the
    old place: half a metre off the map's surfaces, many points, all on one side. Matches
    beyond ROBUST_GATE_K robust sigmas are left out, so the pose stays where the scene says."""
    from lio.mapping import registration

    local_map, T_true, corner_scan, surf_scan = yard
    rng = np.random.default_rng(11)
    # The old car's top and side, in the map; the scan sees the same shape 0.45 m higher up
    # (a van now where a car was): ~15 % of the scan's surface points.
    car_map = np.concatenate(
        [_rect(rng, (4, -3, 1.5), (4, 0, 0), (0, 2, 0), 4000), _rect(rng, (4, -3, 0.3), (4, 0, 0), (0, 0, 1.2), 3000)]
    )
    moved = car_map + (0.0, 0.0, 0.45)
    T_lidar_map = np.linalg.inv(T_true)
    moved_lidar = (moved @ T_lidar_map[:3, :3].T + T_lidar_map[:3, 3]).astype(np.float32)
    with_car = LocalMap.from_points(local_map.corner_xyz, np.concatenate([local_map.surf_xyz, car_map]))
    surf = np.concatenate([surf_scan, moved_lidar[rng.permutation(len(moved_lidar))[:900]]])
    T_init = T_true @ make_pose(0.05, -0.04, 0.03, yaw=np.deg2rad(0.5))
    errors = {}
    for k in (0.0, registration.ROBUST_GATE_K):
        monkeypatch.setattr(registration, "ROBUST_GATE_K", k)
        result = register_scan(corner_scan, surf, with_car, T_init)
        assert result.ok, result.reason
        errors[k] = pose_error(T_true, result.T_map_lidar)[0]
    assert errors[registration.ROBUST_GATE_K] < 0.02 < errors[0.0], errors
    # The van's points are the outliers handed back, to be kept out of the keyframe's map points;
    # the scene's own points are not. (About one in six van points finds no plane at all: near
    # the van's edges their neighbours do not spread both ways.)
    outliers = result.outlier_surf
    on_van = outliers >= len(surf_scan)
    assert on_van.sum() > 0.5 * 900 and (~on_van).sum() < 0.01 * len(surf_scan), (on_van.sum(), (~on_van).sum())


def test_a_scan_without_its_outliers_keeps_every_other_point_in_order():
    from lio.io.records import CloudInfo

    rng = np.random.default_rng(3)
    corner, surf = rng.normal(size=(6, 3)).astype(np.float32), rng.normal(size=(9, 3)).astype(np.float32)
    info = CloudInfo(5, None, corner, np.arange(6, dtype=np.float32), surf, np.arange(9, dtype=np.float32))
    kept = info.without(np.array([1, 4]), None)
    np.testing.assert_array_equal(kept.corner_xyz, corner[[0, 2, 3, 5]])
    np.testing.assert_array_equal(kept.corner_intensity, [0, 2, 3, 5])
    np.testing.assert_array_equal(kept.surf_xyz, surf)
    assert kept.stamp_ns == 5 and len(info.corner_xyz) == 6  # the original is untouched


@pytest.mark.parametrize("best_offset_m, registers_again", [(0.05, False), (0.3, True)])
def test_the_start_alignment_registers_again_only_from_another_solution(monkeypatch, best_offset_m, registers_again):
    """LiDAR-only, while the motion is unknown: the best of the travel hypotheses seeds a second
    registration, unless it lies where the registration from the guess converged already
    (START_SOLUTION_*): that answer is then kept, and its 3 m from the guess need no coarse ICP."""
    from types import SimpleNamespace

    from lio.mapping import large_motion

    rng = np.random.default_rng(2)
    cloud = SimpleNamespace(
        xyz=rng.uniform(-20, 20, (3000, 3)).astype(np.float32), intensity=np.zeros(3000, np.float32)
    )
    info = SimpleNamespace(cloud=cloud)
    local_map = SimpleNamespace(corner_xyz=rng.uniform(-20, 20, (500, 3)), surf_xyz=rng.uniform(-20, 20, (2000, 3)))
    T_res = np.eye(4)
    T_res[:3, 3] = (3.0, 0.0, 0.0)
    T_best = T_res.copy()
    T_best[0, 3] += best_offset_m
    monkeypatch.setattr(large_motion, "start_alignment", lambda xyz, target, guess: T_best.copy())
    coarse = []
    monkeypatch.setattr(large_motion.cloud_alignment, "align", lambda *a, **k: coarse.append(a) and None)

    def result(T):
        return RegistrationResult(T.copy(), False, 3, True, True, 100, 1000, "converged")

    seeds = []

    def register(info_, local_map_, guess):
        seeds.append(guess.copy())
        return result(T_res)  # converges where the first registration did

    motion = SimpleNamespace(T_map_lidar=np.eye(4), times_rel_s=np.zeros(1), T_ref_pose=np.eye(4)[None])
    odometry = SimpleNamespace(
        last_T=np.eye(4),
        prev_T=None,
        last_step_m=lambda: 3.0,
        sweep=lambda t, times, T_now: SimpleNamespace(T_ref_pose=np.eye(4)[None]),
    )
    scan = SimpleNamespace(stamp_s=0.0)
    counts = {}
    res, _ = large_motion.refine_lidar_only(
        odometry, lambda s, m: info, register, counts, scan, motion, result(T_res), info, local_map
    )
    assert counts["start_alignments"] == 1
    assert len(seeds) == int(registers_again)
    assert len(coarse) == int(registers_again)  # not confirmed: the registration moved 3 m from its guess
    if registers_again:
        np.testing.assert_array_equal(seeds[0], T_best)
    np.testing.assert_array_equal(res.T_map_lidar, T_res)
