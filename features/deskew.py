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

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from lio.errors import SensorError

_SMALL_ANGLE_RAD = 1e-8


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

    # Slerp within segment k: R(t) = R_k exp(frac · log(R_kᵀ R_{k+1})), applied as R_k (exp(·) p),
    # so only K-1 logarithms are taken and the per-point work is one Rodrigues rotation.
    R = np.ascontiguousarray(T_ref_pose[:, :3, :3])
    step_rotvec = Rotation.from_matrix(np.transpose(R[:-1], (0, 2, 1)) @ R[1:]).as_rotvec()
    trans = np.ascontiguousarray(T_ref_pose[:, :3, 3])
    out = np.empty_like(p, dtype=np.float64)
    _deskew_kernel(np.ascontiguousarray(p, dtype=np.float64), t_rel_s, pose_times_s, R, step_rotvec, trans, out)
    return out.astype(xyz.dtype, copy=False)


@njit(cache=True, nogil=True)
def _deskew_kernel(p, t_rel, pose_t, R, step_rotvec, trans, out):  # pragma: no cover - compiled
    # Per point: the segment s (pose s -> s+1) holding its time (clamped to the poses' span)
    # and the fraction f along it; then Rodrigues rotation by f * the segment's rotation
    # vector, the segment's start pose, and the linearly interpolated translation: slerp and
    # lerp between the poses, in one pass without (N,3,3) temporaries.
    last = pose_t.shape[0] - 1
    for n in range(p.shape[0]):
        t = min(max(t_rel[n], pose_t[0]), pose_t[last])
        s = min(max(np.searchsorted(pose_t, t, side="right") - 1, 0), last - 1)
        f = (t - pose_t[s]) / (pose_t[s + 1] - pose_t[s])
        wx, wy, wz = f * step_rotvec[s, 0], f * step_rotvec[s, 1], f * step_rotvec[s, 2]
        vx, vy, vz = p[n, 0], p[n, 1], p[n, 2]
        theta = np.sqrt(wx * wx + wy * wy + wz * wz)
        if theta < 1e-9:
            a, b, c = 1.0, 0.5, 1.0
        else:
            a = np.sin(theta) / theta
            b = (1.0 - np.cos(theta)) / (theta * theta)
            c = np.cos(theta)
        dot = wx * vx + wy * vy + wz * vz
        rx = vx * c + a * (wy * vz - wz * vy) + b * dot * wx
        ry = vy * c + a * (wz * vx - wx * vz) + b * dot * wy
        rz = vz * c + a * (wx * vy - wy * vx) + b * dot * wz
        for i in range(3):
            out[n, i] = (
                R[s, i, 0] * rx + R[s, i, 1] * ry + R[s, i, 2] * rz + trans[s, i] + f * (trans[s + 1, i] - trans[s, i])
            )


def _skew(v: np.ndarray) -> np.ndarray:
    """(K,3) → (K,3,3) cross-product matrices."""
    W = np.zeros(v.shape[:-1] + (3, 3))
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    W[..., 1, 0], W[..., 2, 0], W[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return W


def _left_jacobian(rotvec: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian V(ω) (K,3,3): SE(3) exp maps translation part u to V(ω) u."""
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    W = _skew(rotvec)
    small = theta < _SMALL_ANGLE_RAD
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0, (th - np.sin(th)) / th**3)
    return np.eye(3) + a * W + b * (W @ W)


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
    omega = Rotation.from_matrix(T_prev_curr[:3, :3]).as_rotvec()
    u = np.linalg.solve(_left_jacobian(omega[None])[0], T_prev_curr[:3, 3])  # twist translation

    scale = (times_s / dt_prev_s)[:, None]
    omega_t, u_t = scale * omega, scale * u
    T = np.tile(np.eye(4), (len(times_s), 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(omega_t).as_matrix()
    T[:, :3, 3] = np.einsum("kij,kj->ki", _left_jacobian(omega_t), u_t)
    return T
