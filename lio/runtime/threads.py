"""Threads for the compiled kernels (numba ``prange``).

The kernels that run on several threads split work whose items are independent (one query,
point or particle each), so their results are the same on any number of threads: reruns stay
byte-identical whatever the machine.

Importing this module chooses numba's threading layer (OpenMP, else numba's own queue; the TBB
these wheels find is too old and would print a warning on every run) and makes idle OpenMP
threads sleep instead of spinning: between two kernels the run's other process (the bag
helper) needs that core. Both are left alone when the user set them in the environment.
"""

from __future__ import annotations

import os

import numba

if "OMP_WAIT_POLICY" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"  # read by libgomp when numba first loads it
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


def use_threads(threads: int) -> None:
    """Run the kernels on ``threads`` threads (LIO-SAM numberOfCores; -1 or 0: all)."""
    available = numba.config.NUMBA_NUM_THREADS
    numba.set_num_threads(available if threads < 1 else min(int(threads), available))


def threads() -> int:
    """How many threads the kernels run on (``use_threads``)."""
    return int(numba.get_num_threads())
