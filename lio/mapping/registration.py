"""Scan-to-map registration: LIO-SAM's scan2MapOptimization, batched with numpy.

Corner points are matched to lines and surface points to planes of the local map (5 nearest
neighbours, the 5th within 1 m), then the 6-DoF LiDAR pose is refined by Gauss-Newton with
LIO-SAM's weights, degeneracy projection and convergence test.

Two departures from LIO-SAM, both deliberate:
- Perturbation: LIO-SAM adds an update to its (roll, pitch, yaw, x, y, z) Euler vector. We use
  ``R <- Exp(w) R``, ``t <- t + v`` with ``(w, v)`` in the map frame. Like the Euler update it
  rotates about the LiDAR's position and translates along map axes, so the eigen-directions
  of JᵀJ (and the degeneracy threshold of 100) keep LIO-SAM's meaning: a corridor's free
  direction is a pure map-frame translation.
- Planes are fitted by the smallest eigenvector of the neighbours' covariance (total least
  squares) instead of solving ``a x + b y + c z = -1``, which breaks down for planes through
  the map origin. The 0.2 m flatness test is LIO-SAM's; the neighbours must also spread both
  ways (``voxel_map.PLANE_MIN_MID_RATIO``), which LIO-SAM does not ask: through points along
  one ring any tilt fits, and the fit then leans towards the sensor that saw them.

Each point keeps its line or plane until the pose has moved that point more than
``REASSOCIATE_DISPLACEMENT_M`` since it was matched; then that point alone is matched again.
Only the residuals are recomputed each iteration (the neighbour queries and the
neighbourhood fits are most of the cost). The neighbours come from a
voxel-hashed map that grows with the keyframes (``lio.mapping.voxel_map``, which also fits the line
or plane through them): the same 5 a KD-tree would find, without building a tree for every
new keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lio import geometry
from lio.mapping._registration import MIN_WEIGHT, WEIGHT_SLOPE  # noqa: F401 - the row weights, compiled in
from lio.mapping._registration import both_sides as _both_sides
from lio.mapping._registration import moved as _moved
from lio.mapping._registration import sqrt_ranges as _sqrt_ranges
from lio.mapping.voxel_map import VoxelHashMap, match_in_place

NUM_NEIGHBOURS = 5
MAX_NEIGHBOUR_DIST_M = 1.0  # LIO-SAM: 5th neighbour's squared distance < 1.0
EDGE_EIGEN_RATIO = 3.0  # largest covariance eigenvalue > 3 x the second: a line
PLANE_MAX_DEVIATION_M = 0.2
# WEIGHT_SLOPE = 0.9: s = 1 - 0.9 |d| (planes: |d| / sqrt(range)); rows with s <= MIN_WEIGHT = 0.1 are dropped.
MIN_CORRESPONDENCES = 50
# Outliers among the matches (points on things that moved): once the registration has
# converged, matches farther than ROBUST_GATE_K robust sigmas of all matches' distances are
# left out and the pose refined (up to ROBUST_ITERATIONS more).
ROBUST_GATE_K = 3.0
ROBUST_GATE_M = (0.1, 1.0)
ROBUST_ITERATIONS = 5  # gated iterations after LIO-SAM's have converged
CONVERGED_ROT_DEG = 0.05
CONVERGED_TRANS_CM = 0.05
# A scan point is matched again once the pose has moved it more than this since its match:
# an eighth of the 0.4 m surface leaf, so its 5 neighbours and the line or plane through them
# are still the same. At a re-association about one point in seven has moved that far (the
# far ones, after a small turn), so the others keep their matches and cost nothing.
REASSOCIATE_DISPLACEMENT_M = 0.05
# LIO-SAM blends roll/pitch with the IMU's only when the IMU pitch is away from gimbal lock.
MAX_IMU_PITCH_FOR_BLEND_RAD = 1.4


# --- local map ----------------------------------------------------------------------------


@dataclass
class LocalMap:
    """Corner and surface points of the surrounding keyframes, map frame, hashed for the
    5-neighbour queries (``lio.mapping.voxel_map``).

    ``lio.mapping.keyframes.KeyframeStore.local_map`` grows the same two maps in place from keyframe
    to keyframe, so a LocalMap it returned is valid until it returns the next one.
    """

    corner: VoxelHashMap
    surf: VoxelHashMap

    @property
    def corner_xyz(self) -> np.ndarray:
        return self.corner.xyz

    @property
    def surf_xyz(self) -> np.ndarray:
        return self.surf.xyz

    @classmethod
    def from_points(
        cls, corner_xyz: np.ndarray, surf_xyz: np.ndarray, corner_leaf_m: float = 0.2, surf_leaf_m: float = 0.4
    ) -> LocalMap:
        """A map of these points, all kept (the leaves only matter to points added later)."""
        corner, surf = new_map(corner_leaf_m), new_map(surf_leaf_m)
        corner.add(corner_xyz, skip_known=False)
        surf.add(surf_xyz, skip_known=False)
        return cls(corner, surf)


def new_map(leaf_m: float) -> VoxelHashMap:
    """An empty map for the registration's queries (neighbours within 1 m), one point per leaf."""
    return VoxelHashMap(MAX_NEIGHBOUR_DIST_M, leaf_m)


