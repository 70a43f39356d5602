"""SE(3) and SO(3) in one place: poses, points, roll/pitch/yaw, quaternions, gtsam conversion.

A pose is a 4x4 float64 array ``T_a_b`` taking b-coordinates to a-coordinates,
``p_a = T_a_b[:3, :3] @ p_b + T_a_b[:3, 3]``; arrays of poses are (K,4,4).
Roll, pitch, yaw follow LIO-SAM and PCL (pcl::getTransformation, getEulerAngles):
R = Rz(yaw) Ry(pitch) Rx(roll), pitch in [-pi/2, pi/2]. Quaternions are (x, y, z, w), as ROS
and TUM files order them. Angles in radians, lengths in metres.
"""

from __future__ import annotations

import numpy as np


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of one pose (4,4), or of each pose of a (K,4,4) array: (R^T, -R^T t)."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 2:
        out = np.eye(4)
        R = T[:3, :3]
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ T[:3, 3]
        return out
    out = np.zeros_like(T)
    R_t = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform(T_a_b: np.ndarray, xyz_b: np.ndarray) -> np.ndarray:
    """Points (N,3) in frame b to frame a, float64."""
    xyz_b = np.asarray(xyz_b, dtype=np.float64).reshape(-1, 3)
    return xyz_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def make_pose(R: np.ndarray | None = None, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = t
    return T


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), written out as pcl::getTransformation does."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_from_rotations(R: np.ndarray) -> np.ndarray:
    """(N,3,3) or (3,3) rotations -> (N,3) roll, pitch, yaw (the inverse of rotation_from_rpy).

    Pitch by atan2 rather than arcsin: exact to the last digit near the keyframe angle threshold.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = np.arctan2(-R[:, 2, 0], np.hypot(R[:, 2, 1], R[:, 2, 2]))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.stack([roll, pitch, yaw], axis=1)


def rpy_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    roll, pitch, yaw = rpy_from_rotations(R)[0]
    return float(roll), float(pitch), float(yaw)


def yaw_of(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def level(R: np.ndarray) -> np.ndarray:
    """The roll and pitch of R alone: takes vectors of that frame into a gravity-aligned frame
    with the same yaw."""
    roll, pitch, _ = rpy_from_rotation(R)
    return rotation_from_rpy(roll, pitch, 0.0)


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (rad), Rodrigues."""
    w = np.asarray(w, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def pose_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) of T_a^-1 T_b."""
    dT = inv(T_a) @ T_b
    return float(np.linalg.norm(dT[:3, 3])), rotation_angle(dT[:3, :3])


def pose_changes(T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``pose_change`` of each pair of (K,4,4) poses: (translations m (K,), rotations rad (K,))."""
    dT = inv(T_a) @ np.asarray(T_b, dtype=np.float64)
    cos = (np.trace(dT[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
    return np.linalg.norm(dT[:, :3, 3], axis=1), np.arccos(np.clip(cos, -1.0, 1.0))


def orthonormalised(R: np.ndarray) -> np.ndarray:
    """The rotation nearest to R (SVD): removes drift from repeated small updates."""
    u, _, vt = np.linalg.svd(R)
    return u @ vt


def matrix_from_quat(quat_xyzw) -> np.ndarray:
    """A quaternion (x, y, z, w), normalised here, as a (3,3) rotation matrix."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=float).reshape(4) / np.linalg.norm(quat_xyzw)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(3,3) or (N,3,3) -> quaternions (x, y, z, w) with w >= 0, one sign per rotation so that
    files written from the same rotations compare equal."""
    import gtsam  # gtsam's conversion: scipy.spatial would cost a run 0.13 s of imports for it

    R = np.asarray(R, dtype=np.float64)
    quats = [gtsam.Rot3(m).toQuaternion() for m in R.reshape(-1, 3, 3)]
    q = np.array([[c.x(), c.y(), c.z(), c.w()] for c in quats]).reshape(R.shape[:-2] + (4,))
    return np.where(q[..., 3:4] < 0.0, -q, q)


def to_pose3(T: np.ndarray, nearest_rotation: bool = False):
    """gtsam.Pose3 of a 4x4 pose. ``nearest_rotation`` snaps the rotation block to the nearest
    rotation first (for a measurement computed as a product of poses)."""
    import gtsam

    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"a pose must be a 4x4 matrix, got shape {T.shape}")
    if nearest_rotation:
        return gtsam.Pose3(gtsam.Rot3.ClosestTo(T[:3, :3]), T[:3, 3].copy())
    return gtsam.Pose3(T)


def from_pose3(pose) -> np.ndarray:
    """4x4 float64 pose of a gtsam.Pose3."""
    return np.asarray(pose.matrix(), dtype=np.float64)
