"""sensor_msgs/PointCloud2 → ``Scan``, vectorised with numpy structured dtypes.

Drivers disagree on the per-point fields: Velodyne sends ``time`` (f32 s, relative), Ouster
``t`` (u32 ns, relative), Hesai and RoboSense ``timestamp`` (f64 s, absolute), kitti2bag only
x y z [intensity]. Whatever is missing is computed (ring from elevation, time from azimuth)
and named in ``Scan.filled`` so later stages and the run report know it was not measured.
"""

from __future__ import annotations

import logging

import numpy as np

from lio.config import Sensor
from lio.errors import LayoutError
from lio.io import _pointcloud as _kernels
from lio.io.records import Scan

log = logging.getLogger("lio")

# PointField datatype code -> (numpy little-endian type, short name for messages).
_DATATYPES = {
    1: ("<i1", "i8"),
    2: ("<u1", "u8"),
    3: ("<i2", "i16"),
    4: ("<u2", "u16"),
    5: ("<i4", "i32"),
    6: ("<u4", "u32"),
    7: ("<f4", "f32"),
    8: ("<f8", "f64"),
}
INTENSITY_NAMES = ("intensity", "i")
RING_NAMES = ("ring", "channel", "line", "laser_id")
TIME_NAMES = ("time", "t", "timestamp", "offset_time")


class DecodeStats:
    """What decoding found over one run: counts per reason, warnings given once, and the
    values measured from the data (field of view, spin) instead of written into the config.

    One instance per run (the bag reader owns it), so a second run in the same process warns
    again and starts from the configured sensor.
    """

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet  # checks before the run: warnings kept, not logged (the run logs them)
        self.counts: dict[str, int] = {}
        self.warnings: list[str] = []
        self._warned: set[str] = set()
        self.vertical_fov_deg: tuple[float, float] | None = None  # measured when the configured one is wrong
        self.deskew: tuple[str, str] | None = None  # (point times used: time/azimuth/off, why), at the first scan

    def count(self, reason: str, n: int = 1) -> None:
        if n:
            self.counts[reason] = self.counts.get(reason, 0) + int(n)

    def warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(message)
            if not self.quiet:
                log.warning(message)

    def measured(self) -> dict:
        out = {}
        if self.vertical_fov_deg is not None:
            out["vertical_fov_deg"] = [round(v, 3) for v in self.vertical_fov_deg]
        return out

    def chose_deskew(self, used: str, why: str) -> None:
        """The deskew mode of the run, kept at its first scan (the report and run.log say it)."""
        if self.deskew is None:
            self.deskew = (used, why)


def describe_fields(msg) -> str:
    """'x:f32@0, y:f32@4, ...' for messages a user reads."""
    return (
        ", ".join(
            f"{f.name}:{_DATATYPES.get(f.datatype, (None, f'type{f.datatype}'))[1]}@{f.offset}" for f in msg.fields
        )
        or "(none)"
    )


def _layout_error(msg, reason: str) -> LayoutError:
    return LayoutError(
        f"PointCloud2 layout not readable: {reason}; fields [{describe_fields(msg)}], "
        f"point_step={msg.point_step}, row_step={msg.row_step}, width={msg.width}, height={msg.height}, "
        f"data={len(msg.data)} bytes"
    )


def _pick(names: tuple[str, ...], available: dict) -> str | None:
    return next((n for n in names if n in available), None)


