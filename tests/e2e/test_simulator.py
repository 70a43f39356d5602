"""The simulator's ground truth and sensor models: the data every other test relies on."""

from __future__ import annotations

import json

import numpy as np
import pymap3d
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from lio.sim import EPOCH_NS, simulate
from lio.sim.gps import ORIGIN_LAT_LON_ALT
from lio.sim.imu import ROTATED_EXTRINSIC_ROT, ROTATED_EXTRINSIC_TRANS, ImuModel, simulate_imu
from lio.sim.lidar import LidarModel, render_scan
from lio.sim.trajectory import REST_S, Trajectory
from lio.sim.world import build_world

G_WORLD = np.array([0.0, 0.0, -9.80511])


@pytest.fixture(scope="module")
def world():
    return build_world(0)


@pytest.fixture(scope="module")
def drive(world):
    return Trajectory("drive", world.terrain, 0, laps=1, duration_s=None)


@pytest.fixture(scope="module")
def walk(world):
    return Trajectory("walk", world.terrain, 0, laps=1, duration_s=None)


@pytest.fixture(scope="module")
def ros1_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ros1")
    return simulate(out, profile="drive", seed=0, duration_s=6.0, fmt="ros1", horizon_scan=900)


def _read_tum(path):
    rows = [line.split() for line in path.read_text().splitlines()]
    stamps = [int(r[0].replace(".", "")) for r in rows]
    return np.array(stamps, dtype=np.int64), np.array([[float(v) for v in r[1:]] for r in rows])


def _decode(msg, name, dtype):
    f = {pf.name: pf for pf in msg.fields}[name]
    raw = np.frombuffer(msg.data.tobytes(), dtype=np.uint8).reshape(-1, msg.point_step)
    return raw[:, f.offset : f.offset + np.dtype(dtype).itemsize].copy().view(dtype).ravel()


# --- LiDAR geometry -----------------------------------------------------------------------


def _to_world(traj, t0, xyz, t_rel):
    R, p = traj.pose(t0 + t_rel)
    return np.einsum("nij,nj->ni", R, xyz) + p


def test_deskewed_points_lie_on_the_surfaces(world, drive):
    model = LidarModel(horizon_scan=900)
    t0 = 30.0
    pts = render_scan(world, drive, t0, model, np.random.default_rng(1))
    assert len(pts.ring) > 0.6 * model.n_scan * model.horizon_scan
    d_true = world.distance(_to_world(drive, t0, pts.xyz_lidar.astype(float), pts.t_rel_s))
    assert np.mean(d_true < 3 * model.range_sigma_m) >= 0.99
    # Without motion compensation the same points miss the surfaces: the distortion is real.
    d_skewed = world.distance(_to_world(drive, t0, pts.xyz_lidar.astype(float), np.zeros_like(pts.t_rel_s)))
    assert np.mean(d_skewed < 3 * model.range_sigma_m) < 0.8
    assert set(np.unique(pts.class_id)) >= {0, 1}  # ground and buildings at least
    assert pts.ring.min() == 0 and pts.ring.max() == model.n_scan - 1
    assert np.all(np.diff(pts.t_rel_s) >= 0) and pts.t_rel_s.max() < model.period_s


