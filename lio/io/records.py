"""Plain records passed from the bag reader to the pipeline.

Frames follow LIO-SAM: the LiDAR frame is x forward, y left, z up. IMU vectors are in the
IMU's own frame here; the pipeline rotates them into the LiDAR frame with extrinsicRot.
Times are float64 seconds (ROS time) next to the exact integer nanoseconds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from lio.features.projection import OrganizedCloud
    from lio.frontend import PreparedScan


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
    # The front end's range image and feature choice (lio.frontend.PreparedScan), made before
    # the scan's motion is known; None until then.
    prepared: PreparedScan | None = field(default=None, repr=False, compare=False)
    read_s: float = field(default=0.0, repr=False, compare=False)  # bag read and decode since the scan before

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


class ImuRun(NamedTuple):
    """Consecutive ImuSamples as columns, as the bag helper sends them (lio.runtime.bag_worker)."""

    stamps_ns: list[int]
    acc_imu: np.ndarray  # (n, 3) float64
    gyr_imu: np.ndarray  # (n, 3) float64
    quat_xyzw: np.ndarray | None  # (n, 4) float64, None for 6-axis samples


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


# --- records between the stages of a run (LIO-SAM's cloud_info and odometry messages) -------


@dataclass
class SweepMotion:
    """The motion prior of one scan, from the IMU odometry (or constant velocity without one)."""

    T_map_lidar: np.ndarray  # (4,4) guess of the LiDAR pose at the header stamp, map frame
    times_rel_s: np.ndarray  # (K,) sample times across the sweep, relative to the header stamp
    T_ref_pose: np.ndarray  # (K,4,4) LiDAR poses at those times in the LiDAR frame at the stamp


@dataclass
class CloudInfo:
    """One deskewed scan with its LOAM features (LIO-SAM's cloud_info message)."""

    stamp_ns: int
    cloud: OrganizedCloud  # range-image cloud, deskewed into the LiDAR frame at the stamp
    corner_xyz: np.ndarray  # (Nc,3) float32, voxelised at mappingCornerLeafSize
    corner_intensity: np.ndarray
    surf_xyz: np.ndarray  # (Ns,3) float32, voxelised at mappingSurfLeafSize
    surf_intensity: np.ndarray

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9

    def without(self, corner_index: np.ndarray | None, surf_index: np.ndarray | None) -> CloudInfo:
        """This scan with the given corner and surface points left out (None: none)."""
        corner = np.ones(len(self.corner_xyz), dtype=bool)
        surf = np.ones(len(self.surf_xyz), dtype=bool)
        if corner_index is not None:
            corner[corner_index] = False
        if surf_index is not None:
            surf[surf_index] = False
        return dataclasses.replace(
            self,
            corner_xyz=self.corner_xyz[corner],
            corner_intensity=self.corner_intensity[corner],
            surf_xyz=self.surf_xyz[surf],
            surf_intensity=self.surf_intensity[surf],
        )


@dataclass
class LoopConstraint:
    """A verified loop: the relative pose of keyframe ``query`` in keyframe ``match``'s frame."""

    match: int
    query: int
    T_match_query: np.ndarray  # (4,4)
    sigmas: np.ndarray  # (6,) rot rad x3, trans m x3 (gtsam Pose3 order)
    robust: str  # kernel name (lio.config.Loop.robust_kernel)
