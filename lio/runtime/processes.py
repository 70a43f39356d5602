"""Which process does what during one run: the seam between the stages and the helpers.

The stages (lio.pipeline's run loop and what it calls) never ask where they run. This object
decides it, from numberOfCores and the bag's size, and hands the run what it needs:

- ``messages``: the bag's records, read and gated, with each scan's range image and feature
  choice already made, by the bag helper (lio.runtime.bag_worker, through the shared ring of
  lio.runtime.shared_ring) or by the run itself (lio.io.bag), the same records either way;
- ``loop_worker``: loop ICP beside the odometry (lio.runtime.loop_worker), or None, when the
  loop stage verifies in the run;
- ``plotter``: the figures drawn by a helper that loads matplotlib while the run maps
  (lio.runtime.plot_worker), or in the run.

Each helper falls back to the run when it cannot start or dies, and the result is the same
with and without it (tests/e2e/test_robustness.py, one and two cores).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

from lio.loop.closure import ANSWER_AFTER_CHECKS
from lio.runtime import bag_worker
from lio.runtime.loop_worker import LoopWorker
from lio.runtime.plot_worker import PlotWorker


class Processes:
    """The helpers of one run; as a context manager, it stops the bag helper at the end."""

    def __init__(self, threads: int) -> None:
        self.threads = threads
        self._bag: bag_worker.BagWorker | None = None
        self.loop_worker: LoopWorker | None = None
        self.plotter: PlotWorker | None = None

    def read_bag_beside(self, reader, start_s: float | None, duration_s: float | None) -> None:
        """The bag read in a helper, for numberOfCores above 1 and at least MIN_READ_BYTES of
        bag to read (less would not repay the helper's start-up). Called before the input checks,
        so that the helper opens the bag meanwhile."""
        span_s = duration_s if duration_s is not None else reader.duration_s - (start_s or 0.0)
        fraction = min(max(span_s, 0.0) / reader.duration_s, 1.0) if reader.duration_s > 0 else 1.0
        if self.threads == 1 or fraction * bag_worker.bag_bytes(reader.path) < bag_worker.MIN_READ_BYTES:
            bag_worker.discard()  # a helper prestarted by lio run for this bag, not needed
            return
        self._bag = bag_worker.take()

    def start_helpers(self, *, plots: bool, loops: bool) -> contextlib.ExitStack:
        """The plot helper (when figures will be drawn) and the loop ICP helper (when loops are on
        and numberOfCores is above 1), both started by ``launchers``: before the first scan is
        mapped their imports would compete with the run's start on the cores. Returns the
        context that stops them (the plot helper waits for its figures)."""
        self.plotter = PlotWorker(start=plots, later=True)
        self.loop_worker = (
            LoopWorker(later=True, max_queued=ANSWER_AFTER_CHECKS) if loops and self.threads != 1 else None
        )
        stop = contextlib.ExitStack()
        stop.callback(self.plotter.close)
        if self.loop_worker is not None:
            stop.callback(self.loop_worker.close)  # stopped first, as it was started last
        return stop

    def launchers(self) -> list[Callable[[], None]]:
        """What to call once the first scan is mapped."""
        helpers = [self.plotter, self.loop_worker]
        return [helper.launch for helper in helpers if helper is not None]

    def messages(self, reader, cfg, sync, start_s: float | None, duration_s: float | None) -> Iterator:
        """The bag's records from ``start_s`` for ``duration_s`` (None: from the start, to the end),
        with ``sync``'s scan gate applied."""
        messages = self._bag.messages(reader, cfg, sync, start_s, duration_s) if self._bag is not None else None
        if messages is None:
            messages = reader.messages(start_s=start_s, duration_s=duration_s, scan_gate=sync.gate)
        return messages

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *exc) -> None:
        if self._bag is not None:
            self._bag.close()