def test_bag_scan_points_lie_on_the_surfaces(world, ros1_run):
    traj = Trajectory("drive", world.terrain, 0, laps=None, duration_s=6.0)
    with AnyReader([ros1_run.bag_path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        conns = [c for c in reader.connections if c.topic == "/points_raw"]
        *_, (conn, _, raw) = reader.messages(connections=conns)
        msg = reader.deserialize(raw, conn.msgtype)
    xyz = np.column_stack([_decode(msg, k, "<f4") for k in "xyz"]).astype(float)
    t_rel = _decode(msg, "time", "<f4").astype(float)
    stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    d = world.distance(_to_world(traj, (stamp_ns - EPOCH_NS) * 1e-9, xyz, t_rel))
    assert np.mean(d < 0.06) >= 0.99


def test_spin_is_clockwise_and_ring0_lowest():
    m = LidarModel(horizon_scan=360)
    d = m.directions_lidar()
    az = np.unwrap(np.arctan2(d[:, 0, 1], d[:, 0, 0]))
    assert np.all(np.diff(az) < 0)  # azimuth decreasing = clockwise seen from above
    assert np.all(np.diff(d[0, :, 2]) > 0)


# --- IMU ----------------------------------------------------------------------------------


def _strapdown(imu, k0, k1, rate_hz):
    """Integrate from the true state at k0; trapezoidal in rotation rate and specific force."""
    dt = 1.0 / rate_hz
    R, p, v = imu.R_world_imu[k0].copy(), imu.p_world_imu[k0].copy(), imu.v_world_imu[k0].copy()
    for k in range(k0, k1):
        w = 0.5 * (imu.gyr_imu[k] + imu.gyr_imu[k + 1])
        R_next = R @ Rotation.from_rotvec(w * dt).as_matrix()
        a = 0.5 * (R @ imu.acc_imu[k] + R_next @ imu.acc_imu[k + 1]) + G_WORLD
        p = p + v * dt + 0.5 * a * dt * dt
        v = v + a * dt
        R = R_next
    return R, p


@pytest.mark.parametrize("rotated", [False, True])
def test_imu_integrates_to_ground_truth(drive, rotated):
    rot = ROTATED_EXTRINSIC_ROT if rotated else np.eye(3)
    trans = ROTATED_EXTRINSIC_TRANS if rotated else np.zeros(3)
    k0, k1 = 20 * 200, 25 * 200  # 5 s while driving
    for noise, tol_m in ((False, 0.02), (True, 0.5)):
        imu = simulate_imu(drive, ImuModel(noise=noise, R_lidar_imu=rot, t_lidar_imu=trans), np.random.default_rng(3))
        R, p = _strapdown(imu, k0, k1, 200.0)
        assert np.linalg.norm(p - imu.p_world_imu[k1]) < tol_m
        ang = Rotation.from_matrix(R.T @ imu.R_world_imu[k1]).magnitude()
        assert ang < (1e-4 if not noise else 1e-2)
    # Distance travelled, so the check above is not trivial.
    assert np.linalg.norm(imu.p_world_imu[k1] - imu.p_world_imu[k0]) > 30.0


def test_imu_extrinsics_follow_liosam_conventions(drive):
    imu = simulate_imu(
        drive,
        ImuModel(noise=False, R_lidar_imu=ROTATED_EXTRINSIC_ROT, t_lidar_imu=ROTATED_EXTRINSIC_TRANS),
        np.random.default_rng(0),
    )
    R_wl, p_wl = drive.pose(imu.t_s[:10])
    # extrinsicTrans: IMU position = LiDAR pose applied to the translation.
    np.testing.assert_allclose(imu.p_world_imu[:10], p_wl + R_wl @ ROTATED_EXTRINSIC_TRANS, atol=1e-9)
    # extrinsicRot brings IMU vectors into the LiDAR frame: at rest the LiDAR sees +g along its z.
    acc_lidar = imu.acc_imu[:10] @ ROTATED_EXTRINSIC_ROT.T
    np.testing.assert_allclose(acc_lidar, np.einsum("nji,j->ni", R_wl, -G_WORLD), atol=1e-5)
    # Orientation: R_world_lidar = R(q) R_rpy^T with extrinsicRPY = extrinsicRot.
    R_q = Rotation.from_quat(imu.quat_xyzw[:10]).as_matrix()
    np.testing.assert_allclose(R_q @ ROTATED_EXTRINSIC_ROT.T, R_wl, atol=1e-9)
    noisy = simulate_imu(drive, ImuModel(), np.random.default_rng(0))
    err = Rotation.from_matrix(
        np.einsum("nji,njk->nik", Rotation.from_quat(noisy.quat_xyzw).as_matrix(), noisy.R_world_imu)
    ).magnitude()
    assert 0.05 < np.rad2deg(err).max() < 1.5
    sigma = ImuModel().acc_noise * np.sqrt(200.0)
    resid = noisy.acc_imu - noisy.acc_bias - simulate_imu(drive, ImuModel(noise=False), None).acc_imu
    assert abs(resid.std() / sigma - 1.0) < 0.05


# --- motion -------------------------------------------------------------------------------


def _speed(traj, t):
    return np.linalg.norm(traj.kinematics(t)[2], axis=1)


@pytest.mark.parametrize("name", ["drive", "walk"])
def test_starts_from_standstill(name, request):
    traj = request.getfixturevalue(name)
    assert _speed(traj, np.arange(0.0, REST_S - 0.01, 0.05)).max() < 1e-6
    assert _speed(traj, np.array([REST_S + traj.profile.start_s + 1.0]))[0] > 0.5 * traj.profile.cruise_mps


def test_walk_is_handheld_with_fast_yaw_sweeps(walk):
    t = np.arange(REST_S + 5, walk.duration_s - 1, 0.01)
    R, p, v, a, omega = walk.kinematics(t)
    yaw_rate = np.rad2deg(np.abs(np.einsum("nij,nj->ni", R, omega)[:, 2]))
    assert yaw_rate.max() > 100.0
    speed = np.linalg.norm(v[:, :2], axis=1)
    assert 1.2 < np.median(speed) < 1.6
    assert 250.0 <= walk.lap_m <= 400.0
    assert np.linalg.norm(a, axis=1).max() < 15.0  # no jolts a person could not produce


def test_drive_speeds_and_length(drive):
    t = np.arange(REST_S + drive.profile.start_s, drive.duration_s, 0.05)
    speed = _speed(drive, t)
    assert np.percentile(speed, 90) >= 8.0 and speed.max() <= 15.0
    assert np.median(speed) > 6.0
    assert drive.lap_m >= 600.0
    assert np.linalg.norm(drive.kinematics(t)[3][:, :2], axis=1).max() < 5.0  # lateral + longitudinal


@pytest.mark.parametrize("name", ["drive", "walk"])
def test_route_revisits_a_street_in_the_opposite_direction(name, request):
    traj = request.getfixturevalue(name)
    t = np.arange(REST_S + 1, traj.duration_s, 0.5)
    R, p = traj.pose(t)
    heading = R[:, :2, 0]
    close = np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=2) < 2.0
    later = (t[None, :] - t[:, None]) > 20.0
    opposite = np.einsum("ik,jk->ij", heading, heading) < -0.95
    assert np.count_nonzero(close & later & opposite) > 10
    R0, p0 = traj.pose(np.array([0.0, traj.duration_s]))
    assert np.linalg.norm(p0[0] - p0[1]) < 1.0  # closed route: back at the start


def test_terrain_is_gentle(world):
    assert world.terrain.max_grade() <= 0.03


# --- bags and files -----------------------------------------------------------------------


def _check_bag(res, typestore, layout):
    meta = json.loads(res.metadata_json.read_text())
    gt_ns, gt = _read_tum(res.gt_lidar_tum)
    imu_ns, _ = _read_tum(res.gt_imu_tum)
    counts, scan_stamps, imu_stamps, last_record = {}, [], [], 0
    with AnyReader([res.bag_path], default_typestore=typestore) as reader:
        for conn, record_ns, raw in reader.messages():
            assert record_ns >= last_record
            last_record = record_ns
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
            if conn.topic == "/points_raw":
                scan_stamps.append(stamp)
                assert msg.header.frame_id == meta["lidar"]["frame_id"]
                ring = _decode(msg, "ring", "<u2")
                assert ring.min() == 0 and ring.max() == meta["lidar"]["n_scan"] - 1
                xyz = np.column_stack([_decode(msg, k, "<f4") for k in "xyz"])
                r = np.linalg.norm(xyz, axis=1)
                assert np.all(np.isfinite(xyz)) and r.max() <= 100.5 and r.min() > 0.2
                if layout == "ouster":
                    t_ns = _decode(msg, "t", "<u4")
                    assert t_ns.max() < 100_000_000
                    np.testing.assert_allclose(_decode(msg, "range", "<u4") * 1e-3, r, atol=2e-3)
            elif conn.topic == "/imu_raw":
                imu_stamps.append(stamp)
                assert msg.header.frame_id == "imu_link"
            elif conn.topic == "/gps/fix":
                assert msg.position_covariance_type == 2 and msg.status.status == 0
    assert counts["/points_raw"] == res.n_scans == len(gt_ns)
    assert scan_stamps == gt_ns.tolist()  # header stamps are exactly the ground-truth stamps
    assert imu_stamps == imu_ns.tolist()
    assert np.all(np.diff(imu_ns) == 5_000_000)
    assert counts["/gps/fix"] == meta["gps"]["n_fixes"]
    return counts


def test_ros1_bag_reads_back(ros1_run):
    counts = _check_bag(ros1_run, get_typestore(Stores.ROS1_NOETIC), "velodyne")
    assert counts["/points_raw"] == 60 and counts["/imu_raw"] == 6 * 200 + 1
    with AnyReader([ros1_run.bag_path]) as reader:
        conns = [c for c in reader.connections if c.topic == "/points_raw"]
        conn, _, raw = next(reader.messages(connections=conns))
        msg = reader.deserialize(raw, conn.msgtype)
    assert msg.point_step == 32
    t = _decode(msg, "time", "<f4")
    assert t.min() >= 0.0 and t.max() < 0.1


def test_ros2_bag_reads_back_with_gps_and_six_axis(tmp_path):
    res = simulate(
        tmp_path,
        profile="walk",
        seed=1,
        duration_s=4.0,
        fmt="ros2",
        layout="ouster",
        horizon_scan=512,
        six_axis=True,
        imu_rotated=True,
    )
    assert res.bag_path.is_dir()
    _check_bag(res, get_typestore(Stores.ROS2_HUMBLE), "ouster")
    with AnyReader([res.bag_path]) as reader:
        conns = [c for c in reader.connections if c.topic == "/imu_raw"]
        conn, _, raw = next(reader.messages(connections=conns))
        imu = reader.deserialize(raw, conn.msgtype)
    assert imu.orientation.w == 0.0 and imu.orientation_covariance[0] == -1.0
    # Rotated mount: the LiDAR's z sees +g only after extrinsicRot.
    acc = np.array([imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z])
    assert acc[2] < -9.0 and (ROTATED_EXTRINSIC_ROT @ acc)[2] > 9.0
    cfg = res.config_yaml.read_text()
    assert "/imu_raw" in cfg and "ouster" in cfg and "0.05" in cfg


def test_gps_fixes_match_truth_with_an_outage(world, tmp_path):
    res = simulate(
        tmp_path, profile="drive", seed=2, duration_s=20.0, fmt="mcap", layout="xyzi", horizon_scan=90, n_scan=4
    )
    meta = json.loads(res.metadata_json.read_text())
    traj = Trajectory("drive", build_world(2).terrain, 2, laps=None, duration_s=20.0)
    t, enu = [], []
    with AnyReader([res.bag_path]) as reader:
        conns = [c for c in reader.connections if c.topic == "/gps/fix"]
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            t.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec - EPOCH_NS) * 1e-9)
            enu.append(pymap3d.geodetic2enu(m.latitude, m.longitude, m.altitude, *ORIGIN_LAT_LON_ALT))
    t, enu = np.array(t), np.array(enu)
    err = enu - traj.pose(t)[1]
    sigma = np.array(meta["gps"]["sigma_enu_m"])
    assert np.all(np.abs(err) < 5 * sigma)
    np.testing.assert_allclose(err.std(axis=0) / sigma, 1.0, atol=0.35)
    a, b = meta["gps"]["outage_s"]
    assert b - a >= 1.9 and not np.any((t >= a) & (t < b)) and np.diff(t).max() >= b - a


