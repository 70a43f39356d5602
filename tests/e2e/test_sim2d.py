"""The 2D TurtleBot3 simulator: determinism, message contents, geometry against the walls, maps."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml
from PIL import Image
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from lio.sim import EPOCH_NS
from lio.sim.turtlebot import (
    ANGLE_INCREMENT_RAD,
    BASE_T_LASER,
    PROFILES_2D,
    _true_ranges,
    cast_rays,
    segment_distance,
    simulate_2d,
    world_2d,
)

SHORT_S = 15.0
ROBOT_RADIUS_M = 0.26  # the Waffle's footprint, circumscribed about base_footprint


def _read_bag(path):
    """{topic: (msgtype, [(record_ns, msg), ...])}"""
    out = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        for conn, record_ns, raw in reader.messages():
            out.setdefault(conn.topic, (conn.msgtype, []))[1].append((record_ns, reader.deserialize(raw, conn.msgtype)))
    return out


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _read_tum(path):
    rows = [line.split() for line in path.read_text().splitlines()]
    stamps = np.array([int(r[0].replace(".", "")) for r in rows], dtype=np.int64)
    return stamps, np.array([[float(v) for v in r[1:]] for r in rows])


def _yaw(qz, qw):
    return 2.0 * np.arctan2(qz, qw)


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    return simulate_2d(tmp_path_factory.mktemp("house"), "turtlebot-house", seed=0, duration_s=SHORT_S)


@pytest.fixture(scope="module")
def house_bag(house):
    return _read_bag(house.bag_path)


def test_same_seed_same_bytes_other_seed_differs(house, tmp_path):
    again = simulate_2d(tmp_path / "again", "turtlebot-house", seed=0, duration_s=SHORT_S)
    for name in ("sim.bag", "gt_base.tum", "true_map.pgm", "true_map.yaml", "metadata.json", "config.yaml"):
        assert (again.bag_path.parent / name).read_bytes() == (house.bag_path.parent / name).read_bytes(), name
    other = simulate_2d(tmp_path / "other", "turtlebot-house", seed=1, duration_s=SHORT_S)
    assert other.bag_path.read_bytes() != house.bag_path.read_bytes()
    assert other.gt_tum.read_bytes() != house.gt_tum.read_bytes()  # the seed also drives actuator noise


def test_files_and_result(house):
    out = house.bag_path.parent
    for name in ("sim.bag", "gt_base.tum", "true_map.pgm", "true_map.yaml", "world_map.pgm", "world_map.yaml"):
        assert (out / name).is_file(), name
    assert house.duration_s == pytest.approx(SHORT_S)
    assert house.n_scans == 76  # t = 0, 0.2, ..., 15.0
    assert 1.5 < house.length_m < 0.21 * (SHORT_S - 2.0)  # cruise 0.2 m/s after 2 s at rest
    meta = json.loads(house.metadata_json.read_text())
    assert meta["profile"] == "turtlebot-house" and meta["seed"] == 0 and meta["n_scans"] == house.n_scans
    assert meta["requested_duration_s"] == SHORT_S and meta["laps"] == 3
    assert meta["lap_length_m"] >= 20.0
    config = yaml.safe_load(house.config_yaml.read_text())
    assert config == {
        "topics": {"pointcloud": "/scan", "imu": "/imu", "wheel_odom": "/odom"},
        "slam2d": {"base_T_laser": [-0.064, 0.0, 0.0]},
    }


def test_topics_types_counts_and_order(house_bag):
    assert {t: v[0] for t, v in house_bag.items()} == {
        "/scan": "sensor_msgs/msg/LaserScan",
        "/odom": "nav_msgs/msg/Odometry",
        "/imu": "sensor_msgs/msg/Imu",
    }
    counts = {t: len(v[1]) for t, v in house_bag.items()}
    assert counts == {"/scan": 5 * 15 + 1, "/odom": 30 * 15 + 1, "/imu": 100 * 15 + 1}
    latency_ns = {"/scan": 2_000_000, "/odom": 1_000_000, "/imu": 500_000}
    frames = {"/scan": "base_scan", "/odom": "odom", "/imu": "imu_link"}
    for topic, (_, msgs) in house_bag.items():
        stamps = np.array([_stamp_ns(m) for _, m in msgs])
        assert stamps[0] == EPOCH_NS and np.all(np.diff(stamps) > 0)
        assert [m.header.seq for _, m in msgs] == list(range(len(msgs)))
        assert all(r == _stamp_ns(m) + latency_ns[topic] for r, m in msgs)
        assert {m.header.frame_id for _, m in msgs} == {frames[topic]}
    scan_stamps = np.array([_stamp_ns(m) for _, m in house_bag["/scan"][1]])
    np.testing.assert_array_equal(np.diff(scan_stamps), 200_000_000)


def test_record_time_order(house):
    with AnyReader([house.bag_path], default_typestore=get_typestore(Stores.ROS1_NOETIC)) as reader:
        record = [t for _, t, _ in reader.messages()]
    assert record == sorted(record)


def test_laserscan_fields(house_bag):
    scans = [m for _, m in house_bag["/scan"][1]]
    msg = scans[0]
    inc = 2.0 * math.pi / 360
    assert msg.angle_min == 0.0
    assert msg.angle_increment == pytest.approx(inc, rel=1e-6)
    assert msg.angle_max == pytest.approx(359 * inc, rel=1e-6)
    assert msg.time_increment == 0.0
    assert msg.scan_time == pytest.approx(0.2)
    assert msg.range_min == pytest.approx(0.12) and msg.range_max == pytest.approx(3.5)
    assert msg.ranges.dtype == np.float32 and len(msg.ranges) == 360 and len(msg.intensities) == 0
    ranges = np.stack([m.ranges for m in scans])
    valid = np.isfinite(ranges) & (ranges > 0)
    assert np.isinf(ranges).any() and (ranges == 0.0).any()
    assert 0.003 < (ranges == 0.0).mean() < 0.02  # ~1 % dropouts
    assert ranges[valid].min() >= 0.12 and ranges[valid].max() <= 3.5


def test_first_scan_endpoints_lie_on_walls(house, house_bag):
    world = world_2d("turtlebot-house")
    stamps, gt = _read_tum(house.gt_tum)
    msg = house_bag["/scan"][1][0][1]
    assert stamps[0] == _stamp_ns(msg)
    x, y, yaw = gt[0, 0], gt[0, 1], _yaw(gt[0, 5], gt[0, 6])
    r = msg.ranges.astype(float)
    beam = msg.angle_min + np.arange(len(r)) * msg.angle_increment
    ok = np.isfinite(r) & (r > 0)
    bx, by, byaw = BASE_T_LASER
    laser = np.array([x + math.cos(yaw) * bx - math.sin(yaw) * by, y + math.sin(yaw) * bx + math.cos(yaw) * by])
    ang = yaw + byaw + beam[ok]
    ends = laser + r[ok, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    dist = segment_distance(ends, world.segments)
    assert ok.sum() > 250
    assert np.mean(dist < 0.03) > 0.95


def test_ground_truth_keeps_off_the_walls(house):
    _, gt = _read_tum(house.gt_tum)
    world = world_2d("turtlebot-house")
    assert segment_distance(gt[:, :2], world.segments).min() > ROBOT_RADIUS_M
    np.testing.assert_allclose(gt[0], [0, 0, 0, 0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(gt[:, 2:5], 0.0)  # planar: z = 0, roll = pitch = 0


def test_odometry_drifts_but_stays_plausible(house, house_bag):
    stamps, gt = _read_tum(house.gt_tum)
    odom = {_stamp_ns(m): m for _, m in house_bag["/odom"][1]}
    first = odom[EPOCH_NS]
    assert first.child_frame_id == "base_footprint"
    assert first.pose.pose.position.x == 0.0 and first.pose.pose.orientation.w == 1.0
    assert len(first.pose.covariance) == 36 and len(first.twist.covariance) == 36
    assert np.all(np.diag(first.pose.covariance.reshape(6, 6)) > 0)
    common = [i for i, s in enumerate(stamps) if int(s) in odom]
    assert len(common) == len(stamps)  # every 6th odometry stamp is a scan stamp
    last = odom[int(stamps[-1])]
    err = math.hypot(last.pose.pose.position.x - gt[-1, 0], last.pose.pose.position.y - gt[-1, 1])
    assert 0.001 < err < 1.0
    q = last.pose.pose.orientation
    yaw_err = np.angle(np.exp(1j * (_yaw(q.z, q.w) - _yaw(gt[-1, 5], gt[-1, 6]))))
    assert abs(yaw_err) < 0.5
    twist_v = np.array([m.twist.twist.linear.x for m in odom.values()])
    assert twist_v.max() < 0.26 * 1.3 and twist_v[:60].max() == 0.0  # at rest for the first 2 s


def test_imu_six_axis(house_bag):
    msgs = [m for _, m in house_bag["/imu"][1]]
    m = msgs[0]
    assert m.orientation_covariance[0] == -1.0 and m.orientation.w == 0.0
    acc = np.array([[v.linear_acceleration.x, v.linear_acceleration.y, v.linear_acceleration.z] for v in msgs])
    gyr = np.array([[v.angular_velocity.x, v.angular_velocity.y, v.angular_velocity.z] for v in msgs])
    assert acc[:, 2].mean() == pytest.approx(9.80665, abs=0.01)
    assert np.abs(acc[:, :2]).max() < 0.8 and np.abs(gyr[:, :2]).max() < 0.02
    assert np.abs(gyr[:200, 2].mean()) < 0.005  # at rest: bias + noise only
    assert np.abs(gyr[:, 2]).max() < 1.2 + 0.02


def _load_map(yaml_path):
    meta = yaml.safe_load(yaml_path.read_text())
    image = Image.open(yaml_path.parent / meta["image"])
    return meta, image, np.array(image)


def test_true_map_format_and_content(house):
    meta, image, pixels = _load_map(house.true_map_yaml)
    assert meta["image"] == "true_map.pgm" and meta["resolution"] == 0.05
    assert meta["negate"] == 0 and meta["occupied_thresh"] == 0.65 and meta["free_thresh"] == 0.196
    assert meta["mode"] == "trinary" and len(meta["origin"]) == 3
    assert image.format == "PPM" and image.mode == "L"  # Pillow reads P5 PGM as PPM
    assert house.true_map_yaml.with_suffix(".pgm").read_bytes()[:2] == b"P5"
    size_px = json.loads(house.metadata_json.read_text())["map"]["size_px"]
    assert list(image.size) == size_px
    assert set(np.unique(pixels)) == {0, 205, 254}
    # Occupied cells of the observed map are walls of the world map (within a cell).
    _, world_image, world_pixels = _load_map(house.true_map_yaml.parent / "world_map.yaml")
    assert world_image.size == image.size
    wall = world_pixels == 0
    near_wall = wall.copy()
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        near_wall |= np.roll(wall, (dy, dx), axis=(0, 1))
    assert np.mean(near_wall[pixels == 0]) > 0.97
    # Rays only graze wall cells (a face runs through the middle of its cell), never cross a wall.
    assert np.sum((pixels == 254) & wall) < 0.1 * np.sum((pixels == 0) & wall)


def test_map_origin_puts_the_start_in_the_image(house):
    meta, image, pixels = _load_map(house.true_map_yaml)
    x0, y0, _ = meta["origin"]
    col, row = int((0.0 - x0) / 0.05), image.size[1] - 1 - int((0.0 - y0) / 0.05)
    assert pixels[row, col] == 254  # the start cell was seen free (row 0 is the top)


def test_culled_ray_casting_is_exact():
    for profile in PROFILES_2D:
        world = world_2d(profile)
        rng = np.random.default_rng(3)
        route = world.waypoints
        xy = route[rng.integers(len(route), size=12)] + rng.normal(0, 0.05, (12, 2))
        yaw = rng.uniform(-np.pi, np.pi, 12)
        culled = _true_ranges(world, xy, yaw, chunk=4)
        full = cast_rays(xy, yaw[:, None] + np.arange(360) * ANGLE_INCREMENT_RAD, world.segments)
        full[full >= 3.5] = np.inf
        np.testing.assert_array_equal(culled, full)


@pytest.mark.parametrize("profile", PROFILES_2D)
def test_one_lap_closes_without_touching_a_wall(profile, tmp_path):
    res = simulate_2d(tmp_path, profile, seed=2, laps=1)
    meta = json.loads(res.metadata_json.read_text())
    assert meta["route_finished"]
    assert meta["lap_length_m"] >= (20.0 if profile == "turtlebot-house" else 12.0)
    assert res.length_m == pytest.approx(meta["lap_length_m"], rel=0.03)
    _, gt = _read_tum(res.gt_tum)
    assert math.hypot(*gt[-1, :2]) < 0.1  # back at the start
    assert segment_distance(gt[:, :2], world_2d(profile).segments).min() > ROBOT_RADIUS_M
    bag = _read_bag(res.bag_path)
    assert len(bag["/scan"][1]) == res.n_scans
    assert set(np.unique(_load_map(res.true_map_yaml)[2])) == {0, 205, 254}


def test_duration_and_laps_whichever_first(tmp_path):
    res = simulate_2d(tmp_path / "short", "turtlebot-world", seed=0, duration_s=4.0, laps=1)
    assert res.duration_s == pytest.approx(4.0) and res.n_scans == 21


def test_unknown_profile_and_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="profile"):
        simulate_2d(tmp_path, "turtlebot-castle")
    with pytest.raises(ValueError, match="laps"):
        simulate_2d(tmp_path, "turtlebot-world", laps=0)
    with pytest.raises(ValueError, match="duration_s"):
        simulate_2d(tmp_path, "turtlebot-world", duration_s=-1.0)
