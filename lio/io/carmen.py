"""CARMEN laser logs (``.clf``, ``.log``; plain, ``.gz`` or ``.bz2``) as 2D inputs.

The classic 2D SLAM logs (Intel Research Lab, ACES, Freiburg 079, MIT CSAIL; the Radish and
Freiburg collections) are CARMEN text logs, one message per line, the message name first and
``ipc_timestamp ipc_hostname logger_timestamp`` last. What is read, and how it maps onto the
run's inputs (the same ``Inputs2D`` a LaserScan bag gives):

| log message | fields used | becomes |
|---|---|---|
| ``FLASER n r1..rn x y theta odom_x odom_y odom_theta`` | ranges, odometry pose, ``ipc_timestamp`` | one scan; its stamp is ``ipc_timestamp`` (the one relation files use) |
| ``ROBOTLASER1 type start fov res max acc mode n r1..rn m v1..vm lx ly lth rx ry rth ...`` | start angle, resolution, max range, ranges, robot pose | one scan (when the log has no FLASER) |
| ``RAWLASER1 type start fov res max acc mode n r1..rn m v1..vm`` | as ROBOTLASER1, without a pose | one scan (when the log has neither) |
| ``ODOM x y theta tv rv accel`` | pose | wheel odometry, when the scans carry no pose |
| ``PARAM robot_front_laser_max v`` | v | readings at or beyond it are "no return" |
| ``RLASER``, ``TRUEPOS``, ``SYNC``, ``NMEA-*``, others | | counted, not used |

- Beam angles of FLASER are not in the line; as GMapping's CARMEN reader does, they start at
  -90° and step 1° for 180 or 181 readings, 0.5° for 360 or 361, 0.25° for 540 or 541; any other
  count is spread over 180° (with a warning). ROBOTLASER1 and RAWLASER give their own.
- Maximum range: SICK scanners report "no return" as one saturated value (50.00 on ACES,
  81.83 on Intel, 81.91 on Freiburg 079 and MIT CSAIL). A value that is the log's largest and
  repeats is taken as that mark, as is ``robot_front_laser_max`` or a ROBOTLASER1's maximum
  range: readings at or beyond it are free rays to the usable range, not walls.
- Odometry: the robot's pose in each scan line (exact at the scan's stamp); ODOM lines only
  when the scans carry none. The laser's offset from the robot (FLASER's laser pose against
  its odometry pose, constant on a rigid mount) becomes ``slam2d.base_T_laser`` unless the
  config sets it.
"""

from __future__ import annotations

import bz2
import contextlib
import gzip
import io
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lio.errors import BagError

SCAN_MESSAGES = ("FLASER", "ROBOTLASER1", "RAWLASER1")  # in order of preference
KNOWN = {
    "FLASER", "RLASER", "ROBOTLASER1", "ROBOTLASER2", "RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4",
    "ODOM", "PARAM", "SYNC", "TRUEPOS", "POS", "NMEA-GGA", "NMEA-RMC", "GPS-GGA", "SONAR", "BUMPER",
}  # fmt: skip
SNIFF_BYTES = 65536
SATURATION_MIN_M = 20.0  # a SICK's "no return" value is its far limit (50, 80.99, 81.83, 81.91 m in these logs)
SATURATION_MIN_SHARE = 1e-3  # the largest value, repeated in at least this share of readings, marks "no return"
OFFSET_RIGID_M = 0.01  # a laser offset that varies more than this along the log is not a rigid mount


@dataclass
class LaserLine:
    """One scan line, as LaserScan-like fields (lio.slam2d.bag2d reads these names)."""

    ranges: np.ndarray
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    time_increment: float = 0.0


@dataclass
class CarmenLog:
    path: Path
    message: str  # the scan message used: FLASER, ROBOTLASER1 or RAWLASER1
    scans: list  # (stamp_ns, LaserLine)
    odom: list  # (stamp_ns, x, y, yaw) robot odometry
    odom_source: str | None  # "FLASER odometry pose", "ROBOTLASER1 robot pose", "ODOM"
    counts: Counter  # messages by name
    skipped: Counter  # scan lines not used, by reason
    params: dict
    base_T_laser: np.ndarray | None  # (x, y, yaw) of the laser in the robot frame, from the log
    warnings: list
    start_ns: int
    end_ns: int


def _open_text(path: Path):
    with open(path, "rb") as f:
        magic = f.read(3)
    # The text wrapper returned closes the binary stream with it.
    if magic[:2] == b"\x1f\x8b":
        raw = gzip.open(path, "rb")  # noqa: SIM115
    elif magic == b"BZh":
        raw = bz2.open(path, "rb")  # noqa: SIM115
    else:
        raw = open(path, "rb")  # noqa: SIM115
    return io.TextIOWrapper(raw, encoding="ascii", errors="replace", newline=None)


