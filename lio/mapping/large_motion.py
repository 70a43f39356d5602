"""LiDAR-only scan matching when scans are far apart (a 2 Hz LiDAR, a sudden start).

Without an IMU the pose guess and the deskew both come from the last two poses' motion,
which is then wrong by metres:
1. while that motion is unknown (the scans after the first, before two poses give it a
   velocity), the guess is no guess: a bag can start at 40 km/h, 5 m per sweep at 2 Hz, and
   a registration from standing still then locks near it (the scene's own returns, the
   ground, repeat). The scan is aligned onto the local map from START_HYPOTHESES_M of
   travel in every heading, and the best alignment seeds the registration;
2. a guess the registration rejects, or moves by more than COARSE_TRIGGER_*, is replaced by a
   coarse-to-fine ICP of the scan onto the local map (lio.mapping.cloud_alignment), whose first gate grows
   with the motion seen (a guess metres off needs a gate of metres), and registered again;
3. the sweep is deskewed again with the motion the registration found, up to
   DESKEW_REFINEMENTS times, while that moves a point at 20 m by more than DESKEW_REFINE_M;
   deskewed with the previous interval's motion, errors alternate from scan to scan.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lio import geometry
from lio.features.voxel import voxel_downsample
from lio.io.records import CloudInfo, Scan, SweepMotion
from lio.mapping import cloud_alignment
from lio.mapping.registration import LocalMap, RegistrationResult
from lio.mapping.voxel_map import VoxelHashMap

COARSE_TRIGGER_M = 1.0
COARSE_TRIGGER_RAD = np.deg2rad(5.0)
COARSE_LEAF_M = 0.5
COARSE_GATE_M = 6.0
COARSE_ICP_ITERATIONS = 100
COARSE_GATE_PER_STEP = 1.5  # first gate of the coarse ICP: this many times the last step, at least COARSE_GATE_M
COARSE_GATE_MAX_M = 15.0
# Travel tried from the last pose while the motion is unknown: 0 and these distances along 8
# headings (a car at 2 Hz moves 5-7 m per sweep; a walk at 10 Hz centimetres).
START_HYPOTHESES_M = (2.0, 4.0, 6.0, 8.0)
START_HEADINGS = 8
START_GATE_M = 3.0
START_REFINED = 4  # hypotheses aligned by ICP, the best scored of them
START_ICP_ITERATIONS = 30
INLIER_GATE_M = 0.5  # the start alignment is kept when more of the scan lies this close to the map
# Two hypotheses whose first ICP gate ends this close (a car that starts slowly: most do) share
# their fine gates' answer, which is then computed once. On the real KITTI scans all four land
# together: the start alignment 0.33 -> 0.18 s.
START_SAME_M = 0.01
START_SAME_RAD = np.deg2rad(0.1)
# The best alignment within this of where the registration from the guess converged confirms
# that solution: registering again from it lands there too (within 2.5 mm on the LiDAR-only
# cases of the accuracy score and on real KITTI), so the registration's own answer is kept, and
# its distance from the guess (the travel the hypotheses found) asks for no coarse ICP.
START_SOLUTION_M = 0.1
START_SOLUTION_RAD = np.deg2rad(1.0)
DESKEW_REFINEMENTS = 2
DESKEW_REFINE_M = 0.05
DESKEW_CHECK_RANGE_M = 20.0


def sweep_difference_m(T_a: np.ndarray, T_b: np.ndarray, range_m: float = DESKEW_CHECK_RANGE_M) -> float:
    """Largest displacement of a point at ``range_m`` between two deskew motions (K,4,4)."""
    worst = 0.0
    for A, B in zip(T_a, T_b):
        moved_m, moved_rad = geometry.pose_change(A, B)
        worst = max(worst, moved_m + moved_rad * range_m)
    return worst


def refine_lidar_only(
    odometry,
    featurize: Callable[[Scan, SweepMotion], CloudInfo],
    register: Callable[[CloudInfo, LocalMap, np.ndarray], RegistrationResult],
    counts: dict[str, int],
    scan: Scan,
    motion: SweepMotion,
    res: RegistrationResult,
    info: CloudInfo,
    local_map: LocalMap,
) -> tuple[RegistrationResult, CloudInfo]:
    """``res`` and ``info`` improved as the module docstring says. ``odometry`` is the
    constant-velocity motion (lio.imu.odometry's LiDAR-only one); ``featurize(scan, motion)``
    deskews and extracts the features again, ``register(info, local_map, guess)`` registers;
    ``counts`` gets what was done (the report's ``scans.lidar_only``)."""
    if odometry.last_T is None:
        return res, info
    xyz = target = None
    guess = motion.T_map_lidar  # where the registration started
    if odometry.prev_T is None:  # the motion is unknown: try travel in every heading
        xyz = voxel_downsample(info.cloud.xyz.astype(np.float64), info.cloud.intensity, COARSE_LEAF_M)[0]
        target = _coarse_target(local_map)
        best = start_alignment(xyz, target, motion.T_map_lidar)
        counts["start_alignments"] = counts.get("start_alignments", 0) + 1
        if best is not None and res.ok and _same_pose(best, res.T_map_lidar, START_SOLUTION_M, START_SOLUTION_RAD):
            guess = best  # confirmed (START_SOLUTION_*): the coarse ICP below is for unconfirmed moves
        elif best is not None:
            again = register(info, local_map, best)
            inlier_map = _within_map(target, INLIER_GATE_M)  # hashed once for both registrations
            if again.ok and (not res.ok or _inliers(again, xyz, inlier_map) > _inliers(res, xyz, inlier_map)):
                # Started from the best hypothesis: the coarse ICP below is for a registration
                # that moved far from its guess, and this one's guess was that hypothesis.
                res, guess = again, best
    moved_m, moved_rad = geometry.pose_change(guess, res.T_map_lidar) if res.ok else (np.inf, np.inf)
    if moved_m > COARSE_TRIGGER_M or moved_rad > COARSE_TRIGGER_RAD:
        if xyz is None:
            xyz = voxel_downsample(info.cloud.xyz.astype(np.float64), info.cloud.intensity, COARSE_LEAF_M)[0]
            target = _coarse_target(local_map)
        step_m = odometry.last_step_m()
        gate_m = float(np.clip(COARSE_GATE_PER_STEP * step_m, COARSE_GATE_M, COARSE_GATE_MAX_M))
        coarse = cloud_alignment.align(
            geometry.transform(motion.T_map_lidar, xyz),
            target,
            np.eye(4),
            coarse_gate_m=gate_m,
            iterations=COARSE_ICP_ITERATIONS,
            leaf_m=COARSE_LEAF_M,
        )
        counts["coarse_alignments"] = counts.get("coarse_alignments", 0) + 1
        if cloud_alignment.good_overlap(coarse):
            again = register(info, local_map, coarse.T_correction @ motion.T_map_lidar)
            if again.ok:
                res = again
    T_ref_pose = motion.T_ref_pose
    for _ in range(DESKEW_REFINEMENTS):
        if not res.ok:
            break
        refined = odometry.sweep(scan.stamp_s, motion.times_rel_s, T_now=res.T_map_lidar)
        if sweep_difference_m(T_ref_pose, refined.T_ref_pose) < DESKEW_REFINE_M:
            break
        T_ref_pose = refined.T_ref_pose
        info = featurize(scan, SweepMotion(motion.T_map_lidar, motion.times_rel_s, T_ref_pose))
        again = register(info, local_map, res.T_map_lidar)
        counts["deskew_refinements"] = counts.get("deskew_refinements", 0) + 1
        if not again.ok:
            break
        res = again
    return res, info


def _coarse_target(local_map: LocalMap) -> np.ndarray:
    """The local map's points at the coarse leaf: the coarse ICPs' target (their source is
    voxelised so too; a metre-scale alignment needs no denser map, and costs less)."""
    xyz = np.concatenate([local_map.corner_xyz, local_map.surf_xyz]).astype(np.float64)
    return voxel_downsample(xyz, np.zeros(len(xyz), dtype=np.float32), COARSE_LEAF_M)[0]


def start_alignment(xyz: np.ndarray, target: np.ndarray, T_guess: np.ndarray) -> np.ndarray | None:
    """The pose (map <- LiDAR) at which ``xyz`` (LiDAR frame, voxelised) fits ``target`` best,
    from ICPs started at ``T_guess`` moved by 0 and every START_HYPOTHESES_M along
    START_HEADINGS headings in the horizontal plane; None when none fits (lio.mapping.cloud_alignment's
    good_overlap). Best: most points within the fine gate, then the smaller RMSE."""
    best, best_key = None, None
    headings = np.arange(START_HEADINGS) * (2 * np.pi / START_HEADINGS)
    offsets = [np.zeros(3)] + [d * np.array([np.cos(h), np.sin(h), 0.0]) for d in START_HYPOTHESES_M for h in headings]
    prepared = cloud_alignment.Target.of(target)
    # Each hypothesis is first scored by the share of points near the map as it stands (a map
    # point within START_GATE_M; a point's search stops at the first); only the START_REFINED
    # best are aligned (a full ICP from every one would cost seconds).
    near_map = _within_map(prepared.xyz, START_GATE_M)
    near = []
    for offset in offsets:
        T0 = T_guess.copy()
        T0[:3, 3] += T_guess[:3, :3] @ offset  # along the LiDAR's own headings
        moved = geometry.transform(T0, xyz)
        near.append((near_map.count_within(moved) / max(len(moved), 1), -len(near), T0))
    landed: list[np.ndarray] = []  # where each refined hypothesis's first gate took it
    for _, _, T0 in sorted(near, key=lambda n: (n[0], n[1]), reverse=True)[:START_REFINED]:
        # Voxelised once for both calls (as align would, each time, at leaf_m=COARSE_LEAF_M).
        moved = cloud_alignment.voxelise(geometry.transform(T0, xyz), COARSE_LEAF_M)
        # The first gate, then the fine ones from where it ended: the same ICP as in one call.
        first = cloud_alignment.align(
            moved, prepared, np.eye(4), coarse_gate_m=START_GATE_M, fine_gates_m=(),
            iterations=START_ICP_ITERATIONS, leaf_m=0.0,
        )  # fmt: skip
        if first is None:
            continue
        T_landed = first.T_correction @ T0
        if any(_same_pose(T_landed, T) for T in landed):
            continue  # an earlier hypothesis landed here: the fine gates would end where its did
        landed.append(T_landed)
        result = cloud_alignment.align(
            moved, prepared, first.T_correction, coarse_gate_m=cloud_alignment.FINE_GATES_M[0],
            fine_gates_m=cloud_alignment.FINE_GATES_M[1:], iterations=START_ICP_ITERATIONS, leaf_m=0.0,
        )  # fmt: skip
        if not cloud_alignment.good_overlap(result):
            continue
        key = (round(result.overlap, 3), -result.inlier_rmse_m)
        if best_key is None or key > best_key:
            best, best_key = result.T_correction @ T0, key
    return best


def _same_pose(
    T_a: np.ndarray, T_b: np.ndarray, within_m: float = START_SAME_M, within_rad: float = START_SAME_RAD
) -> bool:
    moved_m, moved_rad = geometry.pose_change(T_a, T_b)
    return moved_m < within_m and moved_rad < within_rad


def _inliers(res: RegistrationResult, xyz: np.ndarray, target: VoxelHashMap) -> float:
    """Share of the scan's points within the radius of ``target`` (``_within_map``) at the
    registered pose."""
    return target.count_within(geometry.transform(res.T_map_lidar, xyz)) / max(len(xyz), 1)


def _within_map(xyz: np.ndarray, radius_m: float) -> VoxelHashMap:
    """``xyz``, every point kept, hashed for ``count_within`` at ``radius_m``: the share of
    points within it, as the nearest-neighbour distances of a KD-tree give it (the same
    sum of squares, the same strict bound), at a fraction of the cost."""
    near = VoxelHashMap(radius_m, 2.0 * radius_m)
    near.add(xyz, skip_known=False)
    return near
