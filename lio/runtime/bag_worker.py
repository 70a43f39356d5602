"""The bag read in a helper process, beside the mapping (LIO-SAM runs imageProjection apart).

The helper opens the bag itself and does all the work on the data that does not depend on the
motion estimate: reading and decoding every message, LIO-SAM's mappingProcessInterval gate,
and each scan's range image and feature choice (``lio.frontend.prepare_scan``). The run
receives the records in bag order, as ``BagReader.messages`` yields them in-process, except
that consecutive IMU samples come as one ``ImuRun`` (columns), which the run takes as it
would take the samples one by one; so the result is the same, byte for byte. A thread would
not overlap: rosbags deserialises in Python and holds the GIL (measured, see ``lio.frontend``).

The helper sends its reader's counts, warnings and gate counts with every batch, so an
interrupted run reports what was read. Warnings it logs are logged again by the run. A scan
whose front end raised in the helper reaches the run unprepared, and the run prepares it (and
raises) at the same point as without the helper. When the helper cannot start, the run reads
the bag itself; when it dies during the run, the run stops with an error and saves what it
mapped. Runs that read less than ``MIN_READ_BYTES`` of bag read it in the run: the helper
would not pay.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import pickle
import sys
from collections import Counter
from collections.abc import Iterator

from lio.errors import BagError
from lio.runtime import helper_process
from lio.runtime.shared_ring import SharedRing, ring_bytes

log = logging.getLogger("lio")

BATCH_RECORDS = 256  # records per message to the run (a scan ends a batch at once)
# Bytes of bag to read below which the run reads the bag itself: the helper's start-up (its
# imports, overlapped only when prestarted) and its hand-over are not repaid below this
# (measured, see CHANGELOG.md: "Why the runtime mechanisms exist").
MIN_READ_BYTES = 150_000_000
# ``lio run`` starts the helper before its own imports for bags at least this big; the run then
# decides from the part of the bag it reads whether to use it.
PRESTART_MIN_BYTES = MIN_READ_BYTES


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.records: list[tuple[int, str]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append((record.levelno, record.getMessage()))


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a BagError with its text."""
    try:
        return pickle.loads(pickle.dumps(exc))
    except Exception:  # noqa: BLE001 - any exception type can fail to pickle
        return BagError(f"{type(exc).__name__}: {exc}")


def _columnar(sample) -> bool:
    import numpy as np

    arrays = (sample.acc_imu, sample.gyr_imu) + (() if sample.quat_xyzw is None else (sample.quat_xyzw,))
    return all(isinstance(a, np.ndarray) and a.dtype == np.float64 and a.ndim == 1 for a in arrays) and (
        sample.acc_imu.shape == sample.gyr_imu.shape == (3,)
        and (sample.quat_xyzw is None or sample.quat_xyzw.shape == (4,))
    )


def _pack_imu(records: list) -> list:
    """``records`` with each run of ImuSamples (all 9-axis or all 6-axis) as one ImuRun: one
    message part instead of three small arrays per sample, whose unpickling cost the run
    ~8 us per sample (a 200 Hz IMU). numpy is imported where it is used here: the run imports
    this module first, to start the helper early."""
    import numpy as np

    from lio.io.records import ImuRun, ImuSample

    out: list = []
    run: list = []

    def close_run() -> None:
        if run:
            quats = None if run[0].quat_xyzw is None else np.stack([r.quat_xyzw for r in run])
            out.append(
                ImuRun(
                    [r.stamp_ns for r in run],
                    np.stack([r.acc_imu for r in run]),
                    np.stack([r.gyr_imu for r in run]),
                    quats,
                )
            )
            run.clear()

    for record in records:
        if type(record) is ImuSample and _columnar(record):
            if run and (run[0].quat_xyzw is None) != (record.quat_xyzw is None):
                close_run()
            run.append(record)
        else:
            close_run()
            out.append(record)
    close_run()
    return out


