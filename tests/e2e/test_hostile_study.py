"""Hostile input, third round: ``lio tune`` and ``lio batch`` attacked as the careless or hostile
user would, with the rules every command keeps:

- every input is checked before ``--out`` is touched: exit 2, one line, ``--out`` not created;
- no file of the user's is overwritten or deleted, also not with ``--overwrite``;
- exit 0 means the job was done; a signal ends in 130/143 after keeping what was finished.

Bags are short cuts of the session's simulated drive; the cases that need no run fail before a
cluster starts, so most tests here take a fraction of a second.
"""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosmsgs import read_raw, write_raw

from lio.commands import cluster
from lio.commands.cli import main
from lio.commands.tune_space import parse_space
from lio.commands.tune_storage import StudyLock, check_storage
from lio.config import load_config
from lio.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
TINY_SPACE = {"mapping.keyframe_dist_m": [0.5, 2.0]}


def lio(capsys, *args) -> tuple[int, str, str]:
    rc = main([str(a) for a in args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def assert_user_error(rc: int, err: str, *words: str) -> None:
    assert rc == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("lio: error: "), err
    assert "Traceback" not in err and "internal error" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])


def snapshot(folder: Path) -> dict[str, bytes]:
    out = {}
    for p in sorted(folder.rglob("*")) if folder.exists() else []:
        if p.is_file() and not p.is_symlink():
            out[str(p.relative_to(folder))] = p.read_bytes()
    return out


@pytest.fixture(scope="module")
def short_bag(drive_bag, tmp_path_factory):
    """4 s of the drive: a trial maps it in about two seconds."""
    return write_raw(tmp_path_factory.mktemp("short") / "short.bag", read_raw(drive_bag.bag_path, 4.0))


@pytest.fixture(scope="module")
def config(drive_bag, tmp_path_factory):
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.loop.enable = False
    path = tmp_path_factory.mktemp("cfg") / "cfg.yaml"
    path.write_text(cfg.to_yaml())
    return path


@pytest.fixture(scope="module")
def space(tmp_path_factory):
    path = tmp_path_factory.mktemp("space") / "space.yaml"
    path.write_text(yaml.safe_dump(TINY_SPACE))
    return path


def tune_args(bag, config, gt, space, out, *extra):
    return ["tune", bag, "-c", config, "--gt", gt, "--space", space, "-o", out, "--jobs", "1", *extra]


# --- data loss ----------------------------------------------------------------------------------


