"""How the run waits for a helper process to leave (lio.runtime.helper_process)."""

import os
import subprocess
import sys

import pytest

from lio.runtime import helper_process


def _child(code: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code])


@pytest.mark.parametrize("pidfd", [True, False], ids=["pidfd", "popen-wait"])
def test_wait_exit_reaps_a_helper_that_left_and_reports_one_that_did_not(monkeypatch, pidfd):
    if not pidfd:
        monkeypatch.delattr(os, "pidfd_open", raising=False)
    elif not hasattr(os, "pidfd_open"):
        pytest.skip("no os.pidfd_open on this platform")
    done = _child("raise SystemExit(3)")
    assert helper_process.wait_exit(done, 30.0)
    assert done.returncode == 3  # reaped, with its status
    assert helper_process.wait_exit(done, 0.0)  # already reaped: still True
    stays = _child("import time; time.sleep(60)")
    try:
        assert not helper_process.wait_exit(stays, 0.05)
        assert stays.returncode is None
    finally:
        stays.kill()
    assert helper_process.wait_exit(stays, 30.0)
    assert stays.returncode is not None


def test_stop_terminates_a_helper_that_does_not_leave():
    stays = _child("import time; time.sleep(60)")
    helper_process.stop(stays, 0.05)
    assert stays.returncode is not None  # terminated and reaped


def test_wait_exit_with_descriptors_past_select_s_limit():
    """A run inside a program holding a thousand files (a Dask worker, a user's script): the
    pidfd is then numbered past 1023, which select() cannot take; the wait must still work."""
    import resource

    if not hasattr(os, "pidfd_open"):
        pytest.skip("no os.pidfd_open on this platform")
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 1200:
        pytest.skip("cannot open more than 1200 files here")
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, 1200), hard))
    held = []
    try:
        held = [os.open(os.devnull, os.O_RDONLY) for _ in range(1100)]
        child = _child("pass")
        assert helper_process.wait_exit(child, 30.0)
        assert child.returncode == 0
    finally:
        for fd in held:
            os.close(fd)
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
