"""lio.runtime.jit: numba's numpy support is loaded without scipy.linalg, and nothing else changes."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _run(script: str) -> list[str]:
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout.split()


def test_the_first_kernel_call_leaves_scipy_linalg_unloaded_and_linalg_kernels_still_work():
    words = _run(
        "import sys\n"
        "import numpy as np\n"
        "from lio.runtime.jit import njit\n"
        "njit(lambda a: a.sum())(np.arange(5.0))\n"  # the process's first kernel call
        "import numba.np.arraymath as arraymath\n"
        "print('scipy.linalg' in sys.modules, arraymath._HAVE_BLAS)\n"
        # A kernel that needs LAPACK, compiled after: numba still finds scipy's.
        "from lio.runtime.jit import njit\n"
        "eigh = njit(lambda a: np.linalg.eigh(a))\n"
        "a = np.array([[2.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 4.0]])\n"
        "print(np.allclose(eigh(a)[0], np.linalg.eigh(a)[0]))\n"
        "import scipy.linalg\n"
        "print(np.allclose(scipy.linalg.inv(a) @ a, np.eye(3)))\n"
    )
    assert words == ["False", "False", "True", "True"]


@pytest.mark.parametrize("first", ["scipy.linalg", "numba.np.arraymath"])
def test_a_process_that_loaded_it_first_keeps_numbas_own_import(first):
    words = _run(
        f"import {first}\n"
        "import lio.runtime.jit\n"
        "import sys, numba.np.arraymath as arraymath\n"
        "print('scipy.linalg' in sys.modules, arraymath._HAVE_BLAS)\n"
    )
    assert words == ["True", "True"]


def test_only_the_loading_thread_is_refused_scipy_linalg():
    words = _run(
        "import sys, threading\n"
        "from lio.runtime.jit import _NoScipyLinalg\n"
        "finder = _NoScipyLinalg()\n"
        "sys.meta_path.insert(0, finder)\n"
        "try:\n"
        "    import scipy.linalg\n"
        "    print('imported')\n"
        "except ImportError:\n"
        "    print('refused')\n"
        "other = []\n"
        "t = threading.Thread(target=lambda: other.append(__import__('scipy.linalg').linalg.inv))\n"
        "t.start(); t.join()\n"
        "print(len(other))\n"
        "sys.meta_path.remove(finder)\n"
    )
    assert words == ["refused", "1"]