def test_a_second_tune_on_a_busy_folder_is_refused_and_touches_nothing(
    capsys, tmp_path, short_bag, drive_bag, config, space
):
    out = tmp_path / "study"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    lock = StudyLock(out)
    lock.acquire()  # another lio tune holds the folder
    try:
        before = snapshot(out)
        rc, _, err = lio(capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--trials", "1"))
        assert_user_error(rc, err, "in use by another lio tune", f"pid {os.getpid()}")
        assert snapshot(out) == before
    finally:
        lock.release()


@pytest.mark.parametrize("name", ["best.yaml", "trials.csv", "history.png"])
def test_tune_never_replaces_a_users_file_in_its_folder(capsys, tmp_path, short_bag, drive_bag, config, space, name):
    out = tmp_path / "study"
    out.mkdir()
    (out / name).write_text("the user's own\n")
    before = snapshot(out)
    for extra in ((), ("--overwrite",)):
        rc, _, err = lio(
            capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--trials", "1", *extra)
        )
        assert_user_error(rc, err, name, "did not write")
        assert snapshot(out) == before


def test_batch_never_replaces_a_users_summary_csv(capsys, tmp_path, short_bag, config):
    out = tmp_path / "maps"
    out.mkdir()
    (out / "summary.csv").write_text("my,own,table\n")
    for extra in ((), ("--overwrite",)):
        rc, _, err = lio(capsys, "batch", short_bag, "-c", config, "-o", out, *extra)
        assert_user_error(rc, err, "summary.csv", "did not write")
    assert snapshot(out) == {"summary.csv": b"my,own,table\n"}


def test_a_journal_storage_on_a_users_text_file_is_refused_and_left_alone(
    capsys, tmp_path, short_bag, drive_bag, config, space
):
    notes = tmp_path / "notes.txt"
    notes.write_text("shopping list\n")
    out = tmp_path / "study"
    args = tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--storage", f"journal:{notes}")
    rc, _, err = lio(capsys, *args)
    assert_user_error(rc, err, "not an Optuna journal")
    assert notes.read_text() == "shopping list\n" and not out.exists()


def test_tune_refuses_its_own_output_as_its_config(capsys, tmp_path, short_bag, drive_bag, config, space):
    from lio.output import folder as outputs

    out = tmp_path / "study"
    out.mkdir()
    shutil.copy(config, out / "best.yaml")
    outputs.write_manifest(out, "tune", {"best.yaml"})  # as an earlier study left it
    before = snapshot(out)
    rc, _, err = lio(capsys, *tune_args(short_bag, out / "best.yaml", drive_bag.gt_lidar_tum, space, out))
    assert_user_error(rc, err, "--config", "own output")
    assert snapshot(out) == before


# --- false success and wrong results ------------------------------------------------------------


def test_two_bags_of_the_same_name_are_refused(capsys, tmp_path, short_bag, drive_bag, config, space):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        shutil.copy(short_bag, tmp_path / sub / "sim.bag")
    out = tmp_path / "study"
    gt = drive_bag.gt_lidar_tum
    rc, _, err = lio(capsys, "tune", tmp_path / "a/sim.bag", tmp_path / "b/sim.bag", "-c", config, "--gt", gt,
                     "--gt", gt, "--space", space, "-o", out)  # fmt: skip
    assert_user_error(rc, err, "share a trial's result folder 'sim'")
    assert not out.exists()


@pytest.mark.parametrize("log", ["'no'", "'false'", "1", "yes please"])
def test_a_search_space_log_must_be_a_boolean(log):
    space = yaml.safe_load(f"imu.acc_noise: {{low: 0.001, high: 0.1, log: {log}}}")
    with pytest.raises(ConfigError, match="log must be true or false"):
        parse_space(space)
    assert parse_space(yaml.safe_load("imu.acc_noise: {low: 0.001, high: 0.1, log: no}"))[0].log is False


@pytest.mark.parametrize("objective", ["ate,time,map", "ate,rpe", "time,ate", "map,gps", "ate,time,time"])
def test_one_error_objective_and_at_most_time_beside_it(
    capsys, tmp_path, short_bag, drive_bag, config, space, objective
):
    out = tmp_path / "study"
    rc, _, err = lio(
        capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--objective", objective)
    )
    assert_user_error(rc, err, "--objective")
    assert not out.exists()


def test_ground_truth_that_misses_the_bag_is_an_error_before_the_run(capsys, tmp_path, short_bag, drive_bag, config):
    shifted = tmp_path / "shifted.tum"
    rows = [ln.split() for ln in drive_bag.gt_lidar_tum.read_text().splitlines() if ln and not ln.startswith("#")]
    shifted.write_text("".join(f"{float(r[0]) + 1000:.9f} {' '.join(r[1:])}\n" for r in rows))
    out = tmp_path / "out"
    rc, _, err = lio(capsys, "run", short_bag, "-c", config, "-o", out, "--gt", shifted, "-q")
    assert_user_error(rc, err, "--gt", "0 poses inside the mapped part")
    assert not out.exists()


# --- checked before anything is written -----------------------------------------------------


@pytest.mark.parametrize(
    "storage, words",
    [
        ("garbage", ("not a storage URL",)),
        ("sqlite:///{tmp}/missing/dir/s.db", ("does not exist",)),
        ("postgresql://u@localhost/db", ("driver", "not installed")),
        ("journal:{tmp}", ("is a folder",)),
        ("sqlite:///{tmp}/text.db", ("not an SQLite database",)),
        ("journal:{tmp}/missing/j.log", ("does not exist",)),
        ("sqlite://", ("in-memory",)),
    ],
)
def test_bad_storage_is_refused_before_anything_is_written(
    capsys, tmp_path, short_bag, drive_bag, config, space, storage, words
):
    (tmp_path / "text.db").write_text("not a database\n")
    out = tmp_path / "study"
    args = tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--storage", storage.format(tmp=tmp_path))
    rc, _, err = lio(capsys, *args)
    assert_user_error(rc, err, *words)
    assert not out.exists() and (tmp_path / "text.db").read_text() == "not a database\n"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    url=st.one_of(st.text(max_size=60), st.from_regex(r"(sqlite|postgresql|mysql|journal|oracle)[:/+a-z]{0,12}.{0,20}"))
)
def test_fuzz_storage_urls_give_a_url_or_a_config_error(tmp_path, url):
    try:
        got = check_storage(url, tmp_path)
    except ConfigError:
        return
    assert isinstance(got, str) and got


