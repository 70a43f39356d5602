"""features/: deskew, range-image projection, LOAM features, voxel downsampling.

Scans are made by ray casting a small scene (ground, a box building, a pole) with open3d from
a VLP-16-like sensor: 16 rings from -15° to +15°, 1800 columns, 0.1 s per sweep.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation, Slerp

from lio import geometry
from lio.features.deskew import _check_pose_times, constant_velocity_poses, deskew_organised, deskew_points
from lio.features.extraction import _regions, curvature, extract_features, select_features, unreliable_mask
from lio.features.projection import OrganizedCloud, project
from lio.features.voxel import _HASH_BELOW_CHANGES, _radix_argsort, _voxel_keys, _voxel_labels, voxel_downsample

N_SCAN = 16
HORIZON_SCAN = 1800
SCAN_PERIOD_S = 0.1
SENSOR_HEIGHT_M = 1.8
GROUND_Z = -SENSOR_HEIGHT_M  # in the frame of the sensor at t = 0
# Boxes as (x0, y0, x1, y1); both stand on the ground and rise above every beam.
BUILDINGS = [(14.0, 5.0, 24.0, 15.0), (-22.0, -16.0, -12.0, -8.0)]
POLE_XY, POLE_RADIUS_M = (9.0, -5.0), 0.15


def _relative_poses(T_map_poses, T_map_ref):
    """Map-frame poses (K,4,4) in the frame of ``T_map_ref``."""
    return geometry.inv(np.asarray(T_map_ref, dtype=np.float64)) @ np.asarray(T_map_poses, dtype=np.float64)


def interpolate_poses(pose_times_s: np.ndarray, T_poses: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """Poses (N,4,4) at ``times_s``: slerp of rotations, lerp of translations, clamped."""
    pose_times_s = np.asarray(pose_times_s, dtype=np.float64).reshape(-1)
    T_poses = np.asarray(T_poses, dtype=np.float64).reshape(-1, 4, 4)
    times_s = np.asarray(times_s, dtype=np.float64).reshape(-1)
    _check_pose_times(pose_times_s, T_poses)
    if len(pose_times_s) == 1:
        return np.repeat(T_poses, len(times_s), axis=0)
    t_clamped = np.clip(times_s, pose_times_s[0], pose_times_s[-1])
    k = np.clip(np.searchsorted(pose_times_s, t_clamped, side="right") - 1, 0, len(pose_times_s) - 2)
    frac = (t_clamped - pose_times_s[k]) / (pose_times_s[k + 1] - pose_times_s[k])
    R = Slerp(pose_times_s, Rotation.from_matrix(T_poses[:, :3, :3]))(t_clamped)
    out = np.tile(np.eye(4), (len(times_s), 1, 1))
    out[:, :3, :3] = R.as_matrix()
    out[:, :3, 3] = T_poses[k, :3, 3] + frac[:, None] * (T_poses[k + 1, :3, 3] - T_poses[k, :3, 3])
    return out


def _scene() -> o3d.t.geometry.RaycastingScene:
    meshes = []
    ground = o3d.geometry.TriangleMesh.create_box(200.0, 200.0, 1.0)
    meshes.append(ground.translate((-100.0, -100.0, GROUND_Z - 1.0)))
    for x0, y0, x1, y1 in BUILDINGS:
        box = o3d.geometry.TriangleMesh.create_box(x1 - x0, y1 - y0, 15.0)
        meshes.append(box.translate((x0, y0, GROUND_Z)))
    pole = o3d.geometry.TriangleMesh.create_cylinder(POLE_RADIUS_M, 8.0, resolution=72, split=1)
    meshes.append(pole.translate((POLE_XY[0], POLE_XY[1], GROUND_Z + 4.0)))
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


@pytest.fixture(scope="module")
def scene() -> o3d.t.geometry.RaycastingScene:
    return _scene()


def _beams() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit directions (sensor frame), ring and time of every firing, in firing order."""
    elevation = np.radians(np.linspace(-15.0, 15.0, N_SCAN))
    column = np.arange(HORIZON_SCAN)
    # Clockwise spin from behind (yaw 180°); +0.01° keeps azimuths off rounding ties.
    yaw = np.radians(180.0 - column * 360.0 / HORIZON_SCAN + 0.01)
    E, Y = np.meshgrid(elevation, yaw, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(Y), np.cos(E) * np.sin(Y), np.sin(E)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(N_SCAN), HORIZON_SCAN)
    t_rel_s = np.tile(column * SCAN_PERIOD_S / HORIZON_SCAN, N_SCAN)
    return dirs, ring, t_rel_s


