"""`lio run` / `lio compare2d` / `lio info` on simulated TurtleBot3 LaserScan bags, and the
2D pipeline's answers to broken input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from mapfiles import map_server_load as _map_server_load
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore

from lio.commands.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def house_bag(tmp_path_factory):
    """25 s of the house route: short, no loop yet."""
    from lio.sim.turtlebot import simulate_2d

    return simulate_2d(tmp_path_factory.mktemp("house") / "sim", "turtlebot-house", seed=3, duration_s=25.0)


@pytest.fixture(scope="session")
def world_lap(tmp_path_factory):
    """One lap of the TurtleBot3 world and back to the start: the loop closes."""
    from lio.sim.turtlebot import simulate_2d

    return simulate_2d(tmp_path_factory.mktemp("world") / "sim", "turtlebot-world", seed=5, laps=1)


def _lio(capsys, *args) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def _run(capsys, sim, out: Path, *extra):
    return _lio(
        capsys, "run", sim.bag_path, "--config", sim.config_yaml, "--out", out, "--gt", sim.gt_tum,
        "--true-map", sim.true_map_yaml, "--quiet", *extra,
    )  # fmt: skip


@pytest.mark.parametrize("method, ate_max", [("graphslam", 0.05), ("gmapping", 0.10)])
def test_a_lap_is_mapped_and_scored(capsys, tmp_path, world_lap, method, ate_max):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(world_lap.config_yaml.read_text() + f"  method: {method}\n")
    rc, _, err = _lio(
        capsys, "run", world_lap.bag_path, "--config", cfg, "--out", tmp_path / "out", "--gt", world_lap.gt_tum,
        "--true-map", world_lap.true_map_yaml, "--quiet",
    )  # fmt: skip
    assert rc == 0, err
    out = tmp_path / "out"
    for name in ("map.pgm", "map.yaml", "poses.tum", "keyframes.tum", "odometry.tum", "trajectory.png", "map.png"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["mode"] == "2d" and report["method"] == method
    assert report["evaluation"]["ate_rmse_m"] < ate_max
    assert report["evaluation"]["ate_rmse_m"] < report["odometry_evaluation"]["ate_rmse_m"]
    assert report["map_agreement"]["f1"] >= 0.8
    if method == "graphslam":
        assert report["loops_accepted"] >= 1
    grid, (x0, y0, res) = _map_server_load(out / "map.yaml")
    assert res == 0.05
    assert (grid == 100).sum() == report["map"]["occupied_cells"]
    assert (grid == 0).sum() == report["map"]["free_cells"]
    poses = np.loadtxt(out / "poses.tum")
    assert len(poses) == report["scans"]["estimated"] and np.allclose(poses[:, 3], 0.0)  # planar


def test_rerun_is_byte_identical(capsys, tmp_path, house_bag):
    for method in ("graphslam", "gmapping"):
        cfg = tmp_path / f"{method}.yaml"
        cfg.write_text(house_bag.config_yaml.read_text() + f"  method: {method}\n")
        outs = []
        for k in range(2):
            out = tmp_path / f"{method}_{k}"
            rc, _, err = _lio(capsys, "run", house_bag.bag_path, "--config", cfg, "--out", out, "--quiet", "--no-plots")
            assert rc == 0, err
            outs.append(out)
        files = [
            {p.name: p.read_bytes() for p in out.iterdir() if p.name not in ("run.log", "timing.json")} for out in outs
        ]
        assert {"poses.tum", "keyframes.tum", "map.pgm", "map.yaml", "report.json"} <= set(files[0])
        for name in files[0]:  # report.json too: the wall-clock times are in timing.json
            assert files[0][name] == files[1][name], (method, name)
        assert json.loads((outs[0] / "timing.json").read_text())["wall_time_s"] > 0


def test_compare2d_prints_the_table_and_draws_both_maps(capsys, tmp_path, house_bag):
    out = tmp_path / "cmp"
    rc, stdout, err = _lio(
        capsys, "compare2d", house_bag.bag_path, "--config", house_bag.config_yaml, "--gt", house_bag.gt_tum,
        "--true-map", house_bag.true_map_yaml, "--out", out,
    )  # fmt: skip
    assert rc == 0, err
    assert "wheel odometry" in stdout and "graphslam" in stdout and "gmapping" in stdout and "map F1" in stdout
    rows = json.loads((out / "comparison.json").read_text())["rows"]
    assert [r["method"] for r in rows] == ["wheel odometry", "graphslam", "gmapping"]
    assert all(r["ate_rmse_m"] is not None for r in rows)
    assert (out / "comparison.png").stat().st_size > 10_000
    assert (out / "graphslam" / "map.pgm").is_file() and (out / "gmapping" / "map.pgm").is_file()
    # a second call refuses to replace the results
    rc, _, err = _lio(capsys, "compare2d", house_bag.bag_path, "--config", house_bag.config_yaml, "--out", out)
    assert rc == 2 and "already holds results" in err


def test_info_describes_a_laserscan_bag(capsys, house_bag):
    rc, stdout, err = _lio(capsys, "info", house_bag.bag_path, "--config", house_bag.config_yaml)
    assert rc == 0, err
    assert "laser scan (/scan" in stdout and "360 beams" in stdout
    assert "wheel odometry: /odom" in stdout and "2D method from the config: graphslam" in stdout
    assert "LaserScan bag" in stdout


# --- broken input ---------------------------------------------------------------------------


def _rewrite(src: Path, dst: Path, scan_edit) -> Path:
    """A copy of a ROS1 bag with its LaserScans edited by ``scan_edit(msg, k)``."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([src], default_typestore=ts) as reader, Writer(dst) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        k = 0
        for c, t, data in reader.messages():
            if c.topic == "/scan":
                msg = reader.deserialize(data, c.msgtype)
                msg.ranges = msg.ranges.copy()  # deserialised arrays are read-only views
                scan_edit(msg, k)
                data = ts.serialize_ros1(msg, c.msgtype)
                k += 1
            writer.write(conns[c.id], t, data)
    return dst