def read_points(msg) -> tuple[np.ndarray, dict[str, str]]:
    """Structured array (width*height,) of the fields we use, and role -> field name."""
    if msg.is_bigendian:
        raise _layout_error(msg, "big-endian data is not supported")
    by_name = {}
    for f in msg.fields:
        by_name.setdefault(f.name, f)  # a repeated name: the first one wins
    roles = {"x": "x", "y": "y", "z": "z"}
    if not all(k in by_name for k in roles):
        raise _layout_error(msg, "no x, y, z fields")
    for role, names in (("intensity", INTENSITY_NAMES), ("ring", RING_NAMES), ("time", TIME_NAMES)):
        name = _pick(names, by_name)
        if name is not None:
            roles[role] = name
    point_step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    formats, offsets = [], []
    for name in roles.values():
        f = by_name[name]
        if f.datatype not in _DATATYPES:
            raise _layout_error(msg, f"field '{name}' has unsupported datatype {f.datatype}")
        np_type = _DATATYPES[f.datatype][0]
        if f.offset < 0 or f.offset + np.dtype(np_type).itemsize > point_step:
            raise _layout_error(msg, f"field '{name}' does not fit in point_step {point_step}")
        formats.append(np_type)
        offsets.append(int(f.offset))
    dtype = np.dtype({"names": list(roles), "formats": formats, "offsets": offsets, "itemsize": point_step})
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    row_bytes = width * point_step
    if width < 0 or height < 0 or len(data) != int(msg.row_step) * height or int(msg.row_step) < row_bytes:
        raise _layout_error(msg, "data length does not match row_step*height with row_step >= width*point_step")
    if width * height == 0:
        return np.zeros(0, dtype=dtype), roles
    if int(msg.row_step) != row_bytes:  # rows padded at their end: cut the padding off
        data = np.ascontiguousarray(data.reshape(height, int(msg.row_step))[:, :row_bytes]).reshape(-1)
    return np.frombuffer(np.ascontiguousarray(data), dtype=dtype, count=width * height), roles


def relative_time_s(raw: np.ndarray, stamp_ns: int) -> np.ndarray:
    """Per-point time relative to the header stamp, from any driver's time field (float64 s)."""
    if raw.dtype.kind in "iu":
        return raw.astype(np.float64) * 1e-9  # integer times are nanoseconds (Ouster t, Livox offset_time)
    t = raw.astype(np.float64)
    # Relative times stay within one scan period (< 1 s). Larger values are absolute ROS times
    # (Hesai, RoboSense): subtract the stamp in two parts to keep float64 precision.
    if _is_absolute(t, stamp_ns):
        sec, nsec = divmod(int(stamp_ns), 10**9)
        return (t - sec) - nsec * 1e-9
    return t


FOV_MARGIN_DEG = 1.0
FOV_OUTSIDE_MAX = 0.02  # share of points beyond the configured vertical FOV that means it is wrong
POINT_TIME_MAX_OFFSET_S = 1.0  # point times further from the header stamp are on another clock


def _checked_times(t_rel_s: np.ndarray, stats: DecodeStats) -> np.ndarray | None:
    """Point times that can serve for deskew, or None (that scan is not deskewed)."""
    if len(t_rel_s) == 0:
        return t_rel_s
    lo, hi = float(np.min(t_rel_s)), float(np.max(t_rel_s))
    too_few = len(t_rel_s) < 10  # a handful of points may well share one time
    if (hi - lo <= 0.0 and not too_few) or hi - lo > POINT_TIME_MAX_OFFSET_S:
        stats.count("scans_time_field_unusable")
        stats.warn_once(
            "time_span", f"per-point times span {hi - lo:.3g} s, not one sweep: such scans are not deskewed"
        )
        return None
    if abs(float(np.median(t_rel_s))) > POINT_TIME_MAX_OFFSET_S:
        # PTP or GPS time on the LiDAR, UTC on the header (or the reverse): keep the spacing.
        stats.warn_once(
            "time_offset",
            f"per-point times lie {float(np.median(t_rel_s)):.1f} s from the header stamp "
            "(another clock?): measured from the scan's first point instead",
        )
        return t_rel_s - lo
    return t_rel_s


