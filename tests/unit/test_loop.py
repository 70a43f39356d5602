"""Loop closure: Scan Context, radius candidates, ICP verification, loop factors.

Scans are ray cast (Open3D RaycastingScene) in a synthetic town: a ground plane, buildings
of random footprint and height on both sides of a street along x, and poles along the kerb.
"""

from __future__ import annotations

import gtsam
import numpy as np
import open3d as o3d
import pytest
from gtsam.symbol_shorthand import X

from lio.config import Loop, ScanContext
from lio.factors.loop import loop_factor
from lio.loop.detector import LoopCandidate, LoopDetector, LoopRecord
from lio.loop.icp import (
    build_submap,
    loop_noise_sigmas,
    relative_loop_pose,
    scan_context_initial_correction,
    verify_in_order,
    verify_loop,
)
from lio.loop.radius import radius_candidates
from lio.loop.scan_context import (
    ScanContextDatabase,
    make_scan_context,
    ring_key,
    scan_context_distance,
    sector_key,
    shift_to_yaw,
)
from lio.runtime.loop_worker import LoopWorker

SENSOR_HEIGHT_M = 2.0
SECTOR_RAD = 2.0 * np.pi / 60


def pose(x: float, y: float, yaw_deg: float, z: float = SENSOR_HEIGHT_M) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, z]
    return T


