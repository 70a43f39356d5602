"""Hostile input, second round: every command against what a careless or hostile user gives it.

For every case: no traceback, exit code 2 for a user error (130/143 for SIGINT/SIGTERM), and no
file changed outside ``--out``, nor inside it when the command fails before it has a result.
Bags are a short cut of the session's simulated drive (at rest: scans map from the first one),
corrupted in tmp_path; the readers and the config loader are fuzzed with hypothesis.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosmsgs import decode, encode, encode_humble, make_pointcloud_raw, read_raw, write_raw

from lio.commands.cli import main
from lio.config import Config, load_config
from lio.errors import ConfigError, LayoutError, TrajectoryError
from lio.io.pointcloud import decode_pointcloud2
from lio.io.trajfile import read_kitti, read_tum

CUT_S = 3.0
PC_T, IMU_T = "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Imu"
ROOT = Path(__file__).resolve().parents[2]


# --- helpers ------------------------------------------------------------------------------------


def lio(capsys, *args) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_user_error(rc: int, err: str, *words: str) -> None:
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and not ln.startswith("WARNING")]
    assert len(lines) == 1 and lines[0].startswith("lio: error: "), err
    assert "Traceback" not in err and len(lines[0]) < 700, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (symlinks as their target text), to compare before and after."""
    out = {}
    for p in sorted(folder.rglob("*")) if folder.exists() else []:
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = ("-> " + os.readlink(p)).encode()
        elif p.is_file():
            out[rel] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def cut(drive_bag):
    return read_raw(drive_bag.bag_path, CUT_S)


@pytest.fixture(scope="module")
def cut_bag(cut, tmp_path_factory):
    return write_raw(tmp_path_factory.mktemp("cut") / "cut.bag", cut)


@pytest.fixture(scope="module")
def config(drive_bag, tmp_path_factory):
    """The drive's config without GPS and loops: the runs here are about input, not estimation."""
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.loop.enable = False
    path = tmp_path_factory.mktemp("cfg") / "cfg.yaml"
    path.write_text(cfg.to_yaml())
    return path


@pytest.fixture(scope="module")
def good_run(cut_bag, config, tmp_path_factory):
    """A finished run folder (with plots and Scans/) plus a user's own file, copied by each test."""
    cfg, _ = load_config(config)
    cfg.output.save_scans = True
    cfg_path = tmp_path_factory.mktemp("gcfg") / "scans.yaml"
    cfg_path.write_text(cfg.to_yaml())
    out = tmp_path_factory.mktemp("good") / "good"
    assert main(["run", str(cut_bag), "-c", str(cfg_path), "-o", str(out), "-q"]) == 0
    (out / "my_notes.txt").write_text("keep me\n")
    return out


def copy_run(good_run: Path, tmp_path: Path) -> Path:
    out = tmp_path / "good"
    shutil.copytree(good_run, out, symlinks=True)
    return out


def scans_edited(cut, edit) -> list[list]:
    """The cut with ``edit(msg)`` applied to every PointCloud2 (decoded with its ROS1 header)."""
    msgs = []
    for topic, typ, rec, raw in cut:
        if typ == PC_T:
            raw = edit(decode(raw, typ)) or raw
        msgs.append([topic, typ, rec, raw])
    return msgs


def relayout(msg, fields: dict[str, tuple[str, np.ndarray]]) -> bytes:
    """A PointCloud2 rebuilt with ``fields`` {name: (numpy type, values)}, the original stamp kept."""
    cols, off = [], 0
    for name, (typ, _) in fields.items():
        cols.append((name, typ, off))
        off += np.dtype(typ).itemsize
    values = {name: v for name, (_, v) in fields.items()}
    stamp = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
    n = len(next(iter(values.values())))
    return encode_humble(make_pointcloud_raw(cols, off, values, n, stamp_ns=stamp, frame_id="velodyne"), PC_T)


def velodyne_fields(msg) -> dict[str, np.ndarray]:
    names = [f.name for f in msg.fields]
    dtype = np.dtype(
        {
            "names": names,
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"][: len(names)],
            "offsets": [f.offset for f in msg.fields],
            "itemsize": msg.point_step,
        }
    )
    pts = np.frombuffer(bytes(msg.data), dtype=dtype)
    return {n: pts[n].copy() for n in names}


# --- 1-3. --overwrite never loses results, inputs inside --out, stale files ------------------------


@pytest.mark.parametrize("kind", ["bare_db3", "text_bag", "folder_without_metadata", "missing"])
def test_unreadable_bag_leaves_earlier_results_and_creates_nothing(capsys, tmp_path, good_run, config, kind):
    out = copy_run(good_run, tmp_path)
    before = snapshot(out)
    bag = {
        "bare_db3": tmp_path / "x.db3",
        "text_bag": tmp_path / "x.bag",
        "folder_without_metadata": tmp_path / "f",
        "missing": tmp_path / "nope.bag",
    }[kind]
    if kind == "bare_db3":
        bag.write_bytes(b"SQLite format 3\0" + os.urandom(200))
    elif kind == "text_bag":
        bag.write_text("hello\n")
    elif kind == "folder_without_metadata":
        bag.mkdir()
    rc, _, err = lio(capsys, "run", bag, "-c", config, "-o", out, "--overwrite", "-q")
    assert_user_error(rc, err, str(bag))
    assert snapshot(out) == before
    fresh = tmp_path / "fresh"
    rc, _, err = lio(capsys, "run", bag, "-c", config, "-o", fresh, "-q")
    assert rc == 2 and not fresh.exists()