@pytest.mark.parametrize(
    "address", ["garbage", "inproc://x", "tcp://host", "tcp://host:99999", "tcp://:8786", "ws://h:1"]
)
def test_bad_scheduler_addresses_are_refused_at_once(capsys, tmp_path, short_bag, drive_bag, config, space, address):
    out = tmp_path / "study"
    t0 = time.perf_counter()
    rc, _, err = lio(capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--scheduler", address))
    assert_user_error(rc, err, "--scheduler", "not a Dask scheduler address")
    rc, _, err = lio(capsys, "batch", short_bag, "-c", config, "-o", out, "--scheduler", address)
    assert_user_error(rc, err, "--scheduler")
    assert not out.exists() and time.perf_counter() - t0 < 10


def test_an_unreachable_scheduler_is_refused_within_the_timeout(
    capsys, tmp_path, short_bag, drive_bag, config, space, monkeypatch
):
    import socket

    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "study"
    for address in (f"tcp://127.0.0.1:{port}", "tcp://10.255.255.1:8786"):
        rc, _, err = lio(
            capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--scheduler", address)
        )
        assert_user_error(rc, err, "no Dask scheduler answered within 1 s")
        assert not out.exists()


@settings(max_examples=200, deadline=None)
@given(address=st.one_of(st.text(max_size=40), st.from_regex(r"(tcp|tls|inproc|ucx)://[a-z0-9.:\[\]]{0,20}")))
def test_fuzz_scheduler_addresses_are_checked_without_connecting(address):
    from lio.commands.cluster import _ADDRESS

    match = _ADDRESS.fullmatch(address.strip())
    if match is None:
        with pytest.raises(ConfigError, match="not a Dask scheduler address"):
            cluster.check_scheduler(address)
    else:
        assert match.group(1) in ("tcp", "tls")


@st.composite
def spaces(draw):
    keys = st.sampled_from(["mapping.keyframe_dist_m", "mapping.max_iterations", "loop.method", "nope", "N_SCAN",
                            "imu.acc_noise", "sensor.n_scan", 3, None])  # fmt: skip
    values = st.one_of(
        st.lists(st.one_of(st.floats(allow_nan=True), st.integers(), st.text(max_size=3), st.none()), max_size=3),
        st.dictionaries(st.sampled_from(["low", "high", "log", "step"]),
                        st.one_of(st.floats(), st.integers(), st.booleans(), st.text(max_size=3)), max_size=4),
        st.text(max_size=5), st.integers(), st.none(),
    )  # fmt: skip
    return draw(st.one_of(st.dictionaries(keys, values, max_size=3), st.lists(st.integers(), max_size=2), st.none()))


@settings(max_examples=300, deadline=None)
@given(space=spaces())
def test_fuzz_search_spaces_give_params_or_a_config_error(space):
    try:
        params = parse_space(space)
    except ConfigError:
        return
    for p in params:
        assert p.low < p.high and (not p.integer or int(p.low) <= int(p.high))


def test_an_integer_key_whose_range_holds_no_integer():
    with pytest.raises(ConfigError, match="holds none"):
        parse_space({"mapping.max_iterations": [1.2, 1.8]})


@pytest.mark.parametrize(
    "content", [b"\x89PNG\r\n\x1a\n\x00\x00binary", "mapping.keyframe_dist_m: [1, 2] # \xe9t\xe9\n".encode("latin-1")]
)
def test_a_binary_or_non_utf8_space_file(capsys, tmp_path, short_bag, drive_bag, config, content):
    space = tmp_path / "space.yaml"
    space.write_bytes(content)
    out = tmp_path / "study"
    rc, _, err = lio(capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out))
    assert_user_error(rc, err, "--space", "not a text file")
    assert not out.exists()


def test_batch_out_is_an_existing_file(capsys, tmp_path, short_bag, config):
    blocker = tmp_path / "maps"
    blocker.write_text("mine\n")
    rc, _, err = lio(capsys, "batch", short_bag, "-c", config, "-o", blocker)
    assert_user_error(rc, err, "a file is in the way")
    assert blocker.read_text() == "mine\n"


def test_a_ros2_bag_folder_named_summary_csv(capsys, tmp_path, walk_bag, config):
    folder = tmp_path / "day" / "summary.csv"
    shutil.copytree(walk_bag.bag_path, folder)
    before = snapshot(tmp_path / "day")
    rc, _, err = lio(capsys, "batch", folder, "-c", config, "-o", tmp_path / "day")
    assert_user_error(rc, err, "summary.csv")
    assert snapshot(tmp_path / "day") == before


@pytest.mark.parametrize("command", ["tune", "batch"])
def test_a_corrupt_ground_truth_is_found_before_any_run(capsys, tmp_path, short_bag, config, space, command):
    gt = tmp_path / "gt.tum"
    gt.write_text("1700000000.0 1 2 3 0 0 0 1\n1700000000.1 1 2 nope 0 0 0 1\n")
    out = tmp_path / "out"
    if command == "tune":
        rc, _, err = lio(capsys, *tune_args(short_bag, config, gt, space, out))
    else:
        rc, _, err = lio(capsys, "batch", short_bag, "-c", config, "--gt", gt, "-o", out)
    assert_user_error(rc, err, "--gt", "line 2")
    assert not out.exists()


