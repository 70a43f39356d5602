"""Shared fixtures: short simulated bags, made once per test session.

The bags are short (about 12 s: 3 s at rest, then motion) so the whole suite stays within a
few minutes on 2 cores. Tests that corrupt a bag copy it first; the fixtures are read-only.
"""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")

SHORT_S = 12.0


def _simulate(root: Path, name: str, **kwargs):
    from lio.sim import simulate

    return simulate(root / name, seed=kwargs.pop("seed", 7), **kwargs)


@pytest.fixture(scope="session")
def sim_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("sim")


@pytest.fixture(scope="session")
def drive_bag(sim_root):
    """12 s drive, ROS1, Velodyne layout, 9-axis IMU, GPS. Returns the SimResult."""
    return _simulate(sim_root, "drive", profile="drive", duration_s=SHORT_S, fmt="ros1", layout="velodyne")


@pytest.fixture(scope="session")
def walk_bag(sim_root):
    """12 s handheld walk, ROS2 sqlite, Ouster layout, 6-axis IMU mounted rotated."""
    return _simulate(
        sim_root,
        "walk",
        profile="walk",
        duration_s=SHORT_S,
        fmt="ros2",
        layout="ouster",
        six_axis=True,
        imu_rotated=True,
    )


@pytest.fixture()
def drive_config(drive_bag):
    from lio.config import load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    return cfg


# Test time by folder (tests/unit: fast, no simulated run; tests/e2e: runs on simulated bags),
# summed over setup, call and teardown of every test, on every worker.
_FOLDER_TIME_S: dict[str, list[float]] = {}


def pytest_runtest_logreport(report):
    parts = report.nodeid.split("/")
    folder = parts[1] if len(parts) > 2 and parts[0] == "tests" else "other"
    entry = _FOLDER_TIME_S.setdefault(folder, [0.0, 0])
    entry[0] += report.duration
    entry[1] += report.when == "call"


def pytest_terminal_summary(terminalreporter):
    if _FOLDER_TIME_S:
        shown = ", ".join(f"{k} {v[0]:.0f} s over {v[1]} tests" for k, v in sorted(_FOLDER_TIME_S.items()))
        terminalreporter.write_line(f"test time by folder (summed over the workers): {shown}")