def transform(T: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ T[:3, :3].T + T[:3, 3]


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) of inv(T_a) @ T_b."""
    D = np.linalg.inv(T_a) @ T_b
    angle = np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(angle))


class Town:
    """Ray-cast LiDAR (32 rings, -25°..+15°, 0.5° azimuth) in a fixed random town."""

    def __init__(self, seed: int = 3):
        rng = np.random.default_rng(seed)
        self.scene = o3d.t.geometry.RaycastingScene()
        ground = o3d.geometry.TriangleMesh.create_box(400.0, 400.0, 0.1).translate((-200.0, -200.0, -0.1))
        self._add(ground)
        for side in (-1.0, 1.0):  # buildings both sides of the street |y| < 7 m
            x = -60.0
            while x < 140.0:
                width, depth, height = rng.uniform(4, 14), rng.uniform(5, 15), rng.uniform(3, 18)
                y0 = side * rng.uniform(7.0, 12.0)
                y_min = y0 if side > 0 else y0 - depth
                self._add(o3d.geometry.TriangleMesh.create_box(width, depth, height).translate((x, y_min, 0.0)))
                x += width + rng.uniform(1.0, 8.0)
        for _ in range(40):  # poles along the kerbs
            px, py = rng.uniform(-60, 140), rng.choice([-1.0, 1.0]) * rng.uniform(5.0, 6.5)
            pole = o3d.geometry.TriangleMesh.create_cylinder(radius=0.2, height=rng.uniform(3, 8))
            self._add(pole.translate((px, py, 2.0)))
        for _ in range(25):  # free-standing blocks farther out, to break the symmetry
            bx, by = rng.uniform(-60, 140), rng.choice([-1.0, 1.0]) * rng.uniform(25, 60)
            self._add(o3d.geometry.TriangleMesh.create_box(*rng.uniform(3, 12, 3)).translate((bx, by, 0.0)))
        elevation = np.radians(np.linspace(-25.0, 15.0, 32))
        azimuth = np.radians(np.arange(0.0, 360.0, 0.5))
        el, az = np.meshgrid(elevation, azimuth, indexing="ij")
        self.dirs_lidar = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
        self.noise = np.random.default_rng(seed + 1)

    def _add(self, mesh: o3d.geometry.TriangleMesh) -> None:
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

    def scan(self, T_world_lidar: np.ndarray, max_range_m: float = 80.0) -> np.ndarray:
        """(N,3) LiDAR-frame points seen from T_world_lidar, 1 cm range noise."""
        dirs_world = self.dirs_lidar @ T_world_lidar[:3, :3].T
        origins = np.broadcast_to(T_world_lidar[:3, 3], dirs_world.shape)
        rays = o3d.core.Tensor(np.hstack([origins, dirs_world]).astype(np.float32))
        t_hit = self.scene.cast_rays(rays)["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit) & (t_hit < max_range_m)
        r = t_hit[hit] + self.noise.normal(0.0, 0.01, hit.sum())
        return self.dirs_lidar[hit] * r[:, None]


@pytest.fixture(scope="module")
def town() -> Town:
    return Town()


# Out along the street (0..24), then back the other way 1 m to the left (25..49);
# keyframe 49 revisits keyframe 0's place heading the other way.
OUT = [pose(3.0 * k, 0.0, 0.0) for k in range(25)]
BACK = [pose(72.5 - 3.0 * k, 1.0, 180.0) for k in range(25)]
TRAJECTORY = OUT + BACK
STAMPS_S = 2.0 * np.arange(len(TRAJECTORY))


@pytest.fixture(scope="module")
def trajectory_scans(town: Town) -> list[np.ndarray]:
    return [town.scan(T) for T in TRAJECTORY]


# --- Scan Context --------------------------------------------------------------------------


def test_scan_context_bins_max_height():
    xyz = np.array([[10.0, 0.1, -1.0], [10.5, 0.1, 3.0], [0.0, -30.0, 0.5], [90.0, 0.0, 5.0]])
    desc = make_scan_context(xyz, sensor_height_m=2.0)
    assert desc.shape == (20, 60)
    assert desc[2, 0] == pytest.approx(5.0)  # max of 1.0 and 5.0 after the 2 m lift
    assert desc[7, 45] == pytest.approx(2.5)  # azimuth 270° → sector 45, range 30 m → ring 7
    assert np.count_nonzero(desc) == 2  # the point beyond 80 m is dropped
    np.testing.assert_allclose(ring_key(desc)[2], 5.0 / 60)
    np.testing.assert_allclose(sector_key(desc)[0], 5.0 / 20)


def test_scan_context_is_max_lifted_height_per_bin_of_any_cloud():
    """Every bin holds the largest lifted height of its points, in any point order, with
    heights below the ground reference as empty, at any azimuth (both signs) and range."""
    rng = np.random.default_rng(5)
    n = 3000
    az, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.0, 100.0, n)
    xyz = np.c_[r * np.cos(az), r * np.sin(az), rng.normal(0.0, 3.0, n)].astype(np.float32)
    expected = np.zeros((20, 60))
    for x, y, z in xyz.astype(np.float64):
        range_m, azimuth = np.hypot(x, y), np.mod(np.arctan2(y, x), 2.0 * np.pi)
        if 0.0 < range_m < 80.0:
            ring, sector = min(int(range_m / 80.0 * 20), 19), min(int(azimuth / (2.0 * np.pi) * 60), 59)
            expected[ring, sector] = max(expected[ring, sector], z + 2.0)
    for order in (np.arange(n), rng.permutation(n)):
        np.testing.assert_array_equal(make_scan_context(xyz[order], sensor_height_m=2.0), expected)


def test_shift_to_yaw_sign_on_rotated_scan(town):
    """Rotating the query's points by the returned yaw maps them into the candidate frame."""
    candidate = town.scan(pose(30.0, 0.0, 0.0))
    for yaw_deg in (37.0, -100.0, 150.0):
        T_cand_query = pose(0.0, 0.0, yaw_deg, z=0.0)  # query frame = candidate frame turned by yaw
        query = transform(np.linalg.inv(T_cand_query), candidate)
        distance, shift = scan_context_distance(make_scan_context(query), make_scan_context(candidate))
        yaw = shift_to_yaw(shift, 60)
        assert distance < 0.25  # bins split by a non-integer sector rotation
        assert abs(np.angle(np.exp(1j * (yaw - np.radians(yaw_deg))))) <= SECTOR_RAD
        # and the documented meaning: Rz(yaw) @ p_query lands on the candidate's points
        aligned = transform(pose(0.0, 0.0, np.degrees(yaw), z=0.0), query)
        assert np.median(np.linalg.norm(aligned - candidate, axis=1)) < 0.1 * 30.0
    query = transform(np.linalg.inv(pose(0.0, 0.0, 120.0, z=0.0)), candidate)  # exactly 20 sectors
    distance, shift = scan_context_distance(make_scan_context(query), make_scan_context(candidate))
    assert shift == 20 and distance < 0.02


def test_reverse_revisit_small_distance_and_yaw(town):
    T_a, T_b = pose(20.0, 0.0, 0.0), pose(20.5, 1.0, 180.0)
    desc_a, desc_b = make_scan_context(town.scan(T_a)), make_scan_context(town.scan(T_b))
    distance, shift = scan_context_distance(desc_b, desc_a)
    yaw = shift_to_yaw(shift, 60)
    true_yaw = np.arctan2((np.linalg.inv(T_a) @ T_b)[1, 0], (np.linalg.inv(T_a) @ T_b)[0, 0])
    assert abs(np.angle(np.exp(1j * (yaw - true_yaw)))) <= SECTOR_RAD
    far = make_scan_context(town.scan(pose(75.0, 0.0, 0.0)))
    distance_far, _ = scan_context_distance(desc_b, far)
    assert distance < ScanContext().dist_threshold
    assert distance_far > distance + 0.15


