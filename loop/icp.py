"""Geometric verification of a loop candidate: ICP of the current keyframe against a submap.

LIO-SAM aligns the current keyframe with the candidate ± historyKeyframeSearchNum keyframes
(leaf 0.4 m) by PCL ICP, max correspondence 2 × historyKeyframeSearchRadius (30 m), and
accepts when PCL's fitness score (mean squared distance of the source points to their
nearest target points, lower is better) ≤ historyKeyframeFitnessScore (0.3).

A 30 m gate lets point-to-plane ICP pair points with unrelated surfaces, so we refine
coarse-to-fine: the gate starts at ``max_correspondence_m`` (default 5 m) and shrinks to
1 m and then 0.5 m (``FINE_SCHEDULE_M``), each stage (up to ``iterations`` iterations)
starting where the last one ended. The ICP is small_gicp's point-to-plane on one thread:
Open3D's gives a different result on every call for the same input (measured: 8 calls, 8
results), and a rerun must reproduce a run byte for byte.
A loop is accepted only when all three hold:
  fitness_score (LIO-SAM's meaning, over correspondences within max_correspondence_m) ≤ 0.3,
  inlier RMSE at the finest gate ≤ max_rmse_m, and
  overlap (fraction of source points with a target point within the finest gate) ≥ min_overlap.

Frames: both clouds are in the map frame. ``T_correction`` is a map-frame correction applied
to the source (the current keyframe at its current estimate); the loop's relative pose is
``T_cand_curr = inv(T_map_cand) @ (T_correction @ T_map_curr)``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import small_gicp
from scipy.spatial import cKDTree

from lio.features.voxel import voxel_downsample

FINE_SCHEDULE_M = (1.0, 0.5)
MIN_POINTS = 100  # below this an ICP fit says nothing
NORMAL_NEIGHBOURS = 20  # target normals from the 20 nearest points (Open3D's max_nn before)
SIGMA_MIN, SIGMA_MAX = 0.01, 1.0  # clamp of loop-factor sigmas (rad, m)
# Per-stage convergence: an update below 0.006 deg and 0.1 mm.
CONVERGED_ROT_RAD = 1e-4
CONVERGED_TRANS_M = 1e-4


@dataclass
class LoopVerification:
    accepted: bool
    T_correction: np.ndarray  # (4,4) map-frame correction of the current keyframe
    fitness_score: float  # m², mean squared inlier distance (LIO-SAM's), lower is better
    inlier_rmse_m: float  # at the finest correspondence gate
    overlap: float  # Open3D's fitness: inlier fraction of the source at the finest gate
    reason: str
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))  # point-to-plane Σ JᵀJ, [rot, trans], body frame
    num_correspondences: int = 0  # source points within the finest gate
    plane_rmse_m: float = np.inf  # RMS point-to-plane residual of those, the noise the sigmas scale
    time_s: float = 0.0


def voxelise(xyz: np.ndarray, leaf_m: float) -> np.ndarray:
    """Centroid per voxel of side leaf_m (lio.features.voxel); leaf_m <= 0 returns the points."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if leaf_m <= 0.0:
        return xyz
    return voxel_downsample(xyz, np.zeros(len(xyz), dtype=np.float32), leaf_m)[0]


def build_submap(keyframe_clouds_map: list[np.ndarray], leaf_m: float = 0.4) -> np.ndarray:
    """(M,3) map-frame submap: the candidate ± historyKeyframeSearchNum keyframes, voxelised."""
    clouds = [np.asarray(c, dtype=np.float64).reshape(-1, 3) for c in keyframe_clouds_map]
    if not clouds:
        return np.zeros((0, 3))
    return voxelise(np.concatenate(clouds, axis=0), leaf_m)


