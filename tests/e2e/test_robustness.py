"""Robustness (issue 7): messy bags end in a clear message or a partial result, never a traceback.

Every test copies the first CUT_S seconds of the session's simulated drive (3 s at rest, then
driving) into tmp_path, corrupts that copy, and runs ``lio run`` through ``lio.commands.cli.main`` (or a
subprocess where a real signal is sent). The session fixtures are never modified.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosmsgs import (
    LAYOUTS,
    decode,
    encode,
    encode_humble,
    make_navsatfix,
    make_pointcloud2,
    make_pointcloud_raw,
    read_raw,
    write_raw,
)

from lio.commands.cli import main
from lio.config import load_config

CUT_S = 6.0
IMU_T, PC_T, GPS_T = "sensor_msgs/msg/Imu", "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/NavSatFix"
ROOT = Path(__file__).resolve().parents[2]


# --- building corrupt bags ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def base(drive_bag):
    """[topic, msgtype, record_ns, raw ROS1 bytes] of the drive's first CUT_S seconds, in record order."""
    return read_raw(drive_bag.bag_path, CUT_S)


@pytest.fixture(scope="module")
def base_bag(base, tmp_path_factory):
    """The uncorrupted cut, written once (runs on it never modify it)."""
    return write_raw(tmp_path_factory.mktemp("base") / "base.bag", base)


def of_type(msgs, msgtype: str) -> list[int]:
    return [k for k, m in enumerate(msgs) if m[1] == msgtype]


def stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)


def t_from_start(msgs, k: int) -> float:
    return (msgs[k][2] - msgs[0][2]) * 1e-9


def write_config(tmp_path: Path, drive_bag, edit=None) -> Path:
    cfg, _ = load_config(drive_bag.config_yaml)
    if edit is not None:
        edit(cfg)
    path = tmp_path / "config.yaml"
    path.write_text(cfg.to_yaml())
    return path


def run(capsys, bag, config, out, *extra) -> tuple[int, str]:
    rc = main(["run", str(bag), "--config", str(config), "--out", str(out), "--no-plots", "-q", *extra])
    return rc, capsys.readouterr().err


def report(out: Path) -> dict:
    return json.loads((out / "report.json").read_text())


def tum_stamps_s(out: Path) -> np.ndarray:
    lines = [ln.split() for ln in (out / "poses.tum").read_text().splitlines() if ln.strip()]
    return np.array([float(p[0]) for p in lines])


def assert_one_line_error(err: str, *words: str) -> None:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("lio: error: ") and "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])


# --- input paths --------------------------------------------------------------------------------


