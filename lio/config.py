"""One typed configuration, loaded from our YAML or from LIO-SAM's own params.yaml.

Our native file has sections (``topics``, ``sensor``, ``imu``, ``features``, ``mapping``,
``loop``, ``gps``, ``output``). A file with a top-level ``lio_sam:`` key (ROS1), or a
``ros__parameters:`` block holding LIO-SAM's keys (ROS2 branch), is read as LIO-SAM's
params.yaml, every key with LIO-SAM's meaning (see ``LIOSAM_KEYS``).

Bad config is caught here, before any processing: an unknown key is an error that names the
closest valid key, and a bad value is an error that says why.
"""

from __future__ import annotations

import difflib
import math
import os
import typing
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from lio.commands.validate import shown
from lio.errors import ConfigError

# LIO-SAM's default gpsTopic, meant to switch GPS off by naming a topic no bag has.
LIOSAM_GPS_OFF_TOPIC = "odometry/gpsz"


def _numeric(annotation) -> bool:
    """The annotation is a number (int, float, or a tuple/list of them)."""
    if annotation in (int, float):
        return True
    return any(_numeric(a) for a in typing.get_args(annotation) if a is not type(None))


def _check_value(value: Any, annotation, where: str) -> None:
    if isinstance(value, bool) and _numeric(annotation) and bool not in typing.get_args(annotation):
        raise ValueError(f"must be a number, got the boolean {value}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"must be a finite number, got {value}")
    if isinstance(value, (list, tuple)):
        for v in value:
            _check_value(v, annotation, where)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_numbers_no_nan(cls, value: Any, info: ValidationInfo) -> Any:
        # pydantic reads `N_SCAN: true` as 1 and lets .nan through; neither is a setting.
        _check_value(value, cls.model_fields[info.field_name].annotation, info.field_name)
        return value


class Topics(_Section):
    pointcloud: str = "points_raw"
    imu: str = "imu_correct"
    gps: str = LIOSAM_GPS_OFF_TOPIC
    odom: str = "odometry/imu"  # LIO-SAM's odomTopic; kept for round trips, not read
    wheel_odom: str = Field("odom", description="nav_msgs/Odometry of the wheels, read by the 2D pipeline")


class Sensor(_Section):
    type: Literal["velodyne", "ouster", "livox", "hesai", "robosense", "generic"] = "velodyne"
    n_scan: int = Field(16, gt=0, le=1024, description="LIO-SAM N_SCAN: number of rings")
    horizon_scan: int = Field(1800, gt=0, le=8192, description="LIO-SAM Horizon_SCAN: columns")
    downsample_rate: int = Field(1, ge=1, description="keep rings with ring % rate == 0")
    min_range_m: float = Field(1.0, ge=0.0)
    max_range_m: float = Field(1000.0, gt=0.0)
    scan_period_s: float = Field(0.1, gt=0.0, le=1.0, description="one revolution")
    spin: Literal["cw", "ccw"] = Field("cw", description="spin seen from above; Velodyne and Ouster spin clockwise")
    deskew: Literal["auto", "time", "azimuth", "off"] = Field(
        "auto",
        description="point times for deskew: auto (the time field if the cloud has one, else off, as LIO-SAM), "
        "time (the field, required), azimuth (from each point's azimuth, with spin; for raw sweeps stored in "
        "firing order without times), off (scans already motion-compensated, e.g. KITTI odometry)",
    )
    vertical_fov_deg: tuple[float, float] = (-15.0, 15.0)
    beam_angles_deg: list[float] | None = Field(
        None, description="elevation of each ring, lowest first; used to compute a missing ring field"
    )

    @field_validator("deskew", mode="before")
    @classmethod
    def _deskew_off(cls, v: Any) -> Any:
        return "off" if v is False else v  # YAML 1.1 reads an unquoted `off` as false

    @model_validator(mode="after")
    def _check(self) -> Sensor:
        lo, hi = self.vertical_fov_deg
        if not lo < hi:
            raise ValueError(
                f"vertical_fov_deg must be [lowest, highest] with lowest < highest, got {list(self.vertical_fov_deg)}"
            )
        if self.max_range_m <= self.min_range_m:
            raise ValueError(f"max_range_m ({self.max_range_m}) must exceed min_range_m ({self.min_range_m})")
        if self.beam_angles_deg is not None and len(self.beam_angles_deg) != self.n_scan:
            raise ValueError(f"beam_angles_deg has {len(self.beam_angles_deg)} entries but n_scan is {self.n_scan}")
        return self


MAX_LEVER_ARM_M = 100.0  # LiDAR to IMU, or antenna to base: more is a unit or sign mistake
MAX_SIGMA = 100.0  # a factor sigma (m or rad) beyond this says nothing: a unit mistake


def _identity() -> list[list[float]]:
    return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]


