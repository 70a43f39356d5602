"""GPS: ENU conversion, validation, outlier gate, ENU→map alignment, LIO-SAM gating, end to end."""

from __future__ import annotations

import gtsam
import numpy as np
import pymap3d
import pytest
from gtsam.symbol_shorthand import X

from lio import geometry
from lio.config import Gps
from lio.factors import odometry
from lio.factors.gps import EnuConverter, EnuMapAlignment, GpsFactorizer, GpsOutlierFilter, validate_fix
from lio.geometry import from_pose3, to_pose3
from lio.io.records import GpsFix, GpsOdom
from lio.mapping.graph import PoseGraph

ORIGIN_LLA = (48.1372, 11.5756, 520.0)
TRUE_YAW_RAD = np.deg2rad(37.0)
TRUE_T_MAP_ENU = np.array([12.0, -7.0, 3.0])
SPEED_MPS = 5.0
LOOP_M = 300.0


def _yaw(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def stadium(s_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map-frame positions (N,3) and headings (N,) along a 300 m stadium loop, arc length s."""
    straight, radius = 100.0, 50.0 / np.pi  # two 100 m straights, two 50 m half circles
    s = np.mod(np.asarray(s_m, dtype=float), LOOP_M)
    p = np.zeros((s.size, 3))
    yaw = np.zeros(s.size)
    a = s < straight
    p[a, 0], yaw[a] = s[a], 0.0
    b = (s >= straight) & (s < straight + 50)
    th = (s[b] - straight) / radius
    p[b, 0], p[b, 1], yaw[b] = straight + radius * np.sin(th), radius - radius * np.cos(th), th
    c = (s >= straight + 50) & (s < 2 * straight + 50)
    p[c, 0], p[c, 1], yaw[c] = straight - (s[c] - straight - 50), 2 * radius, np.pi
    d = s >= 2 * straight + 50
    th = (s[d] - 2 * straight - 50) / radius
    p[d, 0], p[d, 1], yaw[d] = -radius * np.sin(th), radius + radius * np.cos(th), np.pi + th
    p[:, 2] = 0.5 * np.sin(2 * np.pi * s / LOOP_M)  # a little elevation change
    return p, yaw


def map_to_enu(p_map: np.ndarray) -> np.ndarray:
    return (p_map - TRUE_T_MAP_ENU) @ _yaw(TRUE_YAW_RAD)  # R^T (p - t), row-wise


def gps_stream(t_s: np.ndarray, noise_m: float = 0.5, seed: int = 0, var_m2: float = 0.25) -> list[GpsFix]:
    rng = np.random.default_rng(seed)
    p_enu = map_to_enu(stadium(SPEED_MPS * t_s)[0]) + rng.normal(0, noise_m, (t_s.size, 3))
    lat, lon, alt = pymap3d.enu2geodetic(p_enu[:, 0], p_enu[:, 1], p_enu[:, 2], *ORIGIN_LLA)
    cov = np.eye(3) * var_m2
    return [
        GpsFix(int(round(t * 1e9)), float(a), float(o), float(h), 0, cov.copy(), 2)
        for t, a, o, h in zip(t_s, lat, lon, alt)
    ]


def odom(t_s: float, p: np.ndarray, var_m2: float = 0.25) -> GpsOdom:
    return GpsOdom(int(round(t_s * 1e9)), np.asarray(p, dtype=float), np.eye(3) * var_m2)


def ready_factorizer(cfg: Gps, lever_arm_m=(0.0, 0.0, 0.0)) -> GpsFactorizer:
    """A factorizer fed GpsOdom equal to the map frame, with the alignment held at identity."""
    alignment = EnuMapAlignment()
    alignment.set_transform(0.0, np.zeros(3))
    return GpsFactorizer(cfg, alignment=alignment, lever_arm_m=lever_arm_m)


# --- ENU conversion and validation -----------------------------------------------------


def test_enu_round_trip_about_first_fix():
    rng = np.random.default_rng(1)
    p_enu = np.vstack([np.zeros(3), rng.uniform(-2000, 2000, (50, 3))])
    lat, lon, alt = pymap3d.enu2geodetic(p_enu[:, 0], p_enu[:, 1], p_enu[:, 2], *ORIGIN_LLA)
    cov = np.diag([0.3, 0.4, 1.2])
    conv = EnuConverter()  # origin = first fix = ORIGIN_LLA
    out = np.array([conv.to_enu(GpsFix(k, a, o, h, 0, cov, 2))[0] for k, (a, o, h) in enumerate(zip(lat, lon, alt))])
    np.testing.assert_allclose(conv.origin_lla, ORIGIN_LLA, atol=1e-9)
    np.testing.assert_allclose(out, p_enu, atol=1e-3)
    np.testing.assert_allclose(conv.to_geodetic(out), np.stack([lat, lon, alt], 1), atol=1e-8)
    np.testing.assert_array_equal(conv.to_enu(GpsFix(0, lat[3], lon[3], alt[3], 0, cov, 2))[1], cov)
    # All-zero covariance is "unknown" and becomes 1 m² per axis.
    np.testing.assert_array_equal(conv.to_enu(GpsFix(0, lat[3], lon[3], alt[3], 0, np.zeros((3, 3)), 0))[1], np.eye(3))


def test_invalid_fixes_are_skipped_and_counted_by_reason():
    good = np.eye(3) * 0.5
    bad = {
        "no_fix": GpsFix(1, 48.0, 11.0, 500.0, -1, good),
        "nan": GpsFix(2, np.nan, 11.0, 500.0, 0, good),
        "zero_position": GpsFix(3, 0.0, 0.0, 0.0, 0, good),
        "out_of_range": GpsFix(4, 95.0, 11.0, 500.0, 0, good),
        "invalid_covariance": GpsFix(5, 48.0, 11.0, 500.0, 0, np.diag([-1.0, 1.0, 1.0])),
        "huge_covariance": GpsFix(6, 48.0, 11.0, 500.0, 0, np.diag([1e5, 1.0, 1.0])),
    }
    for reason, fix in bad.items():
        assert validate_fix(fix) == reason
    assert validate_fix(GpsFix(7, 48.0, 11.0, 500.0, 0, good)) is None
    assert validate_fix(GpsFix(8, 48.0, 11.0, 500.0, 0, np.full((3, 3), np.inf))) == "nan"
    assert validate_fix(odom(1.0, [np.inf, 0, 0])) == "nan"
    assert validate_fix(odom(1.0, [3.0, 4.0, 0])) is None

    fz = GpsFactorizer(Gps())
    for fix in [
        *bad.values(),
        bad["nan"],
        GpsFix(9, 48.0, 11.0, 500.0, 0, good),
        GpsFix(10, 48.0, 11.0, 500.0, 0, np.zeros((3, 3)), 0),
    ]:
        fz.add_measurement(fix)
    assert fz.counts["received"] == 9
    assert fz.counts["skipped_nan"] == 2
    for reason in bad:
        assert fz.counts[f"skipped_{reason}"] >= 1
    assert fz.counts["accepted"] == 2 and fz.counts["unknown_covariance"] == 1
    assert fz.fixes_enu.shape == (2, 3)


# --- outlier filter ------------------------------------------------------------------


def _track(t_s: np.ndarray, seed: int = 2) -> np.ndarray:
    return stadium(SPEED_MPS * t_s)[0] + np.random.default_rng(seed).normal(0, 0.5, (t_s.size, 3))


def test_outlier_filter_accepts_normal_and_rejects_multipath_jump():
    t = np.arange(0, 60, 0.1)
    p = _track(t)
    jump = slice(200, 203)  # 0.3 s of multipath, 15 m off
    p[jump] += np.array([15.0, 0.0, 0.0])
    f = GpsOutlierFilter(gate_chi2=Gps().outlier_gate_chi2)
    ok = np.array([f.accept(ti, pi, np.eye(3) * 0.25) for ti, pi in zip(t, p)])
    assert not ok[jump].any()
    normal = np.ones(t.size, bool)
    normal[jump] = False
    assert ok[normal].mean() > 0.99  # turns included (2 m/s² on the half circles)
    assert ok[203:210].all()


def test_outlier_filter_recovers_after_outage_and_persistent_offset():
    t = np.concatenate([np.arange(0, 20, 0.1), np.arange(30, 50, 0.1)])  # 10 s outage
    p = _track(t, seed=3)
    f = GpsOutlierFilter(max_gap_s=3.0, max_consecutive_rejections=10)
    ok = np.array([f.accept(ti, pi, np.eye(3) * 0.25) for ti, pi in zip(t, p)])
    after = t >= 30
    assert ok[after].mean() > 0.99 and ok[np.argmax(after)]
    assert f.counts["reinit_gap"] == 1

    # A lasting 15 m offset (the receiver switched solution) must not lock the gate out.
    t2 = np.arange(0, 30, 0.1)
    p2 = _track(t2, seed=4)
    p2[150:] += np.array([0.0, 15.0, 0.0])
    f2 = GpsOutlierFilter(max_consecutive_rejections=10)
    ok2 = np.array([f2.accept(ti, pi, np.eye(3) * 0.25) for ti, pi in zip(t2, p2)])
    assert not ok2[150:159].any()
    assert ok2[170:].mean() > 0.99
    assert f2.counts["reinit_lockout"] == 1


def test_outlier_filter_state_follows_the_covariance_form_equations():
    """gtsam's square-root information filter against the textbook predict and update,
    x' = x + K (z - H x), P' = (I - K H) P, for one fix accepted and one rejected."""
    R = np.diag([0.5, 0.3, 1.2])
    f = GpsOutlierFilter(accel_psd=2.0, init_velocity_sigma=10.0)
    assert f.accept(0.0, np.array([1.0, 2.0, 3.0]), R - np.eye(3) * 1e-4)
    x = np.array([1.0, 2.0, 3.0, 0.0, 0.0, 0.0])
    P = np.zeros((6, 6))
    P[:3, :3], P[3:, 3:] = R, np.eye(3) * 100.0
    np.testing.assert_allclose(f.mean, x, atol=1e-12)
    np.testing.assert_allclose(f.covariance, P, rtol=1e-12, atol=1e-12)

    dt, z, eye = 0.2, np.array([1.9, 2.4, 3.1]), np.eye(3)
    assert f.accept(dt, z, R - np.eye(3) * 1e-4)
    F = np.block([[eye, dt * eye], [0 * eye, eye]])
    Q = 2.0 * np.block([[dt**3 / 3 * eye, dt**2 / 2 * eye], [dt**2 / 2 * eye, dt * eye]])
    x, P = F @ x, F @ P @ F.T + Q
    H = np.hstack([eye, 0 * eye])
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    assert f.last_chi2 == pytest.approx((z - H @ x) @ np.linalg.solve(S, z - H @ x), rel=1e-10)
    x, P = x + K @ (z - H @ x), (np.eye(6) - K @ H) @ P
    np.testing.assert_allclose(f.mean, x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f.covariance, P, rtol=1e-9, atol=1e-12)

    before = (f.mean.copy(), f.covariance.copy())
    assert not f.accept(dt, z + 20.0, R - np.eye(3) * 1e-4)  # same stamp: no prediction; rejected: no update
    np.testing.assert_array_equal(f.mean, before[0])
    np.testing.assert_array_equal(f.covariance, before[1])


# --- alignment -----------------------------------------------------------------------


def test_alignment_recovers_yaw_and_translation_after_enough_travel():
    rng = np.random.default_rng(5)
    s = np.arange(0, LOOP_M, 1.0)
    p_map = stadium(s)[0]
    p_enu = map_to_enu(p_map) + rng.normal(0, 0.5, p_map.shape)
    p_enu[100:104] += np.array([15.0, -10.0, 0.0])  # a few bad pairs: the fit must shrug them off
    al = EnuMapAlignment(min_distance_m=20.0)
    ready_at = None
    for k in range(len(s)):
        al.add_pair(p_map[k], p_enu[k], np.eye(3) * 0.25)
        if al.ready and ready_at is None:
            ready_at = k
    assert 19 <= ready_at <= 21  # 1 m per pair, ready at 20 m of spread
    al.fit()
    assert abs(np.rad2deg(al.yaw_rad - TRUE_YAW_RAD)) < 1.0
    assert np.linalg.norm(al.translation_m - TRUE_T_MAP_ENU) < 0.5
    np.testing.assert_allclose(al.T_map_enu[:3, :3], _yaw(TRUE_YAW_RAD), atol=0.02)
    assert al.residual_rms_m < 2.5
    assert al.stable  # stopped refitting once two fits agreed


def test_alignment_with_imu_heading_seed_is_ready_early():
    p_map = stadium(np.arange(0, 10, 1.0))[0]
    al = EnuMapAlignment(min_distance_m=20.0)
    al.seed_yaw(0.0)
    for p in p_map[:3]:
        al.add_pair(p, p - np.array([5.0, 2.0, 1.0]), np.eye(3))
    assert al.ready and al.yaw_rad == 0.0
    np.testing.assert_allclose(al.translation_m, [5.0, 2.0, 1.0], atol=1e-9)


# --- LIO-SAM's gating ----------------------------------------------------------------


def _kf(fz: GpsFactorizer, i: int, t: float, p: np.ndarray, cov=(100.0, 100.0)):
    return fz.factor_for_keyframe(i, t, p, np.asarray(cov))


def test_factorizer_spacing_time_window_and_covariance_gates():
    cfg = Gps(min_spacing_m=5.0, max_time_diff_s=0.2, cov_threshold=2.0, pose_cov_threshold=25.0)
    fz = ready_factorizer(cfg)
    # Keyframes every 1 m (0.2 s at 5 m/s), GPS at 10 Hz in the map frame.
    added = []
    for i in range(60):
        t = 0.2 * i
        p = np.array([SPEED_MPS * t, 0.0, 0.0])
        fz.add_measurement(odom(t, p))
        fz.add_measurement(odom(t + 0.1, p + [0.5, 0, 0]))
        if _kf(fz, i, t, p) is not None:
            added.append(p[0])
    gaps = np.diff(added)
    assert len(added) >= 9 and np.all(gaps >= 5.0 - 1e-9) and np.all(gaps <= 6.0)
    assert added[0] >= 5.0  # keyframes must first span 5 m
    assert fz.counts["gate_keyframe_span"] == 5 and fz.counts["gate_min_spacing"] > 0

    # Small pose covariance: no factor even with perfect GPS.
    fz.add_measurement(odom(20.0, [100.0, 0, 0]))
    assert _kf(fz, 100, 20.0, np.array([100.0, 0, 0]), cov=(1.0, 1.0)) is None
    assert fz.counts["gate_pose_cov_small"] == 1
    # Nearest GPS 0.3 s away: outside ±0.2 s.
    assert _kf(fz, 101, 20.3, np.array([100.0, 0, 0])) is None
    assert fz.counts["gate_no_gps_in_window"] == 1
    # x variance 3 m² > gpsCovThreshold 2 m².
    fz.add_measurement(odom(25.0, [125.0, 0, 0], var_m2=3.0))
    assert _kf(fz, 102, 25.0, np.array([125.0, 0, 0])) is None
    assert fz.counts["gate_gps_cov_too_large"] == 1
    # Fixes either side of the keyframe: interpolated to its time (the nearest, 30.05 s, says 150.25).
    fz.add_measurement(odom(29.85, [149.25, 0, 0]))
    fz.add_measurement(odom(30.05, [150.25, 0, 0]))
    factor = _kf(fz, 103, 30.0, np.array([150.0, 0, 0]))
    np.testing.assert_allclose(factor.measurementIn()[:2], [150.0, 0.0])
    # No fix after the keyframe: the nearest within the window, as LIO-SAM.
    fz.add_measurement(odom(35.0, [175.0, 0, 0]))
    factor = _kf(fz, 104, 35.1, np.array([175.5, 0, 0]))
    np.testing.assert_allclose(factor.measurementIn()[:2], [175.0, 0.0])
    # LIO-SAM's noise floor: max(variance, 1) m² per axis.
    np.testing.assert_allclose(factor.noiseModel().sigmas(), [1.0, 1.0, 1.0])


def test_factorizer_interpolates_across_a_1hz_gap_and_not_across_an_outage():
    cfg = Gps(max_time_diff_s=0.2, max_interpolation_gap_s=1.0)
    fz = ready_factorizer(cfg)
    fz.add_measurement(odom(10.0, [50.0, 0, 0]))
    fz.add_measurement(odom(11.0, [55.0, 0, 0]))  # 1 Hz receiver: nearest 0.4 s away
    assert _kf(fz, 1, 10.4, np.array([52.0, 0, 0])) is None  # the first keyframe: span gate
    factor = _kf(fz, 2, 10.6, np.array([58.0, 0, 0]))
    np.testing.assert_allclose(factor.measurementIn()[:2], [53.0, 0.0])
    assert fz.counts["interpolated"] == 2
    fz.add_measurement(odom(30.0, [150.0, 0, 0]))  # 19 s outage: nothing to interpolate
    assert _kf(fz, 3, 20.0, np.array([100.0, 0, 0])) is None
    assert fz.counts["gate_no_gps_in_window"] == 1


def test_factorizer_lever_arm_constrains_the_antenna():
    """An antenna 1 m left of a LiDAR that is yawed 90°: the factor (GPSFactorArm) is satisfied
    by the LiDAR pose, not by a pose at the antenna."""
    lever = np.array([0.0, 1.0, 0.0])  # LiDAR frame
    fz = ready_factorizer(Gps(use_elevation=True), lever_arm_m=lever)
    R = _yaw(np.pi / 2)
    factor = None
    for i, x in enumerate([0.0, 10.0]):
        lidar = np.array([x, 0.0, 2.0])
        antenna = lidar + R @ lever  # (x - 1, 0, 2)
        fz.add_measurement(odom(float(i), antenna))
        factor = fz.factor_for_keyframe(i, float(i), lidar, np.array([100.0, 100.0]), R)
    assert isinstance(factor, gtsam.GPSFactorArm)
    values = gtsam.Values()
    values.insert(X(1), gtsam.Pose3(gtsam.Rot3(R), np.array([10.0, 0.0, 2.0])))
    assert factor.error(values) < 1e-12
    values.update(X(1), gtsam.Pose3(gtsam.Rot3(R), np.array([9.0, 0.0, 2.0])))
    assert factor.error(values) > 0.1


def test_factorizer_use_elevation():
    for use_elevation, want_z in ((False, 7.0), (True, 2.0)):
        fz = ready_factorizer(Gps(use_elevation=use_elevation))
        for i, x in enumerate([0.0, 10.0]):
            fz.add_measurement(odom(float(i), [x, 1.0, 2.0]))
            factor = _kf(fz, i, float(i), np.array([x, 1.0, 7.0]))
        np.testing.assert_allclose(factor.measurementIn(), [10.0, 1.0, want_z])


def test_factorizer_waits_for_alignment_and_survives_outage():
    cfg = Gps(alignment_min_distance_m=20.0)
    fz = GpsFactorizer(cfg, origin_lla=ORIGIN_LLA)
    t_kf = np.arange(0, 50, 0.2)  # 250 m at 5 m/s
    t_gps = np.arange(0, 50, 0.1)
    t_gps = t_gps[(t_gps < 20) | (t_gps >= 30)]  # 10 s without GPS
    fixes = iter(gps_stream(t_gps, seed=6))
    pending = next(fixes)
    p_true = stadium(SPEED_MPS * t_kf)[0]
    factors = {}
    for i, (t, p) in enumerate(zip(t_kf, p_true)):
        while pending is not None and pending.stamp_s <= t + cfg.max_time_diff_s:
            fz.add_measurement(pending)
            pending = next(fixes, None)
        factors[i] = _kf(fz, i, t, p)
    assert fz.counts["waiting_for_alignment"] > 0
    assert not any(factors[i] for i in range(20))  # less than 20 m of GPS track
    added_t = np.array([t_kf[i] for i, f in factors.items() if f is not None])
    assert not np.any((added_t > 20.2) & (added_t < 29.8))  # nothing during the outage
    assert np.sum(added_t >= 30) >= 8  # and factors again after it
    assert fz.outlier_filter.counts["reinit_gap"] == 1
    assert abs(np.rad2deg(fz.alignment.yaw_rad - TRUE_YAW_RAD)) < 1.0
    fixes_map = fz.fixes_map()
    assert fixes_map.shape == (fz.counts["accepted"], 3)
    p_at_fix = stadium(SPEED_MPS * fz.fix_times_s)[0]
    assert np.sqrt(np.mean(np.sum((fixes_map[:, :2] - p_at_fix[:, :2]) ** 2, 1))) < 1.2


def test_gps_factor_error_is_near_zero_at_true_pose():
    fz = ready_factorizer(Gps(use_elevation=True))
    p_true = np.array([[0.0, 0.0, 0.0], [8.0, 3.0, 1.5]])
    for i, p in enumerate(p_true):
        fz.add_measurement(odom(float(i), p))
        factor = _kf(fz, i, float(i), p)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _yaw(0.7), p_true[1]
    values = gtsam.Values()
    values.insert(X(1), to_pose3(T))
    assert factor.error(values) < 1e-12
    T[0, 3] += 2.0
    values.update(X(1), to_pose3(T))
    assert factor.error(values) == pytest.approx(0.5 * 2.0**2, rel=1e-9)  # σ = 1 m floor


# --- odometry helpers ----------------------------------------------------------------


def test_odometry_noise_and_converters():
    np.testing.assert_allclose(odometry.PRIOR_SIGMAS**2, [1e-2] * 3 + [1e8] * 3)
    np.testing.assert_allclose(odometry.ODOMETRY_SIGMAS**2, [1e-6] * 3 + [1e-4] * 3)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _yaw(1.1), [1.0, -2.0, 3.0]
    np.testing.assert_allclose(from_pose3(to_pose3(T)), T, atol=1e-12)
    values = gtsam.Values()
    values.insert(X(0), to_pose3(np.eye(4)))
    values.insert(X(1), to_pose3(T))
    assert odometry.between_factor(0, 1, T).error(values) < 1e-12
    assert odometry.prior_factor(1, T).error(values) < 1e-12
    with pytest.raises(ValueError):
        to_pose3(np.eye(3))  # not a pose


# --- end to end ----------------------------------------------------------------------


def test_gps_factors_remove_odometry_drift_in_isam2():
    """Drifting odometry (yaw bias, 1 % scale) on the 300 m loop; GPS factors pull it back."""
    cfg = Gps(pose_cov_threshold=0.0)  # ask for a factor whenever the other gates allow
    fz = GpsFactorizer(cfg, origin_lla=ORIGIN_LLA)
    s = np.arange(0.0, LOOP_M, 1.0)
    t_kf = s / SPEED_MPS
    p_true, yaw_true = stadium(s)
    T_true = np.repeat(np.eye(4)[None], s.size, 0)
    T_true[:, :3, :3] = np.array([_yaw(y) for y in yaw_true])
    T_true[:, :3, 3] = p_true
    fixes = iter(gps_stream(np.arange(0, t_kf[-1] + 0.5, 0.1), seed=7))
    pending = next(fixes)

    graph = PoseGraph()  # the pipeline's own graph: LIO-SAM's iSAM2 settings and extra updates
    T_drift = np.eye(4)
    T_odom = [T_drift.copy()]
    for i in range(s.size):
        if i == 0:
            graph.add_keyframe(0, T_true[0])
            graph.add_factor(odometry.prior_factor(0, T_true[0]), "prior", 0, 0)
        else:
            T_rel = np.linalg.inv(T_true[i - 1]) @ T_true[i]
            T_rel[:3, 3] *= 1.01
            T_rel[:3, :3] = T_rel[:3, :3] @ _yaw(0.0005)  # 0.03°/m of yaw drift
            T_drift = T_drift @ T_rel
            T_odom.append(T_drift.copy())
            graph.add_keyframe(i, graph.pose(i - 1) @ T_rel)
            graph.add_factor(odometry.between_factor(i - 1, i, T_rel), "odometry", i - 1, i, T_rel)
        graph.update()
        while pending is not None and pending.stamp_s <= t_kf[i] + cfg.max_time_diff_s:
            fz.add_measurement(pending)
            pending = next(fixes, None)
        factor = fz.factor_for_keyframe(i, t_kf[i], graph.pose(i)[:3, 3], graph.position_covariance(i))
        if factor is not None:
            graph.add_factor(factor, "gps", i, i)
            graph.update()  # with the extra updates LIO-SAM runs after a GPS factor

    p_est = graph.poses()[:, :3, 3]
    p_odom = np.array(T_odom)[:, :3, 3]
    err_odom = np.linalg.norm(p_odom[:, :2] - p_true[:, :2], axis=1)
    err_gps = np.linalg.norm(p_est[:, :2] - p_true[:, :2], axis=1)
    assert fz.counts["factors_added"] >= 30
    assert err_odom.max() > 8.0  # the drift is real
    # Measured: odometry RMSE 4.5 m (8 m at the end), with GPS 0.83 m (1.3 m at the end);
    # what is left is mostly the 0.6 m translation error of the alignment fitted on drift.
    assert err_gps.max() < 2.5
    assert np.sqrt(np.mean(err_gps**2)) < 0.25 * np.sqrt(np.mean(err_odom**2))
    assert err_gps[-1] < 0.25 * err_odom[-1]
    assert abs(np.rad2deg(fz.alignment.yaw_rad - TRUE_YAW_RAD)) < 1.0


def test_graph_pose_of_one_key_is_that_keys_whole_estimate():
    """PoseGraph.pose(i) without the whole estimate made is the same pose, to the bit, as
    poses()[i] from it (both retract iSAM2's delta for that key)."""
    rng = np.random.default_rng(8)
    graph = PoseGraph()
    T_rel = np.eye(4)
    T_rel[:3, :3] = geometry.rot_z(0.1)
    T_rel[:3, 3] = (1.0, 0.1, 0.0)
    for i in range(30):
        T = np.eye(4) if i == 0 else graph.pose(i - 1) @ T_rel
        graph.add_keyframe(i, T)
        if i == 0:
            graph.add_factor(odometry.prior_factor(0, T, np.full(6, 1e-3)), "prior", 0, 0)
        else:
            noisy = T_rel.copy()
            noisy[:3, 3] += rng.normal(0, 0.01, 3)
            graph.add_factor(odometry.between_factor(i - 1, i, noisy, np.full(6, 1e-2)), "odometry", i - 1, i)
        graph.update()
        one = graph.pose(i)
        assert one.tobytes() == graph.poses()[i].tobytes()
        assert graph.pose(i).tobytes() == one.tobytes()
    # poses() takes every Pose3 in one call: the same doubles as key by key, turns included.
    graph.add_factor(odometry.between_factor(0, 29, np.linalg.inv(graph.pose(0)) @ graph.pose(29)), "loop", 0, 29)
    graph.update()
    all_at_once = graph.poses()
    assert np.stack([graph.pose(k) for k in range(30)]).tobytes() == all_at_once.tobytes()
    assert abs(geometry.yaw_of(all_at_once[-1][:3, :3])) > 0.5