def is_carmen_log(path) -> bool:
    """A CARMEN text log (plain, gzip or bzip2): the first lines are CARMEN messages or the
    format comments CARMEN writes. Never raises for an unreadable file (False)."""
    p = Path(path)
    if not p.is_file():
        return False
    try:
        with _open_text(p) as f:
            head = f.read(SNIFF_BYTES)
    except (OSError, EOFError, ValueError):
        return False
    lines = [ln.strip() for ln in head.splitlines() if ln.strip()][:200]
    if not lines:
        return False
    hits = sum(ln.split()[0] in KNOWN for ln in lines)
    comments = sum(ln.startswith("# message") or ln.startswith("# CARMEN") for ln in lines)
    return hits + comments >= max(1, len(lines) // 2) and hits > 0


def flaser_angles(n: int) -> tuple[float, float, bool]:
    """(angle_min, angle_increment, known) of a FLASER line with ``n`` readings."""
    step = {180: 180, 181: 180, 360: 360, 361: 360, 540: 720, 541: 720}.get(n)
    if step is not None:
        return -math.pi / 2, math.pi / step, True
    return -math.pi / 2, math.pi / max(n - 1, 1), False


def _floats(tokens) -> np.ndarray:
    return np.asarray(tokens, dtype=np.float64)


def read_log(path, start_s: float | None = None, duration_s: float | None = None) -> CarmenLog:
    """Every scan and odometry pose of a CARMEN log (in the window, seconds from its first
    message); BagError when it has no scan message at all."""
    path = Path(path)
    counts: Counter = Counter()
    skipped: Counter = Counter()
    params: dict = {}
    lines: dict[str, list] = {m: [] for m in (*SCAN_MESSAGES, "ODOM")}
    first_ts = last_ts = None
    try:
        with _open_text(path) as f:
            for number, line in enumerate(f, 1):
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                name = tok[0]
                counts[name] += 1
                if name == "PARAM" and len(tok) >= 3:
                    params[tok[1]] = tok[2]
                elif name in lines:
                    lines[name].append((number, tok))
    except (OSError, EOFError, ValueError) as exc:
        raise BagError(f"{path}: not readable as a CARMEN log ({type(exc).__name__}: {exc})") from None
    message = next((m for m in SCAN_MESSAGES if lines[m]), None)
    if message is None:
        found = ", ".join(f"{n} {k}" for k, n in counts.most_common(6)) or "no message"
        raise BagError(f"{path}: a CARMEN log without laser scans (FLASER, ROBOTLASER1 or RAWLASER1); it holds {found}")
    warnings: list[str] = []
    parsed = []  # (ts, ranges, a0, inc, r_max_given, robot_pose or None, laser_pose or None)
    odd_counts: Counter = Counter()
    for _, tok in lines[message]:
        try:
            if message == "FLASER":
                n = int(tok[1])
                ranges = _floats(tok[2 : 2 + n])
                poses = _floats(tok[2 + n : 8 + n])
                ts = float(tok[8 + n])
                if len(ranges) != n or len(poses) != 6:
                    raise ValueError
                a0, inc, known = flaser_angles(n)
                if not known:
                    odd_counts[n] += 1
                parsed.append((ts, ranges, a0, inc, None, poses[3:6], poses[0:3]))
            else:
                a0, fov, inc, r_max = (float(v) for v in tok[2:6])
                n = int(tok[8])
                ranges = _floats(tok[9 : 9 + n])
                m = int(tok[9 + n])
                rest = tok[10 + n + m :]
                if message == "ROBOTLASER1":
                    laser, robot = _floats(rest[0:3]), _floats(rest[3:6])
                    ts = float(rest[11])
                else:
                    laser = robot = None
                    ts = float(rest[0])
                if len(ranges) != n:
                    raise ValueError
                parsed.append((ts, ranges, a0, inc, r_max, robot, laser))
        except (ValueError, IndexError):
            skipped["malformed_line"] += 1
            continue
    for n, k in sorted(odd_counts.items()):
        warnings.append(f"{k} FLASER line(s) with {n} readings: beam angles assumed spread over 180 degrees")
    if not parsed:
        raise BagError(f"{path}: none of its {len(lines[message])} {message} lines is readable (malformed)")
    stamps = np.array([p[0] for p in parsed])
    odom_lines = []
    for _, tok in lines["ODOM"]:
        try:
            odom_lines.append((float(tok[7]), *(float(v) for v in tok[1:4])))
        except (ValueError, IndexError):
            continue
    all_ts = np.concatenate([stamps, [o[0] for o in odom_lines]]) if odom_lines else stamps
    first_ts, last_ts = float(np.min(all_ts)), float(np.max(all_ts))
    t_lo = first_ts + (start_s or 0.0)
    t_hi = t_lo + duration_s if duration_s is not None else math.inf
    no_return_m = _no_return_mark(parsed, params) if message == "FLASER" else math.inf
    scans, odom = [], []
    offsets = []
    for ts, ranges, a0, inc, r_max_given, robot, laser in parsed:
        if not (t_lo <= ts <= t_hi):
            continue
        r_max = no_return_m if r_max_given is None else min(r_max_given, no_return_m)
        line = LaserLine(ranges.astype(np.float32), a0, inc, 0.0, float(r_max))
        stamp_ns = int(round(ts * 1e9))
        scans.append((stamp_ns, line))
        if robot is not None and np.all(np.isfinite(robot)):
            odom.append((stamp_ns, float(robot[0]), float(robot[1]), float(robot[2])))
            if laser is not None and np.all(np.isfinite(laser)):
                offsets.append(_offset(robot, laser))
    if scans:
        fixed_ns, moved, worst_s = monotone_stamps(np.array([t for t, _ in scans], dtype=np.int64))
        if moved:
            warnings.append(
                f"{moved} scan(s) carry an ipc_timestamp out of order with their neighbours (up to {worst_s:.2f} s; "
                "the receive times of a busy logger): the scans are kept in the log's order and those stamps "
                "placed between their neighbours'"
            )
            remap = {int(a): int(b) for (a, _), b in zip(scans, fixed_ns)}
            scans = [(int(b), line) for (_, line), b in zip(scans, fixed_ns)]
            odom = [(remap[t], x, y, th) for t, x, y, th in odom]
    source = f"{message} odometry pose" if message == "FLASER" else f"{message} robot pose"
    if len(odom) < 2:
        odom = [(int(round(t * 1e9)), x, y, th) for t, x, y, th in odom_lines if t_lo <= t <= t_hi]
        source = "ODOM" if len(odom) >= 2 else None
    base_T_laser = None
    if offsets:
        off = np.asarray(offsets)
        med = np.median(off, axis=0)
        if np.max(np.hypot(off[:, 0] - med[0], off[:, 1] - med[1])) <= OFFSET_RIGID_M:
            base_T_laser = med
        else:
            warnings.append(
                f"the laser pose in the {message} lines is not at a fixed offset from the odometry pose (corrected "
                "poses?): the laser's offset on the robot is not known from the log; set slam2d.base_T_laser"
            )
    return CarmenLog(
        path=path,
        message=message,
        scans=scans,
        odom=odom,
        odom_source=source,
        counts=counts,
        skipped=skipped,
        params=params,
        base_T_laser=base_T_laser,
        warnings=warnings,
        start_ns=int(round(first_ts * 1e9)),
        end_ns=int(round(last_ts * 1e9)),
    )


def monotone_stamps(stamps_ns: np.ndarray) -> tuple[np.ndarray, int, float]:
    """Strictly increasing stamps for scans in the log's order: a stamp out of order with its
    neighbours (one scan stamped late, or early) is placed midway between them; any still not
    increasing after that moves 1 µs past the previous one. Returns (stamps, how many moved,
    the largest move in s)."""
    t = np.asarray(stamps_ns, dtype=np.int64).copy()
    original = t.copy()
    for _ in range(3):
        bad = np.flatnonzero(t[1:] <= t[:-1])
        if not len(bad):
            break
        for k in bad:  # t[k] >= t[k + 1]
            before = t[k - 1] if k > 0 else None
            after = t[k + 2] if k + 2 < len(t) else None
            if before is not None and before < t[k + 1]:
                t[k] = (before + t[k + 1]) // 2  # t[k] was late
            elif after is not None and t[k] < after:
                t[k + 1] = (t[k] + after) // 2  # t[k + 1] was early
    for k in range(1, len(t)):
        if t[k] <= t[k - 1]:
            t[k] = t[k - 1] + 1000
    moved = t != original
    worst = float(np.abs(t - original).max()) * 1e-9 if moved.any() else 0.0
    return t, int(moved.sum()), worst


def _offset(robot: np.ndarray, laser: np.ndarray) -> tuple[float, float, float]:
    """The laser's pose (x, y, yaw) in the robot frame, from both in the odometry frame."""
    dx, dy = laser[0] - robot[0], laser[1] - robot[1]
    c, s = math.cos(robot[2]), math.sin(robot[2])
    dyaw = math.atan2(math.sin(laser[2] - robot[2]), math.cos(laser[2] - robot[2]))
    return c * dx + s * dy, -s * dx + c * dy, dyaw


def _no_return_mark(parsed, params: dict) -> float:
    """The range at and beyond which a FLASER reading means "no return" (see the module
    docstring): ``robot_front_laser_max``, or the log's largest reading when it is a far one
    (SATURATION_MIN_M) repeated in many readings; else just past the largest reading."""
    with contextlib.suppress(KeyError, ValueError):
        given = float(params["robot_front_laser_max"])
        if given > 0 and math.isfinite(given):
            return given
    every = np.concatenate([p[1] for p in parsed])
    every = every[np.isfinite(every)]
    if not len(every):
        return math.inf
    top = float(every.max())
    saturated = top >= SATURATION_MIN_M and np.count_nonzero(every >= top - 1e-6) >= SATURATION_MIN_SHARE * len(every)
    return top if saturated else math.nextafter(top, math.inf)
