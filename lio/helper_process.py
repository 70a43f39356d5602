"""Helper processes (plots, loop ICP) started as ``python -m <module> <fd>``, with a connection
over a socket pair.

Why not ``multiprocessing.Process``: spawn and forkserver re-import the caller's main script in
the child. A user's script that calls ``Pipeline(...).run`` without an ``if __name__ ==
"__main__"`` guard would then run again inside the helper. Fork is unsafe in a process that
runs threads. Here the child imports only its own module. It runs in its own session, so the
user's Ctrl-C reaches the run alone. It exits when the run closes the connection or dies.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
from multiprocessing.connection import Connection


def start(module: str) -> tuple[subprocess.Popen, Connection]:
    """Start ``python -m module`` and return it with the run's end of the connection."""
    ours, theirs = socket.socketpair()
    try:
        proc = subprocess.Popen(
            [sys.executable, "-m", module, str(theirs.fileno())],
            pass_fds=(theirs.fileno(),),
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


def connection_from_argv() -> Connection:
    """In the helper: its end of the connection (the file descriptor in argv[1])."""
    return Connection(int(sys.argv[1]))


def stop(proc: subprocess.Popen | None, wait_s: float) -> None:
    """Wait up to ``wait_s`` for the helper to leave, then terminate it."""
    if proc is None:
        return
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=wait_s)
        return
    proc.terminate()
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=2.0)
        return
    proc.kill()
    proc.wait()