def test_database_finds_revisit_and_excludes_recent(trajectory_scans):
    cfg = ScanContext()  # exclude_recent 30, 10 candidates, rebuild every 10
    db = ScanContextDatabase(cfg)
    for k, xyz in enumerate(trajectory_scans):
        db.add(k, xyz)
    assert db.query(25) == []  # its neighbour 24 is recent: nothing older than 30 keyframes
    candidates = db.query(49)
    assert candidates and all(c.index <= 49 - cfg.exclude_recent for c in candidates)
    assert [c.distance for c in candidates] == sorted(c.distance for c in candidates)
    best = candidates[0]
    assert best.index in (0, 1)
    assert abs(np.angle(np.exp(1j * (best.yaw_rad - np.pi)))) <= SECTOR_RAD


def test_database_rejects_decreasing_index():
    db = ScanContextDatabase(ScanContext())
    db.add(3, np.ones((5, 3)))
    with pytest.raises(ValueError, match="must increase"):
        db.add(3, np.ones((5, 3)))


# --- radius --------------------------------------------------------------------------------


def test_radius_candidates_radius_and_time():
    positions = np.array([[0.0, 0, 0], [5.0, 0, 0], [20.0, 0, 0], [3.0, 0, 0], [0.6, 0, 0], [0.5, 0, 0], [0.5, 0, 0]])
    stamps_s = np.array([0.0, 10.0, 20.0, 30.0, 80.0, 100.0, 200.0])
    # Query 5 at t = 100 s: 4 is 0.1 m away but only 20 s old; 0 is 0.5 m away, 100 s old.
    assert radius_candidates(positions, stamps_s, 5) == [0]
    assert radius_candidates(positions, stamps_s, 5, time_diff_s=95.0) == [0]
    assert radius_candidates(positions, stamps_s, 5, time_diff_s=100.0) == []
    assert radius_candidates(positions, stamps_s, 5, search_radius_m=0.4) == []
    assert radius_candidates(positions, stamps_s, 5, time_diff_s=10.0) == [4]
    positions[0] = [100.0, 0, 0]  # now the closest old one is 3 at 2.5 m
    assert radius_candidates(positions, stamps_s, 5) == [3]
    assert radius_candidates(positions, stamps_s, 5, time_diff_s=75.0) == [1]  # 3 is too recent
    assert radius_candidates(positions, stamps_s, 5, search_radius_m=2.0) == []
    assert radius_candidates(positions, stamps_s, 0) == []
    assert 6 not in radius_candidates(positions, stamps_s, 5, time_diff_s=0.0)  # later keyframes never


# --- ICP verification ----------------------------------------------------------------------


def submap_around(town: Town, T_center: np.ndarray) -> np.ndarray:
    """Candidate ± 2 keyframes (3 m apart along the street) in the map frame (= world here)."""
    poses = [T_center @ pose(3.0 * k, 0.0, 0.0, z=0.0) for k in range(-2, 3)]
    return build_submap([transform(T, town.scan(T)) for T in poses], leaf_m=0.4)


@pytest.fixture(scope="module")
def loop_scene(town):
    T_cand = pose(30.0, 0.0, 0.0)
    return {
        "T_cand": T_cand,
        "target": submap_around(town, T_cand),
        "T_same": pose(30.7, 0.8, 8.0),  # revisit, same heading
        "T_reverse": pose(31.0, 1.0, 183.0),  # revisit, the other way
    }


def test_verify_true_loop_recovers_perturbation(town, loop_scene):
    T_true = loop_scene["T_same"]
    xyz_lidar = town.scan(T_true)
    T_perturb = pose(0.6, -0.8, 5.0, z=0.0)  # 1 m, 5° drift of the estimate
    T_est = T_perturb @ T_true
    ver = verify_loop(transform(T_est, xyz_lidar), loop_scene["target"], np.eye(4))
    assert ver.accepted, ver.reason
    dt_m, dr_deg = pose_error(ver.T_correction @ T_est, T_true)
    assert dt_m < 0.05 and dr_deg < 0.5
    T_cand_curr = relative_loop_pose(loop_scene["T_cand"], T_est, ver.T_correction)
    dt_m, dr_deg = pose_error(T_cand_curr, np.linalg.inv(loop_scene["T_cand"]) @ T_true)
    assert dt_m < 0.05 and dr_deg < 0.5
    sigmas = loop_noise_sigmas(ver)
    assert sigmas.shape == (6,) and np.all((sigmas >= 0.01) & (sigmas <= 1.0))
    assert np.all(sigmas[3:] < 0.3)  # a well-constrained fit is not left at the clamp ceiling