def rings_from_elevation(xyz: np.ndarray, sensor: Sensor, stats: DecodeStats | None = None) -> np.ndarray:
    """Beam index from each point's elevation: nearest of beam_angles_deg, else N_SCAN even steps.

    Without beam angles the rings span the configured vertical field of view; when most points
    lie outside it (LIO-SAM's params.yaml has no field of view, and an HDL-64E spans -24.8..+2
    deg), the field of view is measured from the first such scan and kept in ``stats`` for the
    rest of the run (the report and the run's config.yaml show it). The config is not changed.

    The answer is that of ``elevation_deg`` put through the rule (nearest beam, or rounding to
    a step), point for point; ``_by_elevation`` finds it without an arctangent per point.
    """
    xyz = np.asarray(xyz)
    if sensor.beam_angles_deg is not None:
        angles = np.asarray(sensor.beam_angles_deg, dtype=np.float64)
        order = np.argsort(angles)
        sorted_angles = angles[order]
        mids = 0.5 * (sorted_angles[1:] + sorted_angles[:-1])
        nearest = _by_elevation(xyz, mids, lambda elev: np.searchsorted(mids, elev))
        return order[nearest].astype(np.uint16)
    measured_before = stats is not None and stats.vertical_fov_deg is not None
    lo, hi = stats.vertical_fov_deg if measured_before else sensor.vertical_fov_deg
    if not measured_before and len(xyz) >= 100:
        # The field-of-view check and the rings in one pass (0.55 ms a 120k-point scan less).
        band = np.array([lo - FOV_MARGIN_DEG, hi + FOV_MARGIN_DEG])
        count = _by_elevation(xyz, *_band_and_rings(band, lo, hi, sensor.n_scan))
        n_outside = np.count_nonzero(count == 0) + np.count_nonzero(count == sensor.n_scan + 1)
        outside = n_outside / len(count)
        if outside <= FOV_OUTSIDE_MAX:
            ring_of_count = np.concatenate([[0], np.arange(sensor.n_scan), [sensor.n_scan - 1]]).astype(np.uint16)
            return ring_of_count[count]
        measured = tuple(float(v) for v in np.percentile(elevation_deg(xyz), [0.05, 99.95]))
        if measured[1] > measured[0]:
            lo, hi = measured
            if stats is not None:
                stats.vertical_fov_deg = (lo, hi)
                stats.warn_once(
                    "fov",
                    f"{100 * outside:.0f} % of points lie outside vertical_fov_deg "
                    f"{list(sensor.vertical_fov_deg)}: using [{lo:.1f}, {hi:.1f}] measured from the "
                    "first scan (set sensor.vertical_fov_deg or beam_angles_deg to fix it)",
                )
    return _by_elevation(xyz, *_rings(lo, hi, sensor.n_scan)).astype(np.uint16)


def _rings(lo: float, hi: float, n_scan: int):
    """(bounds, exact) for ``_by_elevation``: N_SCAN even steps over [lo, hi] degrees, the
    nearest step's ring; ring k+1 starts half a step above ring k's angle."""
    step = (hi - lo) / max(n_scan - 1, 1)

    def ring_of(elev: np.ndarray) -> np.ndarray:
        return np.clip(np.rint((elev - lo) / step), 0, n_scan - 1)

    return lo + (np.arange(max(n_scan - 1, 0)) + 0.5) * step, ring_of


def _band_and_rings(band: np.ndarray, lo: float, hi: float, n_scan: int):
    """(bounds, exact) for ``_by_elevation`` that answer the field-of-view check and the rings
    in one pass: the band's two bounds around the rings' (which lie inside it). A point's count
    is 0 below the band, N_SCAN + 1 above it, and its ring + 1 inside."""
    steps_up, ring_of = _rings(lo, hi, n_scan)

    def exact(elev: np.ndarray) -> np.ndarray:
        return (elev >= band[0]) + ring_of(elev) + (elev > band[1])

    return np.concatenate([band[:1], steps_up, band[1:]]), exact


def elevation_deg(xyz: np.ndarray) -> np.ndarray:
    """Each point's elevation above the sensor's xy plane, degrees."""
    xyz = np.asarray(xyz, dtype=np.float64)
    return np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))