def test_bad_paths_exit_2_with_one_line(tmp_path, capsys, drive_bag):
    cfg = write_config(tmp_path, drive_bag)
    not_a_bag = tmp_path / "notes.bag"
    not_a_bag.write_text("hello\n")
    odd = tmp_path / "odd_ros2"
    odd.mkdir()
    (odd / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: foo\n")
    for k, (bag, expected) in enumerate(
        [(tmp_path / "missing.bag", "does not exist"), (not_a_bag, "not a ROS1 bag"), (odd, "storage 'foo'")]
    ):
        rc, err = run(capsys, bag, cfg, tmp_path / f"out{k}")
        assert rc == 2
        assert_one_line_error(err, str(bag), expected, "expected a ROS1 .bag file or a ROS2 bag folder")


# --- truncated bags -----------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["ros1", "ros2"])
def test_truncated_bag_maps_the_readable_part(tmp_path, capsys, base, drive_bag, fmt):
    bag = write_raw(tmp_path / ("cut.bag" if fmt == "ros1" else "cut_ros2"), base, fmt)
    data_file = bag if fmt == "ros1" else next(bag.glob("*.db3"))
    size = data_file.stat().st_size
    with data_file.open("r+b") as f:  # a recording that died: the tail of the file is missing
        f.truncate(int(size * 0.8))
    out = tmp_path / "out"
    rc, err = run(capsys, bag, write_config(tmp_path, drive_bag), out)
    assert rc == 0, err
    rep = report(out)
    stop_s = rep["bag_stats"]["truncated_at_s"]
    first_s = base[0][2] * 1e-9
    assert stop_s is not None and first_s + 2.0 < stop_s < first_s + CUT_S - 0.5
    assert any("reading stopped" in w for w in rep["warnings"])
    stamps = tum_stamps_s(out)
    assert len(stamps) >= 10 and stamps.max() <= stop_s + 1e-6


# --- topics -------------------------------------------------------------------------------------


def test_missing_lidar_topic_lists_pointcloud_topics(tmp_path, capsys, base_bag, drive_bag):
    def edit(cfg):
        cfg.topics.pointcloud = "/velodyne_points"

    rc, err = run(capsys, base_bag, write_config(tmp_path, drive_bag, edit), tmp_path / "out")
    assert rc == 2
    assert_one_line_error(err, "'/velodyne_points'", "/points_raw", "PointCloud2 topics")


def test_missing_gps_topic_runs_without_gps(tmp_path, capsys, base_bag, drive_bag):
    def edit(cfg):
        cfg.topics.gps = "odometry/gpsz"  # LIO-SAM's default: GPS off

    out = tmp_path / "out"
    rc, err = run(capsys, base_bag, write_config(tmp_path, drive_bag, edit), out)
    assert rc == 0, err
    rep = report(out)
    assert rep["gps"] == {"enabled": False}
    assert any("odometry/gpsz" in w for w in rep["warnings"])
    assert rep["scans"]["mapped"] >= 20


def test_no_imu_runs_lidar_only_or_errors_when_required(tmp_path, capsys, base, drive_bag):
    bag = write_raw(tmp_path / "noimu.bag", [m for m in base if m[1] != IMU_T])
    out = tmp_path / "out"
    rc, err = run(capsys, bag, write_config(tmp_path, drive_bag), out)
    assert rc == 0, err
    rep = report(out)
    assert rep["imu"]["mode"] == "lidar-only"
    assert any("LiDAR-only" in w for w in rep["warnings"])
    assert rep["scans"]["mapped"] >= 20

    def required(cfg):
        cfg.imu.required = True

    rc, err = run(capsys, bag, write_config(tmp_path, drive_bag, required), tmp_path / "out_required")
    assert rc == 2
    assert_one_line_error(err, "imu.required", "/imu_raw")


# --- IMU ----------------------------------------------------------------------------------------


def test_imu_out_of_order_duplicated_and_backwards_are_dropped_and_counted(tmp_path, capsys, base, drive_bag):
    msgs = [list(m) for m in base]
    imu = of_type(msgs, IMU_T)
    dup = imu[300:310]  # 10 duplicates, written right after their original
    for j in range(400, 420, 2):  # 10 neighbouring pairs in swapped order: the second of each is backwards
        a, b = imu[j], imu[j + 1]
        msgs[a][3], msgs[b][3] = msgs[b][3], msgs[a][3]
    jump = decode(msgs[imu[500]][3], IMU_T)  # one sample stamped 2 s in the past
    jump.header.stamp.sec -= 2
    msgs[imu[500]][3] = encode(jump, IMU_T)
    extra = [msgs[k] for k in dup]
    bag = write_raw(tmp_path / "disorder.bag", sorted(msgs + extra, key=lambda m: m[2]))
    out = tmp_path / "out"
    rc, err = run(capsys, bag, write_config(tmp_path, drive_bag), out)
    assert rc == 0, err
    rep = report(out)
    skipped = rep["bag_stats"]["skipped"]
    assert skipped.get("imu_duplicate") == 10
    assert skipped.get("imu_backwards") == 11
    assert rep["imu"]["samples"] == len(imu) - 11
    assert rep["scans"]["mapped"] >= 20 and not rep["imu"]["resets"]


def test_imu_gap_resets_preintegration_and_continues(tmp_path, capsys, base, drive_bag):
    gap = [k for k in of_type(base, IMU_T) if 4.0 <= t_from_start(base, k) < 4.5]
    assert len(gap) > 80
    bag = write_raw(tmp_path / "gap.bag", [m for k, m in enumerate(base) if k not in set(gap)])
    out = tmp_path / "out"
    rc, err = run(capsys, bag, write_config(tmp_path, drive_bag), out)
    assert rc == 0, err
    rep = report(out)
    assert any("gap" in r["reason"] for r in rep["imu"]["resets"])
    stamps = tum_stamps_s(out) - base[0][2] * 1e-9
    assert (stamps > 4.7).sum() >= 4  # mapping went on after the gap


def _rescale_imu(base, acc_factor: float, gyr_factor: float):
    msgs = []
    for topic, typ, rec, raw in base:
        if typ == IMU_T:
            m = decode(raw, typ)
            for v, f in ((m.linear_acceleration, acc_factor), (m.angular_velocity, gyr_factor)):
                v.x, v.y, v.z = v.x * f, v.y * f, v.z * f
            raw = encode(m, typ)
        msgs.append([topic, typ, rec, raw])
    return msgs


@pytest.mark.parametrize(
    "units, factors, words",
    [
        ("g", (1.0 / 9.80665, 1.0), ("reports g", "multiply linear_acceleration by 9.80665")),
        ("deg/s", (1.0, 180.0 / np.pi), ("deg/s", "multiply angular_velocity by pi/180")),
    ],
)
def test_imu_in_wrong_units_is_named_with_the_fix(tmp_path, capsys, base, drive_bag, units, factors, words):
    bag = write_raw(tmp_path / "units.bag", _rescale_imu(base, *factors))
    rc, err = run(capsys, bag, write_config(tmp_path, drive_bag), tmp_path / "out")
    assert rc == 2
    assert_one_line_error(err, *words)


def test_gravity_pointing_up_names_extrinsic_rot(tmp_path, capsys, base_bag, drive_bag):
    def flip(cfg):  # IMU z-axis sign flipped: gravity's reaction points down after extrinsicRot
        cfg.imu.extrinsic_rot = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]

    rc, err = run(capsys, base_bag, write_config(tmp_path, drive_bag, flip), tmp_path / "out")
    assert rc == 2
    assert_one_line_error(err, "extrinsicRot", "gravity")