# --- runs: resumed studies, validation, signals -------------------------------------------------


@pytest.mark.slow
def test_a_resumed_study_samples_as_if_it_had_never_stopped(tmp_path, short_bag, drive_bag, config):
    from lio.commands.tune import tune

    cfg, _ = load_config(config)
    args = dict(gts=[drive_bag.gt_lidar_tum], space=parse_space(TINY_SPACE), jobs=1, objective="ate")
    whole = tune([short_bag], cfg, tmp_path / "whole", trials=4, **args)
    tune([short_bag], cfg, tmp_path / "parts", trials=2, **args)
    parts = tune([short_bag], cfg, tmp_path / "parts", trials=2, **args)
    params = [t.params for t in parts.trials]
    assert params == [t.params for t in whole.trials]
    assert len({p["mapping.keyframe_dist_m"] for p in params}) == 4  # no config tried twice
    assert [t.value for t in parts.trials] == [t.value for t in whole.trials]


@pytest.mark.slow
def test_validation_bags_choose_best_yaml_and_paths_resolve_for_a_scheduler(
    tmp_path, short_bag, drive_bag, config, space, monkeypatch
):
    """Tune on two bags, validate on a third; the scheduler's worker runs in another folder, and
    a relative --out still gets every file."""
    from dask.distributed import Client, LocalCluster

    for name in ("a", "b", "c"):
        shutil.copy(short_bag, tmp_path / f"{name}.bag")
    elsewhere = tmp_path / "worker_cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(tmp_path)
    gt = str(drive_bag.gt_lidar_tum)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as lc:
        with Client(lc) as c:
            c.run(os.chdir, str(elsewhere))
        rc = main(["tune", "a.bag", "b.bag", "-c", str(config), "--gt", gt, "--gt", gt, "--validate", "c.bag",
                   "--validate-gt", gt, "--space", str(space), "--trials", "3",
                   "--jobs", "1", "--scheduler", lc.scheduler_address, "-o", "study", "-q"])  # fmt: skip
    assert rc == 0
    assert not list(elsewhere.iterdir())  # nothing landed in the worker's folder
    with open(tmp_path / "study" / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    validated = {int(r["number"]): float(r["validation"]) for r in rows if r["validation"]}
    assert 0 in validated and len(validated) >= 2
    best_number = min(validated, key=lambda n: (validated[n], n))
    best = yaml.safe_load((tmp_path / "study" / "best.yaml").read_text())
    row = next(r for r in rows if int(r["number"]) == best_number)
    assert best["mapping"]["keyframe_dist_m"] == pytest.approx(float(row["params_mapping.keyframe_dist_m"]))
    assert (tmp_path / "study" / "trials" / f"{best_number:05d}" / "validate" / "c" / "poses.tum").is_file()


def _wait_for(predicate, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError("timed out waiting")
        time.sleep(0.1)


def _clean_stderr(err: str) -> None:
    for noise in ("Traceback", "KeyboardInterrupt", "resource_tracker", "distributed.", "Exception ignored", "WARNING"):
        assert noise not in err, err
    assert len([ln for ln in err.splitlines() if ln.startswith("lio: ")]) == 1, err


@pytest.mark.slow
def test_sigterm_to_batch_keeps_finished_bags_and_leaves_the_others_as_they_were(
    tmp_path, short_bag, drive_bag, config
):
    shutil.copy(short_bag, tmp_path / "first.bag")
    shutil.copy(drive_bag.bag_path, tmp_path / "second.bag")
    out = tmp_path / "maps"
    cmd = [sys.executable, "-m", "lio", "batch", str(tmp_path / "first.bag"), str(tmp_path / "second.bag"), "-c",
           str(config), "-o", str(out), "--jobs", "1", "-q"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: (out / "first" / "report.json").is_file() and list((out / "second").glob(".lio-staging-*")))
    proc.send_signal(signal.SIGTERM)
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    _clean_stderr(err)
    assert "1 of 2 bags mapped" in err
    with open(out / "summary.csv", newline="") as f:
        assert [r["status"] for r in csv.DictReader(f)] == ["ok", "interrupted"]
    assert (out / "first" / "GlobalMap.pcd").is_file()
    assert not (out / "second").exists()  # the unfinished bag's folder is as it was: absent
    assert not list(out.glob(".lio-stop-*"))


@pytest.mark.slow
def test_ctrl_c_in_tune_marks_running_trials_failed_and_prints_one_line(tmp_path, short_bag, drive_bag, config, space):
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "lio", *map(str, tune_args(drive_bag.bag_path, config, drive_bag.gt_lidar_tum,
           space, out, "--trials", "3", "-q"))]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    _wait_for(lambda: (out / "trials" / "00000").is_dir())
    time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to every process of the command
    stdout, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    _clean_stderr(err)
    assert "marked failed" in err and "study 'lio-tune'" in stdout  # the summary of what finished
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and rows[-1]["state"] == "FAIL" and "interrupted" in rows[-1]["error"]
    assert not list(out.glob(".lio-stop-*")) and not list(out.glob(".lio-staging-*"))


def test_info_on_a_bag_with_no_readable_message(capsys, tmp_path, drive_bag):
    whole = drive_bag.bag_path.read_bytes()
    for name, data in (("1k.bag", whole[:1024]), ("header.bag", whole[:4117])):
        (tmp_path / name).write_bytes(data)
        rc, _, err = lio(capsys, "info", tmp_path / name)
        assert_user_error(rc, err, "no message can be read")


def test_eval_never_writes_over_its_inputs(capsys, tmp_path, drive_bag):
    gt = tmp_path / "gt.tum"
    shutil.copy(drive_bag.gt_lidar_tum, gt)
    est = tmp_path / "est.tum"
    shutil.copy(drive_bag.gt_lidar_tum, est)
    before = snapshot(tmp_path)
    for option, target in (("--json", gt), ("--json", est), ("--plot", gt), ("--plot", est)):
        rc, _, err = lio(capsys, "eval", gt, est, option, target, "--overwrite")
        assert_user_error(rc, err, option, "an input is never overwritten")
    assert snapshot(tmp_path) == before
    rc, _, err = lio(capsys, "eval", gt, est, "--json", tmp_path / "m.json", "--plot", tmp_path / "m.json")
    assert_user_error(rc, err, "same file")


def test_config_values_that_overflow_give_one_line(capsys, tmp_path, short_bag):
    for text in ("imu:\n  extrinsic_trans: [1.0e+308, 0, 0]\n", "imu:\n  extrinsic_rot: [[1.0e+308, 0, 0], [0, 1, 0], [0, 0, 1]]\n",
                 "slam2d:\n  delta: 1.0e-9\n", "gps:\n  antenna_offset_m: [0, 0, 1.0e+300]\n"):  # fmt: skip
        cfg = tmp_path / "c.yaml"
        cfg.write_text(text)
        rc, _, err = lio(capsys, "run", short_bag, "-c", cfg, "-o", tmp_path / "out")
        assert_user_error(rc, err, "invalid config")
        assert "RuntimeWarning" not in err and not (tmp_path / "out").exists()


def test_out_paths_the_system_cannot_hold(capsys, tmp_path, short_bag, config):
    for out in (tmp_path / ("a" * 256), tmp_path / "/".join(["b" * 200] * 25)):
        rc, _, err = lio(capsys, "run", short_bag, "-c", config, "-o", out)
        assert_user_error(rc, err, "--out")
        rc, _, err = lio(capsys, "batch", short_bag, "-c", config, "-o", out)
        assert_user_error(rc, err, "--out")


def test_a_non_utf8_out_folder_is_mapped_without_a_logging_error(tmp_path, short_bag, config):
    # In a process of its own: pytest-xdist cannot carry a captured log with such a path.
    out = bytes(tmp_path) + b"/out_\xff\xfe"
    cmd = [
        sys.executable.encode(),
        b"-m",
        b"lio",
        b"run",
        bytes(short_bag),
        b"-c",
        bytes(config),
        b"-o",
        out,
        b"-q",
        b"--no-plots",
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, timeout=300)
    err = proc.stderr.decode("utf-8", "replace")
    assert proc.returncode == 0, err
    assert "Logging error" not in err and "Traceback" not in err
    assert os.path.isfile(out + b"/poses.tum") and b"out_" in Path(os.fsdecode(out + b"/run.log")).read_bytes()


# --- the third hostile pass's findings ---------------------------------------------------------


@pytest.fixture(scope="module")
def laser_bag(tmp_path_factory):
    """A short TurtleBot3 LaserScan bag (2D)."""
    from lio.sim.turtlebot import simulate_2d

    return simulate_2d(tmp_path_factory.mktemp("laser") / "sim", "turtlebot-house", seed=3, duration_s=10.0)


def test_an_image_name_without_a_format_is_refused_before_anything(capsys, tmp_path, drive_bag):
    (tmp_path / "mine.png").write_text("USER\n")
    gt = drive_bag.gt_lidar_tum
    for args in (("eval", gt, gt, "--plot", tmp_path / "mine"), ("eval", gt, gt, "--plot", tmp_path / "p.xyz")):
        rc, stdout, err = lio(capsys, *args)
        assert_user_error(rc, err, "--plot", "image file name")
        assert stdout == ""  # refused before the metrics, not after
    assert (tmp_path / "mine.png").read_text() == "USER\n"


def test_config_convert_never_writes_over_its_input(capsys, tmp_path):
    params = tmp_path / "params.yaml"
    shutil.copy(ROOT / "tests" / "data" / "liosam_params.yaml", params)
    (tmp_path / "link.yaml").symlink_to(params)
    before = params.read_bytes()
    for target in (params, tmp_path / "link.yaml"):
        rc, _, err = lio(capsys, "config", "convert", params, "-o", target, "--overwrite")
        assert_user_error(rc, err, "an input is never overwritten")
    assert params.read_bytes() == before


@pytest.mark.parametrize("name", ["summary.csv.bag", ".lio-batch.json.bag"])
def test_a_bag_named_like_the_batchs_own_files(capsys, tmp_path, short_bag, config, name):
    bag = tmp_path / "in" / name
    bag.parent.mkdir()
    shutil.copy(short_bag, bag)
    out = tmp_path / "maps"
    rc, _, err = lio(capsys, "batch", bag, "-c", config, "-o", out)
    assert_user_error(rc, err, "keeps for itself")
    assert not out.exists()


def test_batch_refuses_what_is_not_a_bag_before_anything(capsys, tmp_path, short_bag, config):
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    folder = tmp_path / "not_a_bag"
    folder.mkdir()
    fifo = tmp_path / "pipe.bag"
    os.mkfifo(fifo)
    out = tmp_path / "maps"
    for bad, words in ((empty, "not a ROS1 bag"), (folder, "metadata.yaml"), (fifo, "not a regular file")):
        rc, _, err = lio(capsys, "batch", short_bag, bad, "-c", config, "-o", out)
        assert_user_error(rc, err, *words.split(" ", 0))
        assert not out.exists()


def test_tune_refuses_a_study_of_2d_and_3d_bags_and_3d_objectives_on_2d_bags(
    capsys, tmp_path, short_bag, drive_bag, config, space, laser_bag
):
    """A study tunes one kind of bag: a LaserScan bag beside a PointCloud2 one, to tune or to
    validate, is refused; so are objectives a 2D run has no score for, and relations on 3D bags."""
    out = tmp_path / "study"
    gt = drive_bag.gt_lidar_tum
    for bags, extra in (
        ((short_bag, laser_bag.bag_path), ("--gt", gt)),
        ((short_bag,), ("--validate", laser_bag.bag_path, "--validate-gt", laser_bag.gt_tum)),
    ):
        rc, _, err = lio(capsys, "tune", *bags, "-c", config, "--gt", gt, "--space", space, "-o", out, *extra)
        assert_user_error(rc, err, "a 2D bag", "a study tunes one kind")
        assert not out.exists()
    rc, _, err = lio(capsys, "tune", laser_bag.bag_path, "--objective", "map", "-o", out)
    assert_user_error(rc, err, "objective map scores 3D runs", "ate or relations")
    rc, _, err = lio(capsys, "tune", short_bag, "-c", config, "--gt", gt, "--objective", "relations", "-o", out)
    assert_user_error(rc, err, "relations scores 2D logs")
    rc, _, err = lio(capsys, "tune", laser_bag.bag_path, "--gt", gt, "--objective", "relations", "-o", out)
    assert_user_error(rc, err, "not a relations file")
    assert not out.exists()


@pytest.mark.parametrize(
    "text, words",
    [
        ("mapping.keyframe_dist_m: [-2, -1]\n", ("keyframe_dist_m", "not a value the config takes")),
        (
            "mapping.keyframe_dist_m: [0.5, 1.0]\nsurroundingkeyframeAddingDistThreshold: [1.5, 2.0]\n",
            ("same config key",),
        ),
        ("mapping.max_iterations: [0, 0.5]\n", ("max_iterations", "not a value the config takes")),
    ],
)
def test_search_spaces_the_config_cannot_take(capsys, tmp_path, short_bag, drive_bag, config, text, words):
    space = tmp_path / "space.yaml"
    space.write_text(text)
    out = tmp_path / "study"
    rc, _, err = lio(capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out))
    assert_user_error(rc, err, *words)
    assert not out.exists()