# A point whose elevation lies this close to a bound (in tan(elevation), scaled by its slope
# 1 + tan^2) gets the exact elevation: about 6e-9 degrees, far above the rounding of either.
_ELEVATION_TAN_MARGIN = 1e-10


def _by_elevation(xyz: np.ndarray, bounds_deg: np.ndarray, exact) -> np.ndarray:
    """For each point, how many of the ascending ``bounds_deg`` lie below its elevation, as
    ``exact(elevation_deg(xyz))`` says it (which must count the bounds below, up to what it
    does at a bound itself).

    Elevation and tan(elevation) rise together, so comparing z / hypot(x, y) with the bounds'
    tangents counts the same bounds. The few points that lie within a hair of a bound, where
    rounding could decide, are given to ``exact`` instead: the result is ``exact``'s, point for
    point, at the cost of a division instead of an arctangent.
    """
    bounds_deg = np.asarray(bounds_deg, dtype=np.float64)
    with np.errstate(over="ignore"):
        tan_bounds = np.tan(np.radians(np.clip(bounds_deg, -90.0, 90.0)))
    tan_bounds[bounds_deg >= 90.0] = np.inf
    tan_bounds[bounds_deg <= -90.0] = -np.inf
    count, unsure = _kernels.count_below(np.ascontiguousarray(_real(xyz)), tan_bounds, _ELEVATION_TAN_MARGIN)
    if unsure.any():
        where = np.flatnonzero(unsure)
        count[where] = exact(elevation_deg(np.asarray(xyz)[where]))
    return count


def _swept(xyz: np.ndarray, ring: np.ndarray) -> tuple[np.ndarray, int, int]:
    """Per point, the azimuth swept since the scan's first point (radians, counter-clockwise
    positive), unwrapped ring by ring in storage order; and the counts of moving and of
    negative azimuth steps along the rings (the spin's evidence)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    # numpy's vectorised loop: twice as fast as a scalar call per point.
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    ring64 = np.ascontiguousarray(ring, dtype=np.int64)
    return _kernels.swept_azimuth(np.ascontiguousarray(az), ring64, int(ring64.max()) + 1 if len(ring64) else 1)


def deskew_mode(sensor: Sensor, has_time_field: bool) -> tuple[str, str]:
    """(point times the run uses: "time", "azimuth" or "off", why) from ``sensor.deskew``.

    Storage order does not tell the spin: KITTI stores each ring with its azimuth rising
    although an HDL-64E spins clockwise. So the spin is never guessed: azimuth times use
    ``sensor.spin``, and without a time field ``auto`` leaves deskew off, as LIO-SAM does."""
    mode = sensor.deskew
    if mode == "off":
        return "off", "sensor.deskew is off: the scans are taken as motion-compensated"
    if mode == "azimuth":
        return "azimuth", f"sensor.deskew is azimuth: point times from each point's azimuth, spin {sensor.spin}"
    if has_time_field:
        return "time", "the cloud's per-point time field"
    if mode == "time":
        raise LayoutError(
            "sensor.deskew is 'time' but the PointCloud2 has no per-point time field; set sensor.deskew to "
            "azimuth (raw sweeps in firing order, with sensor.spin) or off (motion-compensated scans)"
        )
    return "off", (
        "no per-point time field, so deskew is off as in LIO-SAM; if the scans are raw sweeps stored in "
        "firing order, set sensor.deskew: azimuth (with sensor.spin)"
    )


def _spin_from_counts(n_points: int, moving: int, negative: int) -> str | None:
    if n_points < 100 or moving < 50:
        return None
    share = negative / moving
    if share > 0.8:
        return "cw"
    if share < 0.2:
        return "ccw"
    return None


def spin_from_azimuth(xyz: np.ndarray, ring: np.ndarray) -> str | None:
    """ "cw" or "ccw" from the sign of the azimuth step along each ring in storage order
    (points in firing order turn with the sensor), None when the cloud is too small or unordered."""
    if len(xyz) < 100:
        return None
    _, moving, negative = _swept(xyz, ring)
    return _spin_from_counts(len(xyz), moving, negative)


def _times_from_swept(swept: np.ndarray, sensor: Sensor, spin: str | None = None) -> np.ndarray:
    if (spin or sensor.spin) == "cw":  # clockwise seen from above: azimuth atan2(y, x) decreases with time
        swept = -swept
    return np.clip(swept / (2 * np.pi), 0.0, 1.0) * sensor.scan_period_s


def times_from_azimuth(xyz: np.ndarray, ring: np.ndarray, sensor: Sensor, spin: str | None = None) -> np.ndarray:
    """Per-point time (s) from the swept azimuth since the first point, for points in firing order.

    Unwrapped per ring, because within one ring storage order is time order both for firing-order
    clouds and for clouds stored ring by ring; each ring starts at its own first point's azimuth
    offset from the first point of the scan. ``spin`` overrides ``sensor.spin``.
    """
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.float64)
    return _times_from_swept(_swept(xyz, ring)[0], sensor, spin)


_REAL_TYPES = (np.dtype(np.float32), np.dtype(np.float64))


def _real(a: np.ndarray) -> np.ndarray:
    """``a`` as float32 or float64, the types the compiled kernels take: any other field type
    as float64, which holds each of its values exactly."""
    return a if a.dtype in _REAL_TYPES else a.astype(np.float64)


def _reals(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The coordinate fields in place when they share a float type, else as float64."""
    if x.dtype == y.dtype == z.dtype and x.dtype in _REAL_TYPES:
        return x, y, z
    return x.astype(np.float64), y.astype(np.float64), z.astype(np.float64)


