"""The front end: the bag read in order, with each scan's read time, and the work on a scan
that does not depend on the motion estimate: the range image (built from the raw points, as
LIO-SAM does) and the LOAM feature choice (made on its raw ranges).

With numberOfCores above 1 both run in a helper process (``lio.runtime.bag_worker``), beside the
mapping; with 1, in the run's own thread. A worker thread gave nothing on 2 cores: rosbags
deserialises in Python and holds the GIL against the main thread.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

from lio.config import Config
from lio.features.extraction import Selection, selection
from lio.features.image_projection import project_scan
from lio.features.projection import OrganizedCloud
from lio.io.records import Scan


@dataclass
class PreparedScan:
    """What a scan's front end computed before its motion was known."""

    cloud: OrganizedCloud  # range image, raw (not deskewed) points
    chosen: Selection  # corner and surface points of ``cloud``
    projection_s: float = 0.0  # range image and feature choice


def prepare_scan(scan: Scan, cfg: Config) -> PreparedScan:
    t0 = time.perf_counter()
    cloud = project_scan(scan, cfg.sensor)
    prepared = PreparedScan(cloud, selection(cloud, cfg.features))
    prepared.projection_s = time.perf_counter() - t0
    return prepared


def timed(messages: Iterable) -> Iterator:
    """``messages`` in order, each Scan's ``read_s`` set to the time spent reading and decoding
    the bag since the scan before (its IMU and GPS messages included)."""
    messages = iter(messages)
    read_s = 0.0
    while True:
        t0 = time.perf_counter()
        try:
            msg = next(messages)
        except StopIteration:
            return
        read_s += time.perf_counter() - t0
        if isinstance(msg, Scan):
            msg.read_s, read_s = read_s, 0.0
        yield msg