def _as_rotation(value: Any, name: str) -> list[list[float]]:
    try:
        m = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 9 numbers (3x3, row-major), got {value!r}") from None
    if m.size != 9:
        raise ValueError(f"{name} must have 9 numbers (3x3, row-major), got {m.size}")
    if not np.isfinite(m).all():
        raise ValueError(f"{name} must be 9 finite numbers, got {shown(value)}")
    m = m.reshape(3, 3)
    if np.abs(m).max() > 1.0 + 1e-2:  # no entry of a rotation exceeds 1 (and the products below stay finite)
        raise ValueError(
            f"{name} is not a rotation matrix (an entry is {m.flat[np.argmax(np.abs(m))]:.3g}; every entry of "
            "a rotation lies in [-1, 1]); give an orthonormal 3x3 matrix with determinant +1, row-major"
        )
    err = np.abs(m @ m.T - np.eye(3)).max()
    if err > 1e-2 or abs(np.linalg.det(m) - 1.0) > 1e-2:
        raise ValueError(
            f"{name} is not a rotation matrix (|R R^T - I| = {err:.3g}, det = {np.linalg.det(m):.3g}); "
            "give an orthonormal 3x3 matrix with determinant +1, row-major"
        )
    return m.tolist()


class Imu(_Section):
    acc_noise: float = Field(3.9939570888238808e-03, gt=0.0, description="LIO-SAM imuAccNoise, m/s^2/sqrt(Hz)")
    gyr_noise: float = Field(1.5636343949698187e-03, gt=0.0, description="LIO-SAM imuGyrNoise, rad/s/sqrt(Hz)")
    acc_bias_n: float = Field(6.4356659353532566e-05, gt=0.0, description="LIO-SAM imuAccBiasN")
    gyr_bias_n: float = Field(3.5640318696367613e-05, gt=0.0, description="LIO-SAM imuGyrBiasN")
    gravity: float = Field(9.80511, gt=0.0, description="LIO-SAM imuGravity, m/s^2")
    rpy_weight: float = Field(0.01, ge=0.0, le=1.0, description="LIO-SAM imuRPYWeight")
    extrinsic_trans: list[float] = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="LIO-SAM extrinsicTrans")
    extrinsic_rot: list[list[float]] = Field(default_factory=_identity, description="LIO-SAM extrinsicRot")
    extrinsic_rpy: list[list[float]] = Field(default_factory=_identity, description="LIO-SAM extrinsicRPY")
    use_heading_init: bool = Field(False, description="LIO-SAM useImuHeadingInitialization")
    required: bool = Field(False, description="error instead of LiDAR-only mode when the bag has no IMU")

    @field_validator("extrinsic_trans")
    @classmethod
    def _trans(cls, v: list[float]) -> list[float]:
        if len(v) != 3 or not all(np.isfinite(v)):
            raise ValueError(f"extrinsic_trans must be 3 finite numbers, got {v}")
        if max(abs(x) for x in v) > MAX_LEVER_ARM_M:
            raise ValueError(
                f"extrinsic_trans {shown(v)} puts the IMU more than {MAX_LEVER_ARM_M:g} m from the LiDAR; give the "
                "LiDAR-to-IMU translation in metres (LIO-SAM extrinsicTrans)"
            )
        return [float(x) for x in v]

    @field_validator("extrinsic_rot", mode="before")
    @classmethod
    def _rot(cls, v: Any) -> list[list[float]]:
        return _as_rotation(v, "extrinsicRot")

    @field_validator("extrinsic_rpy", mode="before")
    @classmethod
    def _rpy(cls, v: Any) -> list[list[float]]:
        return _as_rotation(v, "extrinsicRPY")

    @property
    def R_lidar_imu(self) -> np.ndarray:
        """extrinsicRot: rotates IMU acceleration and angular rate into the LiDAR frame."""
        return np.asarray(self.extrinsic_rot, dtype=float)

    @property
    def R_rpy(self) -> np.ndarray:
        """extrinsicRPY: LiDAR orientation = IMU orientation * R_rpy^T."""
        return np.asarray(self.extrinsic_rpy, dtype=float)


class Features(_Section):
    edge_threshold: float = Field(1.0, gt=0.0)
    surf_threshold: float = Field(0.1, gt=0.0)
    edge_min_valid: int = Field(10, ge=0, description="LIO-SAM edgeFeatureMinValidNum")
    surf_min_valid: int = Field(100, ge=0, description="LIO-SAM surfFeatureMinValidNum")
    odometry_surf_leaf_m: float = Field(0.4, gt=0.0, description="LIO-SAM odometrySurfLeafSize")


