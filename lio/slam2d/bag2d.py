"""Read a 2D bag: sensor_msgs/LaserScan, nav_msgs/Odometry (wheels) and the IMU's yaw rate.

LaserScans are small (a few kB), so the whole bag's scans are held as arrays. Ranges keep
REP 117's meaning: NaN is an invalid beam, +inf "no return within range_max" (a free ray),
-inf "too close" (invalid); a range at or below range_min is invalid (drivers publish 0 for
a dropout). A scan whose beam angles cannot be computed (angle_increment 0 or not finite), or
with no valid beam, is skipped and counted by reason; a bag where no scan is usable is an
error that says why.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lio.commands import validate
from lio.config import Topics
from lio.errors import NothingMapped, TopicError
from lio.io.bag import IMU, LASERSCAN, ODOMETRY, laser_topic, match_topic, open_source, ros_stamp_ns

MAX_BEAMS = 100_000


@dataclass
class Inputs2D:
    """What the 2D methods read from a bag. Stamps are header stamps (ns)."""

    bag_path: Path
    scan_topic: str
    frame_id: str
    stamps_ns: np.ndarray  # (S,)
    ranges: np.ndarray  # (S, B) float32, NaN-padded when scans differ in beam count
    angle_min: np.ndarray  # (S,) rad
    angle_inc: np.ndarray  # (S,) rad
    range_min: np.ndarray  # (S,) m
    range_max: np.ndarray  # (S,) m
    time_increment: np.ndarray  # (S,) s between beams; 0 for a laser that measures all beams at once
    angles: np.ndarray  # (S, B) rad, beam angles in the laser frame (after deskew: of the deskewed points)
    deskewed: int = 0  # scans whose beams were moved to the first beam's time
    odom_topic: str | None = None
    odom_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    T_odom_base: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (N, 3) x, y, yaw
    imu_topic: str | None = None
    imu_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    gyro_z: np.ndarray = field(default_factory=lambda: np.zeros(0))  # rad/s about the base's up axis
    scans_read: int = 0
    skipped: dict = field(default_factory=dict)  # reason -> scans
    beams: dict = field(default_factory=dict)  # beam counts by kind over the used scans
    warnings: list = field(default_factory=list)
    bag_start_ns: int = 0
    bag_end_ns: int = 0
    base_T_laser_log: np.ndarray | None = None  # (x, y, yaw) of the laser on the robot, as a CARMEN log gives it
    odom_at_scans: bool = False  # the odometry comes with each scan (a CARMEN log): exact at the scan stamps

    @property
    def has_odometry(self) -> bool:
        return len(self.odom_stamps_ns) >= 2

    @property
    def has_imu(self) -> bool:
        return len(self.imu_stamps_ns) >= 2

    @property
    def duration_s(self) -> float:
        return (int(self.stamps_ns[-1]) - int(self.stamps_ns[0])) * 1e-9 if len(self.stamps_ns) else 0.0


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _optional_topic(topics: dict, wanted: str, msgtype: str, key: str) -> tuple[str | None, str | None]:
    """(topic, warning): the configured topic, else the bag's only one of that type."""
    name = match_topic(wanted, topics)
    if name is not None:
        if topics[name][0] != msgtype:
            raise TopicError(f"topic '{name}' ({key}) has type {topics[name][0]}, expected {msgtype}")
        return name, None
    of_type = sorted(t for t, (typ, _) in topics.items() if typ == msgtype)
    if len(of_type) == 1:
        return of_type[0], f"{key} '{wanted}' is not in the bag: using its only {msgtype} topic '{of_type[0]}'"
    return None, f"{key} '{wanted}' is not in the bag ({msgtype} topics: {of_type or 'none'})"


