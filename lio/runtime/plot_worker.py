"""PNG plots drawn by a helper process, beside the run.

matplotlib takes about a second to load and each figure about a third of a second to draw. A
run starts the helper once its first scan is mapped (before, the import would compete with the
run's own start), so the import happens on the core the front end leaves free; at the end the
helper draws the figures while the run writes its maps and poses, half of them in a forked
copy of itself on the other core (Linux, two cores or more). The
figures are the same bytes as when drawn in the run's own process (``draw_here``), which is
also the fallback when the helper cannot start or dies.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing.connection
import os
import signal
import sys
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field

from lio.runtime import helper_process

log = logging.getLogger("lio")


@dataclass
class PlotJob:
    """One figure: ``lio.output.plots.<function>(path, *args, **kwargs)``."""

    name: str  # file name, e.g. "map.png"
    path: str
    function: str
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)


def _draw(job: PlotJob) -> None:
    from lio.output import plots

    getattr(plots, job.function)(job.path, *job.args, **job.kwargs)


def draw_here(job: PlotJob) -> str | None:
    """Draw in this process; the error text, or None."""
    try:
        _draw(job)
        return None
    except Exception as exc:  # noqa: BLE001 - a plot must never cost the user the run
        return str(exc) or type(exc).__name__


PLOT_NICENESS = 15  # added to the helper's niceness (the run's is unchanged)

# Relative drawing cost of the figures (elevation.png draws in about half the time of the
# others), to share them between the helper and its forked copy.
_COST = {"elevation.png": 0.5}


def _draw_and_report(jobs: Sequence[PlotJob], conn) -> None:
    for job in jobs:
        try:
            _draw(job)
            conn.send((job.name, None))
        except Exception as exc:  # noqa: BLE001 - reported to the run, which records it
            conn.send((job.name, f"{exc or type(exc).__name__}\n{traceback.format_exc(limit=3)}"))


def _share(jobs: Sequence[PlotJob]) -> tuple[list[PlotJob], list[PlotJob]]:
    """The jobs in two lists of about equal drawing cost, each in the order given."""
    load, halves = [0.0, 0.0], ([], [])
    for job in jobs:
        side = 0 if load[0] <= load[1] else 1
        halves[side].append(job)
        load[side] += _COST.get(job.name, 1.0)
    return halves


def _can_fork() -> bool:
    return sys.platform.startswith("linux") and len(os.sched_getaffinity(0)) >= 2


def _draw_shared(jobs: Sequence[PlotJob], conn) -> None:  # pragma: no cover - runs in the helper process
    """Draw ``jobs``, half of them in a forked copy of this process (matplotlib already
    loaded: the fork costs milliseconds) on the other core; every answer goes to ``conn``.
    What the copy did not answer (it died) is drawn here."""
    mine, theirs = _share(jobs) if len(jobs) > 1 and _can_fork() else (list(jobs), [])
    if not theirs:
        _draw_and_report(mine, conn)
        return
    reader, writer = multiprocessing.connection.Pipe(duplex=False)
    pid = os.fork()
    if pid == 0:  # the copy: draw, answer, leave without the interpreter's clean-up
        try:
            reader.close()
            _draw_and_report(theirs, writer)
        finally:
            os._exit(0)
    writer.close()
    # Stopped by the run (terminate), take the copy along: no figure is written after that.
    signal.signal(signal.SIGTERM, lambda *_: (os.kill(pid, signal.SIGKILL), os._exit(1)))
    try:
        _draw_and_report(mine, conn)
        answered = set()
        with contextlib.suppress(EOFError, OSError):
            while len(answered) < len(theirs):
                name, error = reader.recv()
                answered.add(name)
                conn.send((name, error))
        _draw_and_report([job for job in theirs if job.name not in answered], conn)
    finally:
        reader.close()
        os.waitpid(pid, 0)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _serve(conn) -> None:  # pragma: no cover - runs in the helper process
    # Ctrl-C reaches the whole process group: the run decides what happens, the helper waits.
    try:
        # Below the run in the scheduler: matplotlib's import (about 0.5 s of CPU) then takes
        # what the run leaves of the cores instead of slowing its kernels; the figures are
        # drawn at the end, when the run only writes files and waits (alternating runs: the
        # 60 s drive 3.90 -> 3.72 s, real KITTI 10 s 2.06 -> 2.02 s, medians of three).
        with contextlib.suppress(OSError):
            os.nice(PLOT_NICENESS)
        from lio.output import plots  # noqa: F401 - loading matplotlib is the point of starting early

        helper_process.serving(conn)
        while True:
            jobs = conn.recv()  # one message with every job, so the run never waits on the pipe
            if jobs is None:
                return
            _draw_shared(jobs, conn)
    except (EOFError, OSError, KeyboardInterrupt):  # the run went away
        return


class PlotWorker(helper_process.StartsOnce):
    """The helper process. ``submit(jobs)`` hands the figures over; ``collect()`` returns
    {name: error or None}, each job drawn by the helper or, when it is not there, here."""

    module, otherwise = "lio.runtime.plot_worker", "plots are drawn in the run"

    @classmethod
    def in_process(cls) -> PlotWorker:
        """No helper: ``collect`` draws every job in this process."""
        return cls(start=False)

    def __init__(self, start: bool = True, *, later: bool = False) -> None:
        """``start`` False: no helper, ``collect`` draws here. ``later``: the helper starts at
        ``launch()`` (or at ``submit``), not now."""
        self._jobs: list[PlotJob] = []
        self._sent = False
        self._checked = False
        self._start_now_or_later(start, later)  # the helper loads matplotlib while the run goes on

    def submit(self, jobs: Sequence[PlotJob]) -> None:
        """Hand the figures to the helper, which starts drawing; ``collect`` waits for them."""
        self._jobs = list(jobs)
        self._sent = False
        self.launch()
        if self._proc is not None and self._ready():
            try:
                self._conn.send(self._jobs)
                self._sent = True
            except (OSError, BrokenPipeError, ValueError) as exc:
                log.debug("plot helper gone (%s): plots are drawn in the run", exc)
                self.close()

    def collect(self, skip=lambda: False) -> dict[str, str | None]:
        """{file name: error or None} for the submitted jobs; what the helper did not draw is
        drawn here. ``skip()`` True stops drawing (the helper is stopped)."""
        done: dict[str, str | None] = {}
        pending = list(self._jobs)
        if self._sent:
            try:
                while pending and not skip():
                    if self._conn.poll(0.1):
                        name, error = self._conn.recv()
                        done[name] = error
                        pending = [j for j in pending if j.name != name]
                    elif self._proc.poll() is not None:
                        raise EOFError("the helper exited")
            except (EOFError, OSError) as exc:
                log.debug("plot helper gone (%s): drawing the rest in the run", exc)
            self.close(wait=not pending)
        for job in pending:
            if skip():
                break
            done[job.name] = draw_here(job)
        for job in self._jobs:  # a figure the helper was stopped in, or that failed, leaves no file
            if done.get(job.name, "") is not None:
                with contextlib.suppress(OSError):
                    os.unlink(job.path)
        self._jobs = []
        return done

    def _ready(self) -> bool:
        if self._checked:
            return True
        if helper_process.ready(self._conn):
            self._checked = True
            return True
        self.close()
        return False

    def close(self, wait: bool = True) -> None:
        """Stop the helper; ``wait`` False stops it at once, in the middle of a figure."""
        self._to_launch = False
        helper_process.close(self._proc, self._conn, (2.0 if self._sent else 0.2) if wait else 0.0)
        self._proc = self._conn = None


if __name__ == "__main__":  # pragma: no cover - the helper, started by PlotWorker
    _serve(helper_process.connection_from_argv())
    helper_process.leave()