def _stream(conn, job: dict, ring: SharedRing | None, source=None) -> None:  # pragma: no cover - in the helper
    from lio.frontend import prepare_scan
    from lio.io.bag import BagReader
    from lio.io.records import Scan
    from lio.sync import SensorSync

    cfg = job["config"]
    if ring is not None:
        ring.use(job["ring_bytes"])
    sync = SensorSync(cfg.mapping.process_interval_s, job["first_scan_s"])
    with BagReader(job["bag"], cfg.topics, cfg.sensor, source=source) as reader:
        reader.imu_clock_offset_ns = job["imu_clock_offset_ns"]
        collect = _Collect()
        log.addHandler(collect)  # after the reader's own start-up warnings, which the run gave
        log.setLevel(logging.INFO)
        batch: list = []

        def send(kind: str, payload=None) -> None:
            snapshot = (reader.stats, reader.decode, sync.read, dict(sync.skipped))
            message = (kind, _pack_imu(batch), collect.records, snapshot, payload)
            if ring is None:
                conn.send(message)
            else:
                ring.send(conn, message)
            batch.clear()
            collect.records = []

        try:
            for record in reader.messages(job["start_s"], job["duration_s"], scan_gate=sync.gate):
                if isinstance(record, Scan):
                    try:
                        record.prepared = prepare_scan(record, cfg)
                    except Exception:  # noqa: BLE001 - the run prepares it again and raises there
                        record.prepared = None
                batch.append(record)
                if isinstance(record, Scan) or len(batch) >= BATCH_RECORDS:
                    send("records")
        except Exception as exc:  # noqa: BLE001 - raised in the run, after the records before it
            send("error", _portable(exc))
            return
        send("end")


def _warm_up() -> None:  # pragma: no cover - runs in the helper process
    """Run the range-image and feature code once on a small synthetic sweep (its modules
    loaded and their first calls made while the run starts)."""
    import numpy as np

    from lio.config import Config
    from lio.frontend import prepare_scan
    from lio.io.records import Scan

    cfg = Config()
    rings, columns = cfg.sensor.n_scan, 64
    azimuth = np.tile(np.linspace(0.0, 2.0 * np.pi, columns, endpoint=False), rings)
    elevation = np.repeat(np.deg2rad(np.linspace(-15.0, 15.0, rings)), columns)
    xyz = 10.0 * np.column_stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    ring = np.repeat(np.arange(rings), columns).astype(np.uint16)
    t_rel = np.tile(np.linspace(0.0, 0.1, columns, endpoint=False), rings).astype(np.float32)
    scan = Scan(0, "warm-up", xyz.astype(np.float32), np.ones(len(xyz), np.float32), ring, t_rel)
    with contextlib.suppress(Exception):  # a warm-up only
        prepare_scan(scan, cfg)


def _serve(conn, ring: SharedRing | None) -> None:  # pragma: no cover - runs in the helper process
    try:
        # Imports and the front end's kernels before READY: the run's wait is the start-up.
        import lio.io.bag  # noqa: F401
        import lio.sync  # noqa: F401

        _warm_up()
        helper_process.serving(conn)
        job, source = conn.recv(), None
        if isinstance(job, tuple) and job[:1] == (_OPEN,):  # the bag, while the run loads and checks
            path, source = job[1], _open_quietly(job[1])
            job = conn.recv()
            if source is not None and (job is None or job["bag"] != path):
                source.close()
                source = None
        if job is None:
            return
        _stream(conn, job, ring, source)
        while conn.recv() is not None:  # acknowledgements still on their way, then the goodbye
            pass
    except (EOFError, OSError, KeyboardInterrupt):
        return


def _open_quietly(path: str):  # pragma: no cover - runs in the helper process
    """The bag's source (``lio.io.bag.open_source``: its index read), or None when that fails (the
    job opens it again and reports why)."""
    from lio.io.bag import open_source

    try:
        return open_source(path)
    except Exception:  # noqa: BLE001 - reported where the job opens it
        return None


_OPEN = "open"  # the run's first message may name the bag, to be opened before the job comes