def _cast(scene, T_world_sensor: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Ray hits in each ray's own sensor frame; NaN where a ray hits nothing."""
    origins = T_world_sensor[:, :3, 3]
    dirs_world = np.einsum("nij,nj->ni", T_world_sensor[:, :3, :3], dirs)
    rays = np.hstack([origins, dirs_world]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    t_hit[~np.isfinite(t_hit)] = np.nan
    return dirs * t_hit[:, None]


def _static_scan(scene):
    dirs, ring, t_rel_s = _beams()
    xyz = _cast(scene, np.tile(np.eye(4), (len(dirs), 1, 1)), dirs)
    hit = np.isfinite(xyz[:, 0])
    return xyz[hit].astype(np.float32), ring[hit], t_rel_s[hit]


def _organized(scene) -> OrganizedCloud:
    xyz, ring, _ = _static_scan(scene)
    intensity = np.linalg.norm(xyz, axis=1).astype(np.float32)
    return project(
        xyz,
        intensity,
        ring,
        n_scan=N_SCAN,
        horizon_scan=HORIZON_SCAN,
        min_range_m=1.0,
        max_range_m=100.0,
        downsample_rate=1,
    )


# --- geometry of the scene, for judging features ---------------------------------------------


def _vertical_edges_xy() -> np.ndarray:
    corners = [(x, y) for x0, y0, x1, y1 in BUILDINGS for x in (x0, x1) for y in (y0, y1)]
    return np.array(corners + [POLE_XY])


def _dist_to_vertical_edges(xyz: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(xyz[:, None, :2] - _vertical_edges_xy()[None], axis=2)
    d[:, -1] -= POLE_RADIUS_M  # the pole's surface, not its axis
    return np.abs(d).min(axis=1)


def _dist_to_box_wall(xyz: np.ndarray) -> np.ndarray:
    """Distance to the nearest wall plane of a building, counted only inside its extent."""
    best = np.full(len(xyz), np.inf)
    x, y = xyz[:, 0], xyz[:, 1]
    for x0, y0, x1, y1 in BUILDINGS:
        in_y, in_x = (y >= y0) & (y <= y1), (x >= x0) & (x <= x1)
        for plane_x in (x0, x1):
            best = np.where(in_y, np.minimum(best, np.abs(x - plane_x)), best)
        for plane_y in (y0, y1):
            best = np.where(in_x, np.minimum(best, np.abs(y - plane_y)), best)
    return best


def _dist_to_planes(xyz: np.ndarray) -> np.ndarray:
    return np.minimum(np.abs(xyz[:, 2] - GROUND_Z), _dist_to_box_wall(xyz))


# --- voxel -----------------------------------------------------------------------------------


def test_voxel_centroid_and_mean_intensity():
    xyz = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [1.2, 0.1, 0.1], [-0.1, 0.1, 0.1]])
    intensity = np.array([1.0, 3.0, 7.0, 5.0], dtype=np.float32)
    out_xyz, out_i = voxel_downsample(xyz, intensity, 0.5)
    # -0.1 falls in voxel -1 (floor), not 0: three voxels.
    assert len(out_xyz) == 3
    order = np.argsort(out_xyz[:, 0])
    np.testing.assert_allclose(out_xyz[order], [[-0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.2, 0.1, 0.1]], atol=1e-12)
    np.testing.assert_allclose(out_i[order], [5.0, 2.0, 7.0])
    assert out_i.dtype == np.float32 and out_xyz.dtype == xyz.dtype


@pytest.mark.parametrize("leaf", [0.7, 0.01], ids=["dense-table", "sorted-keys"])
def test_voxel_matches_brute_force_and_groups_split(leaf):
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-5, 5, size=(5000, 3)).astype(np.float32)
    xyz[2500:] = xyz[:2500] + rng.uniform(0, 0.002, size=(2500, 3))  # neighbours share voxels
    intensity = rng.uniform(0, 100, size=5000).astype(np.float32)
    groups = rng.integers(0, 3, size=5000)
    cells = {}
    for p, i, g in zip(xyz.astype(np.float64), intensity, groups):
        cells.setdefault((g, *np.floor(p / leaf).astype(int)), []).append((*p, i))
    expected = np.array(sorted(np.mean(v, axis=0).tolist() for v in cells.values()))

    out_xyz, out_i = voxel_downsample(xyz, intensity, leaf, groups=groups)
    got = np.column_stack([out_xyz, out_i]).astype(np.float64)
    got = got[np.lexsort(got.T[::-1])]
    assert len(got) == len(expected)
    np.testing.assert_allclose(got, expected, atol=1e-4)
    again_xyz, _ = voxel_downsample(xyz, intensity, leaf, groups=groups)
    np.testing.assert_array_equal(out_xyz, again_xyz)
    # Without groups, voxels merge across groups: fewer points.
    assert len(voxel_downsample(xyz, intensity, leaf)[0]) < len(out_xyz)


def test_voxel_non_positive_leaf_returns_input():
    xyz = np.arange(12.0).reshape(4, 3)
    intensity = np.arange(4.0)
    for leaf in (0.0, -1.0):
        out_xyz, out_i = voxel_downsample(xyz, intensity, leaf)
        np.testing.assert_array_equal(out_xyz, xyz)
        np.testing.assert_array_equal(out_i, intensity)


