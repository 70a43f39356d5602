"""IMU preintegration and start-up checks on IMU data synthesised from an analytic trajectory."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.errors import SensorError
from lio.factors.imu import ImuNoise, ImuPreintegrator
from lio.factors.imu_init import (
    check_gravity_direction,
    check_imu_units,
    detect_standstill,
    gravity_alignment,
    orientation_from_imu,
)

GRAVITY = 9.80511
RATE_HZ = 200.0
# LIO-SAM's params.yaml figures.
NOISE = ImuNoise(
    3.9939570888238808e-03, 1.5636343949698187e-03, 6.4356659353532566e-05, 3.5640318696367613e-05, GRAVITY
)
WALKING_ROT = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])


# ---- analytic trajectory of the LiDAR: smooth curve with yaw, pitch and roll ------------
def lidar_position(t):
    t = np.asarray(t, dtype=float)
    return np.stack(
        [3 * np.sin(0.4 * t) + 1.5 * t, 2 * np.sin(0.3 * t) + 0.5 * np.cos(0.7 * t), 0.3 * np.sin(0.5 * t)], axis=-1
    )


def rpy_to_matrix(roll, pitch, yaw):
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    angles = np.stack([yaw.ravel(), pitch.ravel(), roll.ravel()], axis=-1)
    return Rotation.from_euler("ZYX", angles).as_matrix().reshape(roll.shape + (3, 3))


def lidar_rotation(t):
    t = np.asarray(t, dtype=float)
    return rpy_to_matrix(0.08 * np.sin(0.9 * t + 0.3), 0.1 * np.sin(0.6 * t), 0.5 * np.sin(0.35 * t) + 0.2 * t)


def true_poses(t):
    T = np.tile(np.eye(4), (np.size(t), 1, 1))
    T[:, :3, :3] = lidar_rotation(np.ravel(t))
    T[:, :3, 3] = lidar_position(np.ravel(t))
    return T


def lidar_velocity(t, h=1e-4):
    return (lidar_position(t + h) - lidar_position(t - h)) / (2 * h)


def synth_imu(t, t_lidar_imu=(0, 0, 0), bias_acc=(0, 0, 0), bias_gyr=(0, 0, 0), noisy=False, seed=0):
    """Specific force f = R^T (a - g) at the IMU origin and body rate, in LiDAR axes."""
    t = np.asarray(t, dtype=float)
    lever = np.asarray(t_lidar_imu, dtype=float)

    def p_imu(tt):
        return lidar_position(tt) + lidar_rotation(tt) @ lever

    h = 1e-3
    a = (p_imu(t + h) - 2 * p_imu(t) + p_imu(t - h)) / h**2
    R = lidar_rotation(t)
    g = np.array([0.0, 0.0, -GRAVITY])
    acc = np.einsum("kji,kj->ki", R, a - g)
    h = 1e-5
    W = np.einsum("kji,kjl->kil", R, (lidar_rotation(t + h) - lidar_rotation(t - h)) / (2 * h))
    gyr = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    acc = acc + np.asarray(bias_acc)
    gyr = gyr + np.asarray(bias_gyr)
    if noisy:
        rng = np.random.default_rng(seed)
        # Continuous densities to per-sample sigmas: sigma_d = sigma_c * sqrt(rate).
        acc = acc + rng.normal(0, NOISE.acc_noise * np.sqrt(RATE_HZ), acc.shape)
        gyr = gyr + rng.normal(0, NOISE.gyr_noise * np.sqrt(RATE_HZ), gyr.shape)
    return acc, gyr


def imu_times(t0, t1):
    return t0 + np.arange(int(round((t1 - t0) * RATE_HZ)) + 1) / RATE_HZ


def rot_err(Ra, Rb):
    """Angle (rad) of Ra^T Rb; via the rotation vector, exact near zero (arccos of the trace is not)."""
    dR = np.swapaxes(Ra, -1, -2) @ Rb
    return Rotation.from_matrix(dR.reshape(-1, 3, 3)).magnitude().reshape(np.shape(dR)[:-2])


def started(t0, t_lidar_imu=(0, 0, 0), prior_bias_sigmas=(1e-3, 1e-3), **synth):
    """A fresh preintegrator and IMU data from t0 - 0.5 s to t0 + 25 s (not yet fed)."""
    imu = ImuPreintegrator(NOISE, t_lidar_imu, prior_bias_sigmas=prior_bias_sigmas)
    t = imu_times(t0 - 0.5, t0 + 25.0)
    acc, gyr = synth_imu(t, t_lidar_imu, **synth)
    return imu, t, acc, gyr


def feed_until(imu, t, acc, gyr, t_s, fed):
    """Add the samples up to t_s (inclusive) not yet fed; returns the new fed count."""
    n = int(np.searchsorted(t, t_s, side="right"))
    if n > fed:
        imu.add_imu_batch(t[fed:n], acc[fed:n], gyr[fed:n])
    return max(n, fed)


# ---- prediction -------------------------------------------------------------------------
@pytest.mark.parametrize("t_lidar_imu", [(0.0, 0.0, 0.0), (0.3, -0.2, 0.5)])
def test_predict_follows_truth_noiseless(t_lidar_imu):
    t0 = 1.0
    imu, t, acc, gyr = started(t0, t_lidar_imu)
    imu.add_imu_batch(t, acc, gyr)
    imu.initialize(t0, true_poses(t0)[0], lidar_velocity(t0))
    np.testing.assert_allclose(imu.velocity, lidar_velocity(t0), atol=2e-3)
    times = t0 + np.linspace(0.0, 2.5, 51)
    T_pred, v_pred = imu.predict(times)
    T_true = true_poses(times)
    pos_err = np.linalg.norm(T_pred[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert pos_err.max() < 0.03, pos_err.max()
    assert rot_err(T_pred[:, :3, :3], T_true[:, :3, :3]).max() < 3e-3
    np.testing.assert_allclose(v_pred, lidar_velocity(times), atol=0.03)
    # Between samples and before the state time too (deskew asks for arbitrary times).
    odd = np.array([t0 - 0.02, t0 + 0.0123, t0 + 0.1077])
    T_odd, _ = imu.predict(odd)
    assert np.linalg.norm(T_odd[:, :3, 3] - true_poses(odd)[:, :3, 3], axis=1).max() < 5e-3


def test_predict_with_liosam_noise_stays_close():
    t0 = 1.0
    imu, t, acc, gyr = started(t0, noisy=True, seed=3)
    imu.add_imu_batch(t, acc, gyr)
    imu.initialize(t0, true_poses(t0)[0], lidar_velocity(t0))
    times = t0 + np.linspace(0.1, 2.5, 25)
    T_pred, _ = imu.predict(times)
    pos_err = np.linalg.norm(T_pred[:, :3, 3] - true_poses(times)[:, :3, 3], axis=1)
    assert pos_err.max() < 0.2, pos_err.max()


def test_predict_extrapolates_past_last_sample():
    t0 = 1.0
    imu, t, acc, gyr = started(t0)
    fed = feed_until(imu, t, acc, gyr, t0 + 0.5, 0)
    imu.initialize(t0, true_poses(t0)[0], lidar_velocity(t0))
    T_pred, _ = imu.predict(np.array([t0 + 0.52]))  # held last sample for 20 ms
    assert np.linalg.norm(T_pred[0, :3, 3] - true_poses(t0 + 0.52)[0, :3, 3]) < 0.01
    assert fed > 0


# ---- correction and bias ----------------------------------------------------------------
def run_corrections(
    imu, t, acc, gyr, t_start, t_end, period_s=0.1, pose_noise=(1e-3, 1e-2), seed=1, offset_at=None, offset_m=50.0
):
    rng = np.random.default_rng(seed)
    fed = feed_until(imu, t, acc, gyr, t_start, 0)
    imu.initialize(t_start, true_poses(t_start)[0])
    ok = []
    for t_c in np.arange(t_start + period_s, t_end + 1e-9, period_s):
        fed = feed_until(imu, t, acc, gyr, t_c, fed)
        T = true_poses(t_c)[0]
        dR = rpy_to_matrix(*rng.normal(0, pose_noise[0], 3))
        T[:3, :3] = T[:3, :3] @ dR
        T[:3, 3] += rng.normal(0, pose_noise[1], 3)
        if offset_at is not None and abs(t_c - offset_at) < 1e-6:
            T[:3, 3] += offset_m
        ok.append(imu.correct(t_c, T))
    return np.array(ok)


def test_correct_estimates_constant_bias():
    b_acc = np.array([0.12, -0.08, 0.06])
    b_gyr = np.array([0.010, -0.006, 0.008])
    # LIO-SAM's 1e-3 bias prior pins biases of this (realistic MEMS) size near zero for
    # minutes; a looser prior lets the data speak (see the next test for the default).
    imu, t, acc, gyr = started(1.0, prior_bias_sigmas=(0.1, 0.01), bias_acc=b_acc, bias_gyr=b_gyr, noisy=True, seed=5)
    ok = run_corrections(imu, t, acc, gyr, 1.0, 21.0)
    assert ok.all() and not imu.resets  # also crosses the 100-key window restart
    est_acc, est_gyr = imu.bias
    np.testing.assert_allclose(est_acc, b_acc, atol=0.03)
    np.testing.assert_allclose(est_gyr, b_gyr, atol=1.5e-3)
    np.testing.assert_allclose(imu.velocity, lidar_velocity(imu.state_time_s), atol=0.05)
    # The corrected state predicts the next 0.1 s well.
    t_next = imu.state_time_s + np.array([0.05, 0.1])
    fed = int(np.searchsorted(t, imu.state_time_s, side="right"))
    feed_until(imu, t, acc, gyr, t_next[-1], fed)
    T_pred, _ = imu.predict(t_next)
    assert np.linalg.norm(T_pred[:, :3, 3] - true_poses(t_next)[:, :3, 3], axis=1).max() < 0.03


def test_liosam_bias_prior_learns_gyro_bias_slowly():
    b_acc = np.array([0.02, -0.015, 0.01])
    b_gyr = np.array([2e-3, -1.5e-3, 1e-3])
    imu, t, acc, gyr = started(1.0, bias_acc=b_acc, bias_gyr=b_gyr, noisy=True, seed=5)
    assert run_corrections(imu, t, acc, gyr, 1.0, 21.0).all()
    est_acc, est_gyr = imu.bias
    assert np.linalg.norm(est_gyr - b_gyr) < 0.5 * np.linalg.norm(b_gyr)
    assert np.linalg.norm(est_acc - b_acc) <= np.linalg.norm(b_acc) + 1e-3


def test_blow_up_resets_and_recovers():
    imu, t, acc, gyr = started(1.0, noisy=True, seed=7)
    ok = run_corrections(imu, t, acc, gyr, 1.0, 7.0, offset_at=4.0)
    times = 1.0 + 0.1 * np.arange(1, ok.size + 1)
    assert not ok[np.isclose(times, 4.0)].any()
    assert ok[times < 3.95].all() and ok[times > 4.15].all()
    assert all(3.95 < t_r < 4.15 for t_r, _ in imu.resets)
    # Still works: velocity and prediction back on the truth.
    np.testing.assert_allclose(imu.velocity, lidar_velocity(imu.state_time_s), atol=0.15)
    ba, bg = imu.bias
    assert np.linalg.norm(ba) < 0.2 and np.linalg.norm(bg) < 0.02
    t_next = imu.state_time_s + np.array([0.05, 0.1])
    fed = int(np.searchsorted(t, imu.state_time_s, side="right"))
    feed_until(imu, t, acc, gyr, t_next[-1], fed)
    T_pred, _ = imu.predict(t_next)
    assert np.linalg.norm(T_pred[:, :3, 3] - true_poses(t_next)[:, :3, 3], axis=1).max() < 0.05


def test_large_velocity_resets():
    # Adding a constant 35 m/s leaves the IMU data unchanged: a consistent, fast trajectory
    # that LIO-SAM's 30 m/s failure check rejects.
    imu, t, acc, gyr = started(1.0)
    fast = np.array([35.0, 0.0, 0.0])
    fed = feed_until(imu, t, acc, gyr, 1.0, 0)
    T0 = true_poses(1.0)[0]
    T0[:3, 3] += fast * 1.0
    imu.initialize(1.0, T0, lidar_velocity(1.0) + fast)
    fed = feed_until(imu, t, acc, gyr, 1.1, fed)
    T1 = true_poses(1.1)[0]
    T1[:3, 3] += fast * 1.1
    assert not imu.correct(1.1, T1)
    assert "Large velocity or bias" in imu.resets[-1][1]
    # Re-initialised with the finite-difference velocity would exceed 30 m/s: zero instead.
    np.testing.assert_allclose(imu.velocity, 0.0, atol=1e-9)
    T_pred, _ = imu.predict(np.array([1.15]))
    assert np.all(np.isfinite(T_pred))


def test_imu_gap_resets_preintegration():
    imu, t, acc, gyr = started(1.0)
    keep = (t < 3.02) | (t > 3.33)  # 0.3 s with no sample
    ok = run_corrections(imu, t[keep], acc[keep], gyr[keep], 1.0, 5.0)
    times = 1.0 + 0.1 * np.arange(1, ok.size + 1)
    in_gap = (times > 3.05) & (times < 3.45)  # every correction whose interval lacks data
    assert [t_r for t_r, _ in imu.resets] == pytest.approx(times[in_gap].tolist())
    assert all("gap" in reason for _, reason in imu.resets)
    assert not ok[in_gap].any() and ok[~in_gap].all()
    # Re-initialised with a finite-difference velocity, then refined by later corrections.
    np.testing.assert_allclose(imu.velocity, lidar_velocity(imu.state_time_s), atol=0.05)


def test_correct_with_lever_arm_tracks_lidar_truth():
    lever = (0.3, -0.2, 0.5)
    imu, t, acc, gyr = started(1.0, lever, noisy=True, seed=11)
    ok = run_corrections(imu, t, acc, gyr, 1.0, 6.0)
    assert ok.all()
    np.testing.assert_allclose(imu.velocity, lidar_velocity(imu.state_time_s), atol=0.05)
    t_next = imu.state_time_s + np.linspace(0.01, 0.1, 10)
    fed = int(np.searchsorted(t, imu.state_time_s, side="right"))
    feed_until(imu, t, acc, gyr, t_next[-1], fed)
    T_pred, v_pred = imu.predict(t_next)
    assert np.linalg.norm(T_pred[:, :3, 3] - true_poses(t_next)[:, :3, 3], axis=1).max() < 0.03
    np.testing.assert_allclose(v_pred, lidar_velocity(t_next), atol=0.06)


def test_first_correct_initialises():
    imu, t, acc, gyr = started(1.0)
    feed_until(imu, t, acc, gyr, 1.0, 0)
    assert not imu.initialized
    assert imu.correct(1.0, true_poses(1.0)[0])
    assert imu.initialized and imu.state_time_s == 1.0


# ---- start-up checks --------------------------------------------------------------------
def test_gravity_alignment_recovers_roll_pitch():
    R_true = rpy_to_matrix(0.2, -0.15, 0.0)
    rng = np.random.default_rng(0)
    f = R_true.T @ np.array([0, 0, GRAVITY]) + rng.normal(0, 0.05, (400, 3))
    R = gravity_alignment(f)
    assert rot_err(R, R_true) < 5e-3
    assert abs(np.arctan2(R[1, 0], R[0, 0])) < 1e-9  # yaw 0


def test_detect_standstill_finds_rest_window():
    t = imu_times(0.0, 4.0)
    acc, gyr = synth_imu(t + 5.0, noisy=True)  # moving
    rest = (t >= 1.0) & (t < 2.2)
    rng = np.random.default_rng(1)
    acc[rest] = np.array([0, 0, GRAVITY]) + rng.normal(0, 0.056, (rest.sum(), 3))
    gyr[rest] = rng.normal(0, 0.022, (rest.sum(), 3))
    acc[~rest] += rng.normal(0, 1.0, ((~rest).sum(), 3))  # walking-like vibration
    win = detect_standstill(t, acc, gyr, window_s=0.5)
    assert win is not None
    assert 0.98 <= win[0] < 1.05 and win[1] - win[0] == pytest.approx(0.5, abs=0.01)
    assert detect_standstill(t[~rest], acc[~rest], gyr[~rest]) is None


def test_check_imu_units():
    t = imu_times(0.0, 10.0)
    acc, gyr = synth_imu(t, noisy=True)
    check_imu_units(acc, gyr, GRAVITY)  # m/s^2 and rad/s pass
    with pytest.raises(SensorError, match="9.80665"):
        check_imu_units(acc / 9.80665, gyr, GRAVITY)
    with pytest.raises(SensorError, match="deg/s"):
        check_imu_units(acc, np.degrees(gyr), GRAVITY)
    with pytest.raises(SensorError, match="far from gravity"):
        check_imu_units(acc * 3.0, gyr, GRAVITY)


def test_check_gravity_direction_catches_upside_down_extrinsic():
    f_imu = np.array([0.1, -0.05, -GRAVITY])  # an IMU mounted upside down at rest
    check_gravity_direction(WALKING_ROT @ f_imu)  # the right extrinsicRot: +g along z
    with pytest.raises(SensorError, match="extrinsicRot"):
        check_gravity_direction(np.eye(3) @ f_imu)
    R_tilt = rpy_to_matrix(0.3, 0.2, 0.0)
    check_gravity_direction(R_tilt.T @ [0, 0, GRAVITY], R_tilt)
    with pytest.raises(SensorError, match="upside down"):
        check_gravity_direction(-(R_tilt.T @ [0, 0, GRAVITY]), R_tilt)


def test_orientation_from_imu_keep_yaw():
    R_lidar = rpy_to_matrix(0.1, -0.2, 1.2)
    R_rpy = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # LIO-SAM walking extrinsicRPY
    R_imu = R_lidar @ R_rpy
    # Rotation matrix to quaternion (xyzw), trace branch suffices for this rotation.
    w = np.sqrt(1 + np.trace(R_imu)) / 2
    q = np.array(
        [
            (R_imu[2, 1] - R_imu[1, 2]) / (4 * w),
            (R_imu[0, 2] - R_imu[2, 0]) / (4 * w),
            (R_imu[1, 0] - R_imu[0, 1]) / (4 * w),
            w,
        ]
    )
    assert rot_err(orientation_from_imu(q, R_rpy, keep_yaw=True), R_lidar) < 1e-9
    assert rot_err(orientation_from_imu(q, R_rpy), rpy_to_matrix(0.1, -0.2, 0.0)) < 1e-9


def test_degenerate_first_correction_after_initialise_does_not_reset():
    """A degenerate scan (loose 1.0 pose prior) right after start-up used to make iSAM2 report
    an indeterminate system and reset the filter, every time."""
    p = ImuPreintegrator(ImuNoise(3.99e-3, 1.56e-3, 6.4e-5, 3.56e-5, 9.80511))
    p.initialize(0.0, np.eye(4))
    t = np.arange(1, 41) * 0.005
    p.add_imu_batch(t, np.tile([0, 0, 9.80511], (40, 1)), np.zeros((40, 3)))
    assert p.correct(0.2, np.eye(4), degenerate=True)
    assert not p.resets


def test_imu_runs_as_columns_give_the_state_of_one_sample_at_a_time():
    """ImuOdometry.on_imu_run (the bag helper's columns, lio.pipeline) against on_imu sample
    by sample, with an extrinsic rotation whose products round: bit for bit the same buffer."""
    from lio.config import Imu as ImuConfig
    from lio.imu.odometry import ImuOdometry
    from lio.io.records import ImuRun, ImuSample

    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()  # LiDAR <- IMU
    cfg = ImuConfig(extrinsic_rot=R.tolist(), extrinsic_rpy=R.tolist())
    rng = np.random.default_rng(4)
    n = 600
    stamps_ns = [1_700_000_000_000_000_000 + 5_000_000 * k for k in range(n)]
    acc = (R.T @ np.array([0.0, 0.0, 9.80511])) + rng.normal(scale=0.02, size=(n, 3))
    gyr = rng.normal(scale=0.002, size=(n, 3))
    quat = np.tile(Rotation.from_matrix(R.T).as_quat(), (n, 1))
    one, cols = ImuOdometry(cfg), ImuOdometry(cfg)
    for k in range(n):
        one.on_imu(ImuSample(stamps_ns[k], acc[k], gyr[k], quat[k]))
    start = 150  # the start-up window (0.5 s) is over by then
    for k in range(start):
        cols.on_imu(ImuSample(stamps_ns[k], acc[k], gyr[k], quat[k]))
    assert cols.started
    run = ImuRun(stamps_ns[start:], acc[start:], gyr[start:], quat[start:])
    stamps_s = [ns * 1e-9 for ns in run.stamps_ns]
    for lo, hi in ((0, 7), (7, 8), (8, 300), (300, n - start)):
        cols.on_imu_run(run, slice(lo, hi), stamps_s[lo:hi])
    a, b = one.preint._buffer, cols.preint._buffer
    assert a._t == b._t
    assert all(np.array_equal(x, y) for x, y in zip(a._acc, b._acc)) and len(a._acc) == len(b._acc)
    assert all(np.array_equal(x, y) for x, y in zip(a._gyr, b._gyr)) and len(a._gyr) == len(b._gyr)
    assert one.last_imu_s == cols.last_imu_s and one.report()["samples"] == cols.report()["samples"] == n
    assert [t for t, _ in one._recent_quats] == [t for t, _ in cols._recent_quats]
    assert one.roll_pitch(stamps_s[-1]) == cols.roll_pitch(stamps_s[-1])


def test_gravity_is_found_in_a_map_frame_the_attitudes_tilted():
    """The map frame leans 0.8 deg from gravity (attitudes that all lean alike): the
    accelerometer, rotated by those attitudes and less the change of velocity, finds the lean,
    so heights are measured along gravity and not along the map's z."""

    from lio.imu.odometry import SpecificForceLog

    rng = np.random.default_rng(3)
    R_map_world = Rotation.from_rotvec(np.deg2rad([0.6, -0.53, 0.0])).as_matrix()  # 0.8 deg
    t_s = np.arange(0.0, 30.0, 0.002)
    # A car accelerating from rest to 8 m/s on a winding road (world frame).
    speed = np.clip(t_s / 4.0, 0.0, 1.0) * 8.0
    yaw = 0.3 * np.sin(0.2 * t_s)
    v_world = np.column_stack([speed * np.cos(yaw), speed * np.sin(yaw), np.zeros_like(t_s)])
    a_world = np.gradient(v_world, t_s, axis=0)
    p_world = np.cumsum(v_world, axis=0) * 0.002
    R_world_lidar = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    f_lidar = np.einsum("nji,nj->ni", R_world_lidar, a_world + [0.0, 0.0, 9.80511])
    f_lidar += rng.normal(0.0, 0.05, f_lidar.shape)
    log = SpecificForceLog()
    log.add_batch(t_s[:5000], f_lidar[:5000])
    for k in range(5000, len(t_s)):  # sample by sample as well as in runs
        log.add(t_s[k], f_lidar[k])
    scans = slice(0, None, 50)  # 10 Hz poses
    poses = np.tile(np.eye(4), (len(t_s[scans]), 1, 1))
    poses[:, :3, :3] = R_map_world @ R_world_lidar[scans]
    poses[:, :3, 3] = p_world[scans] @ R_map_world.T
    up = log.up_in_map(t_s[scans], poses)
    truth = R_map_world @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(up @ truth, -1, 1))) < 0.05, (up, truth)
    assert np.degrees(np.arccos(up[2])) > 0.7  # the lean is seen, not the map's z
    assert log.up_in_map(t_s[scans][:30], poses[:30]) is None  # 3 s: too short to tell