def test_verify_reverse_revisit_needs_the_yaw_guess(town, loop_scene):
    T_true, T_cand = loop_scene["T_reverse"], loop_scene["T_cand"]
    xyz_lidar = town.scan(T_true)
    _, shift = scan_context_distance(make_scan_context(xyz_lidar), make_scan_context(town.scan(T_cand)))
    yaw = shift_to_yaw(shift, 60)
    T_est = T_true.copy()  # drift: 35° of heading about the keyframe and 5 m off
    T_est[:3, :3] = pose(0.0, 0.0, 35.0, z=0.0)[:3, :3] @ T_true[:3, :3]
    T_est[:3, 3] += [4.0, -3.0, 0.0]
    source = transform(T_est, xyz_lidar)

    with_guess = verify_loop(source, loop_scene["target"], scan_context_initial_correction(T_est, T_cand, yaw))
    assert with_guess.accepted, with_guess.reason
    dt_m, dr_deg = pose_error(with_guess.T_correction @ T_est, T_true)
    assert dt_m < 0.05 and dr_deg < 0.5

    without = verify_loop(source, loop_scene["target"], np.eye(4))
    dt_without_m, dr_without_deg = pose_error(without.T_correction @ T_est, T_true)
    assert not without.accepted or dt_without_m > 1.0 or dr_without_deg > 5.0
    assert not (without.accepted and without.fitness_score < with_guess.fitness_score)


def test_verify_is_the_same_on_any_number_of_threads(town, loop_scene):
    """The submap's normals may be estimated on several threads (the loop helper does): each
    point's normal is its own neighbours' alone, so the verification is the same bit for bit."""
    T_true = loop_scene["T_same"]
    source = transform(pose(0.6, -0.8, 5.0, z=0.0) @ T_true, town.scan(T_true))
    one, two = (verify_loop(source, loop_scene["target"], np.eye(4), threads=n) for n in (1, 2))
    assert one.accepted and two.accepted
    np.testing.assert_array_equal(one.T_correction, two.T_correction)
    np.testing.assert_array_equal(one.information, two.information)
    assert (one.fitness_score, one.inlier_rmse_m, one.plane_rmse_m) == (
        two.fitness_score,
        two.inlier_rmse_m,
        two.plane_rmse_m,
    )


def test_alignment_normals_come_from_the_nearest_points_asked_for():
    """Each target normal is the least-spread axis of its ``normal_neighbours`` nearest target
    points (itself among them): checked against numpy's eigh of those points' covariance, on a
    curved surface where 10 and 20 neighbours give different normals."""
    from scipy.spatial import cKDTree

    from lio.mapping.cloud_alignment import align

    rng = np.random.default_rng(8)
    u, v = np.meshgrid(np.arange(-4.0, 4.0, 0.35), np.arange(-4.0, 4.0, 0.35))
    surface = np.column_stack([u.ravel(), v.ravel(), 0.08 * (u.ravel() ** 2 + v.ravel() ** 2)])
    surface += rng.normal(0.0, 0.002, surface.shape)

    def normals(k: int) -> np.ndarray:
        _, index = cKDTree(surface).query(surface, k=k)
        local = surface[index] - surface[index].mean(axis=1, keepdims=True)
        return np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))[1][:, :, 0]

    want = {k: normals(k) for k in (10, 20)}
    for k, other in ((10, 20), (20, 10)):
        got = align(surface[::3], surface, np.eye(4), leaf_m=0.0, normal_neighbours=k).target_normals
        assert np.abs(np.einsum("ij,ij->i", got, want[k])).min() > 1.0 - 1e-6
        assert np.abs(np.einsum("ij,ij->i", got, want[other])).min() < 1.0 - 1e-5  # the test tells them apart


def test_loop_verification_estimates_its_normals_from_the_loop_neighbourhood(town, loop_scene, monkeypatch):
    """verify_loop asks the alignment for LOOP_NORMAL_NEIGHBOURS-point normals."""
    import lio.loop.icp as icp

    asked = []
    real_align = icp.align

    def spy(*args, **kwargs):
        asked.append(kwargs.get("normal_neighbours"))
        return real_align(*args, **kwargs)

    monkeypatch.setattr(icp, "align", spy)
    T_true = loop_scene["T_same"]
    ver = verify_loop(
        transform(pose(0.6, -0.8, 5.0, z=0.0) @ T_true, town.scan(T_true)), loop_scene["target"], np.eye(4)
    )
    assert ver.accepted, ver.reason
    assert asked == [icp.LOOP_NORMAL_NEIGHBOURS] and icp.LOOP_NORMAL_NEIGHBOURS == 10