def _without_topic(src: Path, dst: Path, topic: str, keep_connection: bool = False) -> Path:
    """A copy of a ROS1 bag without ``topic``'s messages (and, unless kept, its connection)."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([src], default_typestore=ts) as reader, Writer(dst) as writer:
        conns = {
            c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts)
            for c in reader.connections
            if keep_connection or c.topic != topic
        }
        for c, t, data in reader.messages():
            if c.topic != topic:
                writer.write(conns[c.id], t, data)
    return dst


def _expect_error(capsys, sim, bag: Path, out: Path, *words, config=None):
    rc, _, err = _lio(capsys, "run", bag, "--config", config or sim.config_yaml, "--out", out, "--quiet")
    assert rc == 2, err
    assert "Traceback" not in err and "internal error" not in err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists()  # nothing written, not even the folder


def test_nan_and_inf_ranges(capsys, tmp_path, house_bag):
    def all_nan(msg, k):
        msg.ranges[:] = np.nan

    bag = _rewrite(house_bag.bag_path, tmp_path / "nan.bag", all_nan)
    _expect_error(capsys, house_bag, bag, tmp_path / "out_nan", "none of the", "NaN", "LaserScan")

    def some_bad(msg, k):  # every other beam NaN, some -inf, and every 10th scan sees nothing (all +inf)
        msg.ranges[::2] = np.nan
        msg.ranges[1::50] = -np.inf
        if k % 10 == 0:
            msg.ranges[:] = np.inf

    bag = _rewrite(house_bag.bag_path, tmp_path / "some.bag", some_bad)
    rc, _, err = _run(capsys, house_bag, tmp_path / "out_some")
    assert rc == 0, err
    rc, _, err = _lio(capsys, "run", bag, "--config", house_bag.config_yaml, "--out", tmp_path / "o2", "--quiet")
    assert rc == 0, err
    report = json.loads((tmp_path / "o2" / "report.json").read_text())
    assert 0.4 * report["beams"]["total"] < report["beams"]["nan"] < 0.5 * report["beams"]["total"]
    assert report["beams"]["too_close_or_dropout"] > 0


def test_angle_increment_zero(capsys, tmp_path, house_bag):
    def zero(msg, k):
        msg.angle_increment = 0.0

    bag = _rewrite(house_bag.bag_path, tmp_path / "zero.bag", zero)
    _expect_error(capsys, house_bag, bag, tmp_path / "out", "angle_increment is 0", "fix them")

    def some_zero(msg, k):
        if k % 4 == 0:
            msg.angle_increment = 0.0

    bag = _rewrite(house_bag.bag_path, tmp_path / "some_zero.bag", some_zero)
    out = tmp_path / "out_some"
    rc, stdout, err = _lio(capsys, "run", bag, "--config", house_bag.config_yaml, "--out", out)
    assert rc == 0, err
    report = json.loads((out / "report.json").read_text())
    assert report["scans"]["skipped"]["angle_increment_invalid"] == (report["scans"]["read"] + 3) // 4
    assert any("angle_increment" in w for w in report["warnings"])


def test_odometry_but_no_scans(capsys, tmp_path, house_bag):
    bag = _without_topic(house_bag.bag_path, tmp_path / "no_scan_topic.bag", "/scan")
    _expect_error(capsys, house_bag, bag, tmp_path / "out1", "/scan", "LaserScan", "/odom")
    bag = _without_topic(house_bag.bag_path, tmp_path / "empty_scan.bag", "/scan", keep_connection=True)
    _expect_error(capsys, house_bag, bag, tmp_path / "out2", "no LaserScan message on '/scan'", "wheel odometry")


def test_gmapping_without_odometry_says_so(capsys, tmp_path, house_bag):
    dst = _without_topic(house_bag.bag_path, tmp_path / "no_odom.bag", "/odom")
    cfg = tmp_path / "gm.yaml"
    cfg.write_text(house_bag.config_yaml.read_text() + "  method: gmapping\n")
    _expect_error(capsys, house_bag, dst, tmp_path / "out", "gmapping needs wheel odometry", "graphslam", config=cfg)
    # graphslam maps it from the scans (and the gyro) alone
    rc, _, err = _lio(capsys, "run", dst, "--config", house_bag.config_yaml, "--out", tmp_path / "gs", "--quiet")
    assert rc == 0, err


def test_simulate_cli_and_existing_results_are_kept(capsys, tmp_path):
    out = tmp_path / "sim"
    rc, stdout, err = _lio(capsys, "simulate", out, "--profile", "turtlebot-world", "--duration", "6")
    assert rc == 0, err
    assert (out / "sim.bag").is_file() and (out / "true_map.yaml").is_file() and "lio compare2d" in stdout
    before = (out / "sim.bag").read_bytes()
    rc, _, err = _lio(capsys, "simulate", out, "--profile", "turtlebot-world", "--duration", "7")
    assert rc == 2 and "--overwrite" in err
    assert (out / "sim.bag").read_bytes() == before
    rc, _, err = _lio(capsys, "simulate", out, "--profile", "turtlebot-mars")
    assert rc == 2 and "turtlebot-house" in err
    shutil.rmtree(out)


def test_ctrl_c_saves_what_was_estimated(tmp_path, house_bag):
    import os
    import signal

    from lio.config import load_config
    from lio.errors import Interrupted
    from lio.slam2d.run2d import run_2d

    cfg, _ = load_config(house_bag.config_yaml)

    def progress(k, n):
        if k == 40:
            os.kill(os.getpid(), signal.SIGINT)  # the run's handler only sets its stop flag

    with pytest.raises(Interrupted) as err:
        run_2d(house_bag.bag_path, tmp_path / "out", cfg, progress=progress, write_plots=False)
    assert err.value.exit_code == 130
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["interrupted"]["signal"] == "SIGINT"
    assert 40 <= report["scans"]["estimated"] < report["scans"]["used"]
    assert len(np.loadtxt(tmp_path / "out" / "poses.tum")) == report["scans"]["estimated"]
    assert (tmp_path / "out" / "map.pgm").is_file()


def test_ros2_bags_give_the_same_result(capsys, tmp_path, house_bag):
    from rosbags.convert import convert

    outs = []
    for storage in ("ros1", "mcap"):
        bag = house_bag.bag_path
        if storage != "ros1":
            bag = tmp_path / f"ros2_{storage}"
            ts1, ts2 = get_typestore(Stores.ROS1_NOETIC), get_typestore(Stores.ROS2_HUMBLE)
            convert([house_bag.bag_path], bag, storage, 9, None, "file", ts1, ts2, [], [], [], [])
        out = tmp_path / f"out_{storage}"
        rc, _, err = _lio(capsys, "run", bag, "--config", house_bag.config_yaml, "--out", out, "--quiet", "--no-plots")
        assert rc == 0, err
        outs.append(out)
    for name in ("poses.tum", "map.pgm"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


def test_lio_plot_redraws_a_2d_run(capsys, tmp_path, house_bag):
    out = tmp_path / "out"
    rc, _, err = _lio(capsys, "run", house_bag.bag_path, "--config", house_bag.config_yaml, "--out", out, "--quiet")
    assert rc == 0, err
    first = {n: (out / n).read_bytes() for n in ("trajectory.png", "map.png")}
    (out / "map.png").unlink()
    rc, _, err = _lio(capsys, "plot", out)
    assert rc == 0, err
    assert (out / "map.png").read_bytes() == first["map.png"]
    assert (out / "trajectory.png").read_bytes() == first["trajectory.png"]
    assert not (out / "elevation.png").exists()
    rc, _, err = _lio(capsys, "view", out)
    assert rc == 2 and "2D run" in err


def test_a_ground_truth_that_does_not_fit_is_an_error_and_keeps_the_results(capsys, tmp_path, house_bag, monkeypatch):
    rows = np.loadtxt(house_bag.gt_tum)
    rows[:, 0] += 5000.0  # no stamp in common with the bag: found before the run
    gt = tmp_path / "other.tum"
    np.savetxt(gt, rows, fmt="%.9f")
    out = tmp_path / "out"
    rc, stdout, err = _lio(capsys, "run", house_bag.bag_path, "-c", house_bag.config_yaml, "-o", out, "--gt", gt)
    assert rc == 2 and "0 poses inside the mapped part" in err, err
    assert not out.exists()

    # A score that fails only at the end: the results are kept, and the run is not a success.
    from lio.errors import TrajectoryError
    from lio.output import evaluation

    def fails(*args, **kwargs):
        raise TrajectoryError("no estimated pose is within 0.01 s of a ground-truth pose")

    monkeypatch.setattr(evaluation, "evaluate", fails)
    rc, stdout, err = _lio(
        capsys, "run", house_bag.bag_path, "-c", house_bag.config_yaml, "-o", out, "--gt", house_bag.gt_tum
    )
    assert rc == 2 and "could not score the run" in err and str(out) in err, err
    report = json.loads((out / "report.json").read_text())
    assert "evaluation" not in report and any("evaluation against" in w for w in report["warnings"])
    assert (out / "map.pgm").is_file()


def test_a_laser_mounted_upside_down(capsys, tmp_path, house_bag):
    def mirror(msg, k):  # the same scan seen by a laser with its z axis down: angles mirrored
        msg.angle_min, msg.angle_max, msg.angle_increment = -msg.angle_min, -msg.angle_max, -msg.angle_increment

    bag = _rewrite(house_bag.bag_path, tmp_path / "mirrored.bag", mirror)
    flipped = tmp_path / "flipped.yaml"
    flipped.write_text(house_bag.config_yaml.read_text() + "  laser_upside_down: true\n")
    runs = {}
    for name, b, cfg in (("upright", house_bag.bag_path, house_bag.config_yaml), ("flipped", bag, flipped)):
        out = tmp_path / name
        rc, _, err = _lio(capsys, "run", b, "-c", cfg, "-o", out, "--gt", house_bag.gt_tum, "-q", "--no-plots")
        assert rc == 0, err
        runs[name] = out
    assert (runs["upright"] / "poses.tum").read_bytes() == (runs["flipped"] / "poses.tum").read_bytes()
    assert (runs["upright"] / "map.pgm").read_bytes() == (runs["flipped"] / "map.pgm").read_bytes()


def test_compare2d_checks_gmappings_needs_before_writing(capsys, tmp_path, house_bag):
    bag = _without_topic(house_bag.bag_path, tmp_path / "no_odom.bag", "/odom")
    out = tmp_path / "cmp"
    rc, _, err = _lio(capsys, "compare2d", bag, "--config", house_bag.config_yaml, "--out", out)
    assert rc == 2 and "gmapping needs wheel odometry" in err
    assert not out.exists()  # graphslam did not run ahead and leave its folder


def _rewrite_imu(src: Path, dst: Path, imu_edit) -> Path:
    ts = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([src], default_typestore=ts) as reader, Writer(dst) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for c, t, data in reader.messages():
            if c.topic == "/imu":
                msg = reader.deserialize(data, c.msgtype)
                msg.angular_velocity_covariance = msg.angular_velocity_covariance.copy()
                imu_edit(msg)
                data = ts.serialize_ros1(msg, c.msgtype)
            writer.write(conns[c.id], t, data)
    return dst


def test_imu_without_a_gyro_or_without_gravity(tmp_path, house_bag):
    from lio.config import load_config
    from lio.slam2d.bag2d import read_inputs

    cfg, _ = load_config(house_bag.config_yaml)
    upright = read_inputs(house_bag.bag_path, cfg.topics)
    assert upright.has_imu and not upright.warnings

    def no_gyro(msg):  # REP 145: covariance[0] = -1 means "no angular velocity"
        msg.angular_velocity.z = 0.0
        msg.angular_velocity_covariance[0] = -1.0

    inputs = read_inputs(_rewrite_imu(house_bag.bag_path, tmp_path / "no_gyro.bag", no_gyro), cfg.topics)
    assert not inputs.has_imu and any("no angular velocity" in w for w in inputs.warnings)

    def gravity_removed(msg):
        msg.linear_acceleration.z -= 9.80665

    inputs = read_inputs(_rewrite_imu(house_bag.bag_path, tmp_path / "free_acc.bag", gravity_removed), cfg.topics)
    np.testing.assert_array_equal(inputs.gyro_z, upright.gyro_z)  # not taken for an IMU upside down

    def upside_down(msg):
        msg.linear_acceleration.z = -msg.linear_acceleration.z
        msg.angular_velocity.z = -msg.angular_velocity.z

    inputs = read_inputs(_rewrite_imu(house_bag.bag_path, tmp_path / "flipped.bag", upside_down), cfg.topics)
    np.testing.assert_array_equal(inputs.gyro_z, upright.gyro_z)


def test_the_gyro_is_used_only_where_it_covers(tmp_path, house_bag):
    from lio.config import load_config
    from lio.slam2d import pose2
    from lio.slam2d.bag2d import read_inputs
    from lio.slam2d.motion import coverage_warnings, odometry_at_scans, scan_increments

    cfg, _ = load_config(house_bag.config_yaml)
    inputs = read_inputs(house_bag.bag_path, cfg.topics)
    late = inputs.imu_stamps_ns >= inputs.stamps_ns[0] + 10 * 10**9  # the IMU starts 10 s late
    inputs.imu_stamps_ns, inputs.gyro_z = inputs.imu_stamps_ns[late], inputs.gyro_z[late]
    inc = scan_increments(inputs)
    odom = odometry_at_scans(inputs)
    wheel_yaw = pose2.between(odom[:-1], odom[1:])[:, 2]
    before = inputs.stamps_ns[1:] <= inputs.imu_stamps_ns[0]
    np.testing.assert_array_equal(inc[1:, 2][before], wheel_yaw[before])
    assert not np.array_equal(inc[1:, 2][~before], wheel_yaw[~before])
    assert any("IMU does not cover" in w for w in coverage_warnings(inputs))


# --- hostile input, third round: 2D runs, lio plot on damaged folders, true maps ------------------


def _one_line_error(rc: int, err: str, *words: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("lio: error: "), err
    assert "Traceback" not in err and "internal error" not in err and "Warning" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def _rewrite_odometry(src: Path, dst: Path, edit) -> Path:
    """A copy of a ROS1 bag with its wheel odometry edited by ``edit(msg, k)``."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([src], default_typestore=ts) as reader, Writer(dst) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        k = 0
        for c, t, data in reader.messages():
            if c.msgtype == "nav_msgs/msg/Odometry":
                msg = reader.deserialize(data, c.msgtype)
                edit(msg, k)
                data = ts.serialize_ros1(msg, c.msgtype)
                k += 1
            writer.write(conns[c.id], t, data)
    return dst