@dataclass
class RegistrationResult:
    T_map_lidar: np.ndarray  # (4, 4); equals T_init when ok is False
    degenerate: bool  # some direction was projected out of the update (LIO-SAM isDegenerate)
    iterations: int
    converged: bool
    ok: bool  # False: too few features or correspondences; keep the prediction
    num_corner: int  # corner correspondences used in the last iteration
    num_surf: int  # surface correspondences used in the last iteration
    reason: str
    eigenvalues: np.ndarray | None = None  # (6,) of JᵀJ at the first iteration, ascending
    weak_directions: np.ndarray | None = None  # (6,k) map-frame perturbations (w, v) projected out
    # Indices into the scan's corner and surface points whose match lay beyond the robust gate
    # at the final pose: points on things that moved, kept out of the keyframe's map points.
    outlier_corner: np.ndarray | None = None
    outlier_surf: np.ndarray | None = None


# --- neighbourhood fits -------------------------------------------------------------------


class _PointMatches:
    """Each scan point's line (direction) or plane (normal) through ``centre``, map frame, kept
    between iterations and replaced point by point (``match_moved``)."""

    def __init__(self, points_lidar: np.ndarray) -> None:
        n = len(points_lidar)
        self.points_lidar = points_lidar
        self.found = np.zeros(n, dtype=bool)
        self.centre = np.zeros((n, 3))
        self.axis = np.zeros((n, 3))
        self.matched_at = np.zeros((n, 3))  # each point's map-frame position when it was matched

    @property
    def index(self) -> np.ndarray:
        """The points with a line or plane, ascending."""
        return np.flatnonzero(self.found)

    def answers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.found, self.centre, self.axis


def match_moved(lines: _PointMatches, planes: _PointMatches, local_map: LocalMap, R, t, first: bool) -> None:
    """Match again the points of ``lines`` and ``planes`` that the pose (``R``, ``t``) moved
    more than REASSOCIATE_DISPLACEMENT_M since their match (every point when ``first``):
    lines through the corner map and planes through the surface map, through each point's 5
    nearest map points, the 5th within 1 m (``lio.mapping.voxel_map``)."""
    again_l = _moved(lines.points_lidar, R, t, lines.matched_at, REASSOCIATE_DISPLACEMENT_M, first)
    again_p = _moved(planes.points_lidar, R, t, planes.matched_at, REASSOCIATE_DISPLACEMENT_M, first)
    if len(again_l) == 0 and len(again_p) == 0:
        return
    match_in_place(
        local_map.corner, again_l, lines.matched_at, lines.answers(),
        local_map.surf, again_p, planes.matched_at, planes.answers(),
        NUM_NEIGHBOURS, EDGE_EIGEN_RATIO, PLANE_MAX_DEVIATION_M,
    )  # fmt: skip


# --- residuals and Jacobians --------------------------------------------------------------


