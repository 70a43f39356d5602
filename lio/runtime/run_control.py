"""What a run needs around its stages: stage timers, the stop flag that signals set, and the
run's own log file."""

from __future__ import annotations

import logging
import os
import resource
import signal
import time
from pathlib import Path

log = logging.getLogger("lio")


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: /proc, 10 ms steps), None where unknown.
    Interpreter start and imports included: what a user waits for after typing the command."""
    try:
        start_ticks = float(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        return max(uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"), 0.0)
    except (OSError, ValueError, IndexError):
        return None


class Timers:
    """Wall-clock seconds per stage: in total, and per scan (for timing.json and timing.png),
    and when the first scan was mapped (start-up, and the peak memory by then)."""

    def __init__(self) -> None:
        self.total_s: dict[str, float] = {}
        self.per_scan_ms: dict[str, list[float]] = {}
        self._current: dict[str, float] = {}
        self._inner_s: list[float] = []  # per open clock, innermost last: the time of the clocks inside it
        self.created = time.perf_counter()
        self.first_mapped: dict[str, float | None] = {}

    def first_scan_mapped(self) -> None:
        """Start-up ends here: seconds since the process started and since the run started."""
        if not self.first_mapped:
            self.first_mapped = {
                "process_start_to_first_scan_mapped_s": process_age_s(),
                "run_start_to_first_scan_mapped_s": time.perf_counter() - self.created,
                # The high-water mark so far (KiB on Linux): the run's fixed cost, libraries and
                # kernels loaded, that the memory a map adds per km is counted above.
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            }

    def add(self, stage: str, dt_s: float) -> None:
        self.total_s[stage] = self.total_s.get(stage, 0.0) + dt_s
        self._current[stage] = self._current.get(stage, 0.0) + dt_s

    def end_scan(self) -> None:
        for stage in set(self.per_scan_ms) | set(self._current):
            self.per_scan_ms.setdefault(stage, []).append(1e3 * self._current.get(stage, 0.0))
        self._current = {}

    def clock(self, stage: str) -> _Clock:
        """``with timers.clock("registration"): ...`` adds the block's wall time to the stage;
        a clock opened inside another counts for its own stage only (the stages add up to
        the time spent in them)."""
        return _Clock(self, stage)


class _Clock:
    def __init__(self, timers: Timers, stage: str) -> None:
        self.timers, self.stage = timers, stage

    def __enter__(self) -> None:
        self.timers._inner_s.append(0.0)
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        dt_s = time.perf_counter() - self.t0
        inner_s = self.timers._inner_s.pop()
        if self.timers._inner_s:
            self.timers._inner_s[-1] += dt_s  # not the outer clock's own time
        self.timers.add(self.stage, dt_s - inner_s)


class StopFlag:
    """SIGINT/SIGTERM only set a flag: the run stops at the next message, and saving, which
    checks ``again`` between files, skips what is left of the optional outputs (plots) on a
    second signal. Nothing is interrupted half-way through a file."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.count = 0
        self._old: dict[int, object] = {}

    def __enter__(self) -> StopFlag:
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread: no signal handling
            self._old = {}
        return self

    @property
    def again(self) -> bool:
        return self.count > 1

    def _handle(self, signum, frame) -> None:
        self.count += 1
        if self.signal is None:
            self.signal = signum
            log.warning("%s received: finishing the current scan, then saving results", signal.Signals(signum).name)
        else:
            log.warning("%s received again: saving only the essential files", signal.Signals(signum).name)

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


class RunLog:
    """run.log in the staging folder: INFO and above from the ``lio`` logger, for one run."""

    def __init__(self, path: Path | None) -> None:
        self.handler = None
        if path is not None:
            self.handler = logging.FileHandler(path, mode="w", encoding="utf-8", errors="backslashreplace")
            self.handler.setLevel(logging.INFO)
            self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))

    def __enter__(self) -> RunLog:
        if self.handler is not None:
            if log.level == logging.NOTSET or log.level > logging.INFO:
                self._old_level = log.level
                log.setLevel(logging.INFO)
            log.addHandler(self.handler)
            logging.getLogger("py.warnings").addHandler(self.handler)  # where warnings are captured (Dask workers)
        return self

    def __exit__(self, *exc) -> None:
        if self.handler is not None:
            log.removeHandler(self.handler)
            logging.getLogger("py.warnings").removeHandler(self.handler)
            self.handler.close()
            if hasattr(self, "_old_level"):
                log.setLevel(self._old_level)