def read_inputs(path: str | Path, topics: Topics, start_s: float | None = None, duration_s: float | None = None):
    """Every LaserScan, wheel odometry pose and IMU yaw rate in the window, checked; a CARMEN
    log (lio.io.carmen) gives the same inputs from its laser and odometry lines."""
    path = Path(path)
    from lio.io import carmen

    if carmen.is_carmen_log(path):
        return _read_carmen(path, start_s, duration_s)
    src = open_source(path)
    try:
        scan_topic = laser_topic(src.topics, topics.pointcloud)
        if scan_topic is None:
            scans = sorted(t for t, (typ, _) in src.topics.items() if typ == LASERSCAN)
            raise TopicError(
                f"LiDAR topic '{topics.pointcloud}' is not a LaserScan topic of {path}; LaserScan topics in the "
                f"bag: {scans or 'none'} (set topics.pointcloud to one of them)"
            )
        warnings: list[str] = []
        odom_topic, note = _optional_topic(src.topics, topics.wheel_odom, ODOMETRY, "topics.wheel_odom")
        if note:
            warnings.append(note + ("" if odom_topic else "; mapping from the scans alone"))
        imu_topic, note = _optional_topic(src.topics, topics.imu, IMU, "topics.imu")
        if note and imu_topic:
            warnings.append(note)
        bag_s = max(src.end_ns - src.start_ns, 0) * 1e-9
        validate.window(start_s, duration_s, bag_s)
        start_ns = src.start_ns + int((start_s or 0.0) * 1e9)
        # A duration past the bag's end reads to the end (and 1e308 s would not fit in nanoseconds).
        stop_ns = start_ns + int(duration_s * 1e9) + 1 if duration_s is not None and duration_s <= bag_s else None
        names = [t for t in (scan_topic, odom_topic, imu_topic) if t is not None]
        scans, odom, imu = [], [], []
        skipped: Counter = Counter()
        frame_id = ""
        ros1 = src.storage == "ros1"
        for topic, msgtype, record_ns, data in src.raw(names, start_ns, stop_ns):
            fast = _ros1_fields(data, topic == odom_topic) if ros1 and topic != scan_topic else None
            if fast is not None:
                stamp_ns = fast[0] or int(record_ns)
                (odom if topic == odom_topic else imu).append((stamp_ns, *fast[1:]))
                continue
            try:
                msg = src.deserialize(data, msgtype)
            except Exception:  # noqa: BLE001 - rosbags raises several types for a corrupt message
                if topic == scan_topic:
                    skipped["undecodable"] += 1
                continue
            stamp_ns = ros_stamp_ns(msg.header, record_ns)
            if topic == scan_topic:
                frame_id = frame_id or str(msg.header.frame_id)
                scans.append((stamp_ns, msg))
            elif topic == odom_topic:
                p, q = msg.pose.pose.position, msg.pose.pose.orientation
                pose = (float(p.x), float(p.y), _yaw(q))
                if all(math.isfinite(v) for v in pose):
                    odom.append((stamp_ns, *pose))
            else:
                w, a = msg.angular_velocity, msg.linear_acceleration
                if math.isfinite(w.z) and math.isfinite(a.z):
                    imu.append((stamp_ns, float(w.z), float(msg.angular_velocity_covariance[0]), float(a.z)))
        read_error = src.read_error
        bag_start_ns, bag_end_ns = src.start_ns, src.end_ns
    finally:
        src.close()
    if read_error:
        warnings.append(f"the bag is not readable to its end ({read_error}); used what came before")
    inputs = _scan_arrays(path, scan_topic, frame_id, scans, skipped, warnings, odom_topic, odom)
    inputs.bag_start_ns, inputs.bag_end_ns = bag_start_ns, bag_end_ns
    if imu_topic and len(imu) >= 2:
        _use_gyro(inputs, imu_topic, imu)
    return inputs


def _read_carmen(path: Path, start_s: float | None, duration_s: float | None) -> Inputs2D:
    from lio.io import carmen

    whole = carmen.read_log(path)
    validate.window(start_s, duration_s, max(whole.end_ns - whole.start_ns, 0) * 1e-9)
    got = whole if start_s is None and duration_s is None else carmen.read_log(path, start_s, duration_s)
    skipped = Counter(got.skipped)
    inputs = _scan_arrays(path, got.message, "laser", got.scans, skipped, list(got.warnings), got.odom_source, got.odom)
    inputs.bag_start_ns, inputs.bag_end_ns = got.start_ns, got.end_ns
    inputs.base_T_laser_log = got.base_T_laser
    inputs.odom_at_scans = got.odom_source is not None and got.odom_source != "ODOM"
    return inputs


