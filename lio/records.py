"""Plain records passed from the bag reader to the pipeline.

Frames follow LIO-SAM: the LiDAR frame is x forward, y left, z up. IMU vectors are in the
IMU's own frame here; the pipeline rotates them into the LiDAR frame with extrinsicRot.
Times are float64 seconds (ROS time) next to the exact integer nanoseconds.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scan:
    """One decoded PointCloud2, finite points only.

    ``t_rel_s`` is each point's time relative to the header stamp, in seconds.
    ``ring`` is the beam index, 0 at the lowest beam.
    """

    stamp_ns: int
    frame_id: str
    xyz: np.ndarray  # (N, 3) float32, LiDAR frame, metres
    intensity: np.ndarray  # (N,) float32
    ring: np.ndarray  # (N,) uint16
    t_rel_s: np.ndarray  # (N,) float32, seconds relative to stamp
    filled: tuple[str, ...] = ()  # fields computed rather than read: "ring", "time", "intensity"
    dropped_nonfinite: int = 0

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass
class ImuSample:
    stamp_ns: int
    acc_imu: np.ndarray  # (3,) m/s^2, specific force, IMU frame
    gyr_imu: np.ndarray  # (3,) rad/s, IMU frame
    quat_xyzw: np.ndarray | None = None  # orientation, None for 6-axis IMUs

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


@dataclass
class GpsFix:
    """sensor_msgs/NavSatFix."""

    stamp_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    status: int  # NavSatStatus: -1 no fix, 0 fix, 1 SBAS, 2 GBAS
    covariance_enu: np.ndarray  # (3, 3) m^2, position covariance (ENU, as ROS defines it)
    covariance_type: int = 0

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


@dataclass
class GpsOdom:
    """nav_msgs/Odometry used as GPS, as LIO-SAM's gpsTopic: position already in a local frame."""

    stamp_ns: int
    position_m: np.ndarray  # (3,)
    covariance: np.ndarray  # (3, 3) m^2, position block of the 6x6 pose covariance

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


@dataclass
class BagStats:
    """What the reader saw and did, for the run report."""

    messages: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    repaired: dict[str, int] = field(default_factory=dict)  # messages used after a fix (zero stamps)
    warnings: list[str] = field(default_factory=list)
    truncated_at_s: float | None = None
