"""The ``lio`` command as a user runs it: help, errors, info, config, run, eval, plot, view, loops, simulate.

Commands run in-process through ``lio.commands.cli.main`` (as the console script does) so one mapping run
of the 12 s drive is shared by every test that reads its output folder.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
from pypcd4 import PointCloud
from scipy.spatial import cKDTree

from lio.commands.cli import main
from lio.config import load_config
from lio.output.writers import read_tum

VENV_BIN = Path(sys.executable).parent
PARAMS = Path(__file__).parents[1] / "data" / "liosam_params.yaml"
RESULT_FILES = (
    "GlobalMap.pcd",
    "CornerMap.pcd",
    "SurfMap.pcd",
    "trajectory.pcd",
    "transformations.pcd",
    "poses.tum",
    "poses_kitti.txt",
    "keyframes.tum",
    "pose_graph.g2o",
    "config.yaml",
    "report.json",
    "timing.json",
    "run.log",
)
PLOTS = ("trajectory.png", "map.png", "elevation.png", "timing.png")


def _lio(capsys, *args) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def _ink_fraction(path: Path) -> float:
    """Fraction of pixels that are not near-white background; asserts a sensible image size."""
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 300, img.shape
    return float((img[..., :3] < 0.9).any(axis=2).mean())


def _stamp_strings(tum: Path) -> list[str]:
    return [line.split()[0] for line in tum.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def drive_run(drive_bag, tmp_path_factory):
    """`lio run` on the 12 s drive with --gt, not quiet, on a wide console (rich reads COLUMNS)."""
    out = tmp_path_factory.mktemp("cli") / "run"
    mp = pytest.MonkeyPatch()
    mp.setenv("COLUMNS", "200")
    cap = _Capture()
    with cap:
        rc = main(
            [
                "run",
                str(drive_bag.bag_path),
                "--config",
                str(drive_bag.config_yaml),
                "--out",
                str(out),
                "--gt",
                str(drive_bag.gt_lidar_tum),
            ]
        )
    mp.undo()
    return {"rc": rc, "out": out, "stdout": cap.stdout, "stderr": cap.stderr}


class _Capture:
    """stdout/stderr of an in-process command, for module-scoped fixtures (capsys is per test)."""

    def __enter__(self):
        import io

        self._old = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = io.StringIO(), io.StringIO()
        return self

    def __exit__(self, *exc):
        self.stdout, self.stderr = sys.stdout.getvalue(), sys.stderr.getvalue()
        sys.stdout, sys.stderr = self._old


# -- 1. help and errors --------------------------------------------------------------------------


def test_console_script_help():
    res = subprocess.run([str(VENV_BIN / "lio"), "--help"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0
    for command in ("run", "info", "simulate", "demo", "loops", "eval", "plot", "view", "config"):
        assert re.search(rf"\b{command}\b", res.stdout), command


@pytest.mark.parametrize(
    "command, options",
    [
        (["run"], ["--config", "--out", "--overwrite", "--start", "--duration", "--gt", "--quiet", "--no-plots"]),
        (["info"], ["--config"]),
        (["simulate"], ["--profile", "--seed", "--duration", "--format", "--layout", "--six-axis", "--imu-rotated"]),
        (["demo"], ["--out", "--duration"]),
        (["loops"], ["--config", "--gt", "--methods", "--out"]),
        (["eval"], ["--align", "--segment", "--plot", "--json"]),
        (["plot"], ["out_dir", "a folder written by lio run"]),
        (["view"], ["--map", "--image"]),
        (["config", "show"], ["--config"]),
        (["config", "convert"], ["--out"]),
    ],
)
def test_subcommand_help(capsys, command, options):
    rc, out, _ = _lio(capsys, *command, "--help")
    assert rc == 0
    for opt in options:
        assert opt in out, (command, opt)


def test_every_option_says_what_it_does_and_flags_are_flags():
    """Through click's own model of the commands: no option without help text, no flag with a
    --no- twin (--no-no-plots), and no flag shown as taking a value."""
    import click
    import typer

    from lio.commands.cli import app

    def commands(group, path=()):
        for name, cmd in group.commands.items():
            if isinstance(cmd, click.Group):
                yield from commands(cmd, (*path, name))
            else:
                yield (*path, name), cmd

    root = typer.main.get_command(app)
    for path, cmd in commands(root):
        ctx = click.Context(cmd)
        for param in cmd.get_params(ctx):
            if isinstance(param, click.Option):
                assert param.help, (path, param.opts)
                assert not param.secondary_opts, (path, param.opts, param.secondary_opts)
                if param.is_flag and hasattr(param, "display_type_rich"):
                    assert param.display_type_rich(ctx) is None, (path, param.opts)


@pytest.mark.parametrize(
    "args, expected",
    [
        (
            ["simulate", "{tmp}/s", "--profile", "bogus"],
            "--profile must be walk, drive, corridor, turtlebot-house, turtlebot-world or turtlebot-office",
        ),
        (["simulate", "{tmp}/s", "--format", "zip"], "--format must be"),
        (["run", "{tmp}/missing.bag", "--out", "{tmp}/o"], "does not exist"),
        (["run", "{bag}", "--out", "{tmp}/o", "--gt", "{tmp}/missing.tum"], "--gt"),
        (["run", "{bag}", "--config", "{tmp}/missing.yaml", "--out", "{tmp}/o"], "config file"),
        (["run", "{bag}", "--start", "abc"], "--start"),
        (["run"], "Missing argument"),
        (["run", "{bag}", "--bogus"], "No such option"),
        (["frobnicate"], "No such command"),
        (["eval", "{gt}", "{gt}", "--align", "foo"], "--align must be"),
        (["eval", "{tmp}/missing.tum", "{gt}"], "does not exist"),
        (["eval", "{gt}", "{gt}", "--segment", "-5"], "--segment"),
        (["info", "{tmp}/missing.bag"], "does not exist"),
        (["plot", "{tmp}"], "not a folder written by `lio run`"),
        (["view", "{tmp}"], "does not exist"),
        (["loops", "{bag}", "--methods", "magic", "--out", "{tmp}/l"], "unknown loop method"),
        (["config", "show", "--config", "{tmp}/missing.yaml"], "does not exist"),
    ],
)
def test_bad_arguments_one_line_error(capsys, tmp_path, drive_bag, args, expected):
    args = [a.format(tmp=tmp_path, bag=drive_bag.bag_path, gt=drive_bag.gt_lidar_tum) for a in args]
    rc, out, err = _lio(capsys, *args)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lio: error: "), err
    assert expected in lines[0]
    assert "Traceback" not in err + out
    assert not (tmp_path / "o").exists()  # a bad input never leaves an output folder behind


# -- 2. info ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "which, storage, fields, axes",
    [
        ("drive_bag", "ros1", ["ring:u16", "time:f32", "intensity:f32"], "9-axis"),
        ("walk_bag", "ros2", ["t:u32", "ring:u16", "reflectivity:u16"], "6-axis"),
    ],
)
def test_info_on_simulated_bags(capsys, request, which, storage, fields, axes):
    sim = request.getfixturevalue(which)
    rc, out, _ = _lio(capsys, "info", sim.bag_path, "--config", sim.config_yaml)
    assert rc == 0
    assert f"({storage}" in out
    for topic, rate in (("/points_raw", "10.0 Hz"), ("/imu_raw", "200.0 Hz"), ("/gps/fix", "5.0 Hz")):
        assert re.search(rf"{topic}\s.*{rate}", out), (topic, out)
    for f in fields:
        assert f in out
    assert axes in out
    norm = float(re.search(r"\|acc\| over the first 1 s = ([\d.]+) \(m/s\^2\)", out).group(1))
    assert norm == pytest.approx(9.8, abs=0.1)
    assert "gps (/gps/fix, sensor_msgs/msg/NavSatFix)" in out
    if axes == "6-axis":
        assert "advice: IMU has no orientation" in out
    else:
        assert "advice:" not in out


# -- 3. config show / convert -----------------------------------------------------------------


def test_config_show_defaults_and_file(capsys, drive_bag):
    from lio.config import Config

    rc, out, _ = _lio(capsys, "config", "show")
    assert rc == 0 and out == Config().to_yaml()
    rc, out, _ = _lio(capsys, "config", "show", "--config", drive_bag.config_yaml)
    assert rc == 0 and "/points_raw" in out and "/imu_raw" in out


def test_config_convert_stdout_file_and_no_overwrite(capsys, tmp_path):
    rc, out, _ = _lio(capsys, "config", "convert", PARAMS)
    assert rc == 0 and "# converted from" in out and "topics:" in out
    target = tmp_path / "converted.yaml"
    rc, out, _ = _lio(capsys, "config", "convert", PARAMS, "--out", target)
    assert rc == 0 and target.is_file() and f"wrote {target}" in out
    assert load_config(target)[0] == load_config(PARAMS)[0]
    before = target.read_text()
    rc, _, err = _lio(capsys, "config", "convert", PARAMS, "--out", target)
    assert rc == 2 and "already exists" in err and target.read_text() == before


# -- 4. run: files, stamps, report, plots, progress --------------------------------------------


def test_run_writes_every_result(drive_run, drive_bag):
    out = drive_run["out"]
    assert drive_run["rc"] == 0, drive_run["stderr"]
    for name in RESULT_FILES + PLOTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in ("GlobalMap.pcd", "CornerMap.pcd", "SurfMap.pcd", "trajectory.pcd"):
        header = (out / name).read_bytes()[:400].decode("ascii", "replace")
        assert "DATA binary" in header and "FIELDS x y z intensity\n" in header, name
        assert len(PointCloud.from_path(out / name).numpy()) > 0
    header = (out / "transformations.pcd").read_bytes()[:400].decode("ascii", "replace")
    assert "FIELDS x y z intensity roll pitch yaw time\n" in header and "DATA binary" in header
    report = json.loads((out / "report.json").read_text())
    kf = PointCloud.from_path(out / "transformations.pcd").numpy()
    assert len(kf) == report["keyframes"] == len((out / "keyframes.tum").read_text().splitlines())
    assert load_config(out / "config.yaml")[0] == load_config(drive_bag.config_yaml)[0]
    log_text = (out / "run.log").read_text()
    assert "lio run" in log_text and "mapped" in log_text


def test_run_poses_one_per_mapped_scan_with_exact_stamps(drive_run, drive_bag):
    out = drive_run["out"]
    report = json.loads((out / "report.json").read_text())
    stamps = _stamp_strings(out / "poses.tum")
    assert len(stamps) == report["scans"]["mapped"] > 20
    assert all(re.fullmatch(r"\d+\.\d{9}", s) for s in stamps)
    # The simulator's GT holds every scan's header stamp: each pose is at one of them, exactly.
    gt_stamps = _stamp_strings(drive_bag.gt_lidar_tum)
    assert set(stamps) <= set(gt_stamps) and stamps == sorted(stamps)
    kitti = np.loadtxt(out / "poses_kitti.txt")
    _, poses = read_tum(out / "poses.tum")
    assert kitti.shape == (len(stamps), 12)
    np.testing.assert_allclose(kitti.reshape(-1, 3, 4), poses[:, :3, :], atol=1e-6)
    g2o = (out / "pose_graph.g2o").read_text().splitlines()
    assert sum(line.startswith("VERTEX_SE3:QUAT") for line in g2o) == report["keyframes"]
    assert sum(line.startswith("EDGE_SE3:QUAT") for line in g2o) >= report["keyframes"] - 1


def test_run_report(drive_run):
    report = json.loads((drive_run["out"] / "report.json").read_text())
    s = report["scans"]
    assert s["read"] == 120 and 0 < s["mapped"] <= s["read"]
    assert s["mapped"] + s["skipped_total"] == s["read"]
    assert report["keyframes"] >= 10
    timing = json.loads((drive_run["out"] / "timing.json").read_text())
    for stage in ("deskew", "features", "registration"):
        assert timing["time_per_stage_s"][stage] > 0.0
    assert "time_per_stage_s" not in report and "wall_time_s" not in report  # report.json is reproducible
    assert isinstance(report["warnings"], list)
    ev = report["evaluation"]
    assert 0.0 < ev["ate_rmse_m"] < 0.5 and ev["matched_poses"] == s["mapped"]
    assert set(PLOTS) <= set(report["files"])


def test_run_prints_summary_and_progress(drive_run):
    out = drive_run["stdout"]
    assert re.search(r"mapped \d+ of 120 scans into \d+ keyframes", out)
    assert re.search(r"ATE RMSE \d\.\d{3} m", out) and "nan" not in out
    # rich draws the bar once more on exit when stdout is not a terminal
    assert re.search(r"[\d.]+ scans/s", out) and re.search(r"[\d.]+x real time", out)
    assert "100%" in out and re.search(r"\d:\d\d:\d\d", out)  # time left
    bar = re.findall(r"100% (\d+) scans, (\d+) keyframes", out)[-1]
    summary = re.search(r"mapped (\d+) of \d+ scans into (\d+) keyframes", out).groups()
    assert bar == summary  # the bar ends on the counts the summary gives
    assert "Traceback" not in drive_run["stderr"]


@pytest.mark.parametrize(
    "name, min_ink", [("trajectory.png", 0.02), ("map.png", 0.05), ("elevation.png", 0.02), ("timing.png", 0.05)]
)
def test_run_plots_have_content(drive_run, name, min_ink):
    assert _ink_fraction(drive_run["out"] / name) > min_ink


# -- 5. part of a bag, map resolution, saved scans, --quiet ---------------------------------------


def test_run_part_of_bag_coarse_map_saved_scans_quiet(capsys, tmp_path, drive_bag, drive_run):
    cfg_path = tmp_path / "cfg.yaml"
    cfg, _ = load_config(drive_bag.config_yaml)
    cfg.output.map_resolution_m = 0.5
    cfg.output.save_scans = True
    cfg_path.write_text(cfg.to_yaml())
    out = tmp_path / "part"
    rc, stdout, stderr = _lio(
        capsys,
        "run",
        drive_bag.bag_path,
        "--config",
        cfg_path,
        "--out",
        out,
        "--start",
        2,
        "--duration",
        6,
        "--quiet",
        "--no-plots",
    )
    assert rc == 0 and stdout == "" and stderr == ""
    assert not any((out / p).exists() for p in PLOTS)
    # --start/--duration select by bag (record) time: a scan is recorded one sweep (0.1 s) and a
    # little latency after its header stamp, so headers fall within [2 s - 0.11 s, 8 s].
    stamps_ns, poses = read_tum(out / "poses.tum")
    t0_ns = read_tum(drive_bag.gt_lidar_tum)[0][0]
    t_rel_s = (stamps_ns - t0_ns) * 1e-9
    assert t_rel_s.min() >= 2.0 - 0.11 and t_rel_s.max() <= 8.0 and len(t_rel_s) >= 20
    # map resolution 0.5 m: fewer points than the full-resolution run, one per 0.5 m voxel
    full = len(PointCloud.from_path(drive_run["out"] / "GlobalMap.pcd").numpy())
    coarse = len(PointCloud.from_path(out / "GlobalMap.pcd").numpy())
    assert 0 < coarse < 0.5 * full
    for name in ("CornerMap.pcd", "SurfMap.pcd"):
        xyz = PointCloud.from_path(out / name).numpy()[:, :3]
        cells = np.unique(np.floor(xyz / 0.5).astype(np.int64), axis=0)
        assert len(cells) >= 0.98 * len(xyz), name
    # Scans/: one cloud per keyframe, in the map frame (it lies on the map, unlike the raw scan)
    report = json.loads((out / "report.json").read_text())
    scans = sorted((out / "Scans").glob("*.pcd"))
    assert [p.name for p in scans[:2]] == ["000000.pcd", "000001.pcd"] and len(scans) == report["keyframes"]
    _, kf_poses = read_tum(out / "keyframes.tum")
    last = PointCloud.from_path(scans[-1]).numpy()[:, :3].astype(np.float64)
    assert np.linalg.norm(kf_poses[-1][:3, 3] - kf_poses[0][:3, 3]) > 5.0
    T_inv = np.linalg.inv(kf_poses[-1])
    in_lidar = last @ T_inv[:3, :3].T + T_inv[:3, 3]
    tree = cKDTree(PointCloud.from_path(drive_run["out"] / "GlobalMap.pcd").numpy()[:, :3])
    d_map = np.median(tree.query(last)[0])
    d_lidar = np.median(tree.query(in_lidar)[0])
    assert d_map < 0.3 and d_map < 0.5 * d_lidar, (d_map, d_lidar)


def test_run_refuses_existing_results(capsys, drive_run, drive_bag):
    rc, _, err = _lio(capsys, "run", drive_bag.bag_path, "--out", drive_run["out"])
    assert rc == 2 and "already holds results" in err and "--overwrite" in err


# -- 6. eval agrees with evo's CLI -------------------------------------------------------------


def test_eval_matches_evo_cli(capsys, tmp_path, drive_run, drive_bag):
    gt, est = drive_bag.gt_lidar_tum, drive_run["out"] / "poses.tum"
    plot, js = tmp_path / "eval.png", tmp_path / "eval.json"
    rc, out, _ = _lio(capsys, "eval", gt, est, "--plot", plot, "--json", js, "--segment", 10)
    assert rc == 0 and "ATE RMSE" in out and "RPE translation (10 m segments)" in out
    ours = json.loads(js.read_text())
    zip_path = tmp_path / "evo.zip"
    res = subprocess.run(
        [str(VENV_BIN / "evo_ape"), "tum", str(gt), str(est), "-a", "--save_results", str(zip_path), "--no_warnings"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    with zipfile.ZipFile(zip_path) as z:
        evo_stats = json.loads(z.read("stats.json"))
    for key, theirs in (
        ("ate_rmse_m", "rmse"),
        ("ate_mean_m", "mean"),
        ("ate_median_m", "median"),
        ("ate_max_m", "max"),
    ):
        assert ours[key] == pytest.approx(evo_stats[theirs], abs=1e-6), key
    assert ours["rpe"][0]["pairs"] > 0 and ours["rpe"][0]["trans_pct"] > 0
    assert _ink_fraction(plot) > 0.02
    # lio run --gt put the same figures in report.json
    report = json.loads((drive_run["out"] / "report.json").read_text())
    assert report["evaluation"]["ate_rmse_m"] == pytest.approx(ours["ate_rmse_m"], abs=1e-9)


# -- 7./8. plot and view ------------------------------------------------------------------------


def test_plot_redraws_from_files(capsys, tmp_path, drive_run):
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(drive_run["out"], copy)
    for p in PLOTS:
        (copy / p).unlink()
    rc, out, _ = _lio(capsys, "plot", copy)
    assert rc == 0
    for p in PLOTS:
        assert str(copy / p) in out and _ink_fraction(copy / p) > 0.02, p


def test_elevation_is_along_gravity_beside_the_ground_truth(drive_run, drive_bag):
    """elevation.png's heights are along the gravity the IMU saw, and the ground truth, moved
    onto the estimate as the ATE aligns them, is drawn beside them at the same heights."""
    from lio.output.evaluation import reference_in_estimate_frame
    from lio.output.plot_data import elevation_args

    out = drive_run["out"]
    imu = json.loads((out / "report.json").read_text())["imu"]
    up = np.asarray(imu["up_in_map"])
    assert abs(np.linalg.norm(up) - 1.0) < 1e-9 and imu["map_tilt_deg"] < 3.0
    kf_stamps, kf = read_tum(out / "keyframes.tum")
    stamps, poses = read_tum(out / "poses.tum")
    reference = reference_in_estimate_frame(drive_bag.gt_lidar_tum, stamps, poses)
    (t_s, height_m), kw = elevation_args(kf_stamps * 1e-9, kf[:, :3, 3], up, reference)
    gt_t, gt_h = kw["gt"]
    assert len(gt_t) > 50 and kw["tilt_deg"] == pytest.approx(imu["map_tilt_deg"])
    assert np.abs(np.interp(t_s, gt_t, gt_h) - height_m).max() < 0.2


def test_view_renders_offscreen_without_display(capsys, tmp_path, drive_run, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    image = tmp_path / "view.png"
    rc, out, _ = _lio(capsys, "view", drive_run["out"], "--image", image)
    assert rc == 0 and "no display" in out and _ink_fraction(image) > 0.03
    rc, out, _ = _lio(capsys, "view", drive_run["out"], "--map", "SurfMap.pcd", "--image", tmp_path / "surf.png")
    assert rc == 0 and (tmp_path / "surf.png").is_file()


# -- 9. loops ----------------------------------------------------------------------------------


def test_loops_compares_methods(capsys, tmp_path, drive_bag):
    out = tmp_path / "loops"
    rc, stdout, err = _lio(
        capsys,
        "loops",
        drive_bag.bag_path,
        "--config",
        drive_bag.config_yaml,
        "--gt",
        drive_bag.gt_lidar_tum,
        "--methods",
        "radius,scancontext",
        "--out",
        out,
        "-q",
    )
    assert rc == 0, err
    header = stdout.splitlines()[0]
    for col in ("method", "queries", "accepted", "precision", "recall", "query_ms", "ate_rmse_m"):
        assert col in header
    summary = json.loads((out / "loops_summary.json").read_text())
    rows = {r["method"]: r for r in summary["rows"]}
    assert set(rows) == {"radius", "scancontext"}
    for r in rows.values():
        assert r["queries"] > 0 and 0.0 < r["ate_rmse_m"] < 0.5
        assert r["accepted"] == r["true_accepted"] == 0  # a 12 s straight drive revisits nothing
    assert _ink_fraction(out / "loops.png") > 0.01
    assert (out / "radius" / "poses.tum").is_file() and (out / "scancontext" / "report.json").is_file()


# -- 11. simulate options ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_variants(tmp_path_factory):
    root = tmp_path_factory.mktemp("variants")
    made = {}
    for name, args in (
        ("mcap_hesai", ["--format", "mcap", "--layout", "hesai"]),
        ("ros2_xyzi", ["--format", "ros2", "--layout", "xyzi", "--no-gps"]),
        ("ros1_six_rotated", ["--six-axis", "--imu-rotated"]),
    ):
        cap = _Capture()
        with cap:
            rc = main(["simulate", str(root / name), "--duration", "7", "--seed", "3", *args])
        assert rc == 0, cap.stderr
        made[name] = (root / name, cap.stdout)
    return made


@pytest.mark.parametrize(
    "name, storage, expect",
    [
        ("mcap_hesai", "ros2-mcap", "timestamp:f64"),
        ("ros2_xyzi", "ros2-sqlite3", "no ring field"),
        ("ros1_six_rotated", "ros1", "6-axis"),
    ],
)
def test_simulate_options_give_readable_bags(capsys, sim_variants, name, storage, expect):
    folder, printed = sim_variants[name]
    bag = Path(re.search(r"bag:\s+(\S+)", printed).group(1))
    assert bag.exists() and (folder / "gt_lidar.tum").is_file() and (folder / "config.yaml").is_file()
    rc, out, _ = _lio(capsys, "info", bag, "--config", folder / "config.yaml")
    assert rc == 0 and f"({storage})" in out and expect in out, out
    if name == "ros2_xyzi":
        assert "gps: absent" in out


@pytest.mark.parametrize("name", ["mcap_hesai", "ros2_xyzi"])
def test_simulated_variants_map(capsys, tmp_path, sim_variants, name):
    folder, printed = sim_variants[name]
    bag = re.search(r"bag:\s+(\S+)", printed).group(1)
    rc, _, err = _lio(
        capsys,
        "run",
        bag,
        "--config",
        folder / "config.yaml",
        "--out",
        tmp_path / "run",
        "--duration",
        6,
        "--no-plots",
        "--quiet",
        "--gt",
        folder / "gt_lidar.tum",
    )
    assert rc == 0, err
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["scans"]["mapped"] >= 20 and report["evaluation"]["ate_rmse_m"] < 0.3


def test_demo_runs_end_to_end_and_keeps_earlier_results(tmp_path, capsys):
    """The README's first command, on a shorter drive: simulate, map, score; a second demo
    goes to a new folder instead of refusing or overwriting."""
    assert main(["demo", "--out", str(tmp_path / "demo"), "--duration", "8", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "vs ground truth: ATE RMSE" in out
    run = tmp_path / "demo" / "run"
    assert (run / "GlobalMap.pcd").is_file() and (run / "trajectory.png").is_file()
    assert json.loads((run / "report.json").read_text())["evaluation"]["ate_rmse_m"] < 0.3
    assert main(["demo", "--out", str(tmp_path / "demo"), "--duration", "8", "--quiet"]) == 0
    assert (tmp_path / "demo" / "run_2" / "report.json").is_file()
    assert (run / "report.json").is_file()


def test_loading_pauses_the_collector_and_freezes_what_it_loaded():
    import gc

    from lio.runtime import gc_pause

    assert gc.isenabled()
    frozen_before = gc.get_freeze_count()
    try:
        with gc_pause.paused():
            assert not gc.isenabled()
            loaded = [[i] for i in range(1000)]  # tracked containers, as modules' objects are
        assert gc.isenabled()
        assert gc.get_freeze_count() >= frozen_before + len(loaded)
        gc.disable()
        with gc_pause.paused():
            pass
        assert not gc.isenabled(), "a collector that was off stays off"
    finally:
        gc.enable()
        gc.unfreeze()


def test_run_turns_the_collector_back_on(tmp_path):
    import gc

    rc = main(["run", str(tmp_path / "missing.bag"), "--out", str(tmp_path / "out"), "-q"])
    assert rc != 0
    assert gc.isenabled(), "lio run paused the garbage collector for its imports and left it off"
    gc.unfreeze()
