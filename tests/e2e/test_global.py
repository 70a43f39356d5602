"""Global consistency on short simulated bags: false loops cannot fold the map, and runs with
GPS (including its outage), or with the walk's 6-axis rotated IMU, stay close to the truth."""

from __future__ import annotations

import numpy as np
import pytest

from lio.loop.detector import LoopCandidate, LoopDetector
from lio.loop.icp import LoopVerification
from lio.output.evaluation import evaluate
from lio.pipeline import Pipeline


def _ate(result, gt_path, tmp_path, name) -> float:
    from lio.output.writers import write_tum

    est = tmp_path / f"{name}.tum"
    write_tum(est, result.stamps_ns, result.poses)
    return evaluate(gt_path, est)["ate_rmse_m"]


class _ExtraCandidate(LoopDetector):
    """The real detector, proposing one extra candidate per query after its own."""

    def __init__(self, cfg, make_candidate):
        super().__init__(cfg)
        self.make_candidate = make_candidate

    def find_candidates(self, i, positions, stamps_s):
        found = list(super().find_candidates(i, positions, stamps_s))
        extra = self.make_candidate(i, positions, stamps_s)
        return found + ([extra] if extra is not None else [])


@pytest.fixture(scope="module")
def baseline(drive_bag):
    from lio.config import load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.topics.gps = "odometry/gpsz"
    return cfg, Pipeline(cfg).run(drive_bag.bag_path)


def _far_candidate(i, positions, stamps_s):
    # A keyframe from the standstill at the start, tens of metres behind: a different place.
    if i < 30 or np.linalg.norm(positions[i] - positions[0]) < 30.0:
        return None
    return LoopCandidate(query=i, match=0, method="radius", score=0.1, yaw_guess_rad=0.0, t_query_s=float(stamps_s[i]))


def test_false_loop_candidate_is_rejected_by_icp(baseline, drive_bag, tmp_path):
    cfg, base = baseline
    cfg = cfg.model_copy(deep=True)
    cfg.loop.time_diff_s = 0.0  # let the injected candidate through the time gate
    result = Pipeline(cfg, loop_detector=_ExtraCandidate(cfg.loop, _far_candidate)).run(drive_bag.bag_path)
    injected = [r for r in result.loops if r.match == 0]
    assert injected, "the false candidate was never verified"
    assert not any(r.accepted for r in injected), [r.reason for r in injected]
    ate, ate_base = (
        _ate(result, drive_bag.gt_lidar_tum, tmp_path, "a"),
        _ate(base, drive_bag.gt_lidar_tum, tmp_path, "b"),
    )
    assert ate <= 1.1 * ate_base + 1e-3


def test_false_loop_that_passes_icp_is_neutralised_by_the_robust_kernel(baseline, drive_bag, tmp_path):
    cfg, base = baseline
    cfg = cfg.model_copy(deep=True)
    cfg.loop.time_diff_s = 0.0

    def accept_wrongly(source, target, T_init, **kwargs):
        # Claims the query sits on the candidate, 5 m and 20 degrees from the truth, with a tight fit.
        c, s = np.cos(0.35), np.sin(0.35)
        T = np.eye(4)
        T[:2, :2] = [[c, -s], [s, c]]
        T[:3, 3] = [5.0, -3.0, 0.0]
        info = np.diag([1e4, 1e4, 1e4, 1e3, 1e3, 1e3])
        return LoopVerification(
            True,
            T,
            0.01,
            0.05,
            0.9,
            "accepted (forced by test)",
            information=info,
            num_correspondences=1000,
            plane_rmse_m=0.05,
        )

    result = Pipeline(cfg, loop_detector=_ExtraCandidate(cfg.loop, _far_candidate), loop_verifier=accept_wrongly).run(
        drive_bag.bag_path
    )
    forced = [r for r in result.loops if r.accepted and r.match == 0]
    assert forced, "the forced false loop never joined the graph"
    ate, ate_base = (
        _ate(result, drive_bag.gt_lidar_tum, tmp_path, "a"),
        _ate(base, drive_bag.gt_lidar_tum, tmp_path, "b"),
    )
    assert ate <= 1.1 * ate_base + 0.01, (ate, ate_base)


def test_gps_run_with_outage_is_clean_and_accurate(drive_bag, tmp_path):
    from lio.config import load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    assert cfg.topics.gps == "/gps/fix"
    result = Pipeline(cfg).run(drive_bag.bag_path, tmp_path / "out", gt_path=drive_bag.gt_lidar_tum)
    gps = result.report["gps"]
    assert gps["received"] > 20
    assert result.report["scans"]["mapped"] > 40
    assert result.report["evaluation"]["ate_rmse_m"] < 0.3


def test_walk_with_six_axis_rotated_imu(walk_bag, tmp_path):
    """The handheld walk: Ouster layout, 6-axis IMU mounted upside down with a lever arm."""
    from lio.config import load_config

    cfg, _ = load_config(walk_bag.config_yaml)
    result = Pipeline(cfg).run(walk_bag.bag_path, tmp_path / "out", gt_path=walk_bag.gt_lidar_tum, write_plots=False)
    assert result.report["imu"]["axes"] == 6
    assert "gravity" in result.report["imu"]["attitude_from"]
    assert not result.report["imu"]["resets"]
    assert result.report["evaluation"]["ate_rmse_m"] < 0.2


def test_extrinsic_rpy_that_disagrees_with_gravity_is_caught_and_survived(drive_bag, tmp_path):
    """LIO-SAM's most common set-up error: extrinsicRPY inconsistent with extrinsicRot. At rest
    the orientation then tilts gravity; roll and pitch come from the accelerometer instead."""
    from lio.config import load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.topics.gps = "odometry/gpsz"
    cfg.imu.extrinsic_rpy = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # 90 degrees about x: wrong
    result = Pipeline(cfg).run(drive_bag.bag_path, tmp_path / "out", gt_path=drive_bag.gt_lidar_tum, write_plots=False)
    imu = result.report["imu"]
    assert imu["orientation_vs_gravity_deg"] > 80
    assert "disagreed" in imu["attitude_from"]
    assert any("extrinsicRPY" in w for w in result.report["warnings"])
    assert not imu["resets"]
    assert result.report["evaluation"]["ate_rmse_m"] < 0.3


def test_a_bag_that_starts_while_moving(drive_bag, tmp_path):
    """Cut in mid-drive: the IMU filter's first velocity comes from aligning the first two
    scans (LIO-SAM starts at zero velocity and loses the vehicle at car speed)."""
    from lio.config import load_config

    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.topics.gps = "odometry/gpsz"
    result = Pipeline(cfg).run(
        drive_bag.bag_path, tmp_path / "out", start_s=7.0, gt_path=drive_bag.gt_lidar_tum, write_plots=False
    )
    gt = np.loadtxt(drive_bag.gt_lidar_tum)
    k = np.searchsorted(gt[:, 0], result.stamps_ns[0] * 1e-9)
    true_speed = np.linalg.norm(gt[k + 1, 1:4] - gt[k - 1, 1:4]) / (gt[k + 1, 0] - gt[k - 1, 0])
    assert true_speed > 4.0  # really moving at the cut
    speed = np.linalg.norm(result.report["imu"]["initial_velocity_m_s"])
    assert abs(speed - true_speed) < 0.1 * true_speed
    assert not result.report["imu"]["resets"]
    assert result.report["evaluation"]["ate_rmse_m"] < 0.2