def adopt_log_extrinsic(inputs: Inputs2D, cfg) -> None:
    """A CARMEN log says where its laser sits on the robot: that becomes slam2d.base_T_laser
    unless the config sets it (then a disagreement is a warning)."""
    log_T = inputs.base_T_laser_log
    if log_T is None:
        return
    shown = f"[{log_T[0]:.3f}, {log_T[1]:.3f}, {log_T[2]:.4f}]"
    if "base_T_laser" not in cfg.slam2d.model_fields_set:
        cfg.slam2d.base_T_laser = [float(v) for v in log_T]
        if np.any(np.abs(log_T) > 1e-6):
            inputs.warnings.append(f"slam2d.base_T_laser {shown} from the log (its laser pose against its odometry)")
    elif np.hypot(*(np.asarray(cfg.slam2d.base_T_laser[:2]) - log_T[:2])) > 0.01:
        inputs.warnings.append(
            f"slam2d.base_T_laser {cfg.slam2d.base_T_laser} differs from the log's laser offset {shown}; the config's is used"
        )


UPSIDE_DOWN_ACC_Z = -5.0  # m/s^2: gravity's reaction along -z, an IMU mounted upside down


def _use_gyro(inputs: Inputs2D, topic: str, imu: list) -> None:
    """The IMU's yaw rate, unless it has none: REP 145's covariance[0] = -1 ("no data"), or a
    rate that never changes (a driver that fills in zeros)."""
    imu = sorted(imu, key=lambda row: row[0])  # stamps stay int: float64 ns lose digits
    arr = np.asarray(imu, dtype=np.float64)
    if np.mean(arr[:, 2] < 0) > 0.5 or np.ptp(arr[:, 1]) == 0.0:
        inputs.warnings.append(
            f"IMU '{topic}' has no angular velocity (covariance -1, or a constant rate): rotation from the wheels"
        )
        return
    inputs.imu_topic = topic
    inputs.imu_stamps_ns = np.asarray([row[0] for row in imu], dtype=np.int64)
    # Upside down, gravity's reaction is along -z and the yaw rate changes sign. An IMU that
    # removes gravity (median near 0) is taken as upright.
    inputs.gyro_z = arr[:, 1] * (-1.0 if np.median(arr[:, 3]) < UPSIDE_DOWN_ACC_Z else 1.0)


_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<II")
# from orientation: angular_velocity.z, angular_velocity_covariance[0], linear_acceleration.z
_IMU_GYR_Z_ACC_Z = struct.Struct("<120xdd80xd")
_ODOM_POSE = struct.Struct("<7d")  # position x, y, z, orientation x, y, z, w
IMU_TAIL_BYTES = 296  # orientation, angular velocity, linear acceleration and their covariances
ODOM_TAIL_BYTES = 680  # pose with covariance, twist with covariance


def _ros1_fields(data: bytes, odometry: bool):
    """(stamp_ns, ...) of a ROS1 Imu (gyro z, acc z) or Odometry (x, y, yaw) read from its
    bytes at their fixed offsets, or None when the sizes do not add up (then it is decoded)."""
    try:
        sec, nsec = _STAMP.unpack_from(data, 4)
        h = 16 + _U32.unpack_from(data, 12)[0]
        if odometry:
            h += 4 + _U32.unpack_from(data, h)[0]
            if len(data) != h + ODOM_TAIL_BYTES:
                return None
            x, y, _, qx, qy, qz, qw = _ODOM_POSE.unpack_from(data, h)
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            values = (x, y, yaw)
        else:
            if len(data) != h + IMU_TAIL_BYTES:
                return None
            values = _IMU_GYR_Z_ACC_Z.unpack_from(data, h)
    except struct.error:
        return None
    if not all(math.isfinite(v) for v in values):
        return None
    return (sec * 1_000_000_000 + nsec, *values)