def test_inputs_that_are_outputs_of_the_run_are_refused(capsys, tmp_path, good_run, cut_bag, config):
    out = copy_run(good_run, tmp_path)
    before = snapshot(out)
    rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, "--overwrite", "--gt", out / "poses.tum", "-q")
    assert_user_error(rc, err, "--gt", "own output")
    rc, _, err = lio(capsys, "run", cut_bag, "-c", out / "config.yaml", "-o", out, "--overwrite", "-q")
    assert_user_error(rc, err, "--config", "own output")
    assert snapshot(out) == before


def test_overwrite_replaces_the_whole_earlier_result_set(capsys, tmp_path, good_run, cut_bag, config):
    out = copy_run(good_run, tmp_path)
    assert (out / "Scans").is_dir() and (out / "map.png").is_file()
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "precious.pcd").write_text("mine\n")
    shutil.rmtree(out / "Scans")
    os.symlink(outside, out / "Scans")  # a link with a result name: replaced as a link
    rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, "--overwrite", "--no-plots", "-q")
    assert rc == 0, err
    names = {p.name for p in out.iterdir()} - {".lio-run.json"}  # the run's record of what it wrote
    assert not names & {"Scans", "map.png", "trajectory.png", "timing.png"}  # nothing stale from the earlier run
    assert set(json.loads((out / "report.json").read_text())["files"]) | {"my_notes.txt"} == names
    assert (out / "my_notes.txt").read_text() == "keep me\n"
    assert snapshot(outside) == {"precious.pcd": b"mine\n"}


def test_overwrite_without_plots_keeps_a_users_map_png(capsys, tmp_path, cut_bag, config):
    out = tmp_path / "out"
    assert lio(capsys, "run", cut_bag, "-c", config, "-o", out, "--no-plots", "-q")[0] == 0
    (out / "map.png").write_bytes(b"the user's own figure")  # not a file the run wrote
    rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, "--overwrite", "--no-plots", "-q")
    assert rc == 0, err
    assert (out / "map.png").read_bytes() == b"the user's own figure"
    # With plots the run would write map.png: it refuses rather than replace the user's.
    before = snapshot(out)
    rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, "--overwrite", "-q")
    assert_user_error(rc, err, "map.png", "did not write")
    assert snapshot(out) == before


def test_out_in_the_bags_own_folder_keeps_the_users_config(capsys, tmp_path, cut_bag, config):
    folder = tmp_path / "recording"
    folder.mkdir()
    bag = folder / "cut.bag"
    shutil.copy(cut_bag, bag)
    (folder / "config.yaml").write_text("# the user's notes on this recording\n")
    shutil.copy(config, tmp_path / "cfg.yaml")
    before = snapshot(folder)
    for extra in ((), ("--overwrite",)):
        rc, _, err = lio(capsys, "run", bag, "-c", tmp_path / "cfg.yaml", "-o", folder, *extra, "-q")
        assert_user_error(rc, err, "config.yaml", "did not write")
        assert snapshot(folder) == before


def test_overwrite_never_deletes_a_users_file_or_run_under_scans(capsys, tmp_path, good_run, cut_bag, config):
    scans_cfg = shutil.copy(good_run / "config.yaml", tmp_path / "scans.yaml")  # output.save_scans: true
    for intruder in ("note", "nested run"):
        out = copy_run(good_run, tmp_path / intruder.replace(" ", "_"))
        if intruder == "note":
            (out / "Scans" / "README.txt").write_text("scans of the first lap\n")
        else:
            shutil.copytree(good_run, out / "Scans" / "old_run", symlinks=True)
        before = snapshot(out)
        rc, _, err = lio(capsys, "run", cut_bag, "-c", scans_cfg, "-o", out, "--overwrite", "-q")
        assert_user_error(rc, err, "Scans/", "did not write")
        assert snapshot(out) == before


def test_overwrite_replaces_a_run_written_before_manifests(capsys, tmp_path, good_run, cut_bag, config):
    """A folder from an earlier version has no .lio-run.json: its report.json lists the run's files."""
    out = copy_run(good_run, tmp_path)
    (out / ".lio-run.json").unlink()
    report = json.loads((out / "report.json").read_text())
    del report["manifest"]  # as earlier versions wrote it
    (out / "report.json").write_text(json.dumps(report))
    rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, "--overwrite", "--no-plots", "-q")
    assert rc == 0, err
    assert not (out / "Scans").exists() and not (out / "map.png").exists()
    assert (out / "my_notes.txt").read_text() == "keep me\n"


@pytest.mark.parametrize("damage", ["deleted", "not json", "a list", "nested too deep"])
def test_a_run_folder_whose_manifest_was_lost_is_nobodys_to_replace(
    capsys, tmp_path, good_run, cut_bag, config, damage
):
    """Without its record, lio cannot tell its files from the user's: it replaces none."""
    out = copy_run(good_run, tmp_path)
    (out / "map.png").write_bytes(b"the user's own")
    manifest = out / ".lio-run.json"
    text = {"deleted": None, "not json": "{ no", "a list": "[1, 2]", "nested too deep": "[" * 100_000}[damage]
    manifest.unlink()
    if text is not None:
        manifest.write_text(text)
    before = snapshot(out)
    for extra in ((), ("--overwrite",)):
        rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, *extra, "-q")
        assert_user_error(rc, err, "did not write")
    rc, _, err = lio(capsys, "plot", out)
    assert_user_error(rc, err, "did not write")
    assert snapshot(out) == before


