"""Threads for the compiled kernels: the core's OpenMP loops (``lio.mapping._voxel_map``) and,
in 2D runs, numba's ``prange`` (``lio.runtime.jit``).

The kernels that run on several threads split work whose items are independent (one query,
point or particle each), so their results are the same on any number of threads: reruns stay
byte-identical whatever the machine.

Importing this module makes idle OpenMP threads sleep instead of spinning: between two kernels
the run's other process (the bag helper) needs that core. libgomp reads the setting when it is
first loaded, so the kernel modules import this module before their compiled part. It is left
alone when the user set it in the environment.
"""

from __future__ import annotations

import os
import sys

if "OMP_WAIT_POLICY" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"


def _available() -> int:
    """The cores, or fewer when the environment caps the kernels' threads (OMP_NUM_THREADS, or
    NUMBA_NUM_THREADS as before the compiled core)."""
    cores = os.cpu_count() or 1
    for name in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS"):
        value = os.environ.get(name, "").split(",")[0].strip()
        if value.isdigit() and int(value) > 0:
            cores = min(cores, int(value))
    return cores


AVAILABLE = _available()
_threads = AVAILABLE


def use_threads(threads: int) -> None:
    """Run the kernels on ``threads`` threads (LIO-SAM numberOfCores; -1 or 0: all)."""
    global _threads
    _threads = AVAILABLE if threads < 1 else min(int(threads), AVAILABLE)
    if "numba" in sys.modules:  # the 2D kernels are loaded
        from lio.runtime import jit

        jit.use_threads(_threads)


def threads() -> int:
    """How many threads the kernels run on (``use_threads``)."""
    return _threads