def test_wheel_odometry_that_jumps_is_bridged_by_scan_matching(capsys, tmp_path, house_bag):
    def jump(msg, k):  # an odometry reset a third of the way: +1 km from then on
        if k > 150:
            msg.pose.pose.position.x += 1000.0

    bag = _rewrite_odometry(house_bag.bag_path, tmp_path / "jump.bag", jump)
    out = tmp_path / "out"
    rc, _, err = _lio(capsys, "run", bag, "-c", house_bag.config_yaml, "-o", out, "--gt", house_bag.gt_tum, "-q")
    assert rc == 0, err
    report = json.loads((out / "report.json").read_text())
    assert any("wheel odometry jumps 1 times" in w for w in report["warnings"])
    assert report["evaluation"]["ate_rmse_m"] < 0.5


def test_every_beam_without_a_return_maps_nothing(capsys, tmp_path, house_bag):
    def blind(msg, k):
        msg.ranges[:] = np.inf

    bag = _rewrite(house_bag.bag_path, tmp_path / "blind.bag", blind)
    out = tmp_path / "out"
    rc, _, err = _lio(capsys, "run", bag, "-c", house_bag.config_yaml, "-o", out, "-q")
    _one_line_error(rc, err, "no occupied cell")
    assert not out.exists()


def test_2d_window_and_config_values_that_overflow(capsys, tmp_path, house_bag):
    out = tmp_path / "out"
    rc, _, err = _lio(capsys, "run", house_bag.bag_path, "-c", house_bag.config_yaml, "-o", out, "--start", "1e308")
    _one_line_error(rc, err, "--start")
    for text in ("  iterations: 10000000\n", "  odom_sigmas: [1.0e+300, 1.0e+300, 1.0e+300]\n", "  srr: 1.0e+300\n"):
        cfg = tmp_path / "c.yaml"
        cfg.write_text(house_bag.config_yaml.read_text() + text)
        rc, _, err = _lio(capsys, "run", house_bag.bag_path, "-c", cfg, "-o", out)
        _one_line_error(rc, err, "invalid config", "slam2d.")
    assert not out.exists()


