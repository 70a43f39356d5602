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
