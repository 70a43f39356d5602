"""The Dask side of ``lio batch`` and ``lio tune``: the cluster, its workers, and stopping them.

- ``check_scheduler`` checks a ``--scheduler`` address and connects with a bounded timeout,
  before anything is written.
- ``open_cluster`` starts a ``LocalCluster`` whose workers ignore Ctrl-C (the command
  handles it and stops them) and log nothing to the terminal: a run's log goes to its own
  ``run.log``, the command shows the progress.
- ``StopSignal`` is a flag the command raises on SIGINT/SIGTERM; a task's run looks for it
  through its progress callback (``stop_check``) and ends with ``Cancelled``, which leaves
  the run's folder as it was.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import threading
import time
import uuid
from pathlib import Path

from lio.errors import Cancelled, ConfigError

CONNECT_TIMEOUT_S = 10.0
# Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, and setting any of glibc's
# malloc thresholds turns off its adaptive mmap threshold, so every array above 128 KiB was
# mapped and unmapped afresh. The workers start with the ceiling glibc's adaptation reaches on
# 64-bit (32 MiB, trim at twice that), as a plain run does (lio.runtime.malloc).
WORKER_ENV = {
    "MALLOC_MMAP_THRESHOLD_": str(32 << 20),
    "MALLOC_TRIM_THRESHOLD_": str(64 << 20),
    "DASK_LOGGING__DISTRIBUTED": "critical",
}
STOP_POLL_S = 0.5  # how often a task's run asks whether the command stopped
_ADDRESS = re.compile(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")


def check_scheduler(address: str):
    """A Dask client of the scheduler at ``address`` (``tcp://host:port`` or ``tls://``),
    connected within CONNECT_TIMEOUT_S; ConfigError for a bad or unreachable address."""
    from lio.commands import validate

    match = _ADDRESS.fullmatch(address.strip()) if isinstance(address, str) else None
    if match is None or not 1 <= int(match.group(3)) <= 65535:
        raise ConfigError(
            f"--scheduler {validate.shown(address)} is not a Dask scheduler address: give tcp://HOST:PORT "
            "(the address `dask scheduler` prints, port 1-65535)"
        )
    quiet_dask_logging()
    from dask.distributed import Client

    try:
        return Client(address.strip(), timeout=f"{CONNECT_TIMEOUT_S:g}s", set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError and Dask's own, by address and platform
        raise ConfigError(
            f"--scheduler {address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
            f"({type(exc).__name__}); start one (`dask scheduler`) or check the address"
        ) from None


def quiet_dask_logging() -> None:
    """Dask's own messages (a worker slow to stop, a heartbeat lost while the cluster closes)
    are not the user's business; a task that fails says why in its result."""
    for name in ("distributed", "distributed.nanny", "distributed.scheduler", "distributed.worker"):
        logging.getLogger(name).setLevel(logging.CRITICAL)


@contextlib.contextmanager
def _spawning():
    """While the cluster's processes start: SIGINT is held (blocked) in this thread, and the
    event-loop thread Dask starts here inherits that: a terminal's Ctrl-C reaches the whole
    process group, and only the command is to act on it. (A spawned worker starts with an empty
    signal mask, though: one that is still importing when the Ctrl-C comes prints a traceback
    before its preload, ``dask_setup``, ignores SIGINT; the command's exit is unaffected.)
    SIGTERM is recorded meanwhile. Afterwards a held Ctrl-C, or a recorded SIGTERM, raises
    KeyboardInterrupt here: neither is lost."""
    from lio.runtime import signals

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    seen = len(signals.received)
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        with signals.deferred():
            yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)  # a held Ctrl-C is delivered now, and raises
    if len(signals.received) > seen:
        raise KeyboardInterrupt


@contextlib.contextmanager
def _environ(values: dict[str, str]):
    """``values`` in os.environ inside the block: Dask's nanny prefers the process's own
    variables to its pre-spawn config, and an earlier cluster in this process leaves its
    MALLOC_TRIM_THRESHOLD_ there."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def open_cluster(jobs: int, scheduler: str | None):
    """(client, cluster or None): of the scheduler at ``scheduler`` (checked), or of a new
    LocalCluster with ``jobs`` single-threaded worker processes."""
    if scheduler:
        return check_scheduler(scheduler), None
    quiet_dask_logging()
    import dask
    from dask.distributed import Client, LocalCluster

    settings = {
        "distributed.nanny.pre-spawn-environ": WORKER_ENV,
        "distributed.worker.preload": ["lio.commands.cluster"],
    }
    made: list = []
    try:
        with dask.config.set(settings), _environ(WORKER_ENV), _spawning():
            # Dashboard on any free port: two studies on one machine must not fight over 8787.
            made.append(
                LocalCluster(
                    n_workers=jobs,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=":0",
                    silence_logs=logging.CRITICAL,
                )
            )
            made.append(Client(made[0], set_as_default=False))
    except BaseException:
        from lio.runtime import signals

        with signals.deferred():  # a second Ctrl-C must not leave the processes half started
            close(made[1] if len(made) > 1 else None, made[0] if made else None)
        raise
    return made[1], made[0]


def dask_setup(worker=None) -> None:
    """Run in each worker process as it starts (Dask preload): Ctrl-C ignored, and the
    pipeline's log and Python warnings kept off the terminal (a task sends them to its run's
    run.log)."""
    with contextlib.suppress(ValueError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # held at spawn: now ignored, dropped
    lio_log = logging.getLogger("lio")
    lio_log.propagate = False
    lio_log.setLevel(logging.INFO)
    logging.captureWarnings(True)
    logging.getLogger("py.warnings").propagate = False
    quiet_dask_logging()


def close(client, cluster, timeout_s: float = 10.0) -> None:
    """Close the client and the local cluster without Dask's shutdown noise."""
    if client is not None:
        with contextlib.suppress(Exception):  # noqa: BLE001 - a cluster already gone is closed
            client.close(timeout=timeout_s)
    if cluster is not None:
        with contextlib.suppress(Exception):  # noqa: BLE001
            cluster.close(timeout=timeout_s)


class StopSignal:
    """A flag file in the command's output folder: created by the command when it is told to
    stop, looked for by its tasks (the workers write their results into that folder, so they
    see it, on this machine or on a cluster's shared file system). Removed when closed."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder).absolute() / f".lio-stop-{uuid.uuid4().hex}"
        self.name = str(self.path)

    def set(self) -> None:
        with contextlib.suppress(OSError):
            self.path.touch()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.path.unlink()


def stop_check(name: str | None, then=None):
    """A Pipeline progress callback (run in a task) that raises ``Cancelled`` once the flag
    file ``name`` exists, looking at most every STOP_POLL_S; ``then`` is called before."""
    if name is None:
        return then
    flag = Path(name)
    last = [0.0]

    def check(*args) -> None:
        if then is not None:
            then(*args)
        now = time.monotonic()
        if now - last[0] < STOP_POLL_S:
            return
        last[0] = now
        if flag.exists():
            raise Cancelled(f"stopped by the command that started the run (pid {os.getppid()})")

    return check


def task_threads(jobs: int, scheduler: str | None) -> int | None:
    """Cores each run may use: the machine's share of one of ``jobs`` local workers (runs side
    by side must not each start helpers for all cores); on a scheduler's workers, the config's."""
    if scheduler:
        return None
    return max(1, (os.cpu_count() or 1) // max(int(jobs), 1))