def test_voxel_of_100k_points_matches_a_plain_reference():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-50, 50, size=(100_000, 3)).astype(np.float32)
    xyz[:, 2] *= 0.05
    intensity = rng.uniform(0, 255, size=100_000).astype(np.float32)
    out, out_i = voxel_downsample(xyz, intensity, 0.4)
    cells, inverse = np.unique(np.floor(xyz.astype(np.float64) / 0.4).astype(np.int64), axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    ref = np.stack([np.bincount(inverse, weights=xyz[:, k].astype(np.float64)) for k in range(3)], 1)
    ref /= np.bincount(inverse)[:, None]
    assert len(out) == len(cells)
    np.testing.assert_allclose(np.sort(out[:, 0]), np.sort(ref[:, 0]).astype(np.float32), atol=1e-5)


@pytest.mark.parametrize("path", ["dense-table", "sorted-keys", "hashed-runs"])
def test_voxel_every_labelling_path_gives_numpys_answer_to_the_bit(path):
    """Few cells: an occupancy table; many cells in scattered order: a sort of the points;
    many cells in runs (a scan's points, ring by ring): a hash table and a sort of the cells.
    Each gives the bits of the plain numpy version (keys, a stable sort, bincount)."""
    rng = np.random.default_rng(4)
    n = 60_000
    if path == "dense-table":
        xyz = rng.uniform(-3, 3, (n, 3))
    else:
        xyz = rng.uniform(-400, 400, (n, 3)) * [1.0, 1.0, 0.05]
    if path == "hashed-runs":  # runs of points along a path, as a ring is: cells change at one point in six
        xyz = np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0) + rng.uniform(-400, 400, 3)
    intensity = rng.uniform(0, 255, n).astype(np.float32)
    groups = rng.integers(0, 4, n) if path == "dense-table" else np.repeat(np.arange(4), n // 4)
    leaf = 0.4
    keys = _voxel_keys(xyz, leaf, groups)
    n_cells, changes = int(keys.max()) + 1, int(np.count_nonzero(np.diff(keys)))
    assert (n_cells <= 2 * n + 65536) == (path == "dense-table")
    assert (changes < _HASH_BELOW_CHANGES * n) == (path == "hashed-runs") or path == "dense-table"

    out, out_i = voxel_downsample(xyz, intensity, leaf, groups=groups)
    inverse, n_voxels = _voxel_labels(keys)
    counts = np.bincount(inverse, minlength=n_voxels).astype(np.float64)
    ref = np.column_stack([np.bincount(inverse, weights=xyz[:, a], minlength=n_voxels) for a in range(3)])
    ref_i = np.bincount(inverse, weights=intensity.astype(np.float64), minlength=n_voxels) / counts
    np.testing.assert_array_equal(out, ref / counts[:, None])
    np.testing.assert_array_equal(out_i, ref_i.astype(np.float32))
    assert 1000 < len(out) < n


def test_voxel_of_rows_is_the_voxel_of_their_copy_to_the_bit():
    """``rows`` voxelises the chosen points of a scan's arrays in place (float32 points, a
    uint16 ring, rows out of order and repeated), as a copy of those points would be."""
    rng = np.random.default_rng(9)
    n = 20_000
    xyz = (np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0) + 50.0).astype(np.float32)
    intensity = rng.uniform(0, 255, n).astype(np.float32)
    ring = rng.integers(0, 16, n).astype(np.uint16)
    rows = np.concatenate([rng.permutation(n)[: n // 2], [3, 3, 7]])
    for leaf in (0.4, 0.0):
        got = voxel_downsample(xyz, intensity, leaf, groups=ring, rows=rows)
        want = voxel_downsample(xyz[rows], intensity[rows], leaf, groups=ring[rows])
        for a, b in zip(got, want):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)
    got = voxel_downsample(xyz, intensity, 0.4, rows=rows)  # without groups
    np.testing.assert_array_equal(got[0], voxel_downsample(xyz[rows], intensity[rows], 0.4)[0])
    assert len(voxel_downsample(xyz, intensity, 0.4, groups=ring, rows=rows[:0])[0]) == 0


@pytest.mark.parametrize("case", ["scattered", "far-cells", "high-groups"])
def test_voxel_of_rows_in_one_pass_or_not_is_the_voxel_of_their_copy(case):
    """The one-pass voxels of a scan's rows (cell and group packed in 16 bits each) against the
    voxels of a copy: points each in a cell of their own (the pass's table grows many times),
    cells past 16 bits and groups past 15 (the pass declines and the gathered path answers)."""
    from lio.features import _voxel

    rng = np.random.default_rng(12)
    n, leaf = 30_000, 0.4
    xyz = rng.uniform(-200.0, 200.0, (n, 3)).astype(np.float32)
    ring = rng.integers(0, 128, n).astype(np.uint16)
    rows = rng.permutation(n)[: 2 * n // 3]
    if case == "far-cells":
        xyz[rows[n // 3], 0] = 20_000.0  # cell 50 000 at a 0.4 m leaf
    if case == "high-groups":
        ring[rows[n // 4]] = 40_000
    intensity = rng.uniform(0, 255, n).astype(np.float32)
    one_pass = _voxel.gathered_centroids(xyz, intensity, ring, rows.astype(np.int64), 1.0 / leaf)
    assert (one_pass is None) == (case != "scattered")
    got = voxel_downsample(xyz, intensity, leaf, groups=ring, rows=rows)
    want = voxel_downsample(xyz[rows], intensity[rows], leaf, groups=ring[rows])
    assert len(got[0]) > len(rows) // 2  # most points alone in their cell
    for a, b in zip(got, want):
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("high", [1, 2048, 2049, 1 << 22, (1 << 62) - 1])
def test_radix_argsort_is_a_stable_argsort(high):
    rng = np.random.default_rng(high % 1000)
    for n in (0, 1, 7, 20_000):
        keys = rng.integers(0, high, n) if high > 1 else np.zeros(n, dtype=np.int64)
        order = _radix_argsort(keys, int(keys.max()) if n else 0)
        np.testing.assert_array_equal(order, np.argsort(keys, kind="stable"))


# --- projection ------------------------------------------------------------------------------


def test_projection_columns_follow_lio_sam():
    xyz = np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [-10.0, 0.0, 0.0], [0.0, -10.0, 0.0]])
    cloud = project(
        xyz, np.zeros(4), np.zeros(4, int), n_scan=16, horizon_scan=1800, min_range_m=1.0, max_range_m=100.0
    )
    # Forward is H/2; a quarter turn counter-clockwise (to +y) adds H/4; behind wraps to 0.
    assert sorted(cloud.column.tolist()) == [0, 450, 900, 1350]
    np.testing.assert_array_equal(cloud.xyz[cloud.column == 1350], [[0.0, 10.0, 0.0]])


@pytest.mark.parametrize("horizon_scan", [1800, 2083, 1024])
def test_projection_columns_are_the_exact_azimuths_columns(horizon_scan):
    """Each kept point's column is LIO-SAM's rounding of its azimuth, also for points half a
    column from a bound and on the axes."""
    from lio.features.projection import azimuth_columns

    rng = np.random.default_rng(11)
    res = 2 * np.pi / horizon_scan
    bounds = (np.arange(horizon_scan) + 0.5) * res
    az = np.concatenate(
        [rng.uniform(-np.pi, np.pi, 30000), np.repeat(bounds, 3), [0.0, 0.5 * np.pi, np.pi, -0.5 * np.pi]]
    )
    r = np.concatenate([rng.uniform(1.5, 90.0, len(az) - 4), [5.0, 5.0, 5.0, 5.0]])
    xyz = np.column_stack([r * np.sin(az), r * np.cos(az), rng.uniform(-2, 2, len(az))]).astype(np.float32)
    xyz[-4:, :2] = [[0, 5], [5, 0], [0, -5], [-5, 0]]  # exactly on the axes
    ring = np.arange(len(xyz)) % 256  # (almost) every point its own cell
    cloud = project(
        xyz, np.zeros(len(xyz)), ring, n_scan=256, horizon_scan=horizon_scan, min_range_m=1.0, max_range_m=100.0
    )
    expected = azimuth_columns(xyz[cloud.index].astype(np.float64), horizon_scan)
    np.testing.assert_array_equal(cloud.column, expected)
    assert len(cloud) > 0.8 * len(xyz)


def test_projection_keeps_first_point_per_cell_and_filters():
    xyz = np.array(
        [
            [10.0, 0.0, 0.0],  # ring 2, cell A: first, kept
            [20.0, 0.001, 0.0],  # ring 2, cell A again: dropped
            [0.0, 10.0, 0.0],  # ring 2, other column: kept
            [0.5, 0.0, 0.0],  # too close
            [150.0, 0.0, 0.0],  # too far
            [10.0, 0.0, 1.0],  # ring 3: dropped by downsample rate 2
            [10.0, 0.0, 2.0],  # ring 16: out of range for n_scan 16
            [10.0, 0.0, -1.0],  # ring -1
            [0.0, -10.0, 0.0],  # ring 0: kept
        ]
    )
    ring = np.array([2, 2, 2, 2, 2, 3, 16, -1, 0])
    intensity = np.arange(9, dtype=np.float32)
    cloud = project(
        xyz, intensity, ring, n_scan=16, horizon_scan=1800, min_range_m=1.0, max_range_m=100.0, downsample_rate=2
    )
    np.testing.assert_array_equal(cloud.index, [8, 0, 2])  # ring 0 first, then columns ascending
    np.testing.assert_array_equal(cloud.intensity, [8.0, 0.0, 2.0])
    np.testing.assert_array_equal(cloud.ring, [0, 2, 2])
    np.testing.assert_allclose(cloud.range_m, [10.0, 10.0, 10.0], rtol=1e-6)
    assert cloud.column[1] < cloud.column[2]
    assert cloud.ring_start[2] == 1 and cloud.ring_end[2] == 3
    assert cloud.ring_start[1] == cloud.ring_end[1]
    assert cloud.xyz.dtype == np.float32


def test_projection_of_simulated_scan_is_ordered(scene):
    xyz, ring, _ = _static_scan(scene)
    cloud = project(
        xyz, np.ones(len(xyz)), ring, n_scan=N_SCAN, horizon_scan=HORIZON_SCAN, min_range_m=1.0, max_range_m=1000.0
    )
    # One beam per cell: nothing is lost and every ring/column pair is unique and ascending.
    assert len(cloud) == len(xyz)
    key = cloud.ring.astype(np.int64) * HORIZON_SCAN + cloud.column
    assert np.all(np.diff(key) > 0)
    for r in range(N_SCAN):
        assert np.all(cloud.ring[cloud.ring_start[r] : cloud.ring_end[r]] == r)


# --- deskew ----------------------------------------------------------------------------------


def _moving_poses(times_s, yaw_rate=0.0, roll_rate=0.0, velocity=(0.0, 0.0, 0.0)):
    """T_world_sensor(t): constant angular velocity about a fixed axis, constant velocity."""
    T = np.tile(np.eye(4), (len(times_s), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(np.outer(times_s, [roll_rate, 0.0, yaw_rate])).as_matrix()
    T[:, :3, 3] = np.outer(times_s, velocity)
    return T


@pytest.mark.parametrize(
    "motion",
    [
        dict(yaw_rate=1.0, roll_rate=0.3),
        dict(velocity=(10.0, 1.0, 0.2)),
        dict(yaw_rate=-0.8, roll_rate=0.2, velocity=(10.0, -2.0, 0.1)),
    ],
    ids=["rotation", "translation", "both"],
)
def test_deskew_restores_static_geometry(scene, motion):
    dirs, ring, t_rel_s = _beams()
    T_world_sensor = _moving_poses(t_rel_s, **motion)
    xyz = _cast(scene, T_world_sensor, dirs)
    hit = np.isfinite(xyz[:, 0])
    xyz, t_rel_s = xyz[hit], t_rel_s[hit]

    # Poses known at a few times spanning the sweep, in the frame of the sensor at t = 0.
    pose_times_s = np.array([-0.01, 0.03, 0.07, 0.11])
    T_ref_pose = _relative_poses(_moving_poses(pose_times_s, **motion), _moving_poses([0.0], **motion)[0])
    deskewed = deskew_points(xyz, t_rel_s, pose_times_s, T_ref_pose)

    # The sensor starts at the world origin, so the reference frame is the world frame and
    # each deskewed point must land on the world point its ray hit.
    T_hit = T_world_sensor[hit]
    true_world = np.einsum("nij,nj->ni", T_hit[:, :3, :3], xyz) + T_hit[:, :3, 3]
    assert np.abs(deskewed - true_world).max() < 1e-3

    def off_scene(p):
        return scene.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy()

    assert np.percentile(off_scene(deskewed), 99) < 1e-3
    # The raw sweep really was skewed.
    assert np.median(np.linalg.norm(xyz - true_world, axis=1)) > 0.1


@pytest.mark.parametrize("turn_rad", [1e-7, 2e-3, 9.9e-3, 1.01e-2, 0.3])
def test_deskew_rotates_as_rodrigues_with_sin_and_cos(turn_rad):
    """Small turns use the series of sin(t)/t and (1 - cos t)/t^2 (below 0.01 rad), larger
    ones sin and cos: either way each point turns by the slerp's share of the segment's turn,
    to the last bits of a point at 100 m."""
    rng = np.random.default_rng(int(turn_rad * 1e7))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, :3] = Rotation.from_rotvec(turn_rad * axis).as_matrix()
    xyz = rng.uniform(-100.0, 100.0, (500, 3))
    t_rel_s = rng.uniform(0.0, 0.1, 500)
    out = deskew_points(xyz, t_rel_s, np.array([0.0, 0.1]), T)
    w = (t_rel_s / 0.1)[:, None] * (Rotation.from_matrix(T[1, :3, :3]).as_rotvec())[None]
    theta = np.linalg.norm(w, axis=1, keepdims=True)
    k = w / theta
    rodrigues = (
        xyz * np.cos(theta)
        + np.cross(k, xyz) * np.sin(theta)
        + k * np.sum(k * xyz, axis=1, keepdims=True) * (1.0 - np.cos(theta))
    )
    np.testing.assert_allclose(out, rodrigues, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shared", [True, False])
def test_deskew_of_an_organised_cloud_is_deskew_points_in_float32(shared):
    """``deskew_organised`` (one pass, motion kept per column) moves every point to the same
    float32 as ``deskew_points`` of its float64 copy, whether a column's points share their
    time (Ouster) or each has its own (Velodyne), with turns on both sides of the series."""
    rng = np.random.default_rng(5 if shared else 6)
    n_rings, n_columns = 16, 300
    ring, column = np.divmod(np.arange(n_rings * n_columns), n_columns)
    keep = rng.random(len(ring)) < 0.8  # dropped returns: not every pixel has a point
    ring, column = ring[keep], column[keep].astype(np.int32)
    t_column = np.linspace(0.0, 0.1, n_columns)
    t_all = t_column[column] if shared else t_column[column] + ring * 2.3e-6
    order = rng.permutation(len(t_all))  # the scan's own point order, not the image's
    t_scan = np.empty_like(t_all)
    t_scan[order] = t_all
    xyz = rng.uniform(-60.0, 60.0, (len(ring), 3)).astype(np.float32)
    pose_times_s = np.linspace(-0.01, 0.11, 7)
    T_ref_pose = np.tile(np.eye(4), (7, 1, 1))
    for k, t in enumerate(pose_times_s):
        T_ref_pose[k, :3, :3] = Rotation.from_rotvec([0.02 * t, -0.05 * t, 1.5 * t]).as_matrix()
        T_ref_pose[k, :3, 3] = (8.0 * t, 0.3 * t, 0.0)
    got = deskew_organised(xyz, t_scan, order, column, pose_times_s, T_ref_pose)
    want = deskew_points(xyz.astype(np.float64), t_scan[order], pose_times_s, T_ref_pose).astype(np.float32)
    assert got.dtype == np.float32
    assert got.tobytes() == want.tobytes()
    # Stored column after column (consecutive points share their time), deskew_points reuses
    # the motion from one point to the next: the same answer as point by point.
    by_time = np.argsort(t_scan[order], kind="stable")
    in_columns = deskew_points(xyz[by_time].astype(np.float64), t_scan[order][by_time], pose_times_s, T_ref_pose)
    assert in_columns.astype(np.float32).tobytes() == want[by_time].tobytes()
    with pytest.raises(IndexError, match="column"):
        deskew_organised(xyz, t_scan, order, np.full(len(xyz), -1, np.int32), pose_times_s, T_ref_pose)


def test_deskew_clamps_times_and_keeps_dtype():
    xyz = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=np.float32)
    T = np.tile(np.eye(4), (2, 1, 1))
    T[1, :3, 3] = [1.0, 0.0, 0.0]
    out = deskew_points(xyz, np.array([-1.0, 5.0]), np.array([0.0, 0.1]), T)
    np.testing.assert_allclose(out, [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    assert out.dtype == np.float32


def test_interpolate_poses_agrees_with_deskew_and__relative_poses():
    rng = np.random.default_rng(4)
    pose_times_s = np.array([0.0, 0.04, 0.1])
    T_map = np.tile(np.eye(4), (3, 1, 1))
    T_map[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=(3, 3))).as_matrix()
    T_map[:, :3, 3] = rng.normal(scale=5.0, size=(3, 3))
    T_ref_pose = _relative_poses(T_map, T_map[0])
    np.testing.assert_allclose(T_ref_pose[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T_map[0] @ T_ref_pose, T_map, atol=1e-12)

    t_rel_s = rng.uniform(-0.02, 0.12, size=50)
    xyz = rng.normal(scale=10.0, size=(50, 3))
    T_at = interpolate_poses(pose_times_s, T_ref_pose, t_rel_s)
    expected = np.einsum("nij,nj->ni", T_at[:, :3, :3], xyz) + T_at[:, :3, 3]
    np.testing.assert_allclose(deskew_points(xyz, t_rel_s, pose_times_s, T_ref_pose), expected, atol=1e-9)
    # At the knots the interpolation returns the poses themselves; outside it clamps.
    np.testing.assert_allclose(interpolate_poses(pose_times_s, T_ref_pose, [0.04, 0.5]), T_ref_pose[[1, 2]], atol=1e-12)
    # A single pose applies to every point.
    one = deskew_points(xyz, t_rel_s, [0.05], T_ref_pose[1:2])
    np.testing.assert_allclose(one, xyz @ T_ref_pose[1, :3, :3].T + T_ref_pose[1, :3, 3], atol=1e-12)


def test_constant_velocity_poses_reproduce_twist():
    omega = np.array([0.05, -0.1, 0.6])  # rad/s, body frame
    v = np.array([9.0, 0.5, -0.2])  # m/s, body frame
    twist = np.zeros((4, 4))
    twist[:3, :3] = [[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]]
    twist[:3, 3] = v
    dt_prev_s = 0.1
    times_s = np.array([0.0, 0.025, 0.05, 0.1, 0.13])
    poses = constant_velocity_poses(expm(dt_prev_s * twist), dt_prev_s, times_s)
    expected = np.stack([expm(t * twist) for t in times_s])
    np.testing.assert_allclose(poses, expected, atol=1e-9)


def test_constant_velocity_guess_is_the_sweeps_pose():
    """ConstantVelocityOdometry.guess (gtsam's SE(3) exponential) continues the last motion as
    the sweep does (scipy and constant_velocity_poses), for turns small and large."""
    from lio.imu.odometry import ConstantVelocityOdometry

    rng = np.random.default_rng(4)
    for k in range(200):
        cv = ConstantVelocityOdometry()
        T0 = geometry.make_pose(Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix(), rng.normal(0, 50, 3))
        turn = rng.normal(0, 0.02 if k % 2 else 0.9, 3)
        step = geometry.make_pose(Rotation.from_rotvec(turn).as_matrix(), rng.normal(0, 2, 3))
        cv.correct(10.0, T0)
        cv.correct(10.1, T0 @ step)
        t0 = 10.1 + rng.uniform(0.02, 0.4)
        sweep = cv.sweep(t0, np.array([0.0, 0.05]))
        np.testing.assert_allclose(cv.guess(t0), sweep.T_map_lidar, atol=1e-9)


def test_constant_velocity_pure_translation():
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 0.0]
    poses = constant_velocity_poses(T, 0.1, [0.05])
    np.testing.assert_allclose(poses[0][:3, 3], [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(poses[0][:3, :3], np.eye(3), atol=1e-12)


def test_deskew_off_keeps_every_point_as_it_is():
    """Deskew off: every point time 0, one pose, the identity (exactly, with no rotation
    conversion): the deskewed cloud is the raw one, point for point."""
    from lio.features.image_projection import deskew_cloud
    from lio.io.records import Scan, SweepMotion

    np.testing.assert_array_equal(
        constant_velocity_poses(geometry.make_pose(t=[3.0, 1.0, 0.2]), 0.1, [0.0]), [np.eye(4)]
    )
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-30, 30, (4000, 3)).astype(np.float32)
    cloud = project(
        xyz,
        np.ones(4000),
        np.repeat(np.arange(16), 250),
        n_scan=16,
        horizon_scan=1800,
        min_range_m=1.0,
        max_range_m=100.0,
    )
    scan = Scan(
        0,
        "lidar",
        xyz,
        np.ones(4000, np.float32),
        np.repeat(np.arange(16), 250).astype(np.uint16),
        np.zeros(4000, np.float32),
    )
    same = deskew_cloud(cloud, scan, SweepMotion(np.eye(4), np.array([0.0]), np.eye(4)[None]))
    assert same.xyz.dtype == np.float32 and same.xyz is not cloud.xyz
    np.testing.assert_array_equal(same.xyz, cloud.xyz)
    moved = deskew_cloud(cloud, scan, SweepMotion(np.eye(4), np.array([0.0]), geometry.make_pose(t=[0.5, 0, 0])[None]))
    np.testing.assert_allclose(moved.xyz, cloud.xyz + np.float32([0.5, 0, 0]), atol=1e-5)


# --- curvature, occlusion, extraction --------------------------------------------------------


def test_curvature_matches_definition():
    rng = np.random.default_rng(1)
    r = rng.uniform(1, 30, size=200).astype(np.float32)
    c = curvature(r)
    i = 57
    expected = (r[i - 5 : i].sum() + r[i + 1 : i + 6].sum() - 10 * r[i]) ** 2
    assert c[i] == pytest.approx(float(expected), rel=1e-5)
    assert np.all(c[:5] == 0) and np.all(c[-5:] == 0)


def test_occlusion_marks_far_side_and_parallel_beams():
    r = np.full(40, 10.0)
    r[20:] = 20.0  # depth jump between 19 and 20: the far side is 20..25
    column = np.arange(40)
    picked = unreliable_mask(r, column)
    np.testing.assert_array_equal(np.flatnonzero(picked), np.arange(20, 26))
    r2 = np.full(40, 10.0)
    r2[10] = 10.25  # differs from both neighbours by more than 2 %
    np.testing.assert_array_equal(np.flatnonzero(unreliable_mask(r2, column)), [10])
    column_gap = np.r_[np.arange(20), np.arange(20) + 100]  # far apart: not an occlusion
    assert not unreliable_mask(r, column_gap)[20:26].any()


def test_edge_cap_and_suppression():
    rng = np.random.default_rng(2)
    n = 600  # one ring of rough ranges: every point is an edge candidate
    # A ripple of period 8 columns: curvature up to ~10 m², yet no depth jump > 0.3 m and no
    # neighbour difference > 2 %, so nothing is excluded as occluded or parallel.
    r = (20.0 + 0.2 * np.sin(2 * np.pi * np.arange(n) / 8) + rng.uniform(0, 0.01, n)).astype(np.float32)
    az = np.radians(np.arange(n) * 0.2)
    xyz = np.column_stack([r * np.cos(az), r * np.sin(az), np.zeros(n)]).astype(np.float32)
    cloud = OrganizedCloud(
        xyz=xyz,
        intensity=np.arange(n, dtype=np.float32),
        ring=np.zeros(n, np.int32),
        column=np.arange(n, dtype=np.int32),
        range_m=r,
        ring_start=np.array([0]),
        ring_end=np.array([n]),
        index=np.arange(n),
    )
    f = extract_features(cloud, surf_leaf_m=0.0)
    picked = np.sort(f.corner_intensity.astype(int))
    assert 0 < len(picked) <= 6 * 20
    assert np.all(np.diff(picked) > 5)  # ±5 neighbours of an edge are suppressed
    # Regions span [5, n - 7]: 5 points skipped at each end, and LIO-SAM's last region ends
    # one short of the ring's last selectable point (its ep = .../6 - 1).
    assert picked.min() >= 5 and picked.max() <= n - 7
    # Every other point of the regions is a surface point (leaf 0: no voxelising).
    assert len(f.surf_xyz) == (n - 11) - len(picked)


def _lio_sam_pick(cloud, edge_threshold, surf_threshold, max_edges=20, regions=6):
    """LIO-SAM's extractFeatures loop as written: each region sorted whole, edges from the top,
    then flats from the bottom, each pick suppressing its neighbours. (edges, surface points)."""
    r = cloud.range_m.astype(np.float64)
    column = cloud.column.astype(np.int64)
    curv = curvature(r)
    picked = unreliable_mask(r, column)
    label = np.zeros(len(r), dtype=int)

    def suppress(i):
        for step in (1, -1):
            for k in range(1, 6):
                j = i + step * k
                if not 0 <= j < len(r) or abs(column[j] - column[j - step]) > 10:
                    break
                picked[j] = True

    surf = []
    for sp, ep in zip(*_regions(cloud, regions)):
        order = sorted(range(sp, ep), key=lambda i: (curv[i], i)) + [ep]  # std::sort on [sp, ep)
        n_edges = 0
        for i in reversed(order):
            if not picked[i] and curv[i] > edge_threshold:
                n_edges += 1
                if n_edges > max_edges:
                    break
                label[i], picked[i] = 1, True
                suppress(i)
        for i in order:
            if not picked[i] and curv[i] < surf_threshold:
                label[i], picked[i] = -1, True
                suppress(i)
        surf += [i for i in range(sp, ep + 1) if label[i] <= 0]
    return np.flatnonzero(label == 1), np.array(surf)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_pick_is_lio_sams_whole_sort_point_for_point(seed):
    """The pick sorts only the edge candidates and works out only the flats next to a region's
    end; the edges and surface points are still those of LIO-SAM's loop over the whole sort,
    with ties in curvature (ranges on a 5 cm grid), column gaps and occlusions."""
    rng = np.random.default_rng(seed)
    rings, n = 8, 700
    r = np.round(rng.uniform(4.0, 4.6, (rings, n)) + np.repeat(rng.uniform(0, 6, (rings, n // 50)), 50, axis=1), 1)
    r[:, rng.integers(0, n, 60)] += 0.05 * rng.integers(-8, 8, 60)  # steps and spikes
    r = np.round(r * 20) / 20
    flat = np.repeat(rng.random((rings, n // 25)) < 0.3, 25, axis=1)  # stretches of one range: ties
    r = np.where(flat, 7.0, r)
    column = np.sort(rng.choice(np.arange(3 * n), n, replace=False))  # gaps of every size
    az = np.radians(np.tile(column, rings) * 0.1)
    cloud = OrganizedCloud(
        xyz=np.column_stack([r.ravel() * np.cos(az), r.ravel() * np.sin(az), np.zeros(rings * n)]).astype(np.float32),
        intensity=np.zeros(rings * n, np.float32),
        ring=np.repeat(np.arange(rings), n).astype(np.int32),
        column=np.tile(column, rings).astype(np.int32),
        range_m=r.ravel().astype(np.float32),
        ring_start=np.arange(rings) * n,
        ring_end=np.arange(1, rings + 1) * n,
        index=np.arange(rings * n),
    )
    for edge_threshold, surf_threshold in ((1.0, 0.1), (0.05, 0.5), (0.2, 0.2), (20.0, 1.0)):
        chosen = select_features(cloud, edge_threshold=edge_threshold, surf_threshold=surf_threshold)
        edges, surf = _lio_sam_pick(cloud, edge_threshold, surf_threshold)
        assert len(edges) > 10 or edge_threshold == 20.0
        np.testing.assert_array_equal(chosen.corner, edges)
        np.testing.assert_array_equal(chosen.surf, surf)


def test_features_on_simulated_scan(scene):
    cloud = _organized(scene)
    f = extract_features(cloud, edge_threshold=1.0, surf_threshold=0.1, surf_leaf_m=0.4)

    corner = f.corner_xyz.astype(np.float64)
    assert len(corner) >= 20
    near_vertical_edge = _dist_to_vertical_edges(corner) < 0.3
    assert near_vertical_edge.mean() >= 0.9
    # Edges found on the building corners and on the pole, not just one of them.
    on_pole = np.linalg.norm(corner[:, :2] - POLE_XY, axis=1) < 0.3
    assert on_pole.sum() >= 4 and (near_vertical_edge & ~on_pole).sum() >= 4
    # No edge in the middle of a flat wall (away from its corners and from the ground).
    mid_wall = (
        (_dist_to_box_wall(corner) < 0.05) & (_dist_to_vertical_edges(corner) > 1.0) & (corner[:, 2] > GROUND_Z + 0.5)
    )
    assert not mid_wall.any()

    surf = f.surf_xyz.astype(np.float64)
    assert len(surf) > 500
    assert np.mean(_dist_to_planes(surf) < 0.03) >= 0.9
    assert np.sum(np.abs(surf[:, 2] - GROUND_Z) < 0.03) > 100
    assert np.sum(_dist_to_box_wall(surf) < 0.03) > 100


def _projection_by_numpy(xyz, intensity, ring, n_scan, horizon_scan, min_range_m, max_range_m, downsample_rate):
    """LIO-SAM's range image written out with numpy: the first point in input order keeps its
    (ring, column) cell; the kept points ordered by ring, then column."""
    from lio.features.projection import azimuth_columns

    x, y, z = (xyz[:, k].astype(np.float32) for k in range(3))
    range_m = np.sqrt(x * x + y * y + z * z)
    ok = (range_m >= min_range_m) & (range_m <= max_range_m) & (ring >= 0) & (ring < n_scan)
    ok &= ring % downsample_rate == 0
    column = azimuth_columns(xyz.astype(np.float64), horizon_scan)
    where = np.flatnonzero(ok)
    _, first = np.unique(ring[where] * horizon_scan + column[where], return_index=True)
    index = where[first]  # cells ascending: by ring, then column
    rings = np.arange(n_scan)
    return {
        "xyz": xyz[index], "intensity": intensity[index], "ring": ring[index], "column": column[index],
        "range_m": range_m[index], "index": index,
        "ring_start": np.searchsorted(ring[index], rings, "left"), "ring_end": np.searchsorted(ring[index], rings, "right"),
    }  # fmt: skip


@pytest.mark.parametrize("downsample_rate", [1, 2, 3])
@pytest.mark.parametrize("horizon_scan", [1800, 2083])
def test_the_range_image_is_liosams_rule_cell_for_cell(downsample_rate, horizon_scan):
    """Every azimuth (the wrap, the forward column, atan2's +pi and -pi), rings beyond N_SCAN or
    negative, ranges beyond the limits, several points per cell: the compiled kernel keeps the
    points, columns and order the rule gives."""
    rng = np.random.default_rng(5)
    n = 60000
    az = rng.uniform(-np.pi, np.pi, n)
    h = rng.uniform(0.2, 120.0, n)
    xyz = np.column_stack([h * np.cos(az), h * np.sin(az), rng.uniform(-3.0, 3.0, n)])
    xyz = np.concatenate(
        [xyz, [[-5.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, -5.0, 0.0], [-0.0, -5.0, 0.0]]]
    )  # behind, ahead, left, and right at azimuth +pi and -pi (x = +0 and -0)
    xyz = xyz.astype(np.float32)
    ring = rng.integers(-2, N_SCAN + 3, len(xyz)).astype(np.int64)
    ring[-5:] = 4
    intensity = rng.uniform(0.0, 255.0, len(xyz)).astype(np.float32)
    got = project(
        xyz, intensity, ring, n_scan=N_SCAN, horizon_scan=horizon_scan, min_range_m=1.0, max_range_m=100.0,
        downsample_rate=downsample_rate,
    )  # fmt: skip
    want = _projection_by_numpy(xyz, intensity, ring, N_SCAN, horizon_scan, 1.0, 100.0, downsample_rate)
    assert len(got) > 0.3 * n / downsample_rate
    for name, value in want.items():
        np.testing.assert_array_equal(getattr(got, name), value, err_msg=name)