def test_an_integer_key_keeps_trial_0_a_whole_number_inside_the_range():
    from lio.commands.tune_space import clip

    (p,) = parse_space({"mapping.max_iterations": [3, 7.5]})
    assert clip(p, 30) == 7 and clip(p, 0.2) == 3 and isinstance(clip(p, 5.4), int)


def test_a_study_that_optimises_something_else_is_refused_before_the_folder_is_touched(
    capsys, tmp_path, short_bag, drive_bag, config, space
):
    import optuna

    from lio.commands.tune import _open_study

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = f"sqlite:///{tmp_path / 'ext.db'}"
    _open_study("s1", storage, ["map"])
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine\n")
    rc, _, err = lio(capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, user, "--storage", storage,
                                        "--study", "s1"))  # fmt: skip
    assert_user_error(rc, err, "optimises map, not ate")
    assert snapshot(user) == {"notes.txt": b"mine\n"} and sorted(p.name for p in user.iterdir()) == ["notes.txt"]


def test_eval_of_trajectories_far_beyond_the_earth_or_too_short_segments(capsys, tmp_path, drive_bag):
    rows = [ln.split() for ln in drive_bag.gt_lidar_tum.read_text().splitlines() if ln and not ln.startswith("#")]
    huge = tmp_path / "huge.tum"
    huge.write_text("".join(f"{r[0]} {float(r[1]) * 1e200} {r[2]} {' '.join(r[3:])}\n" for r in rows))
    rc, _, err = lio(capsys, "eval", drive_bag.gt_lidar_tum, huge)
    assert_user_error(rc, err, "is no trajectory")
    rc, _, err = lio(capsys, "eval", drive_bag.gt_lidar_tum, drive_bag.gt_lidar_tum, "--segment", "1e-9")
    assert_user_error(rc, err, "--segment")