def test_a_true_map_that_is_not_one(capsys, tmp_path, house_bag):
    folder = tmp_path / "maps"
    folder.mkdir()
    shutil.copy(house_bag.true_map_yaml.parent / "true_map.pgm", folder / "true_map.pgm")
    (folder / "bomb.pgm").write_bytes(b"P5\n30000 30000\n255\n")
    good = house_bag.true_map_yaml.read_text()
    cases = {
        "bad.yaml": "image: true_map.pgm\nresolution: [0.05\n",
        "nan.yaml": good.replace("origin: [", "origin: [.nan, "),
        "neg.yaml": "\n".join("resolution: -1" if ln.startswith("resolution") else ln for ln in good.splitlines()),
        "bomb.yaml": good.replace("true_map.pgm", "bomb.pgm"),
    }
    for name, text in cases.items():
        (folder / name).write_text(text)
        out = tmp_path / "out"
        rc, _, err = _lio(capsys, "run", house_bag.bag_path, "-c", house_bag.config_yaml, "-o", out,
                          "--true-map", folder / name)  # fmt: skip
        _one_line_error(rc, err, "--true-map")
        assert not out.exists()


def test_plot_on_a_damaged_2d_run(capsys, tmp_path, house_bag):
    run_dir = tmp_path / "run"
    rc, _, err = _lio(capsys, "run", house_bag.bag_path, "-c", house_bag.config_yaml, "-o", run_dir, "-q")
    assert rc == 0, err
    report = json.loads((run_dir / "report.json").read_text())
    for edit in ({"method": None}, {"loops": 5}, {"loops": [[0, 99999]]}, {"evaluation": {"x": 1}}):
        damaged = {**report, **edit}
        if edit == {"method": None}:
            damaged.pop("method")
        (run_dir / "report.json").write_text(json.dumps(damaged))
        rc, _, err = _lio(capsys, "plot", run_dir)
        assert rc == 0, (edit, err)  # what the figures need is taken as far as it is sound
    yaml_text = (run_dir / "map.yaml").read_text()
    for bad in ("resolution: .nan", "resolution: 0", "resolution: [0.05"):
        (run_dir / "map.yaml").write_text(
            "\n".join(bad if ln.startswith("resolution") else ln for ln in yaml_text.splitlines())
        )
        rc, _, err = _lio(capsys, "plot", run_dir)
        _one_line_error(rc, err, "map.yaml")