def test_violent_motion_resets_and_recovers(tmp_path, capsys, base, drive_bag):
    msgs = []
    for topic, typ, rec, raw in base:
        t = (rec - base[0][2]) * 1e-9
        if typ == IMU_T and 4.0 <= t < 4.3:  # a 0.3 s knock of 30 g along x: velocity blows up
            m = decode(raw, typ)
            m.linear_acceleration.x += 300.0
            raw = encode(m, typ)
        msgs.append([topic, typ, rec, raw])
    out = tmp_path / "out"
    rc, err = run(capsys, write_raw(tmp_path / "knock.bag", msgs), write_config(tmp_path, drive_bag), out)
    assert rc == 0, err
    rep = report(out)
    assert rep["imu"]["resets"], rep["imu"]
    stamps = tum_stamps_s(out) - base[0][2] * 1e-9
    assert (stamps > 4.8).sum() >= 4
    # recovered: the last pose is where the vehicle is (ground truth is ENU, poses start at the origin)
    gt = np.loadtxt(drive_bag.gt_lidar_tum)
    est = np.loadtxt(out / "poses.tum")
    travelled_gt = np.linalg.norm(gt[np.searchsorted(gt[:, 0], est[-1, 0]), 1:3] - gt[0, 1:3])
    assert abs(np.linalg.norm(est[-1, 1:3] - est[0, 1:3]) - travelled_gt) < 1.0


# --- scans --------------------------------------------------------------------------------------


