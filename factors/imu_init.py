"""IMU start-up checks and the initial attitude of the map frame (pure numpy).

Specific force convention: an accelerometer at rest measures +g upwards, so a level sensor
reads about (0, 0, +9.8) m/s^2 in the LiDAR frame (x forward, y left, z up).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lio.errors import SensorError
from lio.geometry import matrix_from_quat, rot_x, rot_y, rot_z, yaw_of

G_STANDARD = 9.80665  # m/s^2, the factor from g to m/s^2
DEG_S_RATE_RAD_S = 10.0  # |omega| above this (573 deg/s) is implausible for a vehicle or a hand
DEG_S_MIN_FRACTION = 0.02  # share of samples above it that counts as sustained, not a spike
G_UNITS_TOL = 0.2  # accel norm within 1 +- this means the IMU reports g
GRAVITY_REL_TOL = 0.3  # accel norm further than 30 % from gravity is neither unit
ACC_REST_SPREAD_MAX_MPS2 = 0.25  # accelerometer spread at rest (as detect_standstill)
GYRO_REST_SPREAD_MAX_RAD_S = 0.3  # 17 deg/s of gyro noise at rest: the gyro reports deg/s


def acc_units(norm: float, gravity: float = G_STANDARD) -> str:
    """ "m/s^2", "g" or "unknown" for a mean accelerometer norm: the one rule `lio info` and
    `lio run` share."""
    if abs(norm - 1.0) < G_UNITS_TOL:
        return "g"
    if abs(norm - gravity) <= GRAVITY_REL_TOL * gravity:
        return "m/s^2"
    return "unknown"


def gravity_alignment(acc_lidar) -> np.ndarray:
    """R_map_lidar with yaw 0 whose roll and pitch make the mean specific force point up.

    For 6-axis IMUs (LIO-SAM needs a 9-axis orientation for this). Feed samples at rest.
    """
    f = np.asarray(acc_lidar, dtype=float).reshape(-1, 3).mean(axis=0)
    if np.linalg.norm(f) < 1.0:
        raise SensorError(
            f"mean accelerometer reading {np.round(f, 3).tolist()} m/s^2 is too small to find gravity; "
            "check the IMU topic carries linear_acceleration in m/s^2"
        )
    # At rest f = R_map_lidar^T (0, 0, g); with R = Ry(pitch) Rx(roll):
    # f ∝ (-sin p, sin r cos p, cos r cos p).
    roll = np.arctan2(f[1], f[2])
    pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
    return rot_y(pitch) @ rot_x(roll)


def detect_standstill(
    t_s, acc, gyr, window_s: float = 0.5, gyr_rms_max: float = 0.1, acc_std_max: float = 0.25, min_samples: int = 10
):
    """(t_start, t_end) of the first window of ``window_s`` at rest, or None.

    At rest: RMS gyro norm below ``gyr_rms_max`` rad/s and the accelerometer's spread
    (sqrt of the trace of its covariance) below ``acc_std_max`` m/s^2. The defaults pass
    LIO-SAM's default noise figures at 200 Hz and reject walking or driving.
    """
    t = np.asarray(t_s, dtype=float).ravel()
    acc = np.asarray(acc, dtype=float).reshape(-1, 3)
    gyr = np.asarray(gyr, dtype=float).reshape(-1, 3)
    if t.size < min_samples:
        return None
    zero = np.zeros((1,))
    c_g2 = np.concatenate((zero, np.cumsum(np.sum(gyr**2, axis=1))))
    c_a = np.vstack((np.zeros((1, 3)), np.cumsum(acc, axis=0)))
    c_a2 = np.concatenate((zero, np.cumsum(np.sum(acc**2, axis=1))))
    start = np.arange(t.size)
    end = np.searchsorted(t, t + window_s, side="right")  # exclusive
    full = (t[end - 1] - t >= window_s * 0.95) & (end - start >= min_samples)
    n = np.maximum(end - start, 1)
    gyr_rms = np.sqrt((c_g2[end] - c_g2[start]) / n)
    mean_a = (c_a[end] - c_a[start]) / n[:, None]
    var_a = (c_a2[end] - c_a2[start]) / n - np.sum(mean_a**2, axis=1)
    still = full & (gyr_rms < gyr_rms_max) & (np.sqrt(np.maximum(var_a, 0.0)) < acc_std_max)
    idx = np.flatnonzero(still)
    if idx.size == 0:
        return None
    i = int(idx[0])
    return float(t[i]), float(t[end[i] - 1])


def check_imu_units(acc_imu, gyr_imu, gravity: float = 9.80511) -> None:
    """Raise SensorError when the IMU does not report m/s^2 and rad/s.

    Rules (robust to motion, using medians and shares of samples):
    - median accelerometer norm within 1 +- 0.2: the IMU reports g;
    - median accelerometer norm more than 30 % away from ``gravity``: unknown scale;
    - at least 2 % of the samples where the accelerometer reads about gravity (|f| within
      30 %) have |omega| > 10 rad/s (573 deg/s): the gyro reports deg/s. Genuine rates that
      high are not sustained by a vehicle or a hand-held rig, whereas deg/s turns any ordinary
      turn of 10-60 deg/s into 10-60 "rad/s". A gyro in deg/s that never turns cannot be told
      apart from rad/s; this check needs some motion.
    """
    acc = np.asarray(acc_imu, dtype=float).reshape(-1, 3)
    gyr = np.asarray(gyr_imu, dtype=float).reshape(-1, 3)
    acc_norm = np.linalg.norm(acc, axis=1)
    med = float(np.median(acc_norm))
    if acc_units(med, gravity) == "g":
        raise SensorError(
            f"IMU accelerometer norm is {med:.3f} at rest: the IMU reports g, not m/s^2; "
            f"multiply linear_acceleration by {G_STANDARD} (convert the IMU topic)"
        )
    if acc_units(med, gravity) == "unknown":
        raise SensorError(
            f"IMU accelerometer norm is {med:.3f}, far from gravity {gravity} m/s^2 and from 1 g; "
            "linear_acceleration must be in m/s^2 (convert the IMU topic), or set imu.gravity if it is right"
        )
    about_g = np.abs(acc_norm - gravity) < GRAVITY_REL_TOL * gravity
    if about_g.any():
        fast = np.linalg.norm(gyr[about_g], axis=1) > DEG_S_RATE_RAD_S
        if fast.mean() >= DEG_S_MIN_FRACTION:
            peak = float(np.percentile(np.linalg.norm(gyr[about_g], axis=1), 99))
            raise SensorError(
                f"IMU angular rates reach {peak:.1f} (99th percentile) while the accelerometer reads gravity: "
                f"the gyro likely reports deg/s, not rad/s; multiply angular_velocity by pi/180 = {np.pi / 180:.6f} "
                "(convert the IMU topic)"
            )


def check_gyro_units_at_rest(acc_imu, gyr_imu) -> None:
    """A gyro in deg/s that never turns passes check_imu_units' rate check; at rest it still
    shows: its noise is 57x too large. A still accelerometer with a gyro spread above
    GYRO_REST_SPREAD_MAX_RAD_S (MEMS gyros are ~0.005-0.03 rad/s at 100-400 Hz) means deg/s."""
    acc = np.asarray(acc_imu, dtype=float).reshape(-1, 3)
    gyr = np.asarray(gyr_imu, dtype=float).reshape(-1, 3)
    acc_spread = np.sqrt(np.trace(np.atleast_2d(np.cov(acc.T)))) if len(acc) > 10 else np.inf
    gyr_spread = np.sqrt(np.trace(np.atleast_2d(np.cov(gyr.T)))) if len(gyr) > 10 else 0.0
    if acc_spread < ACC_REST_SPREAD_MAX_MPS2 and gyr_spread > GYRO_REST_SPREAD_MAX_RAD_S:
        raise SensorError(
            f"IMU gyro noise is {gyr_spread:.2f} rad/s while the accelerometer is at rest ({acc_spread:.3f} m/s^2): "
            f"the gyro likely reports deg/s, not rad/s; multiply angular_velocity by pi/180 = {np.pi / 180:.6f} "
            "(convert the IMU topic)"
        )


def check_gravity_direction(acc_lidar_mean, R_map_lidar_initial=None) -> None:
    """Raise SensorError when gravity's reaction points down in the LiDAR frame.

    Without ``R_map_lidar_initial`` the sensor is assumed roughly level, so the mean specific
    force (after extrinsicRot) must point along +z; with it, along R^T (0, 0, 1). A component
    below -0.5 |f| along that direction means the extrinsic flips the IMU.
    """
    f = np.asarray(acc_lidar_mean, dtype=float).reshape(3)
    up_lidar = np.array([0.0, 0.0, 1.0])
    if R_map_lidar_initial is not None:
        up_lidar = np.asarray(R_map_lidar_initial, dtype=float).reshape(3, 3).T @ up_lidar
    norm = np.linalg.norm(f)
    if norm > 0 and f @ up_lidar < -0.5 * norm:
        raise SensorError(
            f"gravity points down in the LiDAR frame after extrinsicRot (mean specific force "
            f"{np.round(f, 2).tolist()} m/s^2, expected about +g along z): the IMU is likely mounted upside "
            "down relative to your extrinsicRot; check its sign, e.g. LIO-SAM's walking dataset uses "
            "[-1,0,0, 0,1,0, 0,0,-1]"
        )


def orientation_from_imu(quat_xyzw, R_rpy, keep_yaw: bool = False) -> np.ndarray:
    """9-axis case: R_map_lidar = R(q_imu) @ R_rpy^T (LIO-SAM's q_imu * q(extrinsicRPY)^-1).

    LIO-SAM zeroes the yaw unless useImuHeadingInitialization; ``keep_yaw`` is that switch.
    """
    R = matrix_from_quat(quat_xyzw) @ np.asarray(R_rpy, dtype=float).reshape(3, 3).T
    if keep_yaw:
        return R
    return rot_z(-yaw_of(R)) @ R  # ZYX: R = Rz(yaw) Ry(pitch) Rx(roll)


# A 9-axis orientation whose gravity is this far off the accelerometer's at rest is not trusted.
# (20 deg: a wrong extrinsicRPY is typically a 90 or 180 deg axis error, while a "standstill" the
# IMU alone detects may be a steady acceleration of a few m/s^2, which tilts gravity by 10-15 deg.)
ORIENTATION_GRAVITY_MAX_DEG = 20.0


@dataclass
class InitialAttitude:
    """The map frame's attitude at the first scan, and where it came from (for the report)."""

    R_map_lidar: np.ndarray  # (3,3); yaw 0 unless the 9-axis heading is kept
    source: str
    blend_orientation: bool  # imuRPYWeight may pull roll/pitch toward the IMU orientation
    orientation_vs_gravity_deg: float | None = None
    warnings: list[str] = field(default_factory=list)


def initial_attitude(t_s, acc_lidar, gyr_lidar, quat0_xyzw, R_rpy, keep_yaw: bool) -> InitialAttitude:
    """Roll and pitch from gravity at the first standstill (an accelerometer at rest levels the
    map better than an AHRS: a 0.01 m/s^2 bias is 0.06 deg, an AHRS is off by tenths of a degree,
    and every 0.1 deg is 0.017 m/s^2 of false acceleration where scans cannot see the motion);
    a 9-axis orientation (``quat0_xyzw``, through extrinsicRPY; None for a 6-axis IMU) gives the
    heading. Without a standstill the orientation, or for a 6-axis IMU the mean acceleration,
    gives roll and pitch. Raises SensorError when gravity points down (extrinsicRot flipped).

    An orientation that tilts gravity by more than ORIENTATION_GRAVITY_MAX_DEG at rest means
    extrinsicRPY disagrees with extrinsicRot (LIO-SAM's most common set-up error): it is then
    not blended in for the rest of the run, and a warning says what to check.
    """
    t = np.asarray(t_s, dtype=float)
    acc = np.asarray(acc_lidar, dtype=float).reshape(-1, 3)
    still = detect_standstill(t, acc, gyr_lidar)
    window = slice(None) if still is None else (t >= still[0]) & (t <= still[1])
    check_gravity_direction(acc[window].mean(axis=0))
    if quat0_xyzw is None:
        if still is None:
            return InitialAttitude(
                gravity_alignment(acc),
                "gravity, no standstill found (6-axis)",
                True,
                None,
                [
                    "6-axis IMU and no standstill at the start: roll and pitch initialised from the "
                    "mean acceleration, which motion biases"
                ],
            )
        return InitialAttitude(gravity_alignment(acc[window]), "gravity at standstill (6-axis)", True)
    R0 = orientation_from_imu(quat0_xyzw, R_rpy, keep_yaw=keep_yaw)
    if still is None:
        return InitialAttitude(R0, "orientation (9-axis)", True)
    up = R0 @ acc[window].mean(axis=0)
    tilt_deg = float(np.degrees(np.arccos(np.clip(up[2] / max(np.linalg.norm(up), 1e-9), -1.0, 1.0))))
    R = rot_z(yaw_of(R0)) @ gravity_alignment(acc[window])
    if tilt_deg <= ORIENTATION_GRAVITY_MAX_DEG:
        return InitialAttitude(R, "gravity at standstill, heading from the orientation (9-axis)", True, tilt_deg)
    return InitialAttitude(
        R,
        "gravity at standstill (9-axis orientation disagreed)",
        False,
        tilt_deg,
        [
            f"the IMU orientation, through extrinsicRPY, tilts gravity by {tilt_deg:.1f} deg at rest: extrinsicRPY "
            "likely disagrees with extrinsicRot (check both; LIO-SAM's walking dataset uses extrinsicRot "
            "[-1,0,0, 0,1,0, 0,0,-1] with extrinsicRPY [0,-1,0, 1,0,0, 0,0,1]). Roll and pitch are taken from the "
            "accelerometer and the IMU orientation is not blended in"
        ],
    )