def test_compare2d_that_fails_half_way_leaves_no_half(capsys, tmp_path, house_bag, monkeypatch):
    from lio.errors import LioError
    from lio.slam2d import graphslam

    def fails(self, *args, **kwargs):
        raise LioError("the pose graph became indeterminate at keyframe 3")

    monkeypatch.setattr(graphslam.GraphSlam2D, "run", fails)
    out = tmp_path / "cmp"
    rc, _, err = _lio(capsys, "compare2d", house_bag.bag_path, "-c", house_bag.config_yaml, "--methods",
                      "gmapping,graphslam", "-o", out, "-q")  # fmt: skip
    _one_line_error(rc, err, "indeterminate")
    assert not out.exists()


def test_info_on_a_laserscan_topic_without_messages(capsys, tmp_path, house_bag):
    bag = _without_topic(house_bag.bag_path, tmp_path / "noscan.bag", "/scan", keep_connection=True)
    rc, stdout, err = _lio(capsys, "info", bag)
    assert rc == 0, err
    assert "has no message: nothing to map" in stdout and "maps it in 2D" not in stdout


def test_batch_maps_a_2d_bag_beside_a_3d_one(capsys, tmp_path, house_bag):
    out = tmp_path / "batch"
    rc, stdout, err = _lio(capsys, "batch", house_bag.bag_path, "-c", house_bag.config_yaml, "-o", out,
                           "--gt", house_bag.gt_tum, "--jobs", "1", "-q")  # fmt: skip
    assert rc == 0, err
    import csv

    with open(out / "summary.csv", newline="") as f:
        (row,) = list(csv.DictReader(f))
    assert row["status"] == "ok" and float(row["ate_rmse_m"]) < 0.5 and int(row["keyframes"]) > 5
    assert (out / "sim" / "map.pgm").is_file()