def test_simulate_refuses_an_earlier_simulation_unless_overwrite(capsys, tmp_path):
    out = tmp_path / "sim"
    args = ["simulate", out, "--duration", "1.5", "--no-gps", "--horizon-scan", "360"]
    assert lio(capsys, *args)[0] == 0
    before = snapshot(out)
    rc, _, err = lio(capsys, *args, "--seed", "3")
    assert_user_error(rc, err, "already holds results", "--overwrite")
    assert snapshot(out) == before
    assert lio(capsys, *args, "--seed", "3", "--overwrite")[0] == 0
    after = snapshot(out)
    assert after.keys() == before.keys() and after["sim.bag"] != before["sim.bag"]


# --- 5. signals: 130 on SIGINT, 143 on SIGTERM, at any moment ------------------------------------


def _complete_or_absent(out: Path) -> None:
    """A result folder after a signal: nothing, or one complete set, never a staging folder."""
    if not out.exists():
        return
    assert not [p for p in out.iterdir() if p.name.startswith((".lio-staging-", ".lio-replaced-"))]
    names = {p.name for p in out.iterdir()} - {".lio-run.json"}
    if names:
        listed = set(json.loads((out / "report.json").read_text())["files"])
        assert listed == names


@pytest.mark.parametrize(
    "sig, after_s",
    [(signal.SIGINT, 0.2), (signal.SIGINT, 1.2), (signal.SIGINT, 2.6), (signal.SIGTERM, 0.6), (signal.SIGTERM, 3.4)],
)
def test_run_exits_130_or_143_whenever_the_signal_comes(tmp_path, cut_bag, config, sig, after_s):
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lio", "run", str(cut_bag), "-c", str(config), "-o", str(out), "-q"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    time.sleep(after_s)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:  # the run finished before the signal: nothing to test at this moment
        return
    assert proc.returncode == 128 + sig, err
    assert "Traceback" not in err and "interrupted" in err
    _complete_or_absent(out)


def test_a_signal_inside_a_callback_is_not_reported_and_other_errors_are(monkeypatch):
    """A signal can land while Python runs a callback that cannot raise (importlib's module-lock
    weakref callback, during an import): Python reports such an exception on stderr, with a
    traceback. The KeyboardInterrupt of a received signal stays quiet (the command exits
    130/143 from ``received``); any other exception is still reported."""
    import weakref

    from lio.runtime import signals

    reported = []
    monkeypatch.setattr(sys, "unraisablehook", reported.append)
    monkeypatch.setattr(signals, "_hook_before", [])
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        signals.install()

        class Held:
            pass

        def dropped(callback) -> None:
            held = Held()
            ref = weakref.ref(held, callback)  # noqa: F841 - alive until the object goes
            del held

        dropped(lambda _: signals._on_signal(signal.SIGINT, None))
        assert signals.received == [signal.SIGINT] and reported == []
        dropped(lambda _: 1 / 0)
        assert [type(u.exc_value) for u in reported] == [ZeroDivisionError]
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        signals.received.clear()


TWO_SIGNALS = """
import os, signal, sys
import lio.commands.cli, lio.output.results

def first_at_1s(self, bag_t_s, bag_start_s, bag_end_s, info):
    if bag_t_s - bag_start_s > 1.0 and not getattr(self, "sent", False):
        self.sent = True
        os.kill(os.getpid(), signal.SIGINT)

save_maps = lio.output.results._save_maps

def second_while_saving(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)
    return save_maps(*args, **kwargs)

lio.commands.cli._Progress.__call__ = first_at_1s
lio.output.results._save_maps = second_while_saving
import lio.runtime.signals
lio.runtime.signals.entry()
"""


def test_second_ctrl_c_while_saving_keeps_the_essentials_and_exits_130(tmp_path, cut_bag, config):
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-c", TWO_SIGNALS, "run", str(cut_bag), "-c", str(config), "-o", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] == "SIGINT" and any("interrupted again" in w for w in rep["warnings"])
    assert (out / "poses.tum").stat().st_size > 0 and (out / "GlobalMap.pcd").is_file()
    _complete_or_absent(out)  # a plot the helper finished is listed; one it was stopped in is gone
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