class Mapping(_Section):
    corner_leaf_m: float = Field(0.2, gt=0.0, description="LIO-SAM mappingCornerLeafSize")
    surf_leaf_m: float = Field(0.4, gt=0.0, description="LIO-SAM mappingSurfLeafSize")
    z_tolerance_m: float = Field(1000.0, gt=0.0, description="LIO-SAM z_tollerance")
    rotation_tolerance_rad: float = Field(1000.0, gt=0.0, description="LIO-SAM rotation_tollerance")
    process_interval_s: float = Field(0.15, ge=0.0, description="LIO-SAM mappingProcessInterval")
    keyframe_dist_m: float = Field(1.0, gt=0.0, description="LIO-SAM surroundingkeyframeAddingDistThreshold")
    keyframe_angle_rad: float = Field(0.2, gt=0.0, description="LIO-SAM surroundingkeyframeAddingAngleThreshold")
    keyframe_density_m: float = Field(2.0, gt=0.0, description="LIO-SAM surroundingKeyframeDensity")
    keyframe_search_radius_m: float = Field(50.0, gt=0.0, description="LIO-SAM surroundingKeyframeSearchRadius")
    recent_keyframe_s: float = Field(10.0, ge=0.0, description="keyframes this recent always join the local map")
    max_iterations: int = Field(30, gt=0)
    degeneracy_eigen_threshold: float = Field(100.0, ge=0.0)
    threads: int = Field(2, ge=-1, description="LIO-SAM numberOfCores; -1 = all")


class ScanContext(_Section):
    num_rings: int = Field(20, gt=0)
    num_sectors: int = Field(60, gt=0)
    max_range_m: float = Field(80.0, gt=0.0)
    sensor_height_m: float = Field(2.0, ge=0.0, description="lift added to z so bin heights are positive")
    dist_threshold: float = Field(0.4, gt=0.0, le=1.0)
    num_candidates: int = Field(10, gt=0)
    exclude_recent: int = Field(30, ge=0, description="most recent keyframes never searched")
    tree_rebuild_every: int = Field(10, gt=0)
    search_ratio: float = Field(0.1, gt=0.0, le=1.0, description="shift window around the sector-key shift")


class Loop(_Section):
    enable: bool = Field(True, description="LIO-SAM loopClosureEnableFlag")
    method: Literal["radius", "scancontext", "both"] = "both"
    frequency_hz: float = Field(1.0, gt=0.0, description="LIO-SAM loopClosureFrequency, in bag time")
    search_radius_m: float = Field(15.0, gt=0.0, description="LIO-SAM historyKeyframeSearchRadius")
    time_diff_s: float = Field(30.0, ge=0.0, description="LIO-SAM historyKeyframeSearchTimeDiff")
    search_num: int = Field(25, ge=0, description="LIO-SAM historyKeyframeSearchNum")
    fitness_score: float = Field(0.3, gt=0.0, description="LIO-SAM historyKeyframeFitnessScore")
    max_inlier_rmse_m: float = Field(0.3, gt=0.0)
    robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    scan_context: ScanContext = Field(default_factory=ScanContext)


class Gps(_Section):
    use_elevation: bool = Field(False, description="LIO-SAM useGpsElevation")
    cov_threshold: float = Field(2.0, gt=0.0, description="LIO-SAM gpsCovThreshold, m^2")
    pose_cov_threshold: float = Field(25.0, ge=0.0, description="LIO-SAM poseCovThreshold, m^2")
    min_spacing_m: float = Field(5.0, ge=0.0, description="distance between GPS factors")
    max_time_diff_s: float = Field(0.2, gt=0.0, description="nearest-in-time match window")
    max_interpolation_gap_s: float = Field(
        1.0, ge=0.0, description="fixes at most this far apart are interpolated to the keyframe's time"
    )
    alignment_min_distance_m: float = Field(20.0, gt=0.0, description="travel before ENU-to-map alignment")
    outlier_gate_chi2: float = Field(16.27, gt=0.0, description="innovation gate (chi-square, 3 dof, 99.9 %)")
    antenna_offset_m: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0],
        description="GPS antenna position in the base (IMU) frame, m: origin at the IMU, axes the LiDAR's",
    )

    @field_validator("antenna_offset_m")
    @classmethod
    def _three_finite(cls, v: list[float]) -> list[float]:
        if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
            raise ValueError(f"antenna_offset_m must be 3 finite numbers (x, y, z in metres), got {v}")
        if max(abs(float(x)) for x in v) > MAX_LEVER_ARM_M:
            raise ValueError(
                f"antenna_offset_m {shown(v)} is more than {MAX_LEVER_ARM_M:g} m from the IMU; give metres"
            )
        return [float(x) for x in v]


