"""Geometric verification of a loop candidate: ICP of the current keyframe against a submap.

LIO-SAM aligns the current keyframe with the candidate ± historyKeyframeSearchNum keyframes
(leaf 0.4 m) by PCL ICP, max correspondence 2 × historyKeyframeSearchRadius (30 m), and
accepts when PCL's fitness score (mean squared distance of the source points to their
nearest target points, lower is better) ≤ historyKeyframeFitnessScore (0.3).

A 30 m gate lets point-to-plane ICP pair points with unrelated surfaces, so the alignment is
coarse to fine (lio.mapping.cloud_alignment: 5 m, then 1 m and 0.5 m). A loop is accepted only when all three hold:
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

from lio import geometry
from lio.mapping.cloud_alignment import align, voxelise

SIGMA_MIN, SIGMA_MAX = 0.01, 1.0  # clamp of loop-factor sigmas (rad, m)


@dataclass
class LoopVerification:
    accepted: bool
    T_correction: np.ndarray  # (4,4) map-frame correction of the current keyframe
    fitness_score: float  # m², mean squared inlier distance (LIO-SAM's), lower is better
    inlier_rmse_m: float  # at the finest correspondence gate
    overlap: float  # inlier fraction of the source at the finest gate
    reason: str
    information: np.ndarray = field(
        default_factory=lambda: np.zeros((6, 6))
    )  # point-to-plane Σ JᵀJ, [rot, trans], body frame
    num_correspondences: int = 0  # source points within the finest gate
    plane_rmse_m: float = np.inf  # RMS point-to-plane residual of those, the noise the sigmas scale
    time_s: float = 0.0


# LIO-SAM gates loop ICP at 2 x historyKeyframeSearchRadius (30 m); point-to-plane ICP needs a
# tighter start, then lio.mapping.cloud_alignment refines at 1 m and 0.5 m.
LOOP_ICP_COARSE_GATE_M = 5.0
LOOP_ICP_RANGE_M = 40.0  # points kept around the query and candidate keyframes for loop ICP
# The submap's normals from its 10 nearest points (the other alignments use 20): at the submap's
# 0.4 m spacing they span about a metre, enough for a plane, and normals were half of a
# verification's time. On the loops bench bag's 197 verifications: 141 -> 97 ms each, the same
# loops accepted, corrections 4 mm apart (median).
LOOP_NORMAL_NEIGHBOURS = 10


def keyframe_cloud_map(T_map_lidar: np.ndarray, corner_lidar: np.ndarray, surf_lidar: np.ndarray) -> np.ndarray:
    """A keyframe's corner and surface features (LiDAR frame) moved into the map frame."""
    return geometry.transform(T_map_lidar, np.concatenate([corner_lidar, surf_lidar]).astype(np.float64))


