"""The front end: the bag read, and each scan's range image and feature choice made, in a
worker thread while the main thread matches the scan before.

LIO-SAM runs its stages as separate processes. Here the stages that do not depend on the
motion estimate run ahead: reading and decoding the bag, the range image (built from the raw
points) and the LOAM feature choice (made on its raw ranges). Everything that needs the motion
(deskew, voxel grids, scan-to-map, the graph) stays in the main thread in bag order, so a run
gives the same result with or without the worker, on any machine, at any load.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

from lio.config import Config
from lio.features.extraction import Selection, selection
from lio.features.image_projection import project_scan
from lio.features.projection import OrganizedCloud
from lio.records import Scan

BATCH_MESSAGES = 256  # IMU and GPS messages handed over together (a scan ends a batch)
QUEUE_BATCHES = 8  # batches the worker may run ahead; each holds at most one scan


@dataclass
class PreparedScan:
    """What a scan's front end computed before its motion was known."""

    cloud: OrganizedCloud  # range image, raw (not deskewed) points
    chosen: Selection  # corner and surface points of ``cloud``
    read_s: float = 0.0  # reading and decoding the bag since the scan before (IMU and GPS included)
    projection_s: float = 0.0  # range image and feature choice


def prepare_scan(scan: Scan, cfg: Config) -> PreparedScan:
    cloud = project_scan(scan, cfg.sensor)
    return PreparedScan(cloud, selection(cloud, cfg.features))


class _End:
    pass


@dataclass
class _Failure:
    error: BaseException


class ReadAhead:
    """Iterates ``messages`` with every Scan's ``prepared`` filled in by ``prepare``.

    ``threaded``: the messages are produced in a worker thread, at most QUEUE_BATCHES batches
    ahead; an exception there is raised here at the same place in the message order. Use as a
    context manager, so that a loop left early stops the worker.
    """

    def __init__(self, messages: Iterable, prepare: Callable[[Scan], PreparedScan], threaded: bool) -> None:
        self._messages = messages
        self._prepare = prepare
        self.threaded = threaded
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_BATCHES)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> ReadAhead:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _timed(self) -> Iterator:
        """The messages, each scan prepared and timed (the worker's stages: bag_read, projection)."""
        messages = iter(self._messages)
        read_s = 0.0
        while True:
            t0 = time.perf_counter()
            try:
                msg = next(messages)
            except StopIteration:
                return
            t1 = time.perf_counter()
            read_s += t1 - t0
            if isinstance(msg, Scan):
                msg.prepared = self._prepare(msg)
                msg.prepared.read_s, msg.prepared.projection_s = read_s, time.perf_counter() - t1
                read_s = 0.0
            yield msg

    def __iter__(self) -> Iterator:
        if not self.threaded:
            yield from self._timed()
            return
        self._thread = threading.Thread(target=self._work, name="lio-front-end", daemon=True)
        self._thread.start()
        while True:
            batch = self._queue.get()
            if isinstance(batch, _End):
                return
            if isinstance(batch, _Failure):
                raise batch.error
            yield from batch

    def close(self) -> None:
        """Stop the worker (it finishes the message in hand) and wait for it."""
        self._stop.set()
        if self._thread is not None:
            while self._thread.is_alive():
                with contextlib.suppress(queue.Empty):  # make room: a worker waiting to hand over sees the stop
                    self._queue.get(timeout=0.05)
            self._thread.join()
            self._thread = None

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _work(self) -> None:
        batch: list = []
        try:
            for msg in self._timed():
                if self._stop.is_set():
                    return
                batch.append(msg)
                if isinstance(msg, Scan) or len(batch) >= BATCH_MESSAGES:
                    if not self._put(batch):
                        return
                    batch = []
            if self._put(batch):
                self._put(_End())
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread, raised there in order
            if self._put(batch):
                self._put(_Failure(exc))
        finally:
            close = getattr(self._messages, "close", None)
            if close is not None:
                close()
