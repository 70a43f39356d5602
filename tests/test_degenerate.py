"""Degenerate but legal data keeps running (issue 10): scans far apart, a corridor, clocks
apart, a sensor spinning the other way. Short simulated bags; the figures for long ones are
in the notes (tools/benchmark.py measures accuracy)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lio.cli import main
from lio.sim import simulate


def _run(sim, tmp_path, capsys, name="run"):
    out = tmp_path / name
    rc = main(
        [
            "run",
            str(sim.bag_path),
            "-c",
            str(sim.config_yaml),
            "-o",
            str(out),
            "--gt",
            str(sim.gt_lidar_tum),
            "-q",
            "--no-plots",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    return json.loads((out / "report.json").read_text()), out


def _path_lengths(out, sim) -> tuple[float, float]:
    est = np.loadtxt(out / "poses.tum")
    gt = np.loadtxt(sim.gt_lidar_tum)
    g = gt[np.searchsorted(gt[:, 0], est[:, 0] - 1e-6)]
    steps = lambda p: np.linalg.norm(np.diff(p[:, 1:4], axis=0), axis=1)  # noqa: E731
    return float(steps(est).sum()), float(steps(g).sum())


def test_two_hertz_dense_lidar_only_scans_far_apart(tmp_path, capsys):
    sim = simulate(
        tmp_path / "sim",
        profile="drive",
        seed=5,
        duration_s=14.0,
        layout="xyzi",
        n_scan=64,
        horizon_scan=1100,
        vfov_deg=(-45.0, 45.0),
        lidar_rate_hz=2.0,
        imu=False,
        gps=False,
    )
    rep, out = _run(sim, tmp_path, capsys)
    assert rep["imu"]["mode"] == "lidar-only" and rep["scans"]["mapped"] == rep["scans"]["read"]
    est_m, gt_m = _path_lengths(out, sim)
    assert gt_m > 40.0 and abs(est_m - gt_m) < 0.05 * gt_m  # no jitter: the path is as long as the true one
    assert rep["scans"].get("deskew_refinements", 0) > 0
    assert rep["evaluation"]["ate_rmse_m"] < 0.5


def test_corridor_degenerate_along_its_axis_keeps_running_and_says_so(tmp_path, capsys):
    sim = simulate(tmp_path / "sim", profile="corridor", seed=2, duration_s=12.0, gps=False)
    rep, out = _run(sim, tmp_path, capsys)
    deg = rep["degeneracy"]
    assert deg["share"] > 0.5 and abs(deg["free_translation_axis_map"][0]) > 0.9  # the corridor runs along x
    assert any("degenerate" in w and "IMU alone" in w for w in rep["warnings"])
    est_m, gt_m = _path_lengths(out, sim)
    assert 0.5 * gt_m < est_m < 1.5 * gt_m  # dead reckoning along the axis: rough, not lost
    poses = np.loadtxt(out / "poses.tum")
    assert np.abs(poses[:, 2:4]).max() < 0.5  # across the corridor and in height the walls hold it


@pytest.mark.parametrize("offset_s", [2.5, -1.5])
def test_imu_on_another_clock_is_measured_and_moved(tmp_path, capsys, offset_s):
    sim = simulate(tmp_path / "sim", profile="drive", seed=3, duration_s=10.0, gps=False, imu_clock_offset_s=offset_s)
    rep, _ = _run(sim, tmp_path, capsys)
    assert rep["imu"]["clock_offset_s"] == pytest.approx(offset_s, abs=0.01)
    assert rep["imu"]["resets"] == []
    assert any("IMU header stamps run" in w for w in rep["warnings"])
    assert rep["evaluation"]["ate_rmse_m"] < 0.3


def test_counter_clockwise_sensor_without_time_field(tmp_path, capsys):
    sim = simulate(tmp_path / "sim", profile="drive", seed=4, duration_s=10.0, gps=False, layout="xyzi", spin="ccw")
    rep, _ = _run(sim, tmp_path, capsys)
    assert rep["sensor_measured"]["spin"] == "ccw"
    assert any("counter-clockwise" in w for w in rep["warnings"])
    cfg = (tmp_path / "run" / "config.yaml").read_text()
    assert "spin: ccw" in cfg  # the effective config reproduces the run
    assert rep["evaluation"]["ate_rmse_m"] < 0.3