class Output(_Section):
    map_resolution_m: float = Field(0.0, ge=0.0, description="voxel size for the map PCDs; 0 keeps every point")
    save_scans: bool = Field(False, description="write each keyframe's deskewed scan in the map frame to Scans/")
    frame: Literal["map", "enu", "utm"] = Field(
        "map", description="frame of the written maps and poses: map (the first scan's, as LIO-SAM), enu or utm (GPS)"
    )
    utm_epsg: int | None = Field(
        None, description="EPSG code of the projected CRS for frame utm; default: the UTM zone of the first fix"
    )
    las: Literal["las", "laz", "none"] = Field("las", description="GlobalMap as LAS 1.4 (or LAZ) in frames enu and utm")


class Slam2d(_Section):
    """The 2D pipeline, chosen when the LiDAR topic is a sensor_msgs/LaserScan.

    GMapping's own parameter names are kept where GMapping has the setting (``particles``,
    ``linearUpdate``, ``delta``, ``srr`` ...), with GMapping's meaning.
    """

    method: Literal["graphslam", "gmapping"] = "graphslam"
    base_T_laser: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0], description="laser pose in the base frame: x, y (m), yaw (rad)"
    )
    laser_upside_down: bool = Field(False, description="the laser is mounted upside down: its beam angles are mirrored")
    seed: int = Field(0, ge=0, description="random seed of the particle filter (runs are deterministic per seed)")
    # shared: the grid and the usable range
    delta: float = Field(
        0.05, ge=0.01, le=1.0, description="GMapping delta: occupancy grid resolution, m (1 cm or coarser)"
    )
    maxUrange: float = Field(
        0.0,
        ge=0.0,
        le=1000.0,
        description="GMapping maxUrange: beams used up to this range, m; 0 = range_max, at most 80",
    )
    maxRange: float = Field(
        0.0,
        ge=0.0,
        le=1000.0,
        description=(
            "GMapping maxRange (gmapping): readings beyond it, and 'no return' taken as the laser's range_max, "
            "are left out of the particles' maps, m; 0 = range_max - 0.01 as ROS GMapping, so 'no return' clears "
            "nothing; set it above range_max to clear free space along such beams up to maxUrange"
        ),
    )
    occ_thresh: float = Field(
        0.25, gt=0.0, lt=1.0, description="GMapping occ_thresh: hit ratio above which a cell is occupied"
    )
    # graphslam
    keyframe_dist_m: float = Field(0.25, gt=0.0, le=100.0, description="new keyframe after this travel")
    keyframe_angle_rad: float = Field(0.35, gt=0.0, description="new keyframe after this rotation")
    local_map_keyframes: int = Field(12, gt=0, le=1000, description="latest keyframes a scan is matched against")
    match_max_dist_m: float = Field(0.3, gt=0.0, le=10.0, description="largest point-to-line correspondence distance")
    match_min_overlap: float = Field(0.5, gt=0.0, le=1.0, description="scan points with a correspondence, fraction")
    match_odom_sigma_m: float = Field(
        0.0075,
        ge=0.0,
        le=10.0,
        description=(
            "graphslam: how far a scan's position may stray from where the wheels put it, weighed against the "
            "scan match (along a bare corridor the wheels decide); 0 keeps the wheels' guess only where the scan "
            "leaves a direction free"
        ),
    )
    wheel_scale: bool = Field(
        True,
        description=(
            "graphslam: learn the wheel odometry's scale from the scans the matcher constrains in every "
            "direction, and scale the guess with it where it does not (a bare corridor); report.json counts.wheel_scale"
        ),
    )
    odom_sigmas: list[float] = Field(
        default_factory=lambda: [0.02, 0.02, 0.01], description="scan-match factor sigmas: x, y (m), yaw (rad)"
    )
    loop_enable: bool = True
    loop_search_radius_m: float = Field(
        2.0, gt=0.0, le=1000.0, description="loop candidates this close to the new keyframe"
    )
    loop_time_diff_s: float = Field(20.0, ge=0.0, description="candidates at least this much older")
    loop_max_rmse_m: float = Field(0.08, gt=0.0, description="verification: largest point-to-line RMSE")
    loop_min_overlap: float = Field(0.6, gt=0.0, le=1.0, description="verification: scan points matched, fraction")
    loop_sigmas: list[float] = Field(
        default_factory=lambda: [0.05, 0.05, 0.02], description="loop factor sigmas: x, y (m), yaw (rad)"
    )
    loop_robust_kernel: Literal["cauchy", "huber", "none"] = "cauchy"
    loop_gap_keyframes: int = Field(
        4, ge=1, description="after a loop closes, the next search waits this many keyframes"
    )
    # gmapping (GMapping's names and defaults unless noted)
    particles: int = Field(30, gt=0, le=1000, description="GMapping particles")
    linearUpdate: float = Field(0.25, ge=0.0, description="GMapping linearUpdate: process a scan after this travel, m")
    angularUpdate: float = Field(0.25, ge=0.0, description="GMapping angularUpdate: ... or after this rotation, rad")
    temporalUpdate: float = Field(-1.0, description="GMapping temporalUpdate: ... or after this time, s; < 0 off")
    resampleThreshold: float = Field(0.5, gt=0.0, le=1.0, description="GMapping: resample when Neff/N is below this")
    sigma: float = Field(0.05, gt=0.0, le=10.0, description="GMapping sigma: scan matcher's endpoint sigma")
    kernelSize: int = Field(1, ge=0, le=5, description="GMapping kernelSize: cells searched around an endpoint")
    lstep: float = Field(
        0.05, gt=0.0, le=10.0, description="GMapping lstep: initial translation step of the optimiser, m"
    )
    astep: float = Field(0.05, gt=0.0, le=3.2, description="GMapping astep: initial rotation step, rad")
    iterations: int = Field(5, gt=0, le=100, description="GMapping iterations: step halvings of the optimiser")
    lsigma: float = Field(0.075, gt=0.0, le=10.0, description="GMapping lsigma: endpoint sigma of the likelihood")
    ogain: float = Field(3.0, gt=0.0, le=1000.0, description="GMapping ogain: smoothing of the weights")
    lskip: int = Field(0, ge=0, le=100, description="GMapping lskip: beams skipped between two used ones")
    minimumScore: float = Field(0.0, ge=0.0, description="GMapping minimumScore: below it the odometry pose is kept")
    srr: float = Field(0.1, ge=0.0, le=10.0, description="GMapping srr: translation noise from translation")
    srt: float = Field(
        0.2,
        ge=0.0,
        le=10.0,
        description="GMapping srt: rotation noise per metre of travel (as GMapping's code uses it)",
    )
    str: float = Field(
        0.1,
        ge=0.0,
        le=10.0,
        description="GMapping str: translation noise per radian of rotation (as GMapping's code uses it)",
    )
    stt: float = Field(0.2, ge=0.0, le=10.0, description="GMapping stt: rotation noise from rotation")

    @field_validator("base_T_laser", "odom_sigmas", "loop_sigmas")
    @classmethod
    def _three(cls, v: list[float], info: ValidationInfo) -> list[float]:
        if len(v) != 3:
            raise ValueError(f"{info.field_name} must be 3 numbers (x, y in metres, yaw in radians), got {v}")
        if not all(math.isfinite(float(x)) for x in v):
            raise ValueError(f"{info.field_name} must be 3 finite numbers, got {v}")
        if info.field_name != "base_T_laser" and not all(0 < float(x) <= MAX_SIGMA for x in v):
            raise ValueError(f"{info.field_name} must be 3 sigmas above 0 and at most {MAX_SIGMA:g}, got {v}")
        if info.field_name == "base_T_laser" and max(abs(float(x)) for x in v[:2]) > MAX_LEVER_ARM_M:
            raise ValueError(f"base_T_laser puts the laser more than {MAX_LEVER_ARM_M:g} m from the base, got {v}")
        return [float(x) for x in v]


