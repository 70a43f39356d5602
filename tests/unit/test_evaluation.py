"""Trajectory metrics: agree with evo's CLI, zero for identical input, known drifts recovered."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from evo.core import transformations as tf
from evo.tools import file_interface

from lio.errors import LioError
from lio.output import evaluation, writers

EVO_APE = Path(sys.executable).parent / "evo_ape"
T0_NS = 1_700_000_000_000_000_000


def _yaw_pose(yaw: float, xyz) -> np.ndarray:
    T = tf.rotation_matrix(yaw, [0, 0, 1])
    T[:3, 3] = xyz
    return T


def _circle(n: int = 400, radius_m: float = 40.0, closed: bool = True) -> np.ndarray:
    """Poses around a circle (path ~251 m), yaw tangent, a gentle climb when not closed."""
    angle = np.linspace(0.0, 2 * np.pi, n, endpoint=closed)
    z = np.zeros(n) if closed else np.linspace(0, 3, n)
    return np.stack(
        [_yaw_pose(a + np.pi / 2, (radius_m * np.cos(a), radius_m * np.sin(a), zi)) for a, zi in zip(angle, z)]
    )


def _line(n: int, step_m: float = 1.0) -> np.ndarray:
    return np.stack([_yaw_pose(0.0, (k * step_m, 0.0, 0.0)) for k in range(n)])


def _stamps(n: int, dt_ns: int = 100_000_000) -> np.ndarray:
    return T0_NS + dt_ns * np.arange(n, dtype=np.int64) + 123_456_789


def _drifted(poses: np.ndarray, seed: int = 0) -> np.ndarray:
    """A wrong global frame, a slow yaw drift and noise: what an odometry estimate looks like."""
    rng = np.random.default_rng(seed)
    offset = _yaw_pose(0.3, (5.0, -2.0, 1.0))
    est = []
    for k, T in enumerate(poses):
        drift = _yaw_pose(np.deg2rad(0.01) * k, rng.normal(0, 0.05, 3))
        est.append(offset @ drift @ T)
    return np.stack(est)


@pytest.fixture(scope="module")
def tum_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("eval")
    gt = _circle(closed=False)
    est = _drifted(gt)
    stamps = _stamps(len(gt))
    gt_path = writers.write_tum(d / "gt.tum", stamps, gt)
    # The estimate is stamped 2 ms late: association within max_diff must still pair them.
    est_path = writers.write_tum(d / "est.tum", stamps + 2_000_000, est)
    return d, gt_path, est_path


def test_ate_agrees_with_evo_cli(tum_pair):
    d, gt_path, est_path = tum_pair
    zip_path = d / "ape.zip"
    subprocess.run(
        [
            str(EVO_APE),
            "tum",
            str(gt_path),
            str(est_path),
            "-a",
            "--no_warnings",
            "--silent",
            "--save_results",
            str(zip_path),
        ],
        check=True,
        cwd=d,
        capture_output=True,
        timeout=60,
    )
    cli_rmse = file_interface.load_res_file(str(zip_path)).stats["rmse"]

    m = evaluation.evaluate(gt_path, est_path, align="se3")
    assert m["ate_rmse_m"] == pytest.approx(cli_rmse, abs=1e-6)
    assert m["ate_rmse_m"] > 0.05  # the drift is really there
    assert m["matched_poses"] == 400
    assert m["gt_path_length_m"] == pytest.approx(2 * np.pi * 40.0, rel=0.01)


def test_identical_trajectories_give_zero(tum_pair):
    _, gt_path, _ = tum_pair
    for align in evaluation.ALIGN_MODES:
        m = evaluation.evaluate(gt_path, gt_path, align=align, segment_lengths_m=(50, 100))
        assert m["ate_rmse_m"] < 1e-6 and m["ate_max_m"] < 1e-6
        assert all(r["trans_pct"] < 1e-6 and r["rot_deg_per_100m"] < 1e-6 for r in m["rpe"])
        assert m["end_to_end_aligned_m"] < 1e-6


def test_constant_offset_without_alignment():
    gt = _circle()
    est = gt.copy()
    est[:, :3, 3] += [1.0, 2.0, 2.0]  # |offset| = 3 m
    stamps = _stamps(len(gt))
    gt_traj = file_interface.PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps * 1e-9)
    est_traj = file_interface.PoseTrajectory3D(poses_se3=list(est), timestamps=stamps * 1e-9)

    m = evaluation.evaluate(gt_traj, est_traj, align="none")
    assert m["ate_rmse_m"] == pytest.approx(3.0, abs=1e-9)
    assert m["ate_max_m"] == pytest.approx(3.0, abs=1e-9)
    assert m["end_to_end_aligned_m"] == pytest.approx(3.0, abs=1e-9)
    assert m["rpe"][0]["trans_pct"] == pytest.approx(0.0, abs=1e-9)  # offsets cancel in RPE
    # SE(3) alignment removes the offset entirely.
    assert evaluation.evaluate(gt_traj, est_traj, align="se3")["ate_rmse_m"] < 1e-9
    assert est_traj.positions_xyz[0] == pytest.approx(est[0, :3, 3])  # caller's copy untouched


def test_rpe_is_percent_drift_per_segment():
    gt = _line(301)  # 300 m straight, a pose per metre
    est = gt.copy()
    est[:, 0, 3] *= 1.01  # 1 % scale drift: 1 m of error every 100 m
    stamps = _stamps(len(gt)) * 1e-9
    gt_traj = file_interface.PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    est_traj = file_interface.PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    m = evaluation.evaluate(gt_traj, est_traj, align="none", segment_lengths_m=(50, 100, 500))
    by_length = {r["segment_m"]: r for r in m["rpe"]}
    assert by_length[100.0]["trans_pct"] == pytest.approx(1.0, rel=1e-9)
    assert by_length[50.0]["trans_pct"] == pytest.approx(1.0, rel=1e-9)
    # Every pose with 100 m of GT path after it (201), and 10 more within the 10 % tolerance;
    # those are 90-99 m long and still give 1 % because each error is divided by its length.
    assert by_length[100.0]["pairs"] == 211
    assert by_length[500.0]["trans_pct"] is None and by_length[500.0]["pairs"] == 0


def test_rpe_rotation_in_degrees_per_100m():
    gt = _line(301)
    est = np.stack([_yaw_pose(np.deg2rad(0.02) * k, T[:3, 3]) for k, T in enumerate(gt)])
    stamps = _stamps(len(gt)) * 1e-9
    gt_traj = file_interface.PoseTrajectory3D(poses_se3=list(gt), timestamps=stamps)
    est_traj = file_interface.PoseTrajectory3D(poses_se3=list(est), timestamps=stamps)
    m = evaluation.evaluate(gt_traj, est_traj, align="none")
    assert m["rpe"][0]["rot_deg_per_100m"] == pytest.approx(2.0, rel=1e-6)  # 0.02 deg per m


def test_end_to_end_gap_of_closed_loop(tmp_path):
    gt = _circle(closed=True)
    est = gt.copy()
    est[-1, :3, 3] += [0.3, 0.4, 0.0]  # the loop fails to close by 0.5 m
    stamps = _stamps(len(gt))
    gt_path = writers.write_tum(tmp_path / "gt.tum", stamps, gt)
    est_path = writers.write_tum(tmp_path / "est.tum", stamps, est)
    m = evaluation.evaluate(gt_path, est_path, align="none")
    assert m["end_to_end_gap_gt_m"] == pytest.approx(0.0, abs=1e-6)
    assert m["end_to_end_gap_est_m"] == pytest.approx(0.5, abs=1e-6)
    assert m["end_to_end_gap_error_m"] == pytest.approx(0.5, abs=1e-6)
    assert m["end_to_end_aligned_m"] == pytest.approx(0.5, abs=1e-6)


def test_format_metrics_names_every_figure(tum_pair):
    _, gt_path, est_path = tum_pair
    m = evaluation.evaluate(gt_path, est_path, segment_lengths_m=(100, 1000))
    text = evaluation.format_metrics(m)
    for label in ("ATE RMSE", "RPE translation (100 m segments)", "deg/100 m", "end-to-end gap, estimate", "n/a"):
        assert label in text
    assert f"{m['ate_rmse_m']:.4f} m" in text


def test_errors_are_actionable(tmp_path, tum_pair):
    _, gt_path, est_path = tum_pair
    with pytest.raises(LioError, match="does not exist"):
        evaluation.evaluate(tmp_path / "missing.tum", est_path)
    with pytest.raises(LioError, match="unknown alignment"):
        evaluation.evaluate(gt_path, est_path, align="affine")
    far = writers.write_tum(tmp_path / "far.tum", _stamps(5) + 10**12, _line(5))
    with pytest.raises(LioError, match="within 0.01 s"):
        evaluation.evaluate(gt_path, far)


def test_plot_errors_writes_png(tmp_path, tum_pair):
    import matplotlib.image as mpimg

    _, gt_path, est_path = tum_pair
    m = evaluation.evaluate(gt_path, est_path)
    path = evaluation.plot_errors(tmp_path / "errors.png", gt_path, est_path, m, "test bag")
    img = mpimg.imread(path)
    assert img.shape[0] > 400 and img.shape[1] > 400
    assert (img[..., :3] < 0.95).any(axis=2).mean() > 0.02