def _scan_arrays(path, scan_topic, frame_id, scans, skipped: Counter, warnings, odom_topic, odom) -> Inputs2D:
    n_read = len(scans) + skipped["undecodable"]
    if not scans and not skipped:
        raise NothingMapped(
            f"{path}: no LaserScan message on '{scan_topic}' in the part of the bag read"
            + (f" (the bag has wheel odometry on '{odom_topic}', but a map needs scans)" if odom else "")
            + "; check --start/--duration and that the recording includes the laser"
        )
    kept, last_ns = [], None
    for stamp_ns, msg in sorted(scans, key=lambda s: s[0]):
        inc, a0 = float(msg.angle_increment), float(msg.angle_min)
        r_min, r_max = float(msg.range_min), float(msg.range_max)
        ranges = np.asarray(msg.ranges, dtype=np.float32)
        if not (math.isfinite(inc) and inc != 0.0 and math.isfinite(a0)):
            skipped["angle_increment_invalid"] += 1
        elif len(ranges) == 0 or len(ranges) > MAX_BEAMS:
            skipped["no_beams"] += 1
        elif not (math.isfinite(r_max) and r_max > 0.0 and math.isfinite(r_min) and r_min < r_max):
            skipped["range_limits_invalid"] += 1
        elif not np.any((ranges > max(r_min, 0.0)) & ~np.isnan(ranges)):
            skipped["no_valid_ranges"] += 1
        elif last_ns is not None and stamp_ns <= last_ns:
            skipped["stamp_not_increasing"] += 1
        else:
            t_inc = float(msg.time_increment) if math.isfinite(msg.time_increment) and msg.time_increment > 0 else 0.0
            kept.append((stamp_ns, ranges, a0, inc, max(r_min, 0.0), r_max, t_inc))
            last_ns = stamp_ns
    if not kept:
        raise NothingMapped(_why_nothing(path, scan_topic, n_read, skipped))
    width = max(len(k[1]) for k in kept)
    ranges = np.full((len(kept), width), np.nan, dtype=np.float32)
    for i, k in enumerate(kept):
        ranges[i, : len(k[1])] = k[1]
    r_min = np.asarray([k[4] for k in kept])
    r_max = np.asarray([k[5] for k in kept])
    n_beams = int(sum(len(k[1]) for k in kept))
    nan = int(np.isnan(ranges).sum()) - (ranges.size - n_beams)
    no_return = int(np.isposinf(ranges).sum() + (np.isfinite(ranges) & (ranges >= r_max[:, None])).sum())
    too_close = int((np.isneginf(ranges) | (ranges <= r_min[:, None])).sum())
    beams = {"total": n_beams, "nan": nan, "no_return": no_return, "too_close_or_dropout": too_close}
    beams["valid"] = n_beams - nan - no_return - too_close
    if nan > 0.5 * n_beams:
        warnings.append(f"{nan} of {n_beams} beams on '{scan_topic}' are NaN (invalid): the map rests on few beams")
    for reason, n in sorted(skipped.items()):
        warnings.append(f"{n} LaserScan message(s) skipped: {_REASONS[reason]}")
    inputs = Inputs2D(
        bag_path=Path(path),
        scan_topic=scan_topic,
        frame_id=frame_id,
        stamps_ns=np.asarray([k[0] for k in kept], dtype=np.int64),
        ranges=ranges,
        angle_min=np.asarray([k[2] for k in kept]),
        angle_inc=np.asarray([k[3] for k in kept]),
        range_min=r_min,
        range_max=r_max,
        time_increment=np.asarray([k[6] for k in kept]),
        angles=np.asarray([k[2] for k in kept])[:, None] + np.asarray([k[3] for k in kept])[:, None] * np.arange(width),
        scans_read=n_read,
        skipped=dict(sorted(skipped.items())),
        beams=beams,
        warnings=warnings,
    )
    if odom_topic and len(odom) >= 2:
        arr = np.asarray(sorted(odom, key=lambda o: o[0]), dtype=object)
        stamps = arr[:, 0].astype(np.int64)
        keep = np.concatenate([[True], np.diff(stamps) > 0])
        inputs.odom_topic = odom_topic
        inputs.odom_stamps_ns = stamps[keep]
        inputs.T_odom_base = arr[keep, 1:].astype(np.float64)
        _mend_odometry(inputs)
    elif odom_topic:
        warnings.append(f"wheel odometry '{odom_topic}' has fewer than 2 usable messages: not used")
    return inputs