def test_empty_nan_and_sparse_scans_are_skipped_and_counted(tmp_path, capsys, base, drive_bag):
    msgs = [list(m) for m in base]
    scans = of_type(msgs, PC_T)
    rng = np.random.default_rng(0)
    replaced = {}
    # Every other scan of a 10 Hz LiDAR is mapped (mappingProcessInterval 0.15 s) and the others
    # are read past undecoded, so the defects go into the mapped ones: 38, 40, ... 48.
    for j, kind in zip(range(38, 50, 2), ["empty", "empty", "nan", "nan", "sparse", "sparse"]):
        k = scans[j]
        stamp = stamp_ns(decode(msgs[k][3], PC_T))
        n = {"empty": 0, "nan": 2000, "sparse": 30}[kind]
        xyz = rng.uniform(-20, 20, (n, 3)).astype(np.float32)
        if kind == "nan":
            xyz[:] = np.nan
        fields = {"intensity": np.ones(n), "ring": np.arange(n) % 16, "time": np.linspace(0, 0.09, n)}
        msgs[k][3] = encode_humble(make_pointcloud2(xyz, fields, "velodyne", stamp_ns=stamp, frame_id="velodyne"), PC_T)
        replaced[j] = stamp * 1e-9
    out = tmp_path / "out"
    rc, err = run(capsys, write_raw(tmp_path / "holes.bag", msgs), write_config(tmp_path, drive_bag), out)
    assert rc == 0, err
    rep = report(out)
    assert rep["bag_stats"]["skipped"].get("scan_empty") == 4  # zero points and all-NaN
    assert rep["scans"]["skipped"].get("few_features", 0) >= 1
    stamps = tum_stamps_s(out)
    assert not np.isin(np.round(stamps, 6), np.round(list(replaced.values()), 6)).any()
    after = stamps[stamps > max(replaced.values())]
    assert len(after) >= 5  # odometry went on across the 0.6 s hole, carried by the IMU
    est = np.loadtxt(out / "poses.tum")
    assert np.linalg.norm(np.diff(est[:, 1:4], axis=0), axis=1).max() < 1.0  # no jump


@pytest.mark.parametrize(
    "defect, words",
    [
        ("point_step", ("point_step=8", "x:f32@0", "z:f32@8", "does not fit")),
        ("data_length", ("data=100 bytes", "row_step=", "data length does not match")),
    ],
)
def test_inconsistent_pointcloud_layout_names_fields_and_sizes(tmp_path, capsys, base, drive_bag, defect, words):
    msgs = [list(m) for m in base]
    k = of_type(msgs, PC_T)[4]  # a mapped scan: the one between mapped scans is not decoded
    stamp = stamp_ns(decode(msgs[k][3], PC_T))
    cols, step = LAYOUTS["xyzi"]
    msg = make_pointcloud_raw(cols, step, {}, 100, stamp_ns=stamp, frame_id="velodyne")
    if defect == "point_step":
        msg.point_step = 8
    else:
        msg.data = msg.data[:100]
    msgs[k][3] = encode_humble(msg, PC_T)
    out = tmp_path / "out"
    rc, err = run(capsys, write_raw(tmp_path / "layout.bag", msgs), write_config(tmp_path, drive_bag), out)
    assert rc == 2
    assert_one_line_error(err, "PointCloud2 layout", *words)


# --- GPS ----------------------------------------------------------------------------------------


def test_bad_gps_fixes_are_skipped_and_counted(tmp_path, capsys, base, drive_bag):
    msgs = [list(m) for m in base]
    good = decode(msgs[of_type(msgs, GPS_T)[5]][3], GPS_T)
    lat, lon, alt = good.latitude, good.longitude, good.altitude
    t0 = base[0][2]
    bad = []
    for k in range(6):
        t = t0 + int((1.0 + 0.7 * k) * 1e9) + 1000
        kwargs = [dict(status=-1), dict(lat=float("nan")), dict(cov_diag=(1e9, 1e9, 1e9))][k % 3]
        fix = make_navsatfix(t, **{"lat": lat, "lon": lon, "alt": alt, **kwargs})
        bad.append(["/gps/fix", GPS_T, t, encode_humble(fix, GPS_T)])
    out = tmp_path / "out"
    rc, err = run(
        capsys,
        write_raw(tmp_path / "gps.bag", sorted(msgs + bad, key=lambda m: m[2])),
        write_config(tmp_path, drive_bag),
        out,
    )
    assert rc == 0, err
    rep = report(out)
    n_good = len(of_type(base, GPS_T))
    skipped = (
        rep["gps"].get("skipped_no_fix", 0)
        + rep["gps"].get("skipped_huge_covariance", 0)
        + rep["gps"].get("skipped_nan", 0)
        + rep["bag_stats"]["skipped"].get("gps_nan", 0)
    )
    assert rep["gps"]["skipped_no_fix"] == 2 and rep["gps"]["skipped_huge_covariance"] == 2
    assert skipped == 6
    assert rep["gps"]["accepted"] + rep["gps"].get("outliers", 0) == n_good


