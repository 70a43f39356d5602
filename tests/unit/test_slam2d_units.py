"""The 2D pipeline's parts on synthetic data: planar poses, scan matching, the grid and its
map_server files, the particle filter's motion model, map agreement."""

from __future__ import annotations

import numpy as np
import pytest
from mapfiles import map_server_load as _map_server_load

from lio.config import Config
from lio.slam2d import grid as grid_mod
from lio.slam2d import matching, pose2
from lio.slam2d.gmapping import _draw_from_motion, _systematic_resample

ROOM = np.array(
    [[0, 0, 6, 0], [6, 0, 6, 4], [6, 4, 0, 4], [0, 4, 0, 0], [3, 0, 3, 1.5], [1, 3, 2, 3], [4.5, 2, 4.5, 3]], float
)


def cast(T_world_laser, angles, segments=ROOM, max_range=3.5):
    """Noise-free ranges from a laser pose to the nearest segment (inf beyond max_range)."""
    o = T_world_laser[:2]
    d = np.stack([np.cos(T_world_laser[2] + angles), np.sin(T_world_laser[2] + angles)], 1)
    p, e = segments[:, :2], segments[:, 2:] - segments[:, :2]
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    den = np.where(den == 0, np.nan, den)
    w = p[None] - o
    t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
    u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    t = np.where((u >= 0) & (u <= 1) & (t > 0), t, np.inf)
    r = np.nanmin(t, 1)
    r[r > max_range] = np.inf
    return r


ANGLES = np.arange(360) * 2 * np.pi / 360


def test_pose2_compose_inverse_between():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    np.testing.assert_allclose(pose2.compose(a, pose2.inverse(a)), 0.0, atol=1e-12)
    np.testing.assert_allclose(pose2.compose(a, pose2.between(a, b)), pose2.compose(b, np.zeros(3)), atol=1e-12)
    T = pose2.to_matrix4(a)
    pts = rng.normal(size=(5, 2))
    for i in range(3):
        expect = (T[i, :2, :2] @ pts.T).T + T[i, :2, 3]
        np.testing.assert_allclose(pose2.transform(a[i], pts), expect, atol=1e-12)


def test_interpolate_unwraps_yaw():
    t = np.array([0, 10, 20], dtype=np.int64)
    poses = np.array([[0, 0, 3.1], [1, 0, -3.1], [2, 0, -3.0]])
    out = pose2.interpolate(np.array([5, 30]), t, poses)
    assert out[0, 0] == pytest.approx(0.5)
    assert abs(pose2.wrap(out[0, 2] - np.pi)) < 0.05  # through pi, not through 0
    np.testing.assert_allclose(out[1], poses[2])