@pytest.fixture(scope="session")
def office_lap(tmp_path_factory):
    """One lap of the office floor: a bare corridor, four identical offices."""
    from lio.sim.turtlebot import simulate_2d

    return simulate_2d(tmp_path_factory.mktemp("office") / "sim", "turtlebot-office", seed=1, laps=1)


def test_a_bare_corridor_is_not_stretched_by_the_wheels_scale(capsys, tmp_path, office_lap):
    """The simulated wheels read 1-2 % long; along the bare corridor the matcher keeps the guess.
    graphslam learns the scale where it can match and uses it there; without it the corridor
    stretches as the wheels do."""
    meta = json.loads(office_lap.metadata_json.read_text())
    ate = {}
    for learn in (True, False):
        cfg = tmp_path / f"cfg_{learn}.yaml"
        cfg.write_text(office_lap.config_yaml.read_text() + f"  wheel_scale: {str(learn).lower()}\n")
        out = tmp_path / f"out_{learn}"
        rc, _, err = _lio(
            capsys, "run", office_lap.bag_path, "--config", cfg, "--out", out, "--gt", office_lap.gt_tum, "--quiet",
            "--no-plots",
        )  # fmt: skip
        assert rc == 0, err
        report = json.loads((out / "report.json").read_text())
        ate[learn] = report["evaluation"]["ate_rmse_m"]
        if learn:
            want = 1.0 / (1.0 + meta["odometry"]["scale_v"])
            assert report["counts"]["wheel_scale"] == pytest.approx(want, abs=0.004)
        else:
            assert report["counts"]["wheel_scale"] == 1.0
    assert ate[True] < 0.03 and ate[True] < 0.6 * ate[False], ate