def test_simulate_refuses_options_it_would_ignore_and_bags_without_scans(capsys, tmp_path):
    out = tmp_path / "sim"
    rc, _, err = lio(capsys, "simulate", out, "--profile", "turtlebot-house", "--duration", "5", "--no-imu")
    assert_user_error(rc, err, "--no-imu", "3D profiles")
    for args in (("--profile", "turtlebot-house", "--duration", "0.1"), ("--profile", "drive", "--duration", "0.01")):
        rc, _, err = lio(capsys, "simulate", out, *args)
        assert_user_error(rc, err, "--duration")
    assert not out.exists()


@pytest.mark.parametrize("content", [bytes(range(256)) * 2, b"rosbag2_bagfile_information: [\n  garbage\n"])
def test_a_ros2_folder_whose_metadata_is_not_yaml(capsys, tmp_path, content):
    folder = tmp_path / "bag"
    folder.mkdir()
    (folder / "metadata.yaml").write_bytes(content)
    for command in (("info", folder), ("run", folder, "-o", tmp_path / "out")):
        rc, _, err = lio(capsys, *command)
        assert_user_error(rc, err, "metadata")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_ctrl_c_while_tune_starts_its_cluster_is_not_lost(tmp_path, short_bag, drive_bag, config, space):
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "lio", *map(str, tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out,
           "--trials", "3", "-q"))]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    _wait_for(lambda: (out / ".lio-tune.lock").exists(), 60)  # the folder is locked: the cluster starts next
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    _clean_stderr(err)
    if (out / "trials.csv").exists():
        with open(out / "trials.csv", newline="") as f:
            assert [r["state"] for r in csv.DictReader(f)].count("COMPLETE") < 3