def _normal_equations(
    corner, surf, sqrt_range, R, t, lines: _PointMatches, planes: _PointMatches, gate=(np.inf, np.inf)
) -> tuple[np.ndarray, np.ndarray, int, int, np.ndarray, np.ndarray]:
    """(H, g, corner rows, surface rows, corner distances, surface distances) of the current
    pose's weighted residuals; matches farther than ``gate`` (lines, planes) are left out.
    The distances are per matched point, in the order of ``index``."""
    return _both_sides(
        corner, lines.found, lines.centre, lines.axis, surf, planes.found, planes.centre, planes.axis,
        sqrt_range, R, t, float(gate[0]), float(gate[1]),
    )  # fmt: skip


def robust_gate(distances: np.ndarray) -> float:
    """The distance beyond which a match is taken for an outlier (a moving car, a passer-by):
    ROBUST_GATE_K robust standard deviations of the matches' distances (1.4826 x their
    median), within ROBUST_GATE_M. inf when the gate is off (K = 0) or there is nothing to judge."""
    d = distances[np.isfinite(distances)]
    if ROBUST_GATE_K <= 0 or len(d) < MIN_CORRESPONDENCES:
        return np.inf
    return float(np.clip(ROBUST_GATE_K * 1.4826 * np.median(d), *ROBUST_GATE_M))


# --- Gauss-Newton -------------------------------------------------------------------------


def register_scan(
    corner_lidar: np.ndarray,
    surf_lidar: np.ndarray,
    local_map: LocalMap,
    T_init: np.ndarray,
    *,
    max_iterations: int = 30,
    edge_min_valid: int = 10,
    surf_min_valid: int = 100,
    degeneracy_eigen_threshold: float = 100.0,
    robust: bool = True,
) -> RegistrationResult:
    """Refine ``T_init`` (map <- LiDAR) by matching the scan's features to ``local_map``.

    ``corner_lidar`` (n,3) and ``surf_lidar`` (m,3) are the downsampled features in the LiDAR
    frame. ``robust``: refine without the outlying matches once converged (ROBUST_GATE_K);
    off while the run recovers from a bad guess, when the map itself may hold a misplaced
    keyframe and the outliers are the truth.
    """
    T_init = np.asarray(T_init, dtype=np.float64)
    corner = np.ascontiguousarray(np.asarray(corner_lidar, dtype=np.float64).reshape(-1, 3))
    surf = np.ascontiguousarray(np.asarray(surf_lidar, dtype=np.float64).reshape(-1, 3))

    def fail(reason: str, iterations: int = 0, n_corner: int = 0, n_surf: int = 0, eig=None) -> RegistrationResult:
        return RegistrationResult(T_init.copy(), False, iterations, False, False, n_corner, n_surf, reason, eig)

    # LIO-SAM requires strictly more than edgeFeatureMinValidNum / surfFeatureMinValidNum.
    if len(corner) <= edge_min_valid or len(surf) <= surf_min_valid:
        return fail(
            f"too few features: {len(corner)} corner (need > {edge_min_valid}), "
            f"{len(surf)} surface (need > {surf_min_valid})"
        )

    sqrt_range = _sqrt_ranges(surf)
    R, t = T_init[:3, :3].copy(), T_init[:3, 3].copy()
    lines, planes = _PointMatches(corner), _PointMatches(surf)
    projector = None  # LIO-SAM's matP, fixed at the first iteration
    eigenvalues = None
    degenerate = False
    converged = False
    num_corner = num_surf = 0
    iteration = 0
    gate = (np.inf, np.inf)
    d_corner = d_surf = np.zeros(0)
    gated = False  # LIO-SAM's iterations first; then, from where they converged, the gated ones
    limit = max_iterations
    for iteration in range(1, max_iterations + ROBUST_ITERATIONS + 1):
        if iteration > limit:
            break
        match_moved(lines, planes, local_map, R, t, first=iteration == 1)
        H, g, num_corner, num_surf, d_corner, d_surf = _normal_equations(
            corner, surf, sqrt_range, R, t, lines, planes, gate
        )
        if num_corner + num_surf < MIN_CORRESPONDENCES:
            return fail(
                f"too few correspondences: {num_corner} corner + {num_surf} surface "
                f"(need {MIN_CORRESPONDENCES}) at iteration {iteration}",
                iteration,
                num_corner,
                num_surf,
                eigenvalues,
            )

        if projector is None:
            eigenvalues, vectors = np.linalg.eigh(H)
            strong = vectors[:, eigenvalues >= degeneracy_eigen_threshold]
            weak = vectors[:, eigenvalues < degeneracy_eigen_threshold]
            projector = strong @ strong.T
            degenerate = strong.shape[1] < 6
        delta = np.linalg.lstsq(H, -g, rcond=None)[0]
        if degenerate:
            delta = projector @ delta
        R = geometry.exp_so3(delta[:3]) @ R
        t = t + delta[3:]

        done = (
            np.linalg.norm(np.rad2deg(delta[:3])) < CONVERGED_ROT_DEG
            and np.linalg.norm(delta[3:] * 100.0) < CONVERGED_TRANS_CM
        )
        if (done or iteration == limit) and not gated and robust and ROBUST_GATE_K > 0:
            # Converged as LIO-SAM does (or out of iterations): the matches farther than the
            # gate are taken for points on things that moved, and the pose is refined without
            # them. From a guess metres off the first distances are the guess's error, so the
            # gate waits for this point.
            gate = (robust_gate(d_corner), robust_gate(d_surf))
            gated, limit = True, iteration + ROBUST_ITERATIONS
            if np.isfinite(gate).any():
                continue
        if done:
            converged = True
            break

    T = geometry.make_pose(geometry.orthonormalised(R), t)  # against drift from repeated small updates
    reason = "converged" if converged else f"not converged after {max_iterations} iterations"
    return RegistrationResult(
        T,
        degenerate,
        iteration,
        converged,
        True,
        num_corner,
        num_surf,
        reason,
        eigenvalues,
        weak if degenerate else None,
        _beyond(lines, d_corner, gate[0]),
        _beyond(planes, d_surf, gate[1]),
    )


