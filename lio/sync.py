"""Sensor sync: which scans are mapped, and when (LIO-SAM's cloud queue and IMU wait).

Scans pass LIO-SAM's mappingProcessInterval gate before they are even decoded, then wait in
a queue until the IMU covers their sweep (LIO-SAM waits for the IMU to reach the scan end).
A scan whose sweep the IMU has not covered after IMU_WAIT_S of bag time runs anyway, and
scans that pile up while the IMU has not started are dropped, oldest first.
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from collections.abc import Iterator

import numpy as np

from lio.config import Config
from lio.errors import ConfigError
from lio.io.records import Scan

PREFLIGHT_MAX_RING_BEYOND = 0.05  # share of a first scan's points with ring >= N_SCAN that is a config error
IMU_WAIT_S = 0.5  # a scan whose sweep the IMU has not covered after this long runs anyway
MAX_SCANS_WAITING_FOR_IMU = 50  # scans held while the IMU has not started; older ones are dropped


class SensorSync:
    def __init__(self, process_interval_s: float, first_scan_s: float = -np.inf) -> None:
        self.process_interval_s = process_interval_s
        self.first_scan_s = first_scan_s  # --start: scans before this are read past (IMU is kept)
        self.read = 0
        self.skipped: Counter[str] = Counter()
        self._pending: deque[Scan] = deque()
        self._last_gate_s = -np.inf  # header stamp of the last scan let through the gate

    def gate(self, stamp_ns: int) -> bool:
        """LIO-SAM's mappingProcessInterval, asked before a scan is decoded: a scan closer than
        the interval to the last one let through is counted and read past. As in LIO-SAM, the
        clock restarts at every scan let through, mapped or not."""
        stamp_s = stamp_ns * 1e-9
        if stamp_s < self.first_scan_s:
            return False
        if stamp_s <= self._last_gate_s:
            self.read += 1
            self.skipped["stamp_not_increasing"] += 1
            return False
        if stamp_s - self._last_gate_s < self.process_interval_s:
            self.read += 1
            self.skipped["process_interval"] += 1
            return False
        self._last_gate_s = stamp_s
        return True

    def add(self, scan: Scan) -> None:
        if scan.stamp_s < self.first_scan_s:
            return
        self.read += 1
        self._pending.append(scan)

    def imu_piece_end(self, stamps_s: list[float], i: int, bag_t_s: float) -> int:
        """For IMU samples at ``stamps_s`` (increasing) taken from ``i`` on, once the IMU has
        started: one past the sample after which ``ready`` lets the oldest waiting scan
        through (the first at or past its sweep's end; ``bag_t_s`` past the end plus the IMU
        wait lets it through at once), or ``len(stamps_s)`` when no scan waits."""
        if not self._pending:
            return len(stamps_s)
        sweep_end_s = _sweep_end_s(self._pending[0])
        if bag_t_s >= sweep_end_s + IMU_WAIT_S:
            return i + 1
        return min(bisect.bisect_left(stamps_s, sweep_end_s, lo=i) + 1, len(stamps_s))

    def ready(self, has_imu: bool, imu_started: bool, last_imu_s: float, bag_t_s: float) -> Iterator[Scan]:
        """Scans whose turn has come, oldest first."""
        while self._pending:
            scan = self._pending[0]
            if has_imu:
                if not imu_started:
                    if len(self._pending) > MAX_SCANS_WAITING_FOR_IMU:
                        self._pending.popleft()
                        self.skipped["before_imu"] += 1
                        continue
                    return
                sweep_end_s = _sweep_end_s(scan)
                if last_imu_s < sweep_end_s and bag_t_s < sweep_end_s + IMU_WAIT_S:
                    return
            yield self._pending.popleft()

    def flush(self) -> Iterator[Scan]:
        """Every scan still waiting (the bag has ended)."""
        while self._pending:
            yield self._pending.popleft()

    def drop_pending(self) -> None:
        self._pending.clear()


def _sweep_end_s(scan: Scan) -> float:
    return scan.stamp_s + (float(scan.t_rel_s.max()) if len(scan) else 0.0)


CLOCK_SAMPLE_S = 3.0  # bag seconds whose stamps and record times tell the sensors' clocks apart
# Enough samples, once both are in, to stop reading sooner: an offset worth correcting is
# CLOCK_OFFSET_MAX_S or more, the medians' jitter milliseconds. A 128-beam bag's 3 s of scans
# are 240 MB to read before the run (0.19 s); ten of them 80 MB.
CLOCK_SAMPLE_SCANS = 10
CLOCK_SAMPLE_IMU = 50
# IMU and LiDAR header clocks further apart than this (against the bag's record times) are on
# different clocks: PTP on one, the host's on the other. Latency differences are milliseconds.
CLOCK_OFFSET_MAX_S = 0.5


def measure_imu_clock_offset(reader, first: Scan | None, start_s: float | None = None) -> float | None:
    """How far the IMU's header clock runs ahead of the LiDAR's, in seconds, from the bag's
    record times (one host clock): IMU samples are recorded as they come, a scan as its sweep
    ends. Beyond CLOCK_OFFSET_MAX_S the reader moves IMU stamps onto the LiDAR clock for the
    whole run (and warns). None without both topics in the first CLOCK_SAMPLE_S (read until
    CLOCK_SAMPLE_SCANS scans and CLOCK_SAMPLE_IMU samples are in)."""
    if not reader.has_imu or first is None or len(first) == 0:
        return None
    sweep_ns = int(round(float(np.max(first.t_rel_s)) * 1e9))
    lag: dict[str, list[int]] = {"imu": [], "scan": []}
    for kind, record_ns, stamp_ns in reader.raw_stamps(("imu", "scan"), start_s, CLOCK_SAMPLE_S):
        lag[kind].append(record_ns - stamp_ns - (sweep_ns if kind == "scan" else 0))
        if len(lag["scan"]) >= CLOCK_SAMPLE_SCANS and len(lag["imu"]) >= CLOCK_SAMPLE_IMU:
            break
    if len(lag["imu"]) < 10 or len(lag["scan"]) < 2:
        return None
    offset_ns = int(np.median(lag["scan"]) - np.median(lag["imu"]))
    if abs(offset_ns) > CLOCK_OFFSET_MAX_S * 1e9:
        reader.use_imu_clock_offset(
            offset_ns,
            f"IMU header stamps run {offset_ns * 1e-9:+.3f} s from the LiDAR's "
            "(measured against the bag's record times): IMU times are moved onto the LiDAR "
            "clock for this run; synchronise the sensors' clocks (PTP, chrony) to make this "
            "unnecessary",
        )
    return offset_ns * 1e-9


def preflight(reader, cfg: Config, start_s: float | None) -> None:
    """Before anything is written: the first scan against the config (a ring field beyond N_SCAN
    maps nothing; LIO-SAM drops those points silently), and the IMU's clock against the LiDAR's."""
    scan = reader.first_scan(start_s)
    measure_imu_clock_offset(reader, scan, start_s)
    if scan is None or not len(scan) or "ring" in scan.filled:
        return
    beyond = scan.ring >= cfg.sensor.n_scan
    if beyond.mean() > PREFLIGHT_MAX_RING_BEYOND:
        valid = scan.ring[scan.ring < np.iinfo(np.uint16).max]
        top = int(valid.max()) if len(valid) else -1
        raise ConfigError(
            f"{100 * beyond.mean():.0f} % of the points of the first scan have a ring >= N_SCAN "
            f"({cfg.sensor.n_scan}); the ring field reaches {top}: set sensor.n_scan (LIO-SAM N_SCAN) "
            f"to the sensor's beam count, {top + 1} or more"
        )