def testnearest_within_is_ckdtrees_answer():
    """The alignment's last nearest-neighbour pass uses the ICP's own tree: scipy's cKDTree
    query with distance_upper_bound to the bit, the bound strict."""
    import small_gicp
    from scipy.spatial import cKDTree

    from lio.mapping.cloud_alignment import nearest_within

    rng = np.random.default_rng(4)
    target = rng.uniform(-20.0, 20.0, (5000, 3))
    queries = np.vstack([rng.uniform(-30.0, 30.0, (3000, 3)), target[:20] + [0.5, 0.0, 0.0]])
    lattice = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    on_bound = np.array([[0.5, 0.0, 0.0], [0.3, 0.4, 0.0], [0.49999999, 0.0, 0.0]])  # 0.5 m from the origin
    for tgt, q, gate in ((target, queries, 2.0), (np.vstack([lattice] * 60), on_bound, 0.5)):
        tree = small_gicp.KdTree(small_gicp.PointCloud(np.ascontiguousarray(tgt)), num_threads=1)
        dist, index = nearest_within(tree, tgt, q, gate)
        want_dist, want_index = cKDTree(tgt).query(q, k=1, distance_upper_bound=gate)
        np.testing.assert_array_equal(dist, want_dist)
        near = np.isfinite(want_dist)
        assert 0 < near.sum() < len(q)
        np.testing.assert_array_equal(index[~near], want_index[~near])
        np.testing.assert_array_equal(tgt[index[near]], tgt[want_index[near]])  # the same point (copies tie)


def test_verify_rejects_different_place(town, loop_scene):
    T_other = pose(95.0, 0.5, 0.0)  # another part of the street, placed at the candidate
    xyz_lidar = town.scan(T_other)
    source = transform(loop_scene["T_cand"] @ pose(0.5, 0.5, 3.0, z=0.0), xyz_lidar)
    ver = verify_loop(source, loop_scene["target"], np.eye(4))
    assert not ver.accepted


def test_verify_rejects_wrong_initial_pose(town, loop_scene):
    T_true = loop_scene["T_same"]
    T_est = pose(8.0, 0.0, 0.0, z=0.0) @ T_true  # 8 m along the street: out of the 5 m gate's reach
    ver = verify_loop(transform(T_est, town.scan(T_true)), loop_scene["target"], np.eye(4))
    dt_m, _ = pose_error(ver.T_correction @ T_est, T_true)
    assert not ver.accepted


def test_loop_noise_sigmas_follow_the_geometry():
    """In a corridor along x the along-axis translation is unconstrained: its sigma is the largest."""
    rng = np.random.default_rng(5)
    ground = np.column_stack([rng.uniform(-30, 30, 6000), rng.uniform(-3, 3, 6000), np.zeros(6000)])
    walls = np.column_stack([rng.uniform(-30, 30, 8000), rng.choice([-3.0, 3.0], 8000), rng.uniform(0, 4, 8000)])
    corridor = np.vstack([ground, walls]) + rng.normal(0.0, 0.01, (14000, 3))
    source = np.vstack([ground[::2], walls[::2]]) + rng.normal(0.0, 0.01, (7000, 3))
    ver = verify_loop(source, corridor, np.eye(4), T_map_source_est=pose(0.0, 0.0, 0.0, z=1.0))
    sigmas = loop_noise_sigmas(ver)
    assert sigmas[3] > 0.2 and sigmas[3] > 5.0 * sigmas[4:].max()  # x: only noisy normals see it
    assert np.all(sigmas[4:] < 0.05)  # y from the walls, z from the ground


def test_verify_rejects_too_few_points():
    ver = verify_loop(np.zeros((10, 3)), np.random.default_rng(0).normal(size=(500, 3)), np.eye(4))
    assert not ver.accepted and "too few points" in ver.reason
    np.testing.assert_allclose(loop_noise_sigmas(ver), 1.0)


def test_scan_context_initial_correction_geometry():
    T_cand, T_curr = pose(10.0, 5.0, 30.0), pose(40.0, -3.0, 100.0)
    C = scan_context_initial_correction(T_curr, T_cand, np.radians(170.0))
    corrected = C @ T_curr
    np.testing.assert_allclose(corrected[:3, 3], T_cand[:3, 3], atol=1e-9)
    _, dr_deg = pose_error(corrected, T_cand @ pose(0.0, 0.0, 170.0, z=0.0))
    assert dr_deg < 1e-6


