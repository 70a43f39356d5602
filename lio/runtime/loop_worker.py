"""Loop ICP in a helper process, beside the odometry (LIO-SAM's loop thread).

A thread would not overlap: small_gicp holds the GIL while it aligns. The helper runs the loop
stage's own ``lio.loop.icp.verify_in_order`` on the jobs the run hands it: in order, stopping
at the first accepted candidate, as the run would. The run
applies the answer at a fixed point in bag time (``lio.loop.closure``), so when the helper is
missing or dies the run computes the same answer itself and nothing else changes.

A job names its keyframes' features by where they are in the run's keyframe archive
(``lio.mapping.keyframes.ArchiveRef``); the helper gets a copy of the archive's file descriptor once
(SCM_RIGHTS over the socket pair) and reads them itself, so the run does not pay for sending
a candidate's submap (~50 keyframes) with every query.
"""

from __future__ import annotations

import logging
from multiprocessing import reduction

from lio.runtime import helper_process

log = logging.getLogger("lio")


_ARCHIVE = "archive"  # the run's next message is the keyframe archive's file descriptor


def _serve(conn) -> None:  # pragma: no cover - runs in the helper process
    try:
        from lio.loop.icp import verify_in_order, verify_loop

        helper_process.serving(conn)
        archive_fd = None
        while True:
            jobs = conn.recv()
            if jobs is None:
                return
            if jobs == _ARCHIVE:
                archive_fd = reduction.recv_handle(conn)
                continue
            try:
                conn.send(("ok", verify_in_order(jobs, verify_loop, archive_fd)))
            except Exception as exc:  # noqa: BLE001 - the run verifies these itself
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    except (EOFError, OSError, KeyboardInterrupt):
        return


class LoopWorker(helper_process.StartsOnce):
    """The helper process. ``submit(jobs)`` queues a query's verifications (up to
    ``max_queued`` at once); ``result()`` waits for the oldest query's list of verifications,
    or returns None when the helper failed (the caller then verifies)."""

    module, otherwise = "lio.runtime.loop_worker", "loops are verified in the run"

    def __init__(self, *, later: bool = False, max_queued: int = 1) -> None:
        """``later``: the helper starts at ``launch()`` (or at the first ``submit``), not now."""
        self._ready = False
        self._queued = 0  # queries handed over and not yet answered
        self.max_queued = int(max_queued)
        self._archive_fd = None  # the run's archive descriptor the helper has a copy of
        self._start_now_or_later(True, later)

    @property
    def alive(self) -> bool:
        return self._proc is not None

    def submit(self, jobs: list[dict], archive_fd: int | None = None) -> bool:
        """True when the helper took the jobs. ``archive_fd``: the keyframe archive their
        ``ArchiveRef``s point into (its descriptor is passed to the helper once)."""
        self.launch()
        if self._proc is None or self._queued >= self.max_queued:
            return False
        try:
            if not self._ready:
                if not helper_process.ready(self._conn):
                    raise EOFError("the helper did not start")
                self._ready = True
            if archive_fd is not None and archive_fd != self._archive_fd:
                self._conn.send(_ARCHIVE)
                reduction.send_handle(self._conn, archive_fd, self._proc.pid)
                self._archive_fd = archive_fd
            self._conn.send(jobs)
            self._queued += 1
            return True
        except (EOFError, OSError, ValueError) as exc:
            log.debug("loop helper gone (%s): loops are verified in the run", exc)
            self.close()
            return False

    def result(self) -> list | None:
        if self._proc is None or not self._queued:
            return None
        try:
            while not self._conn.poll(0.1):
                if self._proc.poll() is not None:
                    raise EOFError("the helper exited")
            status, value = self._conn.recv()
            self._queued -= 1
        except (EOFError, OSError) as exc:
            log.debug("loop helper gone (%s): verifying in the run", exc)
            self.close()
            return None
        if status != "ok":
            log.debug("loop helper failed (%s): verifying in the run", value)
            return None
        return value

    def close(self) -> None:
        self._to_launch = False
        helper_process.close(self._proc, self._conn, 0.5)
        self._proc = self._conn = None
        self._queued = 0


if __name__ == "__main__":  # pragma: no cover - the helper, started by LoopWorker
    _serve(helper_process.connection_from_argv())
    helper_process.leave()
