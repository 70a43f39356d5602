"""The motion between consecutive scans, from wheel odometry and the IMU's yaw rate.

Translation comes from the wheels; rotation from the integrated gyro when there is an IMU
(wheels slip in turns, a gyro does not), else from the wheels. Without either, the methods
fall back on scan matching alone.
"""

from __future__ import annotations

import numpy as np

from lio.slam2d import pose2
from lio.slam2d.bag2d import Inputs2D


def odometry_at_scans(inputs: Inputs2D) -> np.ndarray | None:
    """T_odom_base (S, 3) at every scan stamp, or None without wheel odometry."""
    if not inputs.has_odometry:
        return None
    return pose2.interpolate(inputs.stamps_ns, inputs.odom_stamps_ns, inputs.T_odom_base)


def gyro_yaw_at_scans(inputs: Inputs2D) -> np.ndarray | None:
    """Integrated yaw (rad, unwrapped, 0 at the first IMU sample) at every scan stamp."""
    if not inputs.has_imu:
        return None
    t_s = (inputs.imu_stamps_ns - inputs.imu_stamps_ns[0]) * 1e-9
    w = inputs.gyro_z
    yaw = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t_s))])
    return np.interp((inputs.stamps_ns - inputs.imu_stamps_ns[0]) * 1e-9, t_s, yaw)


MAX_IMU_GAP_S = 0.1  # IMU samples further apart than this: the gyro does not cover that time
MAX_ODOM_GAP_S = 0.5


def covered(stamps_ns: np.ndarray, source_ns: np.ndarray, max_gap_s: float) -> np.ndarray:
    """For each interval between consecutive scans (S - 1,): inside the source's span, and
    crossing no gap between its samples longer than ``max_gap_s``."""
    a, b = stamps_ns[:-1], stamps_ns[1:]
    inside = (a >= source_ns[0]) & (b <= source_ns[-1])
    gap = np.diff(source_ns) > max_gap_s * 1e9
    starts, ends = source_ns[:-1][gap], source_ns[1:][gap]
    crossing = np.searchsorted(starts, b, side="left") - np.searchsorted(ends, a, side="right") > 0
    return inside & ~crossing


def scan_increments(inputs: Inputs2D) -> np.ndarray | None:
    """T_{k-1}_k (S, 3) of the base between consecutive scans (row 0 is identity), or None.
    The gyro's rotation replaces the wheels' only where the IMU covers the interval."""
    odom = odometry_at_scans(inputs)
    yaw = gyro_yaw_at_scans(inputs)
    if odom is None and yaw is None:
        return None
    n = len(inputs.stamps_ns)
    inc = np.zeros((n, 3))
    if odom is not None:
        inc[1:] = pose2.between(odom[:-1], odom[1:])
    if yaw is not None:
        gyro = covered(inputs.stamps_ns, inputs.imu_stamps_ns, MAX_IMU_GAP_S)
        inc[1:, 2] = np.where(gyro, pose2.wrap(np.diff(yaw)), inc[1:, 2])
    return inc


def coverage_warnings(inputs: Inputs2D) -> list[str]:
    """What the motion guess lacks: scan intervals the odometry or the IMU does not cover."""
    notes = []
    n = len(inputs.stamps_ns) - 1
    if n <= 0:
        return notes
    for name, stamps, gap_s, what in (
        ("wheel odometry", inputs.odom_stamps_ns, MAX_ODOM_GAP_S, "no translation guess there"),
        ("IMU", inputs.imu_stamps_ns, MAX_IMU_GAP_S, "rotation from the wheels there"),
    ):
        if len(stamps) < 2 or (name == "wheel odometry" and inputs.odom_at_scans):
            continue  # odometry given with each scan leaves no interval uncovered
        missing = int(n - covered(inputs.stamps_ns, stamps, gap_s).sum())
        if missing:
            notes.append(
                f"{name} does not cover {missing} of {n} intervals between scans (outside its span, or gaps "
                f"over {gap_s:g} s): {what}"
            )
    return notes


def chain(inc: np.ndarray) -> np.ndarray:
    """Poses (S, 3) from increments, starting at the identity."""
    out = np.zeros_like(inc)
    for k in range(1, len(inc)):
        out[k] = pose2.compose(out[k - 1], inc[k])
    return out


def deskew(inputs: Inputs2D, T_base_laser) -> int:
    """Move every beam of a rotating laser's scan (time_increment > 0) to the time of its first
    beam, the header stamp (sensor_msgs/LaserScan), with the base's velocity over that scan
    from the odometry and gyro; ranges and beam angles are rewritten. Returns the scans moved.

    A laser that measures all beams at once (time_increment 0, as Gazebo's) is left alone, and
    so is every scan when there is neither odometry nor an IMU."""
    moving = inputs.time_increment > 0
    inc = scan_increments(inputs)
    if not moving.any() or inc is None or len(inputs.stamps_ns) < 2:
        return 0
    dt_s = np.diff(inputs.stamps_ns) * 1e-9
    velocity = np.empty((len(dt_s) + 1, 3))  # base frame, per second, over the scan that starts at k
    velocity[:-1] = inc[1:] / dt_s[:, None]
    velocity[-1] = velocity[-2]
    T_base_laser = np.asarray(T_base_laser, dtype=np.float64)
    T_laser_base = pose2.inverse(T_base_laser)
    n_beams = inputs.ranges.shape[1]
    for k in np.flatnonzero(moving):
        # beams later than the next scan's stamp would be a wrong time_increment: clamp to it
        sweep_s = dt_s[min(k, len(dt_s) - 1)]
        tau_s = np.minimum(np.arange(n_beams) * inputs.time_increment[k], sweep_s)
        T_b0_bi = velocity[k] * tau_s[:, None]  # constant velocity over one sweep
        T_l0_li = pose2.compose(pose2.compose(T_laser_base, T_b0_bi), T_base_laser)
        r = inputs.ranges[k].astype(np.float64)
        a = inputs.angles[k]
        finite = np.isfinite(r) & (r > 0)
        r_used = np.where(finite, r, 0.0)
        x_i, y_i = r_used * np.cos(a), r_used * np.sin(a)
        c, s = np.cos(T_l0_li[:, 2]), np.sin(T_l0_li[:, 2])
        x0 = T_l0_li[:, 0] + c * x_i - s * y_i
        y0 = T_l0_li[:, 1] + s * x_i + c * y_i
        inputs.ranges[k] = np.where(finite, np.hypot(x0, y0), r).astype(np.float32)
        # a beam without a return keeps its range (inf, NaN, 0) and turns with the laser
        inputs.angles[k] = np.where(finite, np.arctan2(y0, x0), a + T_l0_li[:, 2])
    inputs.deskewed = int(moving.sum())
    return inputs.deskewed


def trim_to_odometry(inputs: Inputs2D) -> int:
    """Drop the scans before the first and after the last odometry message (the particle
    filter moves particles by the odometry alone); returns how many, with a warning."""
    if not inputs.has_odometry:
        return 0
    keep = (inputs.stamps_ns >= inputs.odom_stamps_ns[0]) & (inputs.stamps_ns <= inputs.odom_stamps_ns[-1])
    dropped = int((~keep).sum())
    if dropped == 0 or not keep.any():
        return 0
    for name in ("stamps_ns", "ranges", "angle_min", "angle_inc", "range_min", "range_max", "time_increment", "angles"):
        setattr(inputs, name, getattr(inputs, name)[keep])
    inputs.skipped["outside_odometry"] = dropped
    inputs.warnings.append(f"{dropped} scans before the first or after the last wheel odometry message not used")
    return dropped