class BagWorker:
    """The helper process, started early so that its imports overlap the run's checks.
    ``messages(...)`` is the helper's record stream, or None when it is not available (the run
    then reads the bag itself). Given ``bag_path``, the helper opens that bag (reads its index)
    as soon as its imports are done, while the run still loads and checks."""

    def __init__(self, bag_path=None) -> None:
        self._proc = self._conn = None
        self._ring = SharedRing.create()  # None: records come through the socket
        fds, args = ((), ()) if self._ring is None else ((self._ring.fd,), (str(self._ring.fd), str(self._ring.size)))
        try:
            self._proc, self._conn = helper_process.start("lio.runtime.bag_worker", pass_fds=fds, args=args)
            if bag_path is not None:
                self._conn.send((_OPEN, str(bag_path)))
        except (OSError, RuntimeError, ValueError) as exc:
            log.debug("bag helper not started (%s): the run reads the bag", exc)
            self.close()

    def messages(self, reader, cfg, sync, start_s: float | None, duration_s: float | None) -> Iterator | None:
        """What ``reader.messages(start_s, duration_s, scan_gate=sync.gate)`` would yield, read
        by the helper; ``reader`` and ``sync`` take the helper's counts as they arrive."""
        if self._proc is None:
            return None
        job = {
            "bag": str(reader.path),
            "config": cfg,
            "imu_clock_offset_ns": reader.imu_clock_offset_ns,
            "first_scan_s": sync.first_scan_s,
            "start_s": start_s,
            "duration_s": duration_s,
            "ring_bytes": ring_bytes(cfg.sensor.n_scan, cfg.sensor.horizon_scan),
        }
        try:
            if not helper_process.ready(self._conn):
                raise EOFError("the helper did not start")
            self._conn.send(job)
        except (EOFError, OSError, ValueError) as exc:
            log.debug("bag helper gone (%s): the run reads the bag", exc)
            self.close()
            return None
        return self._receive(reader, sync)

    def _receive(self, reader, sync) -> Iterator:
        own_warnings = list(reader.stats.warnings)
        gate_read, gate_skipped = 0, Counter()
        while True:
            try:
                message = self._conn.recv()
                if self._ring is not None:
                    message = self._ring.receive(self._conn, message)
                kind, records, logs, snapshot, payload = message
            except (EOFError, OSError) as exc:
                self.close()
                raise BagError(
                    f"{reader.path}: the bag-reading helper process stopped ({exc or 'connection closed'}); "
                    "set mapping.threads: 1 (numberOfCores) to read the bag in the run itself"
                ) from None
            stats, decode, read, skipped = snapshot
            stats.warnings = own_warnings + [w for w in stats.warnings if w not in own_warnings]
            reader.stats, reader.decode = stats, decode
            sync.read += read - gate_read
            sync.skipped.update(Counter(skipped) - gate_skipped)
            gate_read, gate_skipped = read, Counter(skipped)
            for level, message in logs:
                log.log(level, message)
            yield from records  # ImuRuns as they came: the run takes them in pieces
            if kind == "error":
                raise payload
            if kind == "end":
                self.close()  # its memory (the reader's caches) is not needed while the run saves
                return

    def close(self) -> None:
        helper_process.close(self._proc, self._conn, 0.5)
        self._proc = self._conn = None
        if self._ring is not None:
            self._ring.close()
            self._ring = None

    def __enter__(self) -> BagWorker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_PRESTARTED: BagWorker | None = None


def bag_bytes(bag_path) -> int:
    """Size of the bag (a file, or a ROS2 folder's files); 0 when it cannot be read."""
    from pathlib import Path

    p = Path(bag_path)
    try:
        return sum(f.stat().st_size for f in p.iterdir() if f.is_file()) if p.is_dir() else p.stat().st_size
    except OSError:
        return 0


def worth_prestarting(bag_path) -> bool:
    """The bag holds at least PRESTART_MIN_BYTES."""
    return bag_bytes(bag_path) >= PRESTART_MIN_BYTES


def prestart(bag_path=None) -> None:
    """Start a helper now, for the next run in this process: ``lio run`` calls this before its
    own imports, so that the helper's start-up (its imports) and its opening of
    ``bag_path`` overlap them."""
    global _PRESTARTED
    if _PRESTARTED is None:
        _PRESTARTED = BagWorker(bag_path)
        atexit.register(discard)


def take() -> BagWorker:
    """The prestarted helper if there is one, else a new one."""
    global _PRESTARTED
    worker, _PRESTARTED = _PRESTARTED, None
    return worker if worker is not None and worker._proc is not None else BagWorker()


def discard() -> None:
    """Stop a prestarted helper the run does not use."""
    global _PRESTARTED
    if _PRESTARTED is not None:
        _PRESTARTED.close()
        _PRESTARTED = None


if __name__ == "__main__":  # pragma: no cover - the helper, started by BagWorker
    _serve(
        helper_process.connection_from_argv(),
        SharedRing.attach(int(sys.argv[2]), int(sys.argv[3])) if len(sys.argv) > 3 else None,
    )
    helper_process.leave()