def loop_clouds(
    source: tuple, targets: list[tuple], leaf_m: float, source_centre: np.ndarray, target_centre: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(source, target) map-frame clouds of a loop candidate, from keyframe features:
    ``source`` is the query keyframe's (T_map_lidar, corner_lidar, surf_lidar), ``targets``
    the same for the candidate's neighbours, voxelised into the submap. Far points are sparse
    and rarely overlap between two visits; they cost normal estimation and ICP time without
    adding constraint, so only points within LOOP_ICP_RANGE_M of the query keyframe (and that
    plus the coarse gate of the candidate) are kept. Built where the ICP runs: in the loop
    helper beside the odometry, or in the run."""
    target = build_submap([keyframe_cloud_map(*t) for t in targets], leaf_m=leaf_m)
    src = keyframe_cloud_map(*source)
    src = src[np.linalg.norm(src - source_centre, axis=1) < LOOP_ICP_RANGE_M]
    target = target[np.linalg.norm(target - target_centre, axis=1) < LOOP_ICP_RANGE_M + LOOP_ICP_COARSE_GATE_M]
    return src, target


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
    delta = geometry.yaw_of(T_map_cand[:3, :3]) + yaw_rad - geometry.yaw_of(T_map_curr[:3, :3])
    Rz = geometry.rot_z(delta)
    return geometry.make_pose(Rz, T_map_cand[:3, 3] - Rz @ T_map_curr[:3, 3])


def relative_loop_pose(T_map_cand: np.ndarray, T_map_curr: np.ndarray, T_correction: np.ndarray) -> np.ndarray:
    """T_cand_curr, the measurement of the loop factor between candidate and current.

    The candidate's pose comes from the graph, a rotation only to rounding: the general inverse
    inverts the matrix as it is (the loop results are sensitive to the last digit)."""
    return np.linalg.inv(T_map_cand) @ (T_correction @ T_map_curr)


def _point_to_plane_information(
    aligned_map: np.ndarray,
    target_xyz: np.ndarray,
    target_normals: np.ndarray,
    nn_index: np.ndarray,
    inlier: np.ndarray,
    T_map_body: np.ndarray,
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
    threads: int = 1,
) -> LoopVerification:
    """Coarse-to-fine point-to-plane ICP of the current keyframe (source) onto the submap (target).

    ``T_map_source_est`` (the current keyframe's estimated pose) sets the frame of the
    information matrix, the frame of the loop factor's error; without it the source centroid
    with map axes stands in. ``threads`` estimate the submap's normals (``lio.mapping.cloud_alignment.align``).
    """
    t0 = time.perf_counter()
    T_init = np.asarray(T_init_correction, dtype=np.float64)
    result = align(
        source_xyz_map,
        target_xyz_map,
        T_init,
        coarse_gate_m=max_correspondence_m,
        iterations=iterations,
        leaf_m=leaf_m,
        threads=threads,
        normal_neighbours=LOOP_NORMAL_NEIGHBOURS,
    )
    if result is None:
        n_source = len(voxelise(source_xyz_map, leaf_m))
        return _rejected(
            f"too few points (source {n_source}, target {len(np.reshape(target_xyz_map, (-1, 3)))})", T_init, t0
        )
    T = result.T_correction
    if T_map_source_est is not None:
        T_map_source = T @ T_map_source_est
    else:
        centroid = T[:3, :3].T @ (result.source_xyz.mean(axis=0) - T[:3, 3])  # of the source before alignment
        T_map_source = T @ geometry.make_pose(t=centroid)
    information, num_corr, plane_rmse_m = _point_to_plane_information(
        result.source_xyz, result.target_xyz, result.target_normals, result.nn_index, result.fine, T_map_source
    )

    failures = []
    if not result.fitness_score <= fitness_threshold:
        failures.append(f"fitness score {result.fitness_score:.3f} m² > {fitness_threshold}")
    if not result.inlier_rmse_m <= max_rmse_m or num_corr == 0:
        failures.append(f"inlier RMSE {result.inlier_rmse_m:.3f} m > {max_rmse_m}")
    if not result.overlap >= min_overlap:
        failures.append(f"overlap {result.overlap:.2f} < {min_overlap} at {result.fine_gate_m} m")
    reason = "; ".join(failures) if failures else "accepted"
    return LoopVerification(
        accepted=not failures,
        T_correction=T,
        fitness_score=result.fitness_score,
        inlier_rmse_m=result.inlier_rmse_m,
        overlap=result.overlap,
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


def verify_in_order(jobs: list[dict], verifier, archive_fd: int | None = None) -> list:
    """``verifier(source, target, T_init, **options)`` for each job (a dict of ``verify_loop``'s
    arguments; or, instead of the two clouds, ``clouds``: ``lio.loop.icp.loop_clouds``'s
    arguments, whose feature arrays may be ``lio.mapping.keyframes.ArchiveRef``s into the keyframe
    archive open as ``archive_fd``) until one is accepted; the verifications made."""
    done = []
    for job in jobs:
        options = dict(job)
        if "clouds" in options:
            source, target = loop_clouds(**read_features(options.pop("clouds"), archive_fd))
        else:
            source, target = options.pop("source_xyz_map"), options.pop("target_xyz_map")
        done.append(verifier(source, target, options.pop("T_init_correction"), **options))
        if done[-1].accepted:
            break
    return done


def read_features(clouds: dict, archive_fd: int | None) -> dict:
    """``clouds`` with every keyframe's (T, corner, surf) read from the archive where they
    are ``ArchiveRef``s."""
    from lio.mapping.keyframes import ArchiveRef

    def read(kf: tuple) -> tuple:
        T, *arrays = kf
        if any(isinstance(a, ArchiveRef) for a in arrays) and archive_fd is None:
            raise ValueError("loop job refers to the keyframe archive, but no archive was given")
        return (T, *(a.read(archive_fd) if isinstance(a, ArchiveRef) else a for a in arrays))

    return {**clouds, "source": read(clouds["source"]), "targets": [read(t) for t in clouds["targets"]]}
