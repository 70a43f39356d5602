"""Exit codes for signals from the first line of the ``lio`` command on: 130 for SIGINT, 143
for SIGTERM. Kept free of heavy imports so the handlers are in place before typer, numpy or
gtsam start loading; a run replaces them with graceful ones (lio.pipeline) while it maps."""

from __future__ import annotations

import contextlib
import os
import signal
import sys

received: list[int] = []


def _on_signal(signum, frame) -> None:
    received.append(signum)
    raise KeyboardInterrupt


_hook_before: list = []  # sys.unraisablehook as it was when install() first replaced it


def _unraisable(unraisable) -> None:
    """Python's report of an exception it cannot raise, one from a weakref callback or a
    ``__del__``: quiet for the KeyboardInterrupt of a signal ``received`` holds (a signal
    during an import can land in importlib's module-lock callback, and the report was a
    traceback on the user's screen). The command sees ``received`` and exits 130 or 143."""
    if received and isinstance(unraisable.exc_value, KeyboardInterrupt):
        return
    (_hook_before[0] if _hook_before else sys.__unraisablehook__)(unraisable)


def _record(signum, frame) -> None:
    received.append(signum)


@contextlib.contextmanager
def deferred():
    """SIGINT and SIGTERM are recorded in ``received`` but raise nothing inside the block: a
    second Ctrl-C must not cut short the saving of what the first one stopped. The command
    exits 130/143 from ``received`` afterwards."""
    try:
        before = {sig: signal.signal(sig, _record) for sig in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def install() -> None:
    received.clear()
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _on_signal)
    except ValueError:  # not the main thread (an embedding program): leave its handlers alone
        return
    if sys.unraisablehook is not _unraisable:
        _hook_before[:] = [sys.unraisablehook]
        sys.unraisablehook = _unraisable


def exit_now(rc: int) -> None:
    """Leave with ``rc`` without Python's finalisation: a KeyboardInterrupt that passed through
    a library's embedded Python code (pybind11's exec) makes CPython's exit re-raise SIGINT,
    which would report death by signal instead of 130/143."""
    import logging

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    os._exit(rc)


def entry() -> None:
    """The console script and ``python -m lio``."""
    install()
    try:
        from lio.runtime import gc_pause, malloc

        malloc.tune()
        with gc_pause.paused():
            from lio.commands.cli import main
    except BaseException:  # noqa: BLE001 - a signal while the program loads
        if received:
            sys.stderr.write(f"lio: interrupted by {signal.Signals(received[0]).name}\n")
            exit_now(128 + received[0])
        raise
    rc = main(install_handlers=False)
    if rc in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        # The exit handlers still run (helpers stopped, a cluster's semaphores released, else
        # multiprocessing's resource tracker warns of leaks), with further signals recorded only.
        run_exit_handlers = getattr(__import__("atexit"), "_run_exitfuncs", None)
        if run_exit_handlers is not None:
            with deferred(), contextlib.suppress(BaseException):
                run_exit_handlers()
        exit_now(rc)
    finish(rc)


def finish(rc: int) -> None:
    """Leave with ``rc`` once the command is done. Tearing down the interpreter (numba, gtsam,
    matplotlib, scipy modules) delayed every command after its last output. When no
    other thread runs and no profiler watches, the exit handlers (helpers stopped, temporary
    folders removed, logs flushed) run and the process leaves without the teardown; else
    Python exits as usual."""
    import atexit
    import threading

    run_exit_handlers = getattr(atexit, "_run_exitfuncs", None)
    # Under a profiler or a tracer (cProfile, pyinstrument, coverage), which write their
    # results after the program returns, Python exits as usual.
    watched = sys.getprofile() is not None or sys.gettrace() is not None
    if run_exit_handlers is None or watched or threading.active_count() > 1:
        sys.exit(rc)
    run_exit_handlers()
    exit_now(rc)
