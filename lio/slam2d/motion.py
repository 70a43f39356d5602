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


def scan_increments(inputs: Inputs2D) -> np.ndarray | None:
    """T_{k-1}_k (S, 3) of the base between consecutive scans (row 0 is identity), or None."""
    odom = odometry_at_scans(inputs)
    yaw = gyro_yaw_at_scans(inputs)
    if odom is None and yaw is None:
        return None
    n = len(inputs.stamps_ns)
    inc = np.zeros((n, 3))
    if odom is not None:
        inc[1:] = pose2.between(odom[:-1], odom[1:])
    if yaw is not None:
        inc[1:, 2] = pose2.wrap(np.diff(yaw))
    return inc


def chain(inc: np.ndarray) -> np.ndarray:
    """Poses (S, 3) from increments, starting at the identity."""
    out = np.zeros_like(inc)
    for k in range(1, len(inc)):
        out[k] = pose2.compose(out[k - 1], inc[k])
    return out