class Config(_Section):
    topics: Topics = Field(default_factory=Topics)
    sensor: Sensor = Field(default_factory=Sensor)
    imu: Imu = Field(default_factory=Imu)
    features: Features = Field(default_factory=Features)
    mapping: Mapping = Field(default_factory=Mapping)
    loop: Loop = Field(default_factory=Loop)
    gps: Gps = Field(default_factory=Gps)
    output: Output = Field(default_factory=Output)
    slam2d: Slam2d = Field(default_factory=Slam2d)

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False, default_flow_style=None)


# --- LIO-SAM's params.yaml --------------------------------------------------------------

# LIO-SAM key -> (section, field). None: a key LIO-SAM has that does not change our result
# (ROS frames, rviz visualisation, save paths: ``lio run --out`` says where results go).
LIOSAM_KEYS: dict[str, tuple[str, str] | None] = {
    "pointCloudTopic": ("topics", "pointcloud"),
    "imuTopic": ("topics", "imu"),
    "odomTopic": ("topics", "odom"),
    "gpsTopic": ("topics", "gps"),
    "lidarFrame": None,
    "baselinkFrame": None,
    "odometryFrame": None,
    "mapFrame": None,
    "useImuHeadingInitialization": ("imu", "use_heading_init"),
    "useGpsElevation": ("gps", "use_elevation"),
    "gpsCovThreshold": ("gps", "cov_threshold"),
    "poseCovThreshold": ("gps", "pose_cov_threshold"),
    "savePCD": None,
    "savePCDDirectory": None,
    "sensor": ("sensor", "type"),
    "N_SCAN": ("sensor", "n_scan"),
    "Horizon_SCAN": ("sensor", "horizon_scan"),
    "downsampleRate": ("sensor", "downsample_rate"),
    "lidarMinRange": ("sensor", "min_range_m"),
    "lidarMaxRange": ("sensor", "max_range_m"),
    "imuAccNoise": ("imu", "acc_noise"),
    "imuGyrNoise": ("imu", "gyr_noise"),
    "imuAccBiasN": ("imu", "acc_bias_n"),
    "imuGyrBiasN": ("imu", "gyr_bias_n"),
    "imuGravity": ("imu", "gravity"),
    "imuRPYWeight": ("imu", "rpy_weight"),
    "extrinsicTrans": ("imu", "extrinsic_trans"),
    "extrinsicRot": ("imu", "extrinsic_rot"),
    "extrinsicRPY": ("imu", "extrinsic_rpy"),
    "edgeThreshold": ("features", "edge_threshold"),
    "surfThreshold": ("features", "surf_threshold"),
    "edgeFeatureMinValidNum": ("features", "edge_min_valid"),
    "surfFeatureMinValidNum": ("features", "surf_min_valid"),
    "odometrySurfLeafSize": ("features", "odometry_surf_leaf_m"),
    "mappingCornerLeafSize": ("mapping", "corner_leaf_m"),
    "mappingSurfLeafSize": ("mapping", "surf_leaf_m"),
    "z_tollerance": ("mapping", "z_tolerance_m"),
    "rotation_tollerance": ("mapping", "rotation_tolerance_rad"),
    "numberOfCores": ("mapping", "threads"),
    "mappingProcessInterval": ("mapping", "process_interval_s"),
    "surroundingkeyframeAddingDistThreshold": ("mapping", "keyframe_dist_m"),
    "surroundingkeyframeAddingAngleThreshold": ("mapping", "keyframe_angle_rad"),
    "surroundingKeyframeDensity": ("mapping", "keyframe_density_m"),
    "surroundingKeyframeSearchRadius": ("mapping", "keyframe_search_radius_m"),
    "surroundingKeyframeSize": None,  # declared by LIO-SAM, read by none of its code
    "loopClosureEnableFlag": ("loop", "enable"),
    "loopClosureFrequency": ("loop", "frequency_hz"),
    "historyKeyframeSearchRadius": ("loop", "search_radius_m"),
    "historyKeyframeSearchTimeDiff": ("loop", "time_diff_s"),
    "historyKeyframeSearchNum": ("loop", "search_num"),
    "historyKeyframeFitnessScore": ("loop", "fitness_score"),
    "globalMapVisualizationSearchRadius": None,
    "globalMapVisualizationPoseDensity": None,
    "globalMapVisualizationLeafSize": None,
    # Keys found in LIO-SAM's forks and branches (ROS2, Livox); accepted, not used.
    "imuType": None,
    "imuRate": None,
    "timeField": None,
    "useImuTime": None,
}