@pytest.mark.slow
def test_a_signal_just_after_the_last_bag_keeps_the_summary(tmp_path, short_bag, config):
    out = tmp_path / "maps"
    for name in ("a", "b"):
        shutil.copy(short_bag, tmp_path / f"{name}.bag")
    cmd = [sys.executable, "-m", "lio", "batch", str(tmp_path / "a.bag"), str(tmp_path / "b.bag"), "-c", str(config),
           "-o", str(out), "--jobs", "1"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith("[2/2]"):
            proc.send_signal(signal.SIGINT)
            break
    stdout, rest = proc.communicate(timeout=120)
    err = "".join(lines) + rest
    assert proc.returncode == 130, err
    assert "resource_tracker" not in err and "Traceback" not in err, err
    with open(out / "summary.csv", newline="") as f:
        assert [r["status"] for r in csv.DictReader(f)] == ["ok", "ok"]
    assert not list(out.glob(".lio-staging-*")) and (out / "a" / "poses.tum").is_file()


# --- the fourth hostile pass's findings --------------------------------------------------------


def test_storage_on_special_files_is_refused(capsys, tmp_path, short_bag, drive_bag, config, space):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    out = tmp_path / "study"
    for storage in (
        "journal:/dev/null",
        "journal:/dev/zero",
        "journal:/proc/version",
        f"journal:{fifo}",
        f"sqlite:///{fifo}",
    ):
        rc, _, err = lio(
            capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, out, "--storage", storage)
        )
        assert_user_error(rc, err, "--storage")
        assert not out.exists()