# --- factor and detector -------------------------------------------------------------------


def test_loop_factor_robust_error():
    T_i, T_j = pose(1.0, 2.0, 10.0), pose(3.0, 1.0, 40.0)
    T_i_j = np.linalg.inv(T_i) @ T_j
    sigmas = np.array([0.05, 0.05, 0.05, 0.1, 0.1, 0.1])
    values = gtsam.Values()
    values.insert(X(3), gtsam.Pose3(T_i))
    values.insert(X(8), gtsam.Pose3(T_j))
    factors = {k: loop_factor(3, 8, T_i_j, sigmas, robust=k) for k in ("cauchy", "huber", "none")}
    for f in factors.values():
        assert isinstance(f, gtsam.BetweenFactorPose3)
        assert list(f.keys()) == [X(3), X(8)]
        assert f.error(values) == pytest.approx(0.0, abs=1e-9)
    assert isinstance(factors["cauchy"].noiseModel(), gtsam.noiseModel.Robust)
    # 0.2 m off in x: whitened residual 2 σ; plain error ½·2² = 2, Cauchy (k=1) ½·ln(1+4) ≈ 0.80.
    values.update(X(8), gtsam.Pose3(T_j @ pose(0.2, 0.0, 0.0, z=0.0)))
    assert factors["none"].error(values) == pytest.approx(2.0, rel=1e-6)
    assert factors["cauchy"].error(values) == pytest.approx(0.5 * np.log(5.0), rel=1e-6)
    assert factors["huber"].error(values) < factors["none"].error(values)
    with pytest.raises(ValueError, match="robust kernel"):
        loop_factor(0, 1, np.eye(4), sigmas, robust="tukey")
    with pytest.raises(ValueError, match=r"6 \(Pose3"):
        loop_factor(0, 1, np.eye(4), np.zeros(6))


def test_detector_methods_and_closed_pairs(trajectory_scans):
    positions = np.array([T[:3, 3] for T in TRAJECTORY])
    detector = LoopDetector(Loop(method="both"))
    for k, xyz in enumerate(trajectory_scans[:50]):
        detector.add_keyframe(k, xyz)
    candidates = detector.find_candidates(49, positions, STAMPS_S)
    radius = [c for c in candidates if c.method == "radius"]
    assert len(radius) == 1 and radius[0].match == 0 and radius[0].score == pytest.approx(np.hypot(0.5, 1.0))
    assert len({(c.query, c.match) for c in candidates}) == len(candidates)  # deduplicated
    assert all(c.t_query_s == STAMPS_S[49] for c in candidates)
    sc = [c for c in candidates if c.method == "scancontext"]
    assert all(c.match != 0 for c in sc)  # 0 is already proposed by the radius search
    assert np.allclose(LoopDetector.initial_correction(radius[0], TRAJECTORY[49], TRAJECTORY[0]), np.eye(4))
    detector.mark_closed(49, 0)
    assert detector.find_candidates(49, positions, STAMPS_S) == []

    sc_only = LoopDetector(Loop(method="scancontext"))
    for k, xyz in enumerate(trajectory_scans[:50]):
        sc_only.add_keyframe(k, xyz)
    sc = sc_only.find_candidates(49, positions + 500.0, STAMPS_S)  # drift does not matter
    assert sc and sc[0].method == "scancontext" and sc[0].match in (0, 1)
    assert abs(np.angle(np.exp(1j * (sc[0].yaw_guess_rad - np.pi)))) <= SECTOR_RAD
    # Its yaw becomes the ICP's initial correction: the query moved onto the match.
    C = LoopDetector.initial_correction(sc[0], TRAJECTORY[49], TRAJECTORY[sc[0].match])
    np.testing.assert_allclose(C @ TRAJECTORY[49][:, 3], TRAJECTORY[sc[0].match][:, 3], atol=1e-9)

    radius_only = LoopDetector(Loop(method="radius"))
    radius_only.add_keyframe(0, trajectory_scans[0])
    assert len(radius_only.scan_context) == 0
    assert [c.method for c in radius_only.find_candidates(49, positions, STAMPS_S)] == ["radius"]
    disabled = LoopDetector(Loop(enable=False))
    disabled.add_keyframe(49, trajectory_scans[49])
    assert disabled.find_candidates(49, positions, STAMPS_S) == []

    ver_fields = dict(fitness_score=0.01, inlier_rmse_m=0.05, overlap=0.9, accepted=True, reason="accepted", time_s=0.1)
    record = LoopRecord.from_verification(radius[0], type("V", (), ver_fields)(), query_time_s=0.002)
    assert (record.query, record.match, record.method, record.accepted) == (49, 0, "radius", True)


