"""Degenerate but legal data keeps running (issue 10): scans far apart, a corridor, clocks
apart, a sensor spinning the other way. Short simulated bags; the figures for long ones are
in the notes (tools/benchmark.py measures accuracy)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lio.commands.cli import main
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
    """Points in firing order, no time field: sensor.deskew azimuth with the sensor's spin
    (the simulator's config says both). A config with the wrong spin is not corrected
    behind the user's back: it is told what the storage order suggests."""
    sim = simulate(tmp_path / "sim", profile="drive", seed=4, duration_s=10.0, gps=False, layout="xyzi", spin="ccw")
    cfg = sim.config_yaml.read_text()
    assert "spin: ccw" in cfg and "deskew: azimuth" in cfg
    rep, _ = _run(sim, tmp_path, capsys)
    assert rep["deskew"]["used"] == "azimuth" and "spin ccw" in rep["deskew"]["why"]
    assert rep["evaluation"]["ate_rmse_m"] < 0.3
    wrong = tmp_path / "cw.yaml"
    wrong.write_text(cfg.replace("spin: ccw", "spin: cw"))
    rc = main(["run", str(sim.bag_path), "-c", str(wrong), "-o", str(tmp_path / "cw"), "-q", "--no-plots"])
    assert rc == 0
    rep = json.loads((tmp_path / "cw" / "report.json").read_text())
    assert any("stored turning counter-clockwise" in w for w in rep["warnings"])
    assert "spin: cw" in (tmp_path / "cw" / "config.yaml").read_text()  # as given: the run says, it does not guess


@pytest.fixture(scope="module")
def moving_walk(tmp_path_factory):
    """14 s of the handheld walk (9-axis IMU), to be started while walking."""
    return simulate(tmp_path_factory.mktemp("walk") / "sim", profile="walk", seed=7, duration_s=14.0, gps=False)


def _true_velocity_in_map(sim, first_pose_map: np.ndarray, t0_s: float) -> np.ndarray:
    """The LiDAR's true velocity at ``t0_s`` in the run's map frame (the first pose's frame)."""
    from scipy.spatial.transform import Rotation

    gt = np.loadtxt(sim.gt_lidar_tum)
    k = int(np.argmin(np.abs(gt[:, 0] - t0_s)))
    v_world = (gt[k + 1, 1:4] - gt[k - 1, 1:4]) / (gt[k + 1, 0] - gt[k - 1, 0])
    R_world_lidar0 = Rotation.from_quat(gt[k, 4:8]).as_matrix()
    return first_pose_map[:3, :3] @ R_world_lidar0.T @ v_world


@pytest.mark.parametrize("start_s", [10.0, 12.0])
def test_a_bag_that_starts_while_walking_starts_the_imu_at_the_walkers_velocity(moving_walk, start_s):
    """The first two sweeps, deskewed by the IMU and aligned, give the velocity at the first
    mapped scan; from rest, or with the average over the interval, it was 0.3-1.4 m/s off."""
    from lio.config import load_config
    from lio.pipeline import Pipeline

    cfg, _ = load_config(moving_walk.config_yaml)
    result = Pipeline(cfg).run(moving_walk.bag_path, None, start_s=start_s, duration_s=1.5, write_plots=False)
    v = np.asarray(result.report["imu"]["initial_velocity_m_s"])
    truth = _true_velocity_in_map(moving_walk, result.poses[0], result.stamps_ns[0] * 1e-9)
    assert np.linalg.norm(truth) > 1.0  # walking
    assert np.linalg.norm(v - truth) < 0.25, (v, truth)