# --- signals ------------------------------------------------------------------------------------


def test_sigint_saves_results_and_exits_130(tmp_path, capsys, base_bag, drive_bag, monkeypatch):
    import lio.commands.cli

    def ctrl_c_at_4s(self, bag_t_s, bag_start_s, bag_end_s, info):
        if bag_t_s - bag_start_s > 4.0 and not getattr(self, "sent", False):
            self.sent = True
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(lio.commands.cli._Progress, "__call__", ctrl_c_at_4s)
    out = tmp_path / "out"
    rc = main(
        ["run", str(base_bag), "--config", str(write_config(tmp_path, drive_bag)), "--out", str(out), "--no-plots"]
    )
    err = capsys.readouterr().err
    assert rc == 130
    assert "interrupted by SIGINT" in err and str(out) in err and "Traceback" not in err
    rep = report(out)
    assert rep["interrupted"] == "SIGINT"
    stamps = tum_stamps_s(out) - base_bag_start_s(base_bag)
    assert len(stamps) >= 10 and stamps.max() < 4.6
    assert (out / "GlobalMap.pcd").stat().st_size > 1000 and (out / "keyframes.tum").exists()


@pytest.mark.parametrize("signals", [1, 2])
def test_ctrl_c_while_saving_keeps_the_results_and_exits_130(
    tmp_path, capsys, base_bag, drive_bag, monkeypatch, signals
):
    """A Ctrl-C that comes after the whole bag was mapped, while the files are written: the
    results are kept (a second one leaves the plots out), and the exit is 130, not 0."""
    import lio.output.results

    save_run = lio.output.results.save_run

    def ctrl_c_then_save(*args, **kwargs):
        for _ in range(signals):
            os.kill(os.getpid(), signal.SIGINT)
        return save_run(*args, **kwargs)

    monkeypatch.setattr(lio.output.results, "save_run", ctrl_c_then_save)
    out = tmp_path / "out"
    rc = main(["run", str(base_bag), "--config", str(write_config(tmp_path, drive_bag)), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 130, err
    assert "interrupted by SIGINT while saving" in err and str(out) in err and "Traceback" not in err
    assert ("plots not yet drawn were left out" in err) == (signals == 2)
    assert (out / "poses.tum").exists() and (out / "GlobalMap.pcd").stat().st_size > 1000
    assert (out / "map.png").exists() == (signals == 1)
    assert report(out).get("interrupted") is None  # every scan was mapped


def base_bag_start_s(bag: Path) -> float:
    with AnyReader([bag]) as reader:
        return reader.start_time * 1e-9


SIGTERM_AT_4S = """
import os, signal, sys
import lio.commands.cli

def sigterm_at_4s(self, bag_t_s, bag_start_s, bag_end_s, info):
    if bag_t_s - bag_start_s > 4.0 and not getattr(self, "sent", False):
        self.sent = True
        os.kill(os.getpid(), signal.SIGTERM)

lio.commands.cli._Progress.__call__ = sigterm_at_4s
import lio.runtime.signals
lio.runtime.signals.entry()
"""


def test_sigterm_in_subprocess_saves_results_and_exits_143(tmp_path, drive_bag):
    # A real SIGTERM to a real process, sent at a fixed bag time so the test does not depend on speed.
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-c",
        SIGTERM_AT_4S,
        "run",
        str(drive_bag.bag_path),
        "--config",
        str(drive_bag.config_yaml),
        "--out",
        str(out),
        "--no-plots",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 143, proc.stderr
    assert "interrupted by SIGTERM" in proc.stderr and "Traceback" not in proc.stderr
    rep = report(out)
    assert rep["interrupted"] == "SIGTERM"
    assert 0 < rep["scans"]["mapped"] < 40
    assert len(tum_stamps_s(out)) == rep["scans"]["mapped"]
    assert not [p for p in out.iterdir() if p.name.startswith((".lio-staging-", ".lio-replaced-"))]  # moved into place


FINISH = """
import atexit, sys, tempfile, threading, time
from pathlib import Path
import lio.runtime.signals
keep = tempfile.TemporaryDirectory()  # removed by its exit handler
print(keep.name, flush=True)
atexit.register(lambda: Path(sys.argv[1]).write_text("exit handlers ran"))
sys.stdout.write("unflushed output")
if sys.argv[2] == "thread":
    threading.Thread(target=lambda: (time.sleep(0.5), Path(sys.argv[1] + ".thread").write_text("done"))).start()
lio.runtime.signals.finish(int(sys.argv[3]))
"""


@pytest.mark.parametrize("threads", ["none", "thread"])
def test_commands_leave_without_teardown_but_with_exit_handlers(tmp_path, threads):
    """signals.finish: the exit code, the exit handlers and the buffered output survive leaving
    without the interpreter's teardown; a thread still running is waited for."""
    flag = tmp_path / "flag"
    proc = subprocess.run(
        [sys.executable, "-c", FINISH, str(flag), threads, "3"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout.endswith("unflushed output")
    assert flag.read_text() == "exit handlers ran"
    assert not Path(proc.stdout.splitlines()[0]).exists()
    if threads == "thread":
        assert (tmp_path / "flag.thread").read_text() == "done"


def test_a_profiled_command_still_writes_its_profile(tmp_path):
    """python -m cProfile -o ... -m lio: the profile is written after lio returns."""
    prof = tmp_path / "lio.prof"
    cmd = [sys.executable, "-m", "cProfile", "-o", str(prof), "-m", "lio", "--help"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert prof.is_file() and prof.stat().st_size > 1000


# --- output folder ------------------------------------------------------------------------------


def test_output_folder_not_usable_is_checked_before_processing(tmp_path, capsys, base_bag, drive_bag):
    blocker = tmp_path / "a_file"
    blocker.write_text("mine\n")
    rc, err = run(capsys, base_bag, write_config(tmp_path, drive_bag), blocker / "out")
    assert rc == 2
    assert_one_line_error(err, str(blocker / "out"), "cannot be created")
    assert blocker.read_text() == "mine\n"


def test_disk_full_while_saving_keeps_earlier_results_and_says_where_the_new_are(
    tmp_path, capsys, base_bag, drive_bag, monkeypatch
):
    import lio.output.writers

    cfg = write_config(tmp_path, drive_bag)
    out = tmp_path / "out"
    rc, err = run(capsys, base_bag, cfg, out)
    assert rc == 0, err
    before = {p.name: p.read_bytes() for p in out.iterdir() if not p.name.startswith(".lio-")}

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(lio.output.writers, "write_map_files", full)
    rc, err = run(capsys, base_bag, cfg, out, "--overwrite")
    assert rc == 2
    assert_one_line_error(err, str(out), "No space left on device", "poses.tum", "untouched")
    assert {p.name: p.read_bytes() for p in out.iterdir() if not p.name.startswith(".lio-")} == before
    (staging,) = [p for p in out.iterdir() if p.name.startswith(".lio-staging-")]
    assert str(staging) in err and len((staging / "poses.tum").read_text().splitlines()) >= 20


def test_existing_results_need_overwrite_and_user_files_survive(tmp_path, capsys, base_bag, drive_bag):
    cfg = write_config(tmp_path, drive_bag)
    out = tmp_path / "out"
    out.mkdir()
    (out / "my_notes.txt").write_text("keep me\n")
    rc, err = run(capsys, base_bag, cfg, out)
    assert rc == 0, err
    rc, err = run(capsys, base_bag, cfg, out)
    assert rc == 2
    assert_one_line_error(err, str(out), "already holds results", "--overwrite")
    rc, err = run(capsys, base_bag, cfg, out, "--overwrite")
    assert rc == 0, err
    assert report(out)["scans"]["mapped"] >= 20
    assert (out / "my_notes.txt").read_text() == "keep me\n"


def test_a_file_of_the_users_at_a_result_name_is_never_replaced(tmp_path, capsys, base_bag, drive_bag):
    cfg = write_config(tmp_path, drive_bag)
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("{}\n")  # the user's own, not a run's
    for extra in ((), ("--overwrite",)):
        rc, err = run(capsys, base_bag, cfg, out, *extra)
        assert rc == 2
        assert_one_line_error(err, str(out), "report.json", "did not write")
        assert (out / "report.json").read_text() == "{}\n"


# --- determinism ---------------------------------------------------------------------------------

# Files that record this execution rather than its result: wall-clock times and log timestamps.
MEASURED_FILES = {"run.log", "timing.json", "timing.png"}


def test_same_bag_and_config_give_identical_files(tmp_path, capsys, base_bag, drive_bag, monkeypatch):
    """With the parallel stages on: loop ICP and the bag read in helper processes."""
    from lio.runtime import bag_worker

    monkeypatch.setattr(bag_worker, "MIN_READ_BYTES", 0)  # the 12 s bag is below the helper's threshold

    def loops_soon(cfg):  # loop candidates within the 6 s cut, so ICP verification runs too
        cfg.loop.time_diff_s = 1.0
        cfg.loop.search_num = 2
        cfg.output.save_scans = True

    cfg = write_config(tmp_path, drive_bag, loops_soon)
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        rc = main(["run", str(base_bag), "--config", str(cfg), "--out", str(out), "-q"])
        assert rc == 0, capsys.readouterr().err

    first, second = result_files(outs[0]), result_files(outs[1])
    assert first.keys() == second.keys() and "Scans/000000.pcd" in first and "map.png" in first
    differ = [name for name in first if name not in MEASURED_FILES and first[name] != second[name]]
    assert differ == []
    assert report(outs[0])["loops"], "no loop candidate was verified: the test no longer covers loop ICP"


def result_files(out: Path) -> dict[str, bytes]:
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


def same_on_one_and_two_cores(tmp_path, capsys, bag, drive_bag, monkeypatch, edit=None) -> dict:
    """Maps ``bag`` with numberOfCores 1 (everything in the run) and 2 (the bag read and loop
    ICP in helper processes), asserts that every result file is the same, and returns the
    report. As for a big bag, `lio run` starts the bag helper before its imports and has it
    open the bag meanwhile."""
    from lio.runtime import bag_worker

    monkeypatch.setattr(bag_worker, "MIN_READ_BYTES", 0)  # the short bags are below the helper's threshold
    monkeypatch.setattr(bag_worker, "PRESTART_MIN_BYTES", 0)
    started = []
    monkeypatch.setattr(bag_worker, "take", lambda take=bag_worker.take: started.append(1) or take())
    outs = {}
    for threads in (1, 2):
        folder = tmp_path / f"threads{threads}"
        folder.mkdir()

        def edit_threads(cfg, threads=threads):
            cfg.mapping.threads = threads
            if edit is not None:
                edit(cfg)

        cfg = write_config(folder, drive_bag, edit_threads)
        outs[threads] = folder / "out"
        rc, err = run(capsys, bag, cfg, outs[threads])
        assert rc == 0, err
    one, two = result_files(outs[1]), result_files(outs[2])
    assert one.keys() == two.keys()
    # The config's path and its numberOfCores, and the manifest that fingerprints those two.
    names_the_config = {"config.yaml", "report.json", ".lio-run.json"}
    assert [n for n in one if n not in MEASURED_FILES | names_the_config and one[n] != two[n]] == []
    rep1, rep2 = report(outs[1]), report(outs[2])
    assert {k: v for k, v in rep1.items() if k != "config"} == {k: v for k, v in rep2.items() if k != "config"}
    assert started == [1]  # the helper read the bag of the numberOfCores 2 run
    return rep1


def test_imu_recorded_late_maps_the_same_with_the_bag_helper(tmp_path, capsys, base, drive_bag, monkeypatch):
    """IMU messages recorded 35 ms after their stamps, so each scan reaches the run before the
    samples that cover its sweep: it waits, and its turn comes in the middle of a run of IMU
    samples. The bag helper hands those runs over as columns (``ImuRun``), which the run takes
    in pieces that end at that sample; reading the bag in the run takes them one by one. Every
    result file is the same."""
    late = sorted(
        ([t, typ, rec + 35_000_000 if typ == IMU_T else rec, raw] for t, typ, rec, raw in base), key=lambda m: m[2]
    )
    bag = write_raw(tmp_path / "late_imu.bag", late)
    rep = same_on_one_and_two_cores(tmp_path, capsys, bag, drive_bag, monkeypatch)
    assert rep["scans"]["mapped"] > 20


def test_a_bag_helper_that_dies_stops_the_run_with_an_error_and_saves_the_part_mapped(tmp_path, drive_bag, monkeypatch):
    """numberOfCores 2 reads the bag in a helper process (lio.runtime.bag_worker). Killed mid-run, the
    run says so, names the way out, and keeps what it mapped."""
    from lio.errors import BagError
    from lio.pipeline import Pipeline
    from lio.runtime import bag_worker

    helpers = []
    original = bag_worker.BagWorker.__init__

    def remember(self):
        original(self)
        helpers.append(self)

    monkeypatch.setattr(bag_worker.BagWorker, "__init__", remember)
    monkeypatch.setattr(bag_worker, "MIN_READ_BYTES", 0)

    def kill_at_6_s(bag_t_s, bag_start_s, bag_end_s, info):
        if bag_t_s - bag_start_s > 6.0 and helpers[0]._proc is not None and helpers[0]._proc.poll() is None:
            helpers[0]._proc.kill()
            helpers[0]._proc.wait()

    cfg, _ = load_config(drive_bag.config_yaml)
    assert cfg.mapping.threads == 2
    with pytest.raises(BagError, match="bag-reading helper process stopped.*mapping.threads: 1"):
        Pipeline(cfg, progress=kill_at_6_s).run(drive_bag.bag_path, tmp_path / "out")
    stamps_s = tum_stamps_s(tmp_path / "out")
    assert len(stamps_s) > 20 and stamps_s[-1] - stamps_s[0] < 11.0  # the part before the helper died
    assert report(tmp_path / "out")["error"]


_FAULTS_SCRIPT = """
import resource, sys
import numpy as np
if sys.argv[1] == "tuned":
    from lio.runtime import malloc
    assert malloc.tune()
def touch():
    a = np.empty(40 << 17)  # 40 MiB: above the 32 MiB to which glibc's own threshold rises
    a[:] = 1.0
    return float(a[-1])
touch()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    touch()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_tuned_allocator_reuses_freed_arrays_instead_of_new_pages():
    """Without lio.runtime.malloc.tune, each 40 MiB array comes back as fresh pages, faulted in and
    zeroed by the kernel; tuned, the freed heap is reused."""
    faults = {
        mode: int(
            subprocess.run(
                [sys.executable, "-c", _FAULTS_SCRIPT, mode], capture_output=True, text=True, check=True
            ).stdout
        )
        for mode in ("plain", "tuned")
    }
    # 5 x 40 MiB is 51200 pages of 4 KiB, or 100 huge pages where the kernel gives those.
    assert faults["plain"] >= 100
    assert faults["tuned"] < 0.1 * faults["plain"]


@pytest.fixture(scope="module")
def hdl64_bag(sim_root):
    """6 s of a 64-beam drive (HDL-64E layout, 1024 columns), as the benchmark's real-KITTI-like case."""
    from lio.sim import simulate

    return simulate(sim_root / "hdl64", profile="drive", seed=7, duration_s=6.0, n_scan=64, horizon_scan=1024)


@pytest.mark.parametrize("kind", ["drive", "walk", "hdl64"])
def test_each_benchmark_kind_gives_the_same_files_on_one_and_two_cores(kind, request, tmp_path, capsys, monkeypatch):
    """The benchmark's kinds of bag (a 16-beam drive with GPS and loops, a handheld Ouster walk
    from a ROS2 bag, 64 beams): numberOfCores 1 (everything in the run) and 2 (the bag read,
    range images and feature choice in lio.runtime.bag_worker, loop ICP in lio.runtime.loop_worker,
    plots in lio.runtime.plot_worker) write the same results."""
    sim = request.getfixturevalue(f"{kind}_bag")

    def loops_soon(cfg):
        cfg.loop.time_diff_s = 1.0
        cfg.loop.search_num = 2

    rep = same_on_one_and_two_cores(tmp_path, capsys, sim.bag_path, sim, monkeypatch, loops_soon)
    assert rep["scans"]["mapped"] > 10
    if kind == "drive":
        assert rep["loops"], "no loop candidate was verified: the test no longer covers loop ICP"