def test_images_are_not_written_through_links(capsys, tmp_path, drive_bag):
    gt = drive_bag.gt_lidar_tum
    (tmp_path / "other.png").write_bytes(b"another run's figure")
    (tmp_path / "link.png").symlink_to(tmp_path / "other.png")
    (tmp_path / "dangling.png").symlink_to(tmp_path / "nowhere.png")
    for target in ("link.png", "dangling.png"):
        rc, stdout, err = lio(capsys, "eval", gt, gt, "--plot", tmp_path / target, "--overwrite")
        assert_user_error(rc, err, "--plot", "link")
        assert stdout == ""
    assert (tmp_path / "other.png").read_bytes() == b"another run's figure"


def test_batch_does_not_take_another_bags_or_configs_results_for_complete(
    capsys, tmp_path, short_bag, drive_bag, config
):
    out = tmp_path / "maps"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    shutil.copy(short_bag, tmp_path / "a" / "d.bag")
    shutil.copy(short_bag, tmp_path / "b" / "d.bag")
    assert lio(capsys, "batch", tmp_path / "a" / "d.bag", "-c", config, "-o", out, "--jobs", "1", "-q")[0] == 0
    rc, _, err = lio(capsys, "batch", tmp_path / "b" / "d.bag", "-c", config, "-o", out, "--jobs", "1", "-q")
    assert_user_error(rc, err, "another bag", "--overwrite")
    other = tmp_path / "other.yaml"
    other.write_text(config.read_text().replace("keyframe_dist_m: 1.0", "keyframe_dist_m: 1.5"))
    rc, _, err = lio(capsys, "batch", tmp_path / "a" / "d.bag", "-c", other, "-o", out, "--jobs", "1", "-q")
    assert_user_error(rc, err, "another config", "--overwrite")
    rc, _, err = lio(capsys, "batch", tmp_path / "a" / "d.bag", "-c", config, "-o", out, "--jobs", "1",
                     "--gt", drive_bag.gt_lidar_tum, "-q")  # fmt: skip
    assert_user_error(rc, err, "without --gt", "--overwrite")  # not "skipped (complete)" with no score
    assert lio(capsys, "batch", tmp_path / "a" / "d.bag", "-c", config, "-o", out, "--jobs", "1", "-q")[0] == 0


def test_a_study_continued_on_other_bags_or_another_config_is_refused(
    capsys, tmp_path, short_bag, drive_bag, config, space
):
    out = tmp_path / "study"
    gt = drive_bag.gt_lidar_tum
    assert lio(capsys, *tune_args(short_bag, config, gt, space, out, "--trials", "1", "-q"))[0] == 0
    other_bag = tmp_path / "other.bag"
    shutil.copy(short_bag, other_bag)
    other_cfg = tmp_path / "other.yaml"
    other_cfg.write_text(config.read_text().replace("keyframe_angle_rad: 0.2", "keyframe_angle_rad: 0.3"))
    for args in (tune_args(other_bag, config, gt, space, out), tune_args(short_bag, other_cfg, gt, space, out)):
        rc, _, err = lio(capsys, *args, "--trials", "1", "-q")
        assert_user_error(rc, err, "study 'lio-tune'", "another --study")


def test_a_validation_bag_must_not_be_a_tuning_bag(capsys, tmp_path, short_bag, drive_bag, config, space):
    out = tmp_path / "study"
    gt = drive_bag.gt_lidar_tum
    rc, _, err = lio(
        capsys, *tune_args(short_bag, config, gt, space, out, "--validate", short_bag, "--validate-gt", gt)
    )
    assert_user_error(rc, err, "--validate", "also a bag the search tunes on")


def test_messages_name_the_options(capsys, tmp_path, short_bag, drive_bag, config, space):
    rc, _, err = lio(
        capsys, *tune_args(short_bag, config, drive_bag.gt_lidar_tum, space, tmp_path / "s", "--validate-top", "0")
    )
    assert_user_error(rc, err, "--validate-top")
    rc, stdout, _ = lio(capsys, "tune", "--help")
    assert "[low, high]" in " ".join(stdout.replace("│", " ").split())  # not swallowed as Rich markup
    rc, _, err = lio(capsys, "config", "convert", "/dev/zero")
    assert_user_error(rc, err, "not a regular file")