def decode_pointcloud2(
    msg, sensor: Sensor, stamp_ns: int, stats: DecodeStats | None = None, *, stamp_from_record: bool = False
) -> Scan:
    """Decode one PointCloud2 (rosbags message object) into a Scan of usable points.

    ``stamp_ns`` is the scan stamp (the header stamp); per-point ``t_rel_s`` is relative to it.
    Each field is checked on its own: points with non-finite or all-zero xyz, or beyond
    ``sensor.max_range_m``, are dropped (for every later consumer, counted in ``stats``); a
    non-finite intensity becomes 0; non-finite or implausible point times make the whole
    scan's times come from azimuth. ``stamp_from_record``: ``stamp_ns`` is the bag's record
    time (the header stamp was zero), taken as the time of the sweep's last point.
    """
    stats = stats if stats is not None else DecodeStats()
    points, roles = read_points(msg)
    filled = []
    # (0,0,0) is what Ouster and others publish for "no return".
    x, y, z = _reals(points["x"], points["y"], points["z"])
    keep, nonfinite, zero, far = _kernels.usable(x, y, z, float(sensor.max_range_m))
    stats.count("points_nonfinite", nonfinite)
    stats.count("points_zero", zero)
    stats.count("points_beyond_max_range", far)
    dropped = nonfinite + zero + far
    xyz = _kernels.gather_xyz(x, y, z, keep, len(points) - dropped)
    if "intensity" in roles:
        intensity = points["intensity"][keep].astype(np.float64)
        bad = ~np.isfinite(intensity)
        if bad.any():
            stats.count("intensity_nonfinite", int(bad.sum()))
            stats.warn_once("intensity", "PointCloud2 has non-finite intensity values: set to 0 (points kept)")
            intensity[bad] = 0.0
        intensity = np.clip(intensity, -3.0e38, 3.0e38).astype(np.float32)
    else:
        intensity = np.zeros(len(xyz), dtype=np.float32)
        filled.append("intensity")
    if "ring" in roles:
        ring_values = points["ring"][keep]
        if ring_values.dtype.kind == "f":  # a float ring field: NaN or absurd values are no ring
            ring_values = np.where(np.isfinite(ring_values) & (np.abs(ring_values) < 65535), ring_values, 65535)
        ring_raw = ring_values.astype(np.int64)
        if len(ring_raw) and (ring_raw.min() < 0 or ring_raw.max() >= sensor.n_scan):
            out_of_range = int(((ring_raw < 0) | (ring_raw >= sensor.n_scan)).sum())
            stats.count("points_ring_out_of_range", out_of_range)
            stats.warn_once(
                "ring_range",
                f"PointCloud2 ring field spans {ring_raw.min()}..{ring_raw.max()} but "
                f"N_SCAN is {sensor.n_scan}: points outside 0..{sensor.n_scan - 1} are not "
                "mapped (set sensor.n_scan / N_SCAN to the sensor's beam count)",
            )
        # Out-of-range rings (negative included) become 65535, which projection never keeps.
        ring_raw[ring_raw < 0] = np.iinfo(np.uint16).max
        ring = np.minimum(ring_raw, np.iinfo(np.uint16).max).astype(np.uint16)
    else:
        stats.warn_once(
            "ring", f"PointCloud2 has no ring field: rings computed from elevation over N_SCAN={sensor.n_scan}"
        )
        ring = rings_from_elevation(xyz, sensor, stats)
        filled.append("ring")
    t_rel_s, absolute = None, False
    used, why = deskew_mode(sensor, "time" in roles)
    stats.chose_deskew(used, why)
    if used == "time":
        raw_t = points["time"][keep]
        t_raw = relative_time_s(raw_t, stamp_ns)
        absolute = raw_t.dtype.kind == "f" and _is_absolute(raw_t, stamp_ns)
        if not np.isfinite(t_raw).all():
            stats.count("scans_time_nonfinite")
            stats.warn_once(
                "time_nan", "PointCloud2 has non-finite per-point times: such scans are not deskewed (points kept)"
            )
        else:
            t_rel_s = _checked_times(t_raw, stats)
    if used == "azimuth":
        swept, moving, negative = _swept(xyz, ring) if len(xyz) else (np.zeros(0), 0, 0)
        stored = _spin_from_counts(len(xyz), moving, negative)
        if stored is not None and stored != sensor.spin:
            # A hint, not a guess: storage order is firing order for some drivers and not others.
            stats.warn_once(
                "spin",
                f"along each ring the points are stored turning {'counter-clockwise' if stored == 'ccw' else 'clockwise'}"
                f", but sensor.spin is '{sensor.spin}': if the points are stored in firing order, set sensor.spin: "
                f"{stored}; point times use '{sensor.spin}'",
            )
        t_rel_s = _times_from_swept(swept, sensor)
        filled.append("time")
        absolute = False
    elif t_rel_s is None:
        if used == "time":  # a scan whose time field is unusable: left as it is, not deskewed
            stats.count("scans_not_deskewed")
        t_rel_s = np.zeros(len(xyz), dtype=np.float64)
        filled.append("time")
        absolute = False
    if stamp_from_record and len(t_rel_s) and not absolute:
        # The header stamp was zero: the message was recorded as its sweep ended, so the last
        # point is put at the record time; point times keep their spacing from the new stamp.
        stamp_ns = int(stamp_ns) - int(round(float(np.max(t_rel_s)) * 1e9))
    return Scan(
        stamp_ns=int(stamp_ns),
        frame_id=str(msg.header.frame_id),
        xyz=xyz,
        intensity=intensity,
        ring=ring,
        t_rel_s=np.asarray(t_rel_s, dtype=np.float64).astype(np.float32),
        filled=tuple(filled),
        dropped_nonfinite=dropped,
    )


def _is_absolute(raw: np.ndarray, stamp_ns: int) -> bool:
    finite = raw[np.isfinite(raw)].astype(np.float64)
    return bool(finite.size and np.abs(finite).max() >= 1.0 and stamp_ns > 10**9)