# Blocks beside ``lio_sam:`` in LIO-SAM's params.yaml, for robot_localization. We convert
# NavSatFix ourselves, so they are read past.
LIOSAM_SIDE_BLOCKS = ("navsat", "ekf_gps", "robot_localization")


def _closest(key: str, valid: list[str]) -> str:
    lowered = {v.lower(): v for v in valid}
    match = difflib.get_close_matches(key.lower(), list(lowered), n=1, cutoff=0.5)
    return f"; did you mean '{lowered[match[0]]}'?" if match else f"; valid keys: {', '.join(sorted(valid))}"


def _check_keys(data: Any, model: type[BaseModel], where: str, source: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{where or 'top level'}' must be a mapping, got {type(data).__name__}")
    fields = model.model_fields
    for key, value in data.items():
        if not isinstance(key, str) or key not in fields:
            raise ConfigError(
                f"{source}: unknown key '{where + '.' if where else ''}{key}'{_closest(str(key), list(fields))}"
            )
        ann = fields[key].annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel) and value is not None:
            _check_keys(value, ann, f"{where}.{key}" if where else key, source)


def _validation_message(err: ValidationError, source: str, names: dict[tuple[str, ...], str] | None = None) -> str:
    parts = []
    for e in err.errors():
        loc = tuple(str(x) for x in e["loc"])
        name = (names or {}).get(loc[:2]) or ".".join(loc)
        msg = e["msg"].removeprefix("Value error, ")
        got = e.get("input")
        parts.append(
            f"{name}: {msg} (got {shown(got)})"
            if "input" in e and not isinstance(got, dict) and "got" not in msg
            else f"{name}: {msg}"
        )
    return f"{source}: invalid config: " + "; ".join(parts)


