"""The project's numba, for the 2D kernels (``lio.slam2d``): they are made with the ``njit`` and
``prange`` from here. The 3D path's kernels are the compiled core (setup.py) and never load numba.

Importing this module sets numba up once for the process:

- the threads (OpenMP's threading layer, idle threads that sleep, ``lio.runtime.threads``'s count);
- numba's numpy support, loaded without scipy.linalg. A process's first kernel call makes
  numba load its numpy implementations, and ``numba.np.arraymath`` imports scipy.linalg there
  for one question: is a BLAS at hand for the inner product of ``np.correlate`` and
  ``np.convolve``? No kernel here calls either. That import was the larger part of numba's
  first call: 0.065 s of every run's start-up in a fast hour, 0.15-0.3 s in a slow one. So
  the module is loaded here with scipy.linalg out of reach, and numba takes the answer
  "no BLAS" (those two would loop instead). Nothing else changes: a kernel that calls
  ``np.linalg`` still finds scipy's LAPACK, which numba looks up when such a kernel is
  compiled or first called, after this import. When scipy.linalg is loaded already, numba's
  own import runs unchanged.
"""

from __future__ import annotations

import importlib.abc
import os
import sys
import threading

import numba
from numba import njit, prange

from lio.runtime import threads as _threads  # idle OpenMP threads sleep (set before libgomp loads)

if "NUMBA_THREADING_LAYER" not in os.environ:
    # OpenMP, else numba's own queue; the TBB these wheels find is too old and would print a
    # warning on every run.
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

__all__ = ["njit", "prange", "use_threads"]

_SCIPY_LINALG = "scipy.linalg"


class _NoScipyLinalg(importlib.abc.MetaPathFinder):
    """Refuses scipy.linalg and its modules to the thread that made it, while it is on
    ``sys.meta_path`` (another thread's import of them goes on as usual)."""

    def __init__(self) -> None:
        self._thread = threading.get_ident()

    def find_spec(self, name, path=None, target=None):
        if threading.get_ident() == self._thread and (name == _SCIPY_LINALG or name.startswith(_SCIPY_LINALG + ".")):
            raise ImportError(f"{name} is kept out while numba loads its numpy support (lio.runtime.jit)")
        return None


def _load_numpy_support() -> None:
    if "numba.np.arraymath" in sys.modules or _SCIPY_LINALG in sys.modules:
        return
    finder = _NoScipyLinalg()
    sys.meta_path.insert(0, finder)
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        sys.meta_path.remove(finder)


_load_numpy_support()


def use_threads(threads: int) -> None:
    """Run numba's kernels on ``threads`` threads (at most numba's own count)."""
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))


if _threads.threads() < numba.config.NUMBA_NUM_THREADS:  # a count chosen before numba was loaded
    use_threads(_threads.threads())