def test_same_seed_same_bytes(tmp_path, ros1_run):
    kw = dict(profile="drive", seed=0, duration_s=6.0, fmt="ros1", horizon_scan=900)
    res = simulate(tmp_path / "again", **kw)
    assert res.gt_lidar_tum.read_bytes() == ros1_run.gt_lidar_tum.read_bytes()
    assert res.gt_imu_tum.read_bytes() == ros1_run.gt_imu_tum.read_bytes()
    assert res.bag_path.read_bytes() == ros1_run.bag_path.read_bytes()
    other = simulate(tmp_path / "other", **{**kw, "seed": 5, "duration_s": 3.5})
    assert other.gt_lidar_tum.read_bytes()[:200] != res.gt_lidar_tum.read_bytes()[:200]


def test_project_bag_reader_reads_the_simulated_bag(ros1_run):
    from lio.config import load_config
    from lio.io.bag import BagReader
    from lio.io.records import GpsFix, ImuSample, Scan

    cfg, _ = load_config(ros1_run.config_yaml)
    gt_ns, _ = _read_tum(ros1_run.gt_lidar_tum)
    scans, n_imu, n_gps = [], 0, 0
    with BagReader(ros1_run.bag_path, cfg.topics, cfg.sensor) as reader:
        for rec in reader.messages():
            if isinstance(rec, Scan):
                scans.append(rec.stamp_ns)
                assert rec.filled == () and rec.ring.max() == 15 and 0.0 <= rec.t_rel_s.min() < rec.t_rel_s.max() < 0.1
            n_imu += isinstance(rec, ImuSample)
            n_gps += isinstance(rec, GpsFix)
    assert scans == gt_ns.tolist() and n_imu == 6 * 200 + 1 and n_gps > 0