def _find_liosam_block(data: dict) -> dict | None:
    if isinstance(data.get("lio_sam"), dict):
        return data["lio_sam"]
    for value in data.values():  # ROS2: {"/**": {"ros__parameters": {...}}}
        if isinstance(value, dict) and isinstance(value.get("ros__parameters"), dict):
            params = value["ros__parameters"]
            if any(k in LIOSAM_KEYS for k in params):
                return params
    return None


def from_liosam(params: dict, source: str = "params.yaml", native: dict | None = None) -> tuple[Config, list[str]]:
    """Config from the ``lio_sam:`` block of LIO-SAM's params.yaml, with notes on what was ignored.
    ``native``: blocks of our own sections written beside it (``output: {frame: utm}``), applied
    on top; a setting given both ways with two values is refused."""
    nested: dict[str, dict[str, Any]] = {}
    notes: list[str] = []
    for key, value in params.items():
        if key not in LIOSAM_KEYS:
            # LIO-SAM itself ignores parameters it does not read, and forks add their own: a key
            # close to one of LIO-SAM's is a typo (an error), any other is read past with a note.
            close = difflib.get_close_matches(str(key).lower(), [k.lower() for k in LIOSAM_KEYS], n=1, cutoff=0.8)
            if close:
                raise ConfigError(
                    f"{source}: unknown LIO-SAM key 'lio_sam.{key}'{_closest(str(key), list(LIOSAM_KEYS))}"
                )
            notes.append(f"lio_sam.{key} is not a LIO-SAM parameter we know; read past")
            continue
        target = LIOSAM_KEYS[key]
        if target is None:
            continue
        section, field = target
        if key in ("pointCloudTopic", "imuTopic", "gpsTopic", "odomTopic") and isinstance(value, str):
            value = value.strip()
        if key == "sensor" and isinstance(value, str):
            value = value.strip().lower()
        nested.setdefault(section, {})[field] = value
    if "savePCDDirectory" in params:
        notes.append("savePCDDirectory is not used: results go to the folder given by --out")
    names = {t: f"lio_sam.{k}" for k, t in LIOSAM_KEYS.items() if t is not None}
    for section, block in (native or {}).items():
        for field_name, value in (block or {}).items():
            was = nested.get(section, {}).get(field_name, value)
            if was != value:
                raise ConfigError(
                    f"{source}: {names.get((section, field_name), section + '.' + field_name)} is {shown(was)} and "
                    f"{section}.{field_name} beside it is {shown(value)}; keep one of the two"
                )
            nested.setdefault(section, {})[field_name] = value
    try:
        cfg = Config.model_validate(nested)
    except ValidationError as err:
        raise ConfigError(_validation_message(err, source, names)) from None
    return cfg, notes + _clamp_threads(cfg)


def _clamp_threads(cfg: Config) -> list[str]:
    """numberOfCores beyond the machine's cores only slows a run down: clamp it, with a note."""
    cores = os.cpu_count() or 1
    if cfg.mapping.threads > cores:
        note = f"mapping.threads (numberOfCores) {cfg.mapping.threads} is more than this machine's {cores} cores: using {cores}"
        cfg.mapping.threads = cores
        return [note]
    return []