@pytest.mark.parametrize("command", ["simulate", "loops"])
def test_other_commands_exit_130_when_interrupted(tmp_path, drive_bag, config, command):
    out = tmp_path / "out"
    args = (
        ["simulate", str(out), "--duration", "30"]
        if command == "simulate"
        else ["loops", str(drive_bag.bag_path), "-c", str(config), "-o", str(out), "-q"]
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "lio", *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    # Interrupted once it is at work (its output folder made), not after a fixed delay that a
    # fast machine finishes the job in: three runs of the 12 s drive take far longer than this.
    deadline = time.monotonic() + 60.0
    while not out.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    assert proc.poll() is None, "the command ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    if command == "simulate":  # no partial bag without its ground truth and config
        assert not out.exists() or not any(out.iterdir())


# --- 6. a run that maps nothing is an error; each point field is checked on its own --------------


def test_nan_intensity_and_nan_point_times_keep_the_points(capsys, tmp_path, cut, config):
    def nan_fields(msg):
        f = velodyne_fields(msg)
        f["intensity"][:] = np.nan
        f["time"][::7] = np.nan
        return relayout(
            msg,
            {
                "x": ("f4", f["x"]),
                "y": ("f4", f["y"]),
                "z": ("f4", f["z"]),
                "intensity": ("f4", f["intensity"]),
                "ring": ("u2", f["ring"]),
                "time": ("f4", f["time"]),
            },
        )

    out = tmp_path / "out"
    rc, _, err = lio(
        capsys, "run", write_raw(tmp_path / "nan.bag", scans_edited(cut, nan_fields)), "-c", config, "-o", out, "-q"
    )
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["scans"]["mapped"] >= 5
    points = rep["bag_stats"]["points"]
    assert points["intensity_nonfinite"] > 0 and points["scans_time_nonfinite"] >= 5


def test_far_and_float64_points_are_dropped_at_decode_and_counted(capsys, tmp_path, cut, config):
    def far(msg):
        f = velodyne_fields(msg)
        x = f["x"].astype(np.float64)
        x[:3] = [1e10, 1e20, 1e38]
        return relayout(
            msg,
            {
                "x": ("f8", x),
                "y": ("f4", f["y"]),
                "z": ("f4", f["z"]),
                "intensity": ("f4", f["intensity"]),
                "ring": ("u2", f["ring"]),
                "time": ("f4", f["time"]),
            },
        )

    out = tmp_path / "out"
    rc, _, err = lio(
        capsys, "run", write_raw(tmp_path / "far.bag", scans_edited(cut, far)), "-c", config, "-o", out, "-q"
    )
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["scans"]["mapped"] >= 5 and rep["bag_stats"]["points"]["points_beyond_max_range"] >= 3 * 5


def test_ring_beyond_n_scan_is_refused_before_the_run(capsys, tmp_path, cut, config):
    def shifted(msg):
        f = velodyne_fields(msg)
        return relayout(
            msg,
            {
                "x": ("f4", f["x"]),
                "y": ("f4", f["y"]),
                "z": ("f4", f["z"]),
                "intensity": ("f4", f["intensity"]),
                "ring": ("u2", f["ring"] + 16),
                "time": ("f4", f["time"]),
            },
        )

    out = tmp_path / "out"
    rc, _, err = lio(
        capsys, "run", write_raw(tmp_path / "ring.bag", scans_edited(cut, shifted)), "-c", config, "-o", out, "-q"
    )
    assert_user_error(rc, err, "N_SCAN", "32")
    assert not out.exists()


def test_every_scan_unusable_is_an_error_with_the_reason(capsys, tmp_path, cut, config):
    def empty(msg):
        f = velodyne_fields(msg)
        f["x"][:] = np.nan
        return relayout(msg, {"x": ("f4", f["x"]), "y": ("f4", f["y"]), "z": ("f4", f["z"])})

    out = tmp_path / "out"
    rc, _, err = lio(
        capsys, "run", write_raw(tmp_path / "empty.bag", scans_edited(cut, empty)), "-c", config, "-o", out, "-q"
    )
    assert_user_error(rc, err, "no scan was mapped", "scan_empty")
    assert not out.exists()


@pytest.mark.parametrize(
    "option, value, words",
    [
        ("--start", "1000", ("--start", "end of the bag")),
        ("--duration", "0", ("--duration",)),
        ("--duration", "-1", ("--duration",)),
        ("--start", "nan", ("--start", "finite")),
        ("--start", "inf", ("--start",)),
        ("--duration", "1e308", ("--duration",)),
        ("--start", "-5", ("--start",)),
    ],
)
def test_bad_window_options(capsys, tmp_path, cut_bag, config, option, value, words):
    out = tmp_path / "out"
    rc, _, err = lio(capsys, "run", cut_bag, "-c", config, "-o", out, option, value, "-q")
    if option == "--duration" and value == "1e308":  # longer than the bag: the whole bag, a valid run
        assert rc == 0, err
        return
    assert_user_error(rc, err, *words)
    assert not out.exists()


def test_summary_lists_only_files_written(capsys, tmp_path, cut_bag, config):
    rc, out_text, err = lio(capsys, "run", cut_bag, "-c", config, "-o", tmp_path / "out", "--no-plots")
    assert rc == 0, err
    summary = out_text.strip().splitlines()[-1]
    assert "poses.tum" in summary and ".png" not in summary


def test_zero_header_stamps_are_warned_about_in_the_report(capsys, tmp_path, cut, config):
    def zero(msg):
        msg.header.stamp.sec, msg.header.stamp.nanosec = 0, 0
        return encode(msg, PC_T)

    out = tmp_path / "out"
    rc, _, err = lio(
        capsys, "run", write_raw(tmp_path / "zero.bag", scans_edited(cut, zero)), "-c", config, "-o", out, "-q"
    )
    assert rc == 0, err
    rep = json.loads((out / "report.json").read_text())
    assert rep["bag_stats"]["repaired"]["scan_zero_stamp"] >= 5
    assert any("header stamps are zero" in w and "record time" in w for w in rep["warnings"])


# --- tracebacks turned into one clear message -----------------------------------------------------


@pytest.mark.parametrize(
    "args, words",
    [
        (["--duration", "-1"], ("--duration",)),
        (["--duration", "nan"], ("--duration",)),
        (["--duration", "inf"], ("--duration",)),
        (["--n-scan", "0"], ("--n-scan",)),
        (["--horizon-scan", "0"], ("--horizon-scan",)),
        (["--seed", "-1"], ("--seed",)),
        (["--n-scan", "5000"], ("--n-scan", "128")),
        (["--laps", "0"], ("--laps",)),
        (["--profile", "fly"], ("--profile",)),
    ],
)
def test_simulate_bad_options(capsys, tmp_path, args, words):
    out = tmp_path / "sim"
    t0 = time.perf_counter()
    rc, _, err = lio(capsys, "simulate", out, *args)
    assert_user_error(rc, err, *words)
    assert time.perf_counter() - t0 < 10.0 and not out.exists()


def test_demo_negative_duration(capsys, tmp_path):
    rc, _, err = lio(capsys, "demo", "-o", tmp_path / "demo", "--duration", "-3")
    assert_user_error(rc, err, "--duration")
    assert not (tmp_path / "demo").exists()


GOOD_TUM = "".join(f"{1700000000 + k}.5 {k} {0.1 * k} 0 0 0 0 1\n" for k in range(20))
BAD_TUM = {
    "empty": "",
    "comments_only": "# t x y z qx qy qz qw\n# nothing\n",
    "garbage": "hello world\n",
    "binary": b"\x00\x01\x02\xff\xfe" * 50,
    "latin1": "t\xe9st 1 2 3 4 5 6 7\n".encode("latin-1"),
    "nan": GOOD_TUM + "1700000099.0 nan 0 0 0 0 0 1\n",
    "inf": GOOD_TUM + "1700000099.0 1 inf 0 0 0 0 1\n",
    "too_few": "1700000000.0 1 2 3\n" * 3,
    "too_many": "1700000000.0 1 2 3 0 0 0 1 9\n",
    "kitti_against_tum": "1 0 0 0 0 1 0 0 0 0 1 0\n" * 5,
    "one_pose": "1700000000.0 0 0 0 0 0 0 1\n",
    "zero_quaternion": GOOD_TUM.replace(" 0 0 0 1\n", " 0 0 0 0\n"),
    "duplicate_stamp": GOOD_TUM + GOOD_TUM.splitlines(keepends=True)[-1],
    "backwards": "".join(reversed(GOOD_TUM.splitlines(keepends=True))),
    "no_overlap": "".join(f"{1800000000 + k}.5 {k} 0 0 0 0 0 1\n" for k in range(20)),
    "text_in_stamp": GOOD_TUM + "abc 1 2 3 0 0 0 1\n",
    "huge_value": GOOD_TUM + "1700000099.0 1e400 0 0 0 0 0 1\n",
    "a_folder": None,
    "missing": None,
    "commas_bad": "1700000000.0,1,2\n",
}


@pytest.mark.parametrize("case", sorted(BAD_TUM))
def test_eval_malformed_trajectories(capsys, tmp_path, case):
    gt = tmp_path / "gt.tum"
    gt.write_text(GOOD_TUM)
    est = tmp_path / "est.tum"
    content = BAD_TUM[case]
    if case == "a_folder":
        est.mkdir()
    elif case != "missing":
        est.write_bytes(content if isinstance(content, bytes) else content.encode())
    rc, _, err = lio(capsys, "eval", gt, est)
    assert_user_error(rc, err)
    rc, _, err = lio(capsys, "eval", est, gt)  # the same file as ground truth
    assert_user_error(rc, err)


def test_eval_compares_two_kitti_files_pose_by_pose(capsys, tmp_path):
    rows = [f"1 0 0 {k} 0 1 0 {0.1 * k * k} 0 0 1 0\n" for k in range(20)]
    gt, est = tmp_path / "gt.txt", tmp_path / "est.txt"
    gt.write_text("".join(rows))
    est.write_text("".join(r.replace(" 0 0 1 0\n", " 0 0 1 0.05\n") for r in rows))  # 5 cm off in z
    rc, out, err = lio(capsys, "eval", gt, est, "--align", "none")
    assert rc == 0, err
    assert re.search(r"ATE RMSE\s+0\.0500 m", out), out


def test_eval_of_a_robot_at_rest_aligns_the_first_poses(capsys, tmp_path):
    gt, est = tmp_path / "gt.tum", tmp_path / "est.tum"
    gt.write_text("".join(f"{1700000000 + k}.5 1 1 1 0 0 0 1\n" for k in range(20)))
    est.write_text("".join(f"{1700000000 + k}.5 0 0 {0.01 * k} 0 0 0 1\n" for k in range(20)))
    rc, out, err = lio(capsys, "eval", gt, est)
    assert rc == 0, err
    assert "origin" in out and "at rest" in out


def test_eval_accepts_comments_and_commas_and_checks_its_outputs(capsys, tmp_path):
    gt, est = tmp_path / "gt.tum", tmp_path / "est.tum"
    gt.write_text(GOOD_TUM)
    est.write_text("# a comment\n" + GOOD_TUM.replace(" ", ","))
    rc, _, err = lio(capsys, "eval", gt, est, "--align", "none")
    assert rc == 0, err
    for option, path in (("--plot", tmp_path / "missing" / "e.png"), ("--json", tmp_path / "missing" / "m.json")):
        rc, _, err = lio(capsys, "eval", gt, est, option, path)
        assert_user_error(rc, err, option, "does not exist")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        if not os.access(locked, os.W_OK):  # root writes anywhere
            rc, _, err = lio(capsys, "eval", gt, est, "--json", locked / "m.json")
            assert_user_error(rc, err, "not writable")
    finally:
        locked.chmod(stat.S_IRWXU)
    existing = tmp_path / "m.json"
    existing.write_text("mine\n")
    rc, _, err = lio(capsys, "eval", gt, est, "--json", existing)
    assert_user_error(rc, err, "already exists", "--overwrite")
    assert existing.read_text() == "mine\n"
    rc, out, err = lio(capsys, "eval", gt, est, "--json", existing, "--overwrite")
    assert rc == 0, err
    assert "straight line" in out  # a line leaves se3 open: the first poses are aligned, and it says so
    assert "ate_rmse_m" in json.loads(existing.read_text())


@pytest.mark.parametrize("case", ["empty", "garbage", "nan", "missing"])
def test_loops_checks_its_ground_truth_before_any_run(capsys, tmp_path, cut_bag, config, case):
    gt = tmp_path / "gt.tum"
    if case != "missing":
        gt.write_text(BAD_TUM[case])
    out = tmp_path / "loops"
    t0 = time.perf_counter()
    rc, _, err = lio(capsys, "loops", cut_bag, "-c", config, "--gt", gt, "-o", out, "-q")
    assert_user_error(rc, err, "--gt")
    assert not out.exists() and time.perf_counter() - t0 < 5.0


def test_loops_with_no_method(capsys, tmp_path, cut_bag, config):
    rc, _, err = lio(capsys, "loops", cut_bag, "-c", config, "--methods", ",", "-o", tmp_path / "l")
    assert_user_error(rc, err, "--methods")


def test_output_paths_of_view_convert_and_plot(capsys, tmp_path, good_run, drive_bag):
    out = copy_run(good_run, tmp_path)
    rc, _, err = lio(capsys, "view", out, "--image", tmp_path / "no" / "view.png")
    assert_user_error(rc, err, "--image", "does not exist")
    rc, _, err = lio(capsys, "config", "convert", drive_bag.config_yaml, "--out", tmp_path / "no" / "c.yaml")
    assert_user_error(rc, err, "--out", "does not exist")
    (out / "report.json").write_text("{ not json")
    rc, _, err = lio(capsys, "plot", out)
    assert_user_error(rc, err, "report.json")
    (out / "report.json").write_text("[1, 2]")
    rc, _, err = lio(capsys, "plot", out)
    assert_user_error(rc, err, "report.json")


def test_view_without_a_display_never_replaces_an_existing_image(capsys, tmp_path, good_run, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = copy_run(good_run, tmp_path)
    (out / "GlobalMap_view.png").write_bytes(b"the user's own render")
    rc, _, err = lio(capsys, "view", out)
    assert_user_error(rc, err, "GlobalMap_view.png", "already exists", "--overwrite")
    assert (out / "GlobalMap_view.png").read_bytes() == b"the user's own render"
    rc, stdout, err = lio(capsys, "view", out, "--overwrite")
    assert rc == 0, err
    assert (out / "GlobalMap_view.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, _, err = lio(capsys, "view", out, "--image", out / "GlobalMap.pcd", "--overwrite")
    assert_user_error(rc, err, "--image", "an input is never overwritten")


def test_plot_redraws_the_runs_pngs_and_never_a_users(capsys, tmp_path, good_run):
    out = copy_run(good_run, tmp_path)
    before = (out / "map.png").read_bytes()
    (out / "map.png").unlink()
    rc, stdout, err = lio(capsys, "plot", out)
    assert rc == 0 and (out / "map.png").read_bytes() == before, err  # redrawn, the same bytes
    (out / "elevation.png").unlink()
    (out / "elevation.png").write_bytes(b"the user's own figure")
    rc, _, err = lio(capsys, "plot", out)
    assert_user_error(rc, err, "elevation.png", "did not write")
    assert (out / "elevation.png").read_bytes() == b"the user's own figure"


def test_plot_says_when_the_map_cannot_be_redrawn(capsys, tmp_path, good_run):
    for damage in ("empty", "folder"):
        out = copy_run(good_run, tmp_path / damage)
        (out / "GlobalMap.pcd").unlink()
        if damage == "empty":
            (out / "GlobalMap.pcd").write_bytes(b"")
        else:
            (out / "GlobalMap.pcd").mkdir()
        rc, _, err = lio(capsys, "plot", out)
        assert_user_error(rc, err, "GlobalMap.pcd", "map.png was not redrawn")


def test_plot_takes_what_is_sound_of_a_hand_edited_report(capsys, tmp_path, good_run):
    out = copy_run(good_run, tmp_path)
    report = json.loads((out / "report.json").read_text())
    timing = json.loads((out / "timing.json").read_text())
    for rep, tim in (
        ({**report, "loops": None}, timing),
        ({**report, "loops": [{"accepted": True, "query": "a", "match": 0, "method": "radius"}]}, timing),
        (report, {**timing, "timing_per_scan_ms": {"a": "x"}}),
        (report, {**timing, "timing_per_scan_ms": {"a": [1.0, 2.0], "b": [1.0]}}),
    ):
        (out / "report.json").write_text(json.dumps(rep))
        (out / "timing.json").write_text(json.dumps(tim))
        rc, _, err = lio(capsys, "plot", out)
        assert rc == 0 and "Traceback" not in err, err


def test_view_draws_a_utm_map_where_it_is(capsys, tmp_path, good_run):
    """float64 x/y/z (frame utm): Open3D's legacy reader returned zeros, and the image was a dot."""
    import numpy as np
    from pypcd4 import PointCloud

    pc = PointCloud.from_path(good_run / "GlobalMap.pcd")
    xyz = pc.numpy(("x", "y", "z")).astype(np.float64) + np.array([691_000.0, 5_334_000.0, 500.0])
    utm = PointCloud.from_points(
        np.column_stack([xyz, pc.numpy(("intensity",))]).astype(np.float64), ("x", "y", "z", "intensity"),
        (np.float64, np.float64, np.float64, np.float64),
    )  # fmt: skip
    run = tmp_path / "utm"
    run.mkdir()
    utm.save(run / "GlobalMap.pcd")
    rc, stdout, err = lio(capsys, "view", run, "--image", tmp_path / "v.png")
    assert rc == 0, err
    from lio.commands.view import _load_colored

    pcd, offset = _load_colored(run / "GlobalMap.pcd")
    pts = np.asarray(pcd.points) + offset
    assert np.allclose(pts.mean(0), xyz.mean(0), atol=1e-3) and np.ptp(np.asarray(pcd.points)[:, 0]) > 1.0


# --- configs ------------------------------------------------------------------------------------

BOMB = (
    "a: &a [x,x,x,x,x,x,x,x,x]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
    "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n"
    "g: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]\nh: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]\nsensor:\n  n_scan: *h\n"
)


@pytest.mark.parametrize(
    "text, words",
    [
        (BOMB, ("anchors",)),
        ("imu:\n  extrinsic_rot: [.nan, 0, 0, 0, 1, 0, 0, 0, 1]\n", ("imu.extrinsic_rot", "finite")),
        ("lio_sam:\n  extrinsicRot: [1, 0, 0, 0, .nan, 0, 0, 0, 1]\n", ("extrinsicRot", "finite")),
        ("lio_sam:\n  N_SCAN: true\n", ("lio_sam.N_SCAN", "boolean")),
        ("mapping:\n  keyframe_dist_m: .inf\n", ("mapping.keyframe_dist_m", "finite")),
        ("sensor:\n  n_scan: 16\n  n_scan: 32\n", ("duplicate key 'n_scan'", "line 3")),
        ("lio_sam:\n  N_SCAN: 16\n  N_SCAN: 64\n", ("duplicate key 'N_SCAN'",)),
        ("sensor:\n  type: " + "x" * 100_000 + "\n", ("sensor.type",)),
    ],
)
def test_config_errors_are_short_and_name_the_key(capsys, tmp_path, text, words):
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    t0 = time.perf_counter()
    rc, _, err = lio(capsys, "config", "show", "-c", path)
    assert_user_error(rc, err, *words)
    assert time.perf_counter() - t0 < 5.0


def test_number_of_cores_is_clamped_to_the_machine(capsys, tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("lio_sam:\n  numberOfCores: 100000\n")
    rc, out, err = lio(capsys, "config", "show", "-c", path)
    assert rc == 0, err
    assert f"threads: {os.cpu_count()}" in out and "more than this machine" in out


# --- lio info -----------------------------------------------------------------------------------


def test_info_on_a_bare_storage_file_names_metadata(capsys, tmp_path, walk_bag):
    db3 = next(Path(walk_bag.bag_path).glob("*.db3"))
    bare = tmp_path / db3.name
    shutil.copy(db3, bare)
    rc, _, err = lio(capsys, "info", bare)
    assert_user_error(rc, err, "metadata.yaml", "reindex")


def test_info_ignores_a_nan_imu_sample(capsys, tmp_path, cut):
    msgs, spoiled = [], False
    for topic, typ, rec, raw in cut:
        if typ == IMU_T and not spoiled:
            m = decode(raw, typ)
            m.linear_acceleration.x = float("nan")
            raw, spoiled = encode(m, typ), True
        msgs.append([topic, typ, rec, raw])
    rc, out, err = lio(capsys, "info", write_raw(tmp_path / "spoiled_imu.bag", msgs))
    assert rc == 0, err
    imu_lines = [ln for ln in out.splitlines() if "acc" in ln]
    assert imu_lines and not any("nan" in ln.lower() for ln in imu_lines) and "along +z" in out


# --- fuzzing: the readers and the loader end in our own errors only --------------------------------

_token = st.one_of(
    st.sampled_from(["0", "1", "-1", "1e3", "nan", "inf", "1700000000.5", "x", "#", ",", "1e999", ""]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=6),
)
_line = st.lists(_token, max_size=14).map(" ".join)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_line, max_size=12))
def test_fuzz_trajectory_readers(tmp_path, lines):
    path = tmp_path / "t.txt"
    path.write_bytes("\n".join(lines).encode("utf-8", "replace"))
    for reader in (read_tum, read_kitti):
        try:
            result = reader(path)
        except TrajectoryError:
            continue
        poses = result[1] if isinstance(result, tuple) else result
        assert np.isfinite(poses).all()


_FIELD_NAMES = ["x", "y", "z", "intensity", "ring", "time", "t", "timestamp"]


@settings(max_examples=150, deadline=None)
@given(
    names=st.lists(st.sampled_from(_FIELD_NAMES), min_size=3, max_size=7, unique=True),
    types=st.lists(st.integers(1, 8), min_size=7, max_size=7),
    n=st.integers(0, 40),
    specials=st.lists(st.sampled_from([np.nan, np.inf, -np.inf, 1e38, -1e38, 0.0, 5.0, 1e300]), max_size=5),
    seed=st.integers(0, 2**16),
)
def test_fuzz_pointcloud_values(names, types, n, specials, seed):
    from lio.config import Sensor

    rng = np.random.default_rng(seed)
    np_types = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
    cols, off, values = [], 0, {}
    for name, code in zip(names, types):
        typ = np_types[code]
        cols.append((name, typ, off))
        off += np.dtype(typ).itemsize
        v = rng.normal(0, 30, n)
        if typ.startswith("f") and specials and n:
            v[rng.integers(0, n, len(specials))] = specials
        info = np.iinfo(typ) if typ[0] in "iu" else None
        with np.errstate(over="ignore"):  # float64 specials into float32 become inf: wanted
            values[name] = np.clip(np.nan_to_num(v), info.min, info.max).astype(typ) if info else v.astype(typ)
    msg = make_pointcloud_raw(cols, off, values, n, stamp_ns=1_700_000_000 * 10**9)
    try:
        scan = decode_pointcloud2(msg, Sensor(), 1_700_000_000 * 10**9)
    except LayoutError:
        assert not {"x", "y", "z"} <= set(names)
        return
    assert np.isfinite(scan.xyz).all() and np.isfinite(scan.intensity).all() and np.isfinite(scan.t_rel_s).all()
    assert (np.linalg.norm(scan.xyz.astype(np.float64), axis=1) <= Sensor().max_range_m + 1e-3).all()


_SECTIONS = {name: list(field.annotation.model_fields) for name, field in Config.model_fields.items()}
_value = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(10**6), 10**6), st.floats(), st.text(max_size=8)),
    lambda inner: st.lists(inner, max_size=9),
    max_leaves=12,
)