def _beyond(matches: _PointMatches, distances: np.ndarray, gate_m: float) -> np.ndarray | None:
    """The scan points of ``matches`` whose distance (the last iteration's) exceeds ``gate_m``."""
    if not np.isfinite(gate_m):
        return None
    return matches.index[distances > gate_m]


# --- LIO-SAM transformUpdate --------------------------------------------------------------


def _slerp_angle(angle: float, target: float, weight: float) -> float:
    """Slerp between two rotations about one axis: the shortest way round, by ``weight``."""
    diff = (target - angle + np.pi) % (2.0 * np.pi) - np.pi
    return float((angle + weight * diff + np.pi) % (2.0 * np.pi) - np.pi)


def blend_with_imu(
    T_map_lidar: np.ndarray,
    imu_roll_pitch: tuple[float, float] | None,
    rpy_weight: float,
    z_tolerance_m: float,
    rotation_tolerance_rad: float,
) -> np.ndarray:
    """LIO-SAM transformUpdate: pull roll and pitch toward the IMU's (gravity keeps them from
    drifting), then clamp roll/pitch to +-rotation_tolerance and z to +-z_tolerance.

    ``imu_roll_pitch`` (rad, the IMU's orientation of the LiDAR in the map frame) is None when
    no IMU orientation is available; then only the clamps apply.
    """
    T = np.array(T_map_lidar, dtype=np.float64)
    roll, pitch, yaw = geometry.rpy_from_rotation(T[:3, :3])
    if imu_roll_pitch is not None and abs(imu_roll_pitch[1]) < MAX_IMU_PITCH_FOR_BLEND_RAD:
        roll = _slerp_angle(roll, float(imu_roll_pitch[0]), rpy_weight)
        pitch = _slerp_angle(pitch, float(imu_roll_pitch[1]), rpy_weight)
    roll = float(np.clip(roll, -rotation_tolerance_rad, rotation_tolerance_rad))
    pitch = float(np.clip(pitch, -rotation_tolerance_rad, rotation_tolerance_rad))
    T[:3, :3] = geometry.rotation_from_rpy(roll, pitch, yaw)
    T[2, 3] = float(np.clip(T[2, 3], -z_tolerance_m, z_tolerance_m))
    return T
