"""Planar poses as arrays (x, y, yaw): composition, inverse and point transforms, vectorised.

A pose ``T_a_b`` maps points of frame b into frame a. Arrays of poses have shape (..., 3).
"""

from __future__ import annotations

import numpy as np


def wrap(angle_rad):
    """Angle(s) into [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def compose(T_a_b, T_b_c) -> np.ndarray:
    """T_a_c = T_a_b * T_b_c."""
    T_a_b, T_b_c = np.asarray(T_a_b, dtype=np.float64), np.asarray(T_b_c, dtype=np.float64)
    c, s = np.cos(T_a_b[..., 2]), np.sin(T_a_b[..., 2])
    x = T_a_b[..., 0] + c * T_b_c[..., 0] - s * T_b_c[..., 1]
    y = T_a_b[..., 1] + s * T_b_c[..., 0] + c * T_b_c[..., 1]
    return np.stack([x, y, wrap(T_a_b[..., 2] + T_b_c[..., 2])], axis=-1)


def inverse(T_a_b) -> np.ndarray:
    """T_b_a."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    c, s = np.cos(T_a_b[..., 2]), np.sin(T_a_b[..., 2])
    x, y = T_a_b[..., 0], T_a_b[..., 1]
    return np.stack([-c * x - s * y, s * x - c * y, wrap(-T_a_b[..., 2])], axis=-1)


def between(T_w_a, T_w_b) -> np.ndarray:
    """T_a_b from two poses in one frame."""
    return compose(inverse(T_w_a), T_w_b)


def transform(T_a_b, points_b: np.ndarray) -> np.ndarray:
    """Points (N, 2) of frame b in frame a."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    c, s = np.cos(T_a_b[2]), np.sin(T_a_b[2])
    R = np.array([[c, -s], [s, c]])
    return points_b @ R.T + T_a_b[:2]


def to_matrix4(poses) -> np.ndarray:
    """(N, 3) planar poses as (N, 4, 4) homogeneous transforms (z = 0), for the TUM writer."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    T = np.tile(np.eye(4), (len(poses), 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, :2, 3] = poses[:, :2]
    return T


def interpolate(t_query_ns: np.ndarray, t_ns: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses at ``t_query_ns`` by linear interpolation of (x, y) and of the unwrapped yaw;
    clamped to the first and last pose outside the span."""
    t_query = np.asarray(t_query_ns, dtype=np.int64)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    rel_q = (t_query - t_ns[0]).astype(np.float64)
    rel = (t_ns - t_ns[0]).astype(np.float64)
    yaw = np.unwrap(poses[:, 2])
    out = np.stack(
        [np.interp(rel_q, rel, poses[:, 0]), np.interp(rel_q, rel, poses[:, 1]), np.interp(rel_q, rel, yaw)], axis=-1
    )
    out[:, 2] = wrap(out[:, 2])
    return out