@settings(max_examples=200, deadline=None)
@given(
    data=st.dictionaries(
        st.sampled_from([*_SECTIONS, "lio_sam", "bogus"]),
        st.dictionaries(
            st.sampled_from(
                sorted({k for v in _SECTIONS.values() for k in v} | {"N_SCAN", "extrinsicRot", "numberOfCores"})
            ),
            _value,
            max_size=4,
        ),
        max_size=3,
    )
)
def test_fuzz_config_loader(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("fuzz") / "c.yaml"
    path.write_text(yaml.safe_dump(data, allow_unicode=True))
    try:
        cfg, _ = load_config(path)
    except ConfigError:
        return
    assert isinstance(cfg, Config)


def test_info_on_a_truncated_db3_counts_what_is_readable(capsys, tmp_path, cut):
    bag = write_raw(tmp_path / "cut_ros2", cut, fmt="ros2")
    db3 = next(bag.glob("*.db3"))
    full = sum(1 for m in cut if m[1] == PC_T)
    with db3.open("r+b") as f:
        f.truncate(db3.stat().st_size // 2)
    rc, out, err = lio(capsys, "info", bag)
    assert rc == 0, err
    line = next(ln for ln in out.splitlines() if "/points_raw" in ln and " msgs " in ln)
    readable = int(re.search(r"(\d+) msgs ", line).group(1))
    assert 0 < readable < full


def test_results_never_go_into_the_ros2_bag_folder(capsys, tmp_path, walk_bag):
    bag = tmp_path / "walk_ros2"
    shutil.copytree(walk_bag.bag_path, bag)
    before = sorted(p.name for p in bag.iterdir())
    for out in (bag, bag / "results"):
        rc, _, err = lio(capsys, "run", bag, "-c", walk_bag.config_yaml, "-o", out, "-q")
        assert_user_error(rc, err, "--out", "bag folder")
    assert sorted(p.name for p in bag.iterdir()) == before


def test_a_2d_simulation_over_a_3d_one_leaves_none_of_the_3d_files(capsys, tmp_path):
    out = tmp_path / "sim"
    assert lio(capsys, "simulate", out, "--profile", "drive", "--duration", "2")[0] == 0
    (out / "notes.txt").write_text("mine\n")
    assert lio(capsys, "simulate", out, "--profile", "turtlebot-house", "--duration", "2", "--overwrite")[0] == 0
    names = {p.name for p in out.iterdir() if not p.name.startswith(".")}
    assert "gt_lidar.tum" not in names and "gt_imu.tum" not in names  # no stale set beside the new bag
    assert {"gt_base.tum", "true_map.yaml", "notes.txt"} <= names


def test_a_manifest_far_larger_than_any_lio_writes_owns_nothing(tmp_path):
    """2 million entries took 98 s and 1.5 GB to check one by one: such a file is not one lio
    wrote, so nothing in the folder is taken for the command's."""
    from lio.output import folder as outputs

    (tmp_path / "poses.tum").write_text("1 0 0 0 0 0 0 1\n")
    entries = {f"junk{i}": {"size": 1} for i in range(outputs.MAX_MANIFEST_ENTRIES + 1)}
    entries["poses.tum"] = None
    outputs.manifest_path(tmp_path, "run").write_text(json.dumps({"files": entries}))
    assert outputs.owned_files(tmp_path, "run") == set()  # poses.tum, listed, is not taken for the run's
