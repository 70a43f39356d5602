"""Motion compensation of one sweep (deskew).

A spinning LiDAR takes ~0.1 s per sweep; every point is measured from the pose the sensor had
at that point's own time. Deskewing moves each point into one reference frame, the LiDAR at
``t_rel_s = 0`` (the scan's header stamp):

    p_ref = T_ref_pose(t) @ p_t

with ``T_ref_pose(t)`` interpolated from a few known poses: rotation by slerp, translation
linearly. LIO-SAM applies the rotation only; at car speeds (10 m/s → 1 m per sweep) the
translation matters as much, so both are applied here.

Poses are 4×4 float64 ``T_a_b`` (p_a = R p_b + t); times are seconds relative to the header.
"""

from __future__ import annotations

import gtsam
import numpy as np

from lio.errors import SensorError
from lio.features._deskew import deskew as _deskew_kernel
from lio.features._deskew import deskew_columns as _deskew_columns_kernel


def _check_pose_times(pose_times_s: np.ndarray, T_poses: np.ndarray) -> None:
    if len(pose_times_s) != len(T_poses) or len(pose_times_s) == 0:
        raise SensorError(
            f"deskew needs one pose per pose time, got {len(T_poses)} poses for {len(pose_times_s)} times"
        )
    if np.any(np.diff(pose_times_s) <= 0):
        raise SensorError("deskew pose times must be strictly increasing; sort the motion samples by time")


def deskew_points(xyz: np.ndarray, t_rel_s: np.ndarray, pose_times_s: np.ndarray, T_ref_pose: np.ndarray) -> np.ndarray:
    """Move every point into the LiDAR frame at t_rel = 0.

    xyz (N,3) in the LiDAR frame at each point's time ``t_rel_s`` (N,) seconds;
    ``T_ref_pose`` (K,4,4): LiDAR poses at ``pose_times_s`` (K,) expressed in the reference
    frame (identity at t = 0). Times outside ``pose_times_s`` clamp to the first/last pose.
    Returns (N,3) with the dtype of ``xyz``.
    """
    xyz = np.asarray(xyz)
    t_rel_s = np.asarray(t_rel_s, dtype=np.float64).reshape(-1)
    pose_times_s = np.asarray(pose_times_s, dtype=np.float64).reshape(-1)
    T_ref_pose = np.asarray(T_ref_pose, dtype=np.float64).reshape(-1, 4, 4)
    if len(t_rel_s) != len(xyz):
        raise SensorError(f"deskew got {len(xyz)} points but {len(t_rel_s)} point times")
    _check_pose_times(pose_times_s, T_ref_pose)
    if len(xyz) == 0:
        return xyz.copy()
    p = xyz.astype(np.float64, copy=False)
    if len(pose_times_s) == 1:
        out = p @ T_ref_pose[0, :3, :3].T + T_ref_pose[0, :3, 3]
        return out.astype(xyz.dtype, copy=False)

    out = np.empty_like(p, dtype=np.float64)
    _deskew_kernel(
        np.ascontiguousarray(p, dtype=np.float64),
        np.ascontiguousarray(t_rel_s),
        *_segments(pose_times_s, T_ref_pose),
        out,
    )
    return out.astype(xyz.dtype, copy=False)


def deskew_organised(
    xyz: np.ndarray,
    t_rel_s: np.ndarray,
    index: np.ndarray,
    column: np.ndarray,
    pose_times_s: np.ndarray,
    T_ref_pose: np.ndarray,
) -> np.ndarray:
    """``deskew_points`` of a range image's float32 points (M,3): point m's time is
    ``t_rel_s[index[m]]`` and its range-image column ``column[m]``. The same float32 values as
    ``deskew_points(xyz, t_rel_s[index], ...)`` rounded to float32, in one pass without the
    float64 copies; the motion at a time is computed once per column while the column's
    points share their time (a sensor that stamps whole columns, as Ouster's). In the run's
    deskew stage (the IMU prediction included), alternating runs: the OS1-128-like sweep of
    242k points 14.9-17.8 -> 7.0-9.0 ms, the VLP-16 drive's 2.1 -> 1.5 ms."""
    xyz = np.ascontiguousarray(xyz, dtype=np.float32).reshape(-1, 3)
    t_rel_s = np.ascontiguousarray(t_rel_s, dtype=np.float64).reshape(-1)
    index = np.ascontiguousarray(index, dtype=np.int64).reshape(-1)
    column = np.ascontiguousarray(column, dtype=np.int32).reshape(-1)
    pose_times_s = np.asarray(pose_times_s, dtype=np.float64).reshape(-1)
    T_ref_pose = np.asarray(T_ref_pose, dtype=np.float64).reshape(-1, 4, 4)
    if not len(index) == len(column) == len(xyz):
        raise SensorError(f"deskew got {len(xyz)} points, {len(index)} time indices and {len(column)} columns")
    _check_pose_times(pose_times_s, T_ref_pose)
    if len(xyz) == 0 or len(pose_times_s) == 1:
        return deskew_points(xyz, t_rel_s[index], pose_times_s, T_ref_pose).astype(np.float32)
    out = np.empty_like(xyz)
    n_columns = int(column.max()) + 1
    _deskew_columns_kernel(xyz, t_rel_s, index, column, n_columns, *_segments(pose_times_s, T_ref_pose), out)
    return out


def _segments(pose_times_s: np.ndarray, T_ref_pose: np.ndarray) -> tuple:
    """The kernels' view of the motion: (pose times, rotations, per-segment rotation vectors,
    translations). Slerp within segment k: R(t) = R_k exp(frac · log(R_kᵀ R_{k+1})), applied as
    R_k (exp(·) p), so only K-1 logarithms are taken and the per-point work is one Rodrigues
    rotation."""
    R = np.ascontiguousarray(T_ref_pose[:, :3, :3])
    step_rotvec = np.array([gtsam.Rot3.Logmap(gtsam.Rot3(step)) for step in np.transpose(R[:-1], (0, 2, 1)) @ R[1:]])
    trans = np.ascontiguousarray(T_ref_pose[:, :3, 3])
    return np.ascontiguousarray(pose_times_s), R, np.ascontiguousarray(step_rotvec), trans


def constant_velocity_poses(T_prev_curr: np.ndarray, dt_prev_s: float, times_s: np.ndarray) -> np.ndarray:
    """Constant-twist motion model (no IMU): poses at ``times_s`` in the frame at t = 0.

    ``T_prev_curr`` (4,4) is the motion over the previous interval of ``dt_prev_s`` seconds
    (pose of the later scan in the earlier one's frame). Assuming the same body twist
    continues, the pose at t is exp((t / dt) · log(T_prev_curr)) on SE(3) — exact for a car
    on a circular arc at constant speed. Returns (K,4,4).
    """
    if dt_prev_s <= 0:
        raise SensorError(f"constant-velocity deskew needs a positive previous interval, got {dt_prev_s} s")
    T_prev_curr = np.asarray(T_prev_curr, dtype=np.float64)
    times_s = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if not times_s.any():  # every pose at t = 0 (deskew off): the identity, with no conversions
        return np.tile(np.eye(4), (len(times_s), 1, 1))
    # gtsam's SE(3) logarithm and exponential: the same twist as scipy's rotation vector and
    # the left Jacobian gave, a third of the time for a sweep's dozen poses.
    twist = gtsam.Pose3.Logmap(gtsam.Pose3(T_prev_curr))
    return np.stack([gtsam.Pose3.Expmap(twist * (t / dt_prev_s)).matrix() for t in times_s])