def test_the_specific_force_sums_do_not_depend_on_how_the_samples_came():
    """One by one (the bag read in the run) or in runs of any length (read by its helper): the
    same sums to the bit, so 1 and 2 cores write the same report.json."""
    from lio.imu.odometry import SpecificForceLog

    rng = np.random.default_rng(5)
    t_s = np.arange(0.0, 3.0, 0.005)
    f = rng.normal([0.3, -0.2, 9.8], 0.7, (len(t_s), 3))
    one = SpecificForceLog()
    for t, a in zip(t_s, f):
        one.add(t, a)
    runs = SpecificForceLog()
    cuts = np.sort(rng.choice(np.arange(1, len(t_s)), 40, replace=False))
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(t_s)]):
        runs.add_batch(t_s[a:b], f[a:b])
    assert one.windows == runs.windows and one.counts == runs.counts
    assert all(np.array_equal(x, y) for x, y in zip(one.sums, runs.sums))


def test_attitudes_between_poses_are_scipys_slerp():
    """up_in_map rotates each IMU window's force by the attitude at its time: gtsam's slerp
    between the poses around it, as scipy's Slerp gives (to rounding)."""
    from scipy.spatial.transform import Slerp

    from lio.imu.odometry import _slerped

    rng = np.random.default_rng(3)
    stamps_s = np.cumsum(rng.uniform(0.05, 0.3, 40))
    R = Rotation.from_rotvec(np.cumsum(rng.normal(0.0, 0.2, (40, 3)), axis=0)).as_matrix()
    times_s = rng.uniform(stamps_s[0], stamps_s[-1], 200)
    times_s[:2] = stamps_s[0], stamps_s[-1]
    vectors = rng.normal(0.0, 9.8, (200, 3))
    expected = Slerp(stamps_s, Rotation.from_matrix(R))(times_s).apply(vectors)
    np.testing.assert_allclose(_slerped(stamps_s, R, times_s, vectors), expected, atol=1e-9)