def from_dict(data: Any, source: str = "<config>") -> tuple[Config, list[str]]:
    """Config from parsed YAML: native sections, or LIO-SAM's params.yaml."""
    if data is None:
        return Config(), []
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: a config file must be a YAML mapping, got {type(data).__name__}")
    block = _find_liosam_block(data)
    if block is not None:
        holder = next(
            k for k, v in data.items() if v is block or (isinstance(v, dict) and v.get("ros__parameters") is block)
        )
        native = {k: v for k, v in data.items() if k in Config.model_fields and k != holder}
        unknown = [str(k) for k in data if k != holder and k not in native and k not in LIOSAM_SIDE_BLOCKS]
        for key in unknown:  # a near miss of one of our sections is a typo; another fork's block is read past
            if difflib.get_close_matches(key.lower(), list(Config.model_fields), n=1, cutoff=0.75):
                raise ConfigError(
                    f"{source}: top-level key '{key}' beside the LIO-SAM parameters is no section of ours"
                    f"{_closest(key, list(Config.model_fields))}"
                )
        native, _ = _without_retired_keys(native)
        _check_keys(native, Config, "", source)
        cfg, notes = from_liosam(block, source, native)
        if native:
            notes.append(f"{', '.join(native)} block(s) beside the LIO-SAM parameters applied")
        if unknown:
            notes.append(f"top-level {', '.join(unknown)} read past: neither LIO-SAM's nor a section of ours")
        side = [k for k in data if k in LIOSAM_SIDE_BLOCKS]
        if side:
            notes.append(
                f"{', '.join(side)} block(s) read past: NavSatFix is converted to ENU directly, without robot_localization"
            )
        return cfg, notes
    data, notes = _without_retired_keys(data)
    _check_keys(data, Config, "", source)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_validation_message(err, source)) from None
    return cfg, notes + _clamp_threads(cfg)


# Keys earlier versions wrote into config.yaml that no longer mean anything: read past, with a note.
RETIRED_KEYS = {("mapping", "keyframe_size"): "LIO-SAM's surroundingKeyframeSize, which none of its code reads"}


def _without_retired_keys(data: dict) -> tuple[dict, list[str]]:
    notes = []
    for (section, key), why in RETIRED_KEYS.items():
        block = data.get(section)
        if isinstance(block, dict) and key in block:
            data = {**data, section: {k: v for k, v in block.items() if k != key}}
            notes.append(f"{section}.{key} is no longer used ({why}); read past")
    return data, notes


MAX_CONFIG_BYTES = 1 << 20  # a config is a few kB; LIO-SAM's params.yaml is 5 kB
MAX_YAML_NODES = 100_000  # nodes after expanding aliases: a 364-byte "billion laughs" is billions


class _ConfigLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses duplicate keys (YAML would silently keep the last)."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                raise yaml.constructor.ConstructorError(
                    None, None, "a mapping key must be a plain value", key_node.start_mark
                ) from None
            if key in seen:
                raise ConfigError(
                    f"duplicate key '{shown(key)[1:-1] if isinstance(key, str) else shown(key)}' at line "
                    f"{key_node.start_mark.line + 1} (first at line {seen[key] + 1}): remove one"
                )
            seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def _expanded_size(node, memo: dict) -> int:
    """Nodes in the document once every alias is expanded (memoised: linear in distinct nodes)."""
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = 1  # a recursive structure counts once per cycle, then the limit catches it
    if isinstance(node, yaml.SequenceNode):
        size = 1 + sum(_expanded_size(child, memo) for child in node.value)
    elif isinstance(node, yaml.MappingNode):
        size = 1 + sum(_expanded_size(k, memo) + _expanded_size(v, memo) for k, v in node.value)
    else:
        size = 1
    memo[key] = size
    return size


def load_yaml_text(text: str, source: str) -> Any:
    """Parse one YAML document safely: bounded in size and in alias expansion, no duplicate keys."""
    if len(text) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{source}: {len(text)} bytes is too large for a config file (limit {MAX_CONFIG_BYTES})")
    loader = _ConfigLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _expanded_size(node, {}) > MAX_YAML_NODES:
            raise ConfigError(
                f"{source}: the YAML expands to more than {MAX_YAML_NODES} values through anchors and "
                "aliases (&name / *name); write the values out"
            )
        return loader.construct_document(node)
    finally:
        loader.dispose()


def load_config(path: str | Path | None) -> tuple[Config, list[str]]:
    """Load a config file (native or LIO-SAM params.yaml). ``None`` gives the defaults."""
    if path is None:
        return Config(), []
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"config file {p} is a folder; give --config a YAML file (see configs/)")
    if p.exists() and not p.is_file():
        raise ConfigError(f"config file {p} is not a regular file; give --config a YAML file (see configs/)")
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist (give --config with a YAML file, or see configs/)")
    try:
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{p}: {p.stat().st_size} bytes is too large for a config file")
        text = p.read_text(encoding="utf-8")
        data = load_yaml_text(text, str(p))
    except ConfigError as err:
        raise ConfigError(str(err) if str(err).startswith(str(p)) else f"{p}: {err}") from None
    except OSError as err:
        raise ConfigError(f"{p}: cannot be read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{p}: not a text file ({err.reason})") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{p}: not valid YAML: {str(err).splitlines()[0][:200]}") from None
    except RecursionError:
        raise ConfigError(f"{p}: YAML nested too deeply") from None
    return from_dict(data, str(p))
