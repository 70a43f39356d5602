"""lio.runtime.threads: how many threads the compiled kernels run on."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def _available(env: dict[str, str]) -> int:
    script = "from lio.runtime import threads; print(threads.AVAILABLE, threads.threads())"
    clean = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", script], env={**clean, **env}, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    available, current = (int(w) for w in out.stdout.split())
    assert current == available
    return available


@pytest.mark.parametrize("name", ["OMP_NUM_THREADS", "NUMBA_NUM_THREADS"])
def test_the_environment_caps_the_kernels_threads(name):
    cores = os.cpu_count() or 1
    assert _available({}) == cores
    assert _available({name: "1"}) == 1
    assert _available({name: str(cores + 5)}) == cores
    assert _available({name: "nonsense"}) == cores


def test_use_threads_takes_the_configs_count_within_the_cores():
    from lio.runtime import threads

    try:
        threads.use_threads(1)
        assert threads.threads() == 1
        threads.use_threads(0)  # LIO-SAM's numberOfCores <= 0: all
        assert threads.threads() == threads.AVAILABLE
        threads.use_threads(threads.AVAILABLE + 3)
        assert threads.threads() == threads.AVAILABLE
    finally:
        threads.use_threads(threads.AVAILABLE)
