"""Helper processes (plots, loop ICP) started as ``python -m <module> <fd>``, with a connection
over a socket pair.

Why not ``multiprocessing.Process``: spawn and forkserver re-import the caller's main script in
the child. A user's script that calls ``Pipeline(...).run`` without an ``if __name__ ==
"__main__"`` guard would then run again inside the helper. Fork is unsafe in a process that
runs threads. Here the child imports only its own module. It runs in its own session, so the
user's Ctrl-C reaches the run alone. It exits when the run closes the connection or dies.
"""

from __future__ import annotations

import abc
import contextlib
import logging
import os
import select
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from typing import Self

log = logging.getLogger(__name__)
START_TIMEOUT_S = 60.0  # a helper loads matplotlib or small_gicp; a machine that slow works in the run
READY = "ready"


def start(
    module: str, pass_fds: tuple[int, ...] = (), args: tuple[str, ...] = ()
) -> tuple[subprocess.Popen, Connection]:
    """Start ``python -m module <fd> *args`` and return it with the run's end of the connection;
    ``pass_fds`` are more descriptors the helper keeps open."""
    ours, theirs = socket.socketpair()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, str(theirs.fileno()), *args],
            pass_fds=(theirs.fileno(), *pass_fds),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    return proc, Connection(ours.detach())


class StartsOnce(abc.ABC):
    """A run-side worker whose helper (``python -m <module>``) starts once: when made, or at
    ``launch()`` when made with ``later``. A helper that cannot start leaves ``_proc`` None;
    the worker then does the work in the run, as ``otherwise`` says."""

    module: str
    otherwise: str

    def _start_now_or_later(self, wanted: bool, later: bool) -> None:
        self._proc, self._conn = None, None
        self._to_launch = wanted
        if not later:
            self.launch()

    @abc.abstractmethod
    def close(self) -> None:
        """Stop the helper (each worker knows how its own finishes)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def launch(self) -> None:
        """Start the helper, once; after ``close`` (``_to_launch`` False) never."""
        if not self._to_launch:
            return
        self._to_launch = False
        try:
            self._proc, self._conn = start(self.module)
        except (OSError, RuntimeError, ValueError) as exc:
            log.debug("%s not started (%s): %s", self.module, exc, self.otherwise)


def connection_from_argv() -> Connection:
    """In the helper: its end of the connection (the file descriptor in argv[1]); the
    allocator tuned as in the run (``lio.runtime.malloc``), and the garbage collector paused while the
    helper loads (``lio.runtime.gc_pause``; ``serving`` resumes it)."""
    from lio.runtime import gc_pause, malloc

    gc_pause.pause()
    malloc.tune()
    return Connection(int(sys.argv[1]))


def serving(conn: Connection) -> None:
    """In the helper, once its imports are done: the garbage collector back on (paused by
    ``connection_from_argv``), Ctrl-C is the run's to handle; tell the run."""
    from lio.runtime import gc_pause

    gc_pause.resume()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    conn.send(READY)


def leave() -> None:
    """In the helper, when its work is done and sent: exit now. The interpreter's clean-up of
    numba, gtsam and matplotlib takes a noticeable time, which the run would wait for; the helper has
    nothing left to flush (its output goes nowhere, its answers are sent)."""
    os._exit(0)


def ready(conn: Connection, timeout_s: float = START_TIMEOUT_S) -> bool:
    """In the run: the helper said READY within ``timeout_s``."""
    try:
        return bool(conn.poll(timeout_s)) and conn.recv() == READY
    except (EOFError, OSError):
        return False


def close(proc: subprocess.Popen | None, conn: Connection | None, wait_s: float) -> None:
    """Tell the helper to leave (None on the connection), close it, and stop the process."""
    if conn is not None:
        with contextlib.suppress(OSError, ValueError):
            conn.send(None)
        conn.close()
    stop(proc, wait_s)


def stop(proc: subprocess.Popen | None, wait_s: float) -> None:
    """Wait up to ``wait_s`` for the helper to leave, then terminate it."""
    if proc is None:
        return
    if wait_exit(proc, wait_s):
        return
    proc.terminate()
    if wait_exit(proc, 2.0):
        return
    proc.kill()
    proc.wait()


def wait_exit(proc: subprocess.Popen, timeout_s: float) -> bool:
    """Whether ``proc`` ended within ``timeout_s`` (it is then reaped). ``Popen.wait`` with a
    timeout polls, sleeping up to 50 ms between looks, so a helper that leaves at once was seen
    gone up to 50 ms late, at the end of every run; a pidfd (Linux) is readable the moment the
    process ends. Elsewhere, or without pidfds, ``Popen.wait``."""
    if proc.returncode is not None:
        return True
    fd = None
    with contextlib.suppress(AttributeError, OSError):  # no os.pidfd_open, or the kernel has none
        fd = os.pidfd_open(proc.pid)
    if fd is None:
        try:
            proc.wait(timeout=timeout_s)
            return True
        except subprocess.TimeoutExpired:
            return False
    try:
        poller = select.poll()  # not select.select: a descriptor past 1023 is fine
        poller.register(fd, select.POLLIN)
        if not poller.poll(max(timeout_s, 0.0) * 1000.0):
            return False
    finally:
        os.close(fd)
    proc.wait()
    return True
