"""LiDAR-only scan matching when scans are far apart (a 2 Hz LiDAR, a sudden start).

Without an IMU the pose guess and the deskew both come from the last two poses' motion,
which is then wrong by metres:
1. a guess the registration rejects, or moves by more than COARSE_TRIGGER_*, is replaced by a
   coarse-to-fine ICP of the scan onto the local map (lio.alignment), and registered again;
2. the sweep is deskewed again with the motion the registration found, up to
   DESKEW_REFINEMENTS times, while that moves a point at 20 m by more than DESKEW_REFINE_M;
   deskewed with the previous interval's motion, errors alternate from scan to scan.
"""

from __future__ import annotations

import numpy as np

from lio import alignment, geometry
from lio.features.voxel import voxel_downsample
from lio.records import CloudInfo, Scan, SweepMotion
from lio.registration import LocalMap, RegistrationResult

COARSE_TRIGGER_M = 1.0
COARSE_TRIGGER_RAD = np.deg2rad(5.0)
COARSE_LEAF_M = 0.5
COARSE_GATE_M = 6.0
COARSE_ICP_ITERATIONS = 100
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
    run, scan: Scan, motion: SweepMotion, res: RegistrationResult, info: CloudInfo, local_map: LocalMap
) -> tuple[RegistrationResult, CloudInfo]:
    """``res`` and ``info`` improved as the module docstring says. ``run`` (lio.pipeline) gives
    the stages: ``odometry`` (constant velocity), ``cloud_info(scan, motion)``,
    ``register(info, local_map, guess)``, and ``scans.lidar_only`` counts what was done."""
    odometry, counts = run.odometry, run.scans.lidar_only
    if odometry.last_T is None:
        return res, info
    moved_m, moved_rad = geometry.pose_change(motion.T_map_lidar, res.T_map_lidar) if res.ok else (np.inf, np.inf)
    if moved_m > COARSE_TRIGGER_M or moved_rad > COARSE_TRIGGER_RAD:
        xyz = voxel_downsample(info.cloud.xyz.astype(np.float64), info.cloud.intensity, COARSE_LEAF_M)[0]
        target = np.concatenate([local_map.corner_xyz, local_map.surf_xyz])
        coarse = alignment.align(
            geometry.transform(motion.T_map_lidar, xyz),
            target,
            np.eye(4),
            coarse_gate_m=COARSE_GATE_M,
            iterations=COARSE_ICP_ITERATIONS,
            leaf_m=COARSE_LEAF_M,
        )
        counts["coarse_alignments"] = counts.get("coarse_alignments", 0) + 1
        if alignment.good_overlap(coarse):
            again = run.register(info, local_map, coarse.T_correction @ motion.T_map_lidar)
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
        info = run.cloud_info(scan, SweepMotion(motion.T_map_lidar, motion.times_rel_s, T_ref_pose))
        again = run.register(info, local_map, res.T_map_lidar)
        counts["deskew_refinements"] = counts.get("deskew_refinements", 0) + 1
        if not again.ok:
            break
        res = again
    return res, info