def scan_context_initial_correction(T_map_curr: np.ndarray, T_map_cand: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Map-frame correction from a Scan Context match: yaw about the current position, then a move to the candidate.

    Scan Context says the current LiDAR frame is the candidate's rotated by ``yaw_rad`` about
    z (``p_cand ≈ Rz(yaw) p_curr``), at about the same place. The current keyframe's heading in
    the map should then be heading(cand) + yaw; the correction turns it by the difference
    about its own position (roll and pitch kept) and translates it onto the candidate.
    """
    def heading(R: np.ndarray) -> float:
        return float(np.arctan2(R[1, 0], R[0, 0]))

    delta = heading(T_map_cand[:3, :3]) + yaw_rad - heading(T_map_curr[:3, :3])
    c, s = np.cos(delta), np.sin(delta)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = Rz
    T[:3, 3] = T_map_cand[:3, 3] - Rz @ T_map_curr[:3, 3]
    return T


def relative_loop_pose(T_map_cand: np.ndarray, T_map_curr: np.ndarray, T_correction: np.ndarray) -> np.ndarray:
    """T_cand_curr, the measurement of the loop factor between candidate and current."""
    return np.linalg.inv(T_map_cand) @ (T_correction @ T_map_curr)


def _centroid_frame(points: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = points.mean(axis=0)
    return T


def _point_to_plane_information(
    aligned_map: np.ndarray, target_xyz: np.ndarray, target_normals: np.ndarray, nn_index: np.ndarray,
    inlier: np.ndarray, T_map_body: np.ndarray
) -> tuple[np.ndarray, int, float]:
    """(Σ JᵀJ, count, RMS residual m) of the point-to-plane fit, for a body perturbation T·Exp([ω, v]).

    With p and n in the body frame the residual's Jacobian is [p × n, n] (rotation first, as
    gtsam's Pose3 tangent), so directions no surface constrains have no information.
    """
    if not inlier.any():
        return np.zeros((6, 6)), 0, np.inf
    normals = target_normals[nn_index[inlier]]
    residual_m = np.einsum("ij,ij->i", aligned_map[inlier] - target_xyz[nn_index[inlier]], normals)
    R_t = T_map_body[:3, :3].T
    p_body = (aligned_map[inlier] - T_map_body[:3, 3]) @ R_t.T
    n_body = normals @ R_t.T
    J = np.hstack([np.cross(p_body, n_body), n_body])
    return J.T @ J, int(inlier.sum()), float(np.sqrt(np.mean(residual_m**2)))


def _rejected(reason: str, T: np.ndarray, t0: float) -> LoopVerification:
    return LoopVerification(False, T, np.inf, np.inf, 0.0, reason, time_s=time.perf_counter() - t0)


def verify_loop(
    source_xyz_map: np.ndarray,
    target_xyz_map: np.ndarray,
    T_init_correction: np.ndarray,
    max_correspondence_m: float = 5.0,
    fitness_threshold: float = 0.3,
    max_rmse_m: float = 0.3,
    iterations: int = 100,
    min_overlap: float = 0.3,
    leaf_m: float = 0.4,
    T_map_source_est: np.ndarray | None = None,
) -> LoopVerification:
    """Coarse-to-fine point-to-plane ICP of the current keyframe (source) onto the submap (target).

    ``T_map_source_est`` (the current keyframe's estimated pose) sets the frame of the
    information matrix, the frame of the loop factor's error; without it the source centroid
    with map axes stands in.
    """
    t0 = time.perf_counter()
    T_init = np.asarray(T_init_correction, dtype=np.float64)
    source_xyz = voxelise(source_xyz_map, leaf_m)
    target_xyz = np.ascontiguousarray(np.asarray(target_xyz_map, dtype=np.float64).reshape(-1, 3))
    if len(source_xyz) < MIN_POINTS or len(target_xyz) < MIN_POINTS:
        return _rejected(f"too few points (source {len(source_xyz)}, target {len(target_xyz)}, need {MIN_POINTS})",
                         T_init, t0)
    # One thread: small_gicp's parallel reductions sum in a run-dependent order.
    target = small_gicp.PointCloud(target_xyz)
    target_tree = small_gicp.KdTree(target, num_threads=1)
    small_gicp.estimate_normals(target, target_tree, num_neighbors=NORMAL_NEIGHBOURS, num_threads=1)
    source = small_gicp.PointCloud(source_xyz)

    schedule_m = [max_correspondence_m] + [d for d in FINE_SCHEDULE_M if d < max_correspondence_m]
    T = T_init
    for gate_m in schedule_m:
        result = small_gicp.align(target, source, target_tree, T, registration_type="PLANE_ICP",
                                  max_correspondence_distance=gate_m, num_threads=1, max_iterations=iterations,
                                  rotation_epsilon=CONVERGED_ROT_RAD, translation_epsilon=CONVERGED_TRANS_M)
        T = np.asarray(result.T_target_source, dtype=np.float64)

    # LIO-SAM's fitness score: mean squared nearest-target distance of the aligned source points
    # (PCL's getFitnessScore), over those within the coarse gate so far outliers do not dominate.
    aligned = source_xyz @ T[:3, :3].T + T[:3, 3]
    nn_dist_m, nn_index = cKDTree(target_xyz).query(aligned, k=1, distance_upper_bound=max_correspondence_m)
    inlier = np.isfinite(nn_dist_m)
    fitness_score = float(np.mean(nn_dist_m[inlier] ** 2)) if inlier.any() else np.inf
    fine_gate_m = schedule_m[-1]
    fine = nn_dist_m <= fine_gate_m
    overlap = float(np.mean(fine))
    rmse_m = float(np.sqrt(np.mean(nn_dist_m[fine] ** 2))) if fine.any() else np.inf

    T_map_source = T @ (T_map_source_est if T_map_source_est is not None else _centroid_frame(source_xyz))
    information, num_corr, plane_rmse_m = _point_to_plane_information(
        aligned, target_xyz, np.asarray(target.normals())[:, :3], nn_index, fine, T_map_source)

    failures = []
    if not fitness_score <= fitness_threshold:
        failures.append(f"fitness score {fitness_score:.3f} m² > {fitness_threshold}")
    if not rmse_m <= max_rmse_m or num_corr == 0:
        failures.append(f"inlier RMSE {rmse_m:.3f} m > {max_rmse_m}")
    if not overlap >= min_overlap:
        failures.append(f"overlap {overlap:.2f} < {min_overlap} at {fine_gate_m} m")
    reason = "; ".join(failures) if failures else "accepted"
    return LoopVerification(
        accepted=not failures,
        T_correction=T,
        fitness_score=fitness_score,
        inlier_rmse_m=rmse_m,
        overlap=overlap,
        reason=reason,
        information=information,
        num_correspondences=num_corr,
        plane_rmse_m=plane_rmse_m,
        time_s=time.perf_counter() - t0,
    )


def loop_noise_sigmas(verification: LoopVerification) -> np.ndarray:
    """(6,) sigmas [rot rad x3, trans m x3] (gtsam Pose3 order) of the loop factor.

    LIO-SAM puts the fitness score on all six axes. We keep its scale but give it a shape: the
    fit is counted as one correspondence with the point-to-plane RMS residual as noise (scan points are far
    from independent, so the raw Σ JᵀJ would claim millimetres), spread over the axes by the
    mean per-correspondence information. Directions the scene does not constrain (a corridor's
    axis) get large sigmas; everything is clamped to [0.01, 1.0].
    """
    n = verification.num_correspondences
    if n == 0 or not np.isfinite(verification.plane_rmse_m):
        return np.full(6, SIGMA_MAX)
    mean_info = verification.information / n
    # A tiny ridge keeps unconstrained directions finite (and huge) instead of singular.
    ridge = 1e-9 * max(np.trace(mean_info), 1e-12)
    cov_unit = np.linalg.inv(mean_info + ridge * np.eye(6))
    diag = np.clip(np.diag(cov_unit), 0.0, None)
    sigmas = max(verification.plane_rmse_m, 1e-3) * np.sqrt(diag)
    sigmas = np.where(np.isfinite(sigmas), sigmas, SIGMA_MAX)
    return np.clip(sigmas, SIGMA_MIN, SIGMA_MAX)