# --- the loop helper process -----------------------------------------------------------------


def _jobs(town, loop_scene) -> list[dict]:
    T_true = loop_scene["T_same"]
    T_est = pose(0.6, -0.8, 5.0, z=0.0) @ T_true
    good = transform(T_est, town.scan(T_true))
    far = transform(pose(0.0, 0.0, 0.0), town.scan(pose(150.0, 40.0, 0.0)))  # another place
    return [
        {"source_xyz_map": far, "target_xyz_map": loop_scene["target"], "T_init_correction": np.eye(4)},
        {"source_xyz_map": good, "target_xyz_map": loop_scene["target"], "T_init_correction": np.eye(4)},
        {"source_xyz_map": good, "target_xyz_map": loop_scene["target"], "T_init_correction": np.eye(4)},
    ]


def test_the_helper_verifies_as_the_run_would(town, loop_scene):
    jobs = _jobs(town, loop_scene)
    here = verify_in_order(jobs, verify_loop)
    assert [v.accepted for v in here] == [False, True]  # stops at the first accepted, as the run
    with LoopWorker() as worker:  # the run hands it its thread count for the normals
        assert worker.submit([job | {"threads": 2} for job in jobs])
        assert not worker.submit(jobs)  # one query at a time
        there = worker.result()
    assert there is not None and len(there) == len(here)
    for a, b in zip(here, there):
        assert a.accepted == b.accepted and a.reason == b.reason
        assert np.array_equal(a.T_correction, b.T_correction) and np.array_equal(a.information, b.information)


def test_the_helper_takes_the_queries_the_run_has_out_and_answers_them_in_order(town, loop_scene):
    """The run has up to ANSWER_AFTER_CHECKS queries out at once: the helper queues them and
    answers oldest first."""
    from lio.loop.closure import ANSWER_AFTER_CHECKS

    jobs = _jobs(town, loop_scene)
    first, second = jobs[:1], jobs[1:2]  # another place (rejected), the true loop (accepted)
    with LoopWorker(max_queued=ANSWER_AFTER_CHECKS) as worker:
        assert worker.submit(first) and worker.submit(second)
        assert ANSWER_AFTER_CHECKS > 2 or not worker.submit(first)
        answers = [worker.result(), worker.result()]
    assert [[v.accepted for v in a] for a in answers] == [[False], [True]]
    assert worker.result() is None  # nothing left out


def test_the_helper_reads_the_keyframes_from_the_runs_archive(town, loop_scene, tmp_path):
    """Jobs that name their features by place in the keyframe archive (ArchiveRef): the helper,
    handed the archive's descriptor, verifies them as the run does with the arrays."""
    from lio.mapping.keyframes import ArchiveRef, FeatureArchive

    archive = FeatureArchive(tmp_path)
    T_true, T_est = loop_scene["T_same"], pose(0.6, -0.8, 5.0, z=0.0) @ loop_scene["T_same"]
    keyframes = [(T_est, town.scan(T_true))] + [(pose(x, 0.0, 0.0), town.scan(pose(x, 0.0, 0.0))) for x in (27, 30, 33)]
    slots = [
        archive.append((xyz[::7].astype(np.float32), xyz.astype(np.float32)), "a keyframe") for _, xyz in keyframes
    ]
    refs = [(T, archive.ref(slot, 0), archive.ref(slot, 1)) for (T, _), slot in zip(keyframes, slots)]
    arrays = [(T, archive.read(slot, 0), archive.read(slot, 1)) for (T, _), slot in zip(keyframes, slots)]
    assert all(isinstance(r, ArchiveRef) for r in refs[0][1:])

    def job(kfs):
        clouds = {"source": kfs[0], "targets": kfs[1:], "leaf_m": 0.4}
        clouds |= {"source_centre": T_est[:3, 3], "target_centre": loop_scene["T_cand"][:3, 3]}
        return [{"clouds": clouds, "T_init_correction": np.eye(4), "T_map_source_est": T_est}]

    here = verify_in_order(job(arrays), verify_loop)
    assert here[0].accepted, here[0].reason
    with LoopWorker() as worker:
        assert worker.submit(job(refs), archive.fileno())
        there = worker.result()
    assert there is not None and len(there) == 1
    assert np.array_equal(there[0].T_correction, here[0].T_correction)
    assert np.array_equal(there[0].information, here[0].information)
    assert verify_in_order(job(refs), verify_loop, archive.fileno())[0].fitness_score == here[0].fitness_score
    with pytest.raises(ValueError, match="no archive"):
        verify_in_order(job(refs), verify_loop)