# Wheel odometry beyond these is a reset or a fault, not motion: a robot's base neither moves
# 30 m/s nor turns 20 rad/s, and no odometry frame is 10,000 km across.
MAX_ODOM_SPEED_M_S = 30.0
MAX_ODOM_YAW_RATE_RAD_S = 20.0
MAX_ODOM_POSITION_M = 1e7
# Odometry stamped by receive time bunches (Intel's log has scans 1 ms apart): a speed is judged
# over at least this long.
MIN_ODOM_DT_S = 0.05


def _mend_odometry(inputs: Inputs2D) -> None:
    """Odometry messages at absurd positions are dropped, and a jump between two messages (a
    reset, a fault) is taken out: the poses after it are moved so that the jump's interval has
    no motion, and scan matching alone bridges it. Both are counted in the warnings."""
    from lio.slam2d import pose2

    T = inputs.T_odom_base
    sane = np.abs(T[:, :2]).max(axis=1) <= MAX_ODOM_POSITION_M
    if not sane.all():
        inputs.warnings.append(
            f"{int((~sane).sum())} wheel odometry messages at positions beyond {MAX_ODOM_POSITION_M:.0e} m dropped"
        )
        inputs.odom_stamps_ns, T = inputs.odom_stamps_ns[sane], T[sane]
    if len(T) < 2:
        inputs.odom_topic, inputs.odom_stamps_ns, inputs.T_odom_base = None, np.zeros(0, np.int64), np.zeros((0, 3))
        inputs.warnings.append("wheel odometry has fewer than 2 usable messages: not used")
        return
    dt_s = np.maximum(np.diff(inputs.odom_stamps_ns) * 1e-9, MIN_ODOM_DT_S)
    inc = pose2.between(T[:-1], T[1:])
    jumps = np.flatnonzero(
        (np.hypot(inc[:, 0], inc[:, 1]) > MAX_ODOM_SPEED_M_S * dt_s)
        | (np.abs(inc[:, 2]) > MAX_ODOM_YAW_RATE_RAD_S * dt_s)
    )
    if len(jumps):
        inc[jumps] = 0.0
        mended = np.zeros_like(T)
        mended[0] = T[0]
        for k in range(1, len(T)):
            mended[k] = pose2.compose(mended[k - 1], inc[k - 1])
        T = mended
        inputs.warnings.append(
            f"wheel odometry jumps {len(jumps)} times (faster than {MAX_ODOM_SPEED_M_S:g} m/s or "
            f"{MAX_ODOM_YAW_RATE_RAD_S:g} rad/s: a reset?); those intervals are bridged by scan matching alone"
        )
    inputs.T_odom_base = T


_REASONS = {
    "undecodable": "not decodable (corrupt message)",
    "angle_increment_invalid": "angle_increment is 0 or not finite, so the beams' angles are unknown",
    "no_beams": "no ranges, or more than 100000",
    "range_limits_invalid": "range_min/range_max not finite or range_max <= range_min",
    "no_valid_ranges": "every range NaN, -inf or below range_min",
    "stamp_not_increasing": "header stamp not after the previous scan's (duplicate or out of order)",
}


def _why_nothing(path, topic: str, n_read: int, skipped: Counter) -> str:
    reasons = "; ".join(f"{n} {_REASONS[r]}" for r, n in sorted(skipped.items(), key=lambda kv: -kv[1]))
    fix = ""
    if "angle_increment_invalid" in skipped:
        fix = "; the laser driver's angle settings are broken: fix them (angle_increment = field of view / beams)"
    elif "no_valid_ranges" in skipped:
        fix = "; check the driver's range_min/range_max and that the laser was running"
    return f"{path}: none of the {n_read} LaserScan messages on '{topic}' is usable ({reasons}){fix}"