def test_correspondences_are_scipys_nearest_within_the_bound():
    """The map's tree (small_gicp's) gives each scan point the reference point scipy's cKDTree
    gives with distance_upper_bound, including queries a hair either side of the bound and
    within a few ulp of it (cKDTree compares squared distances)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    ref_xy = rng.uniform(-10.0, 10.0, (3000, 2))
    normals = rng.normal(size=(3000, 2))
    ref = matching.LineMap(ref_xy, normals / np.linalg.norm(normals, axis=1, keepdims=True))
    max_dist_m = 0.3
    direction = rng.normal(size=(200, 2))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    offsets = np.concatenate([rng.uniform(0.0, 0.6, 400), max_dist_m * np.array([1 - 1e-9, 1 + 1e-9] * 100)])
    anchors = ref_xy[rng.integers(0, 3000, 600)]
    world = anchors + np.concatenate([direction, direction, direction])[:600] * offsets[:, None]
    T = np.array([0.5, -0.2, 0.3])
    ok, idx = matching._associate(ref, world, T, max_dist_m)
    dist, want = cKDTree(ref_xy).query(world, distance_upper_bound=max_dist_m)
    found = np.isfinite(dist)
    facing = np.einsum("ij,ij->i", ref.normals[np.where(found, want, 0)], T[:2] - world) > 0.0
    assert 0 < ok.sum() < len(world)
    np.testing.assert_array_equal(ok, found & facing)
    np.testing.assert_array_equal(idx[ok], want[ok])
    # Within a few ulp of the bound, from a lone point whose normal faces every query.
    lone = matching.LineMap(np.zeros((1, 2)), np.array([[0.0, 1.0]]))
    angle = rng.uniform(0.1, np.pi - 0.1, 4000)
    radius = max_dist_m * (1.0 + rng.integers(-3, 4, 4000) * 2.0**-52)
    near = np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])
    ok, _ = matching._associate(lone, near, np.array([0.0, 5.0, 0.0]), max_dist_m)
    dist, _ = cKDTree(np.zeros((1, 2))).query(near, distance_upper_bound=max_dist_m)
    assert 0 < ok.sum() < len(near)
    np.testing.assert_array_equal(ok, np.isfinite(dist))


def test_icp_recovers_an_offset_and_flags_a_corridor():
    T_true = np.array([2.0, 2.0, 0.3])
    scan = matching.scan_points(cast(T_true, ANGLES), ANGLES, 0.12, 3.5)
    T_ref = np.array([2.2, 1.9, 0.25])
    ref = _line_map(T_ref, matching.scan_points(cast(T_ref, ANGLES), ANGLES, 0.12, 3.5))
    res = matching.match(scan, ref, T_true + [0.12, -0.08, 0.05], 0.3)
    np.testing.assert_allclose(res.T_map_laser, T_true, atol=5e-3)
    assert res.overlap > 0.8 and res.rmse_m < 0.01 and not res.degenerate
    # Two parallel walls: the axis along them is unconstrained and keeps its guess.
    corridor = np.array([[-20, -1, 20, -1], [-20, 1, 20, 1]], float)
    scan = matching.scan_points(cast(np.zeros(3), ANGLES, corridor), ANGLES, 0.12, 3.5)
    ref = _line_map(np.zeros(3), scan)
    res = matching.match(scan, ref, np.array([0.3, 0.05, 0.0]), 0.3)
    assert res.degenerate
    assert res.T_map_laser[0] == pytest.approx(0.3, abs=1e-6)  # the guess along the corridor
    assert abs(res.T_map_laser[1]) < 5e-3  # across it, matched


def test_the_correlative_search_finds_a_pose_beyond_icps_basin():
    """A loop's guess 1 m and 5 degrees off: ICP within the loop's correspondence distance fits
    little of the scan, the windowed search lands within a cell of the truth, and ICP from
    there recovers the pose."""
    T_true = np.array([2.0, 2.0, 0.3])
    scan = matching.scan_points(cast(T_true, ANGLES), ANGLES, 0.12, 3.5)
    T_ref = np.array([2.2, 1.9, 0.25])
    ref = _line_map(T_ref, matching.scan_points(cast(T_ref, ANGLES), ANGLES, 0.12, 3.5))
    guess = T_true + [0.8, -0.6, np.deg2rad(5.0)]
    stuck = matching.match(scan, ref, guess, 0.3)
    assert stuck.overlap < 0.6 or stuck.rmse_m > 0.08  # a loop would be rejected from here
    wide = matching.correlative_search(scan, ref.points, guess, 1.5, np.deg2rad(6.0), 0.1, np.deg2rad(2.0), 0.1)
    assert np.hypot(*(wide[:2] - T_true[:2])) < 0.15 and abs(pose2.wrap(wide[2] - T_true[2])) < np.deg2rad(2.5)
    res = matching.match(scan, ref, wide, 0.3)
    np.testing.assert_allclose(res.T_map_laser, T_true, atol=5e-3)
    assert res.overlap > 0.8 and res.rmse_m < 0.01


def _line_map(T_map_laser, scan_xy):
    normals, on_line = matching.line_normals(scan_xy, np.zeros(2))
    c, s = np.cos(T_map_laser[2]), np.sin(T_map_laser[2])
    R = np.array([[c, -s], [s, c]])
    return matching.LineMap(pose2.transform(T_map_laser, scan_xy[on_line]), normals[on_line] @ R.T)


def test_thin_wall_faces_do_not_mix():
    """A laser on one side of a 5 cm thick wall is never matched against its far face."""
    wall = np.array([[-5, 0.0, 5, 0.0], [5, 0.05, -5, 0.05]], float)
    below, above = np.array([0.0, -1.0, 0.0]), np.array([0.3, 1.0, 0.0])
    ref_below = matching.scan_points(cast(below, ANGLES, wall[:1]), ANGLES, 0.12, 3.5)
    ref_above = matching.scan_points(cast(above, ANGLES, wall[1:]), ANGLES, 0.12, 3.5)
    both = [_line_map(below, ref_below), _line_map(above, ref_above)]
    ref = matching.LineMap(np.vstack([m.points for m in both]), np.vstack([m.normals for m in both]))
    T_true = np.array([0.1, -0.96, 0.0])
    scan = matching.scan_points(cast(T_true, ANGLES, wall[:1]), ANGLES, 0.12, 3.5)
    res = matching.match(scan, ref, T_true + [0.0, 0.04, 0.0], 0.3)
    assert res.T_map_laser[1] == pytest.approx(T_true[1], abs=3e-3)  # the near face, not between the two


def test_grid_counts_and_map_server_round_trip(tmp_path):
    spec = grid_mod.GridSpec.around(np.array([[0.0, 0.0], [6.0, 4.0]]), 0.2, 0.05)
    count = grid_mod.CountGrid(spec)
    poses = np.array([[1.5, 2.0, 0.0], [4.0, 1.0, 1.0]])
    ranges = np.stack([cast(p, ANGLES) for p in poses]).astype(np.float32)
    ranges[0, :10] = np.nan  # invalid beams are skipped
    ranges[0, 10:20] = 0.0  # dropouts too
    count.add_scans(poses, np.tile(ANGLES, (2, 1)), ranges, np.full(2, 0.12), 3.5)
    occ = count.occupancy(0.25)
    occupied = grid_mod.occupied_xy(occ, spec)
    # every occupied cell is on a wall
    d = np.min([_segment_distance(occupied, s) for s in ROOM], axis=0)
    assert len(occupied) > 200 and d.max() < 0.05 * 0.75
    # the laser's own cell is free
    assert occ[int((2.0 - spec.origin_xy[1]) / 0.05), int((1.5 - spec.origin_xy[0]) / 0.05)] == grid_mod.FREE

    grid, cut = grid_mod.crop(occ, spec)
    pgm, yml = grid_mod.write_map(tmp_path / "map.yaml", grid, cut)
    back, back_spec = _map_server_load(yml)
    np.testing.assert_array_equal(back, grid)
    assert back_spec == pytest.approx((cut.origin_xy[0], cut.origin_xy[1], cut.resolution_m))
    ours, our_spec = grid_mod.read_map(yml)
    np.testing.assert_array_equal(ours, grid)
    assert our_spec.shape == cut.shape


def _segment_distance(xy, seg):
    a, b = seg[:2], seg[2:]
    t = np.clip(((xy - a) @ (b - a)) / np.dot(b - a, b - a), 0, 1)
    return np.linalg.norm(xy - (a + t[:, None] * (b - a)), axis=1)


def test_map_agreement():
    true_xy = np.column_stack([np.arange(100) * 0.05, np.zeros(100)])
    same = grid_mod.map_agreement(true_xy, true_xy, 0.05)
    assert same["f1"] == pytest.approx(1.0)
    shifted = grid_mod.map_agreement(true_xy + [0, 0.05], true_xy, 0.05)  # one cell off: still agrees
    assert shifted["f1"] == pytest.approx(1.0)
    far = grid_mod.map_agreement(true_xy + [0, 0.15], true_xy, 0.05)
    assert far["f1"] == 0.0
    half = grid_mod.map_agreement(true_xy[:50], true_xy, 0.05)
    assert half["precision"] == 1.0 and half["recall"] == pytest.approx(0.5, abs=0.02)


def test_motion_model_noise_scales_with_motion():
    cfg = Config().slam2d
    rng = np.random.default_rng(0)
    start = np.zeros((4000, 3))
    still = _draw_from_motion(rng, start, np.zeros(3), cfg)
    moved = _draw_from_motion(rng, start, np.array([0.5, 0.0, 0.0]), cfg)
    assert np.std(moved[:, 0]) > 3 * np.std(still[:, 0])
    assert np.mean(moved[:, 0]) == pytest.approx(0.5, abs=0.01)
    quiet = cfg.model_copy(update={"srr": 0.0, "srt": 0.0, "str": 0.0, "stt": 0.0})
    np.testing.assert_allclose(_draw_from_motion(rng, start[:3], np.array([0.5, 0.1, 0.2]), quiet)[0], [0.5, 0.1, 0.2])


def test_systematic_resampling_follows_the_weights():
    rng = np.random.default_rng(0)
    w = np.array([0.0, 0.5, 0.0, 0.5])
    idx = _systematic_resample(rng, w)
    assert sorted(idx.tolist()) == [1, 1, 3, 3]


def test_deskew_moves_a_rotating_lasers_beams_to_the_first_beams_time():
    """A laser sweeping its 360 beams over 0.2 s on a robot turning at 1 rad/s and driving at
    0.2 m/s: each beam is cast from the pose at its own time; deskewed, the points fit the
    walls from the pose at the header stamp."""
    from pathlib import Path

    from lio.slam2d.bag2d import Inputs2D
    from lio.slam2d.motion import deskew

    T_base_laser = np.array([-0.064, 0.0, 0.0])
    v_mps, w_rps, sweep_s, n = 0.2, 1.0, 0.2, 360
    t_inc = sweep_s / n

    def base_at(t_s):  # exact unicycle arc from (2, 2, 0)
        th = w_rps * t_s
        return np.array([2.0 + v_mps / w_rps * np.sin(th), 2.0 + v_mps / w_rps * (1 - np.cos(th)), th])

    stamps_s = np.array([0.0, sweep_s, 2 * sweep_s])
    ranges = np.zeros((3, n), np.float32)
    for k, t0 in enumerate(stamps_s):
        for i in range(n):
            T_laser = pose2.compose(base_at(t0 + i * t_inc), T_base_laser)
            ranges[k, i] = cast(T_laser, ANGLES[i : i + 1])[0]
    odom_t = np.arange(0, 0.61, 0.02)
    odom = np.array([base_at(t) for t in odom_t])
    stamps_ns = (stamps_s * 1e9).astype(np.int64)
    inputs = Inputs2D(
        Path("x"), "/scan", "laser", stamps_ns, ranges.copy(), np.zeros(3), np.full(3, ANGLES[1]), np.full(3, 0.12),
        np.full(3, 3.5), np.full(3, t_inc), np.tile(ANGLES, (3, 1)), odom_topic="/odom",
        odom_stamps_ns=(odom_t * 1e9).astype(np.int64), T_odom_base=odom,
    )  # fmt: skip

    def wall_error(rng, angles):
        pts = matching.scan_points(rng, angles, 0.12, 3.5)
        world = pose2.transform(pose2.compose(base_at(stamps_s[1]), T_base_laser), pts)
        return np.min([_segment_distance(world, s) for s in ROOM], axis=0)

    before = wall_error(inputs.ranges[1], inputs.angles[1])
    assert deskew(inputs, T_base_laser) == 3
    after = wall_error(inputs.ranges[1], inputs.angles[1])
    assert np.percentile(before, 90) > 0.02
    assert np.percentile(after, 90) < 0.003
    # a laser that measures all beams at once is left alone
    inputs.time_increment[:] = 0.0
    kept = inputs.ranges.copy()
    assert deskew(inputs, T_base_laser) == 0 and np.array_equal(inputs.ranges, kept)


def test_a_loop_candidate_faces_the_way_the_new_keyframe_does():
    from lio.slam2d.graphslam import loop_candidate

    new = np.array([0.0, 0.0, 0.0])
    older = np.array(
        [
            [0.3, 0.0, np.pi],  # nearest, but seen going the other way
            [1.2, 0.0, 0.1],  # farther, facing the same way
            [5.0, 0.0, 0.0],  # beyond the radius
        ]
    )
    assert loop_candidate(older, new, 2.0) == 1
    assert loop_candidate(older[[0, 2]], new, 2.0) == 0  # none faces the same way: the nearest
    assert loop_candidate(older[[2]], new, 2.0) is None


def test_the_wheels_prior_weighs_a_weak_direction_and_leaves_a_strong_one_to_the_scan():
    """A corridor with a short end wall ahead: the scan constrains the position along the
    corridor weakly (18 points on the end wall) and across it strongly (the side walls). Map and
    scan agree at the origin; the wheels put the laser at x = y = 0.05 m. With the wheels as a
    prior, the position along the corridor moves part of the way toward them, and across it the
    scan still decides."""
    walls = np.array([[-20, -1, 20, -1], [-20, 1, 20, 1], [3.2, -0.5, 3.2, 0.5]], float)
    scan = matching.scan_points(cast(np.zeros(3), ANGLES, walls), ANGLES, 0.12, 3.5)
    ref = _line_map(np.zeros(3), scan)
    start, wheels = np.zeros(3), np.array([0.05, 0.05, 0.0])
    alone = matching.match(scan, ref, start, 0.3)
    assert not alone.degenerate and np.abs(alone.T_map_laser).max() < 1e-3
    weight = (matching.POINT_SIGMA_M / 0.0075) ** 2
    res = matching.match(scan, ref, start, 0.3, prior=(wheels, np.array([weight, weight, 0.0])))
    assert 0.005 < res.T_map_laser[0] < 0.045  # along: between the scan and the wheels
    assert abs(res.T_map_laser[1]) < 5e-3  # across: the scan