def test_a_dead_helper_hands_the_query_back(town, loop_scene):
    worker = LoopWorker()
    worker._proc.kill()
    worker._proc.wait()
    assert not worker.submit(_jobs(town, loop_scene)) and not worker.alive
    assert worker.result() is None


def test_a_later_helper_starts_at_the_first_submit_and_not_after_close(town, loop_scene):
    worker = LoopWorker(later=True)
    assert not worker.alive  # nothing started yet
    with worker:
        assert worker.submit(_jobs(town, loop_scene)) and worker.alive
        there = worker.result()
    assert [v.accepted for v in there] == [v.accepted for v in verify_in_order(_jobs(town, loop_scene), verify_loop)]
    closed = LoopWorker(later=True)
    closed.close()
    closed.launch()
    assert not closed.alive and not closed.submit(_jobs(town, loop_scene))


# --- when an answer joins ---------------------------------------------------------------------


class _Keyframes:
    """A keyframe store's interface for LoopClosure: one keyframe a second along x."""

    def __init__(self, n: int) -> None:
        self.stamps_s = np.arange(float(n))
        self._poses = [pose(float(k), 0.0, 0.0) for k in range(n)]

    def __len__(self) -> int:
        return len(self.stamps_s)

    def __getitem__(self, k):
        xyz = np.zeros((10, 3))
        return type("Kf", (), {"T_map_lidar": self._poses[k], "corner_lidar": xyz, "surf_lidar": xyz})()

    def positions(self) -> np.ndarray:
        return np.array([T[:3, 3] for T in self._poses])


class _EveryKeyframeDetector(LoopDetector):
    """Proposes keyframe 0 for every query from keyframe 3 on."""

    def find_candidates(self, keyframe_index, positions, stamps_s):
        self.last_query_time_s = 0.0
        if keyframe_index < 3:
            return []
        return [LoopCandidate(keyframe_index, 0, "radius", 1.0, 0.0, float(stamps_s[keyframe_index]))]


def test_a_querys_answer_joins_checks_later_and_the_end_takes_every_answer():
    """Queries every check; the one of keyframe 5 is accepted. Its loop comes back
    ANSWER_AFTER_CHECKS checks later, while the queries between go on; at the end of the bag
    (``force``) the answers still out are taken oldest first, then the last keyframe's own."""
    from lio.io.records import LoopConstraint
    from lio.loop.closure import ANSWER_AFTER_CHECKS, LoopClosure
    from lio.loop.icp import LoopVerification

    verified: list[int] = []

    def verifier(source, target, T_init_correction, T_map_source_est, **_):
        query = int(round(T_map_source_est[0, 3]))  # the query keyframe's x, which is its index
        verified.append(query)
        ok = query == 5
        return LoopVerification(ok, np.eye(4), 0.01, 0.05, 0.9, "accepted" if ok else "fitness", np.eye(6) * 1e4)

    cfg = Loop(method="radius", time_diff_s=0.0, search_num=0)
    closure = LoopClosure(cfg, 0.4, detector=_EveryKeyframeDetector(cfg), verifier=verifier)
    n = 12
    store = _Keyframes(n)
    returned = {}
    for k in range(2, n):
        store_k = _Keyframes(k + 1)
        got = closure.check(store_k, now_s=float(k))
        if got is not None:
            returned[k] = got
    assert list(returned) == [5 + ANSWER_AFTER_CHECKS]
    loop = returned[5 + ANSWER_AFTER_CHECKS]
    assert isinstance(loop, LoopConstraint) and (loop.query, loop.match) == (5, 0)
    # The check that took the loop made no query of its own; the next keyframe's check did.
    assert 5 + ANSWER_AFTER_CHECKS not in closure.queries and 5 + ANSWER_AFTER_CHECKS + 1 in closure.queries
    assert len(closure._pending) == ANSWER_AFTER_CHECKS  # the last checks' queries are still out
    for _ in range(closure.pending):
        assert closure.check(store, now_s=float(n - 1), force=True) is None
    assert not closure.pending
    closure.check(store, now_s=float(n - 1), force=True)  # the last keyframe was queried already
    assert sorted(verified) == sorted(set(verified)) and verified == sorted(verified)
    assert verified[-1] == n - 1 and set(closure.queries) - {0, 1, 2} == set(verified)
