"""The ``lio`` command: run, info, simulate, demo, loops, eval, plot, view, config.

Every command goes through ``main()``, which turns our own errors into one line on stderr
and an exit code: 2 for bad input, 130 on SIGINT and 143 on SIGTERM at any moment (start-up
and saving included), 1 for an internal error (``LIO_DEBUG=1`` shows its traceback).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

import typer

from lio.commands import validate
from lio.errors import BagError, Interrupted, LioError, OutputError
from lio.runtime import signals


def _flags_without_type() -> None:
    """Typer 0.29 prints ``<bool>`` beside every flag (--overwrite, --help), as if it took a
    value; a flag takes none, so its help shows none."""
    option = getattr(getattr(typer, "core", None), "TyperOption", None)
    shown_type = getattr(option, "display_type_rich", None)
    if shown_type is None or getattr(shown_type, "lio_flags", False):
        return

    def display_type_rich(self, ctx):
        return None if getattr(self, "is_flag", False) else shown_type(self, ctx)

    display_type_rich.lio_flags = True
    option.display_type_rich = display_type_rich


_flags_without_type()
app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Offline LiDAR-inertial SLAM in the style of LIO-SAM: ROS bags in, maps and trajectories out.",
)
config_app = typer.Typer(no_args_is_help=True, help="Show or convert configuration files.")
app.add_typer(config_app, name="config")

log = logging.getLogger("lio")


def _setup_logging(quiet: bool) -> None:
    """Warnings on stderr (errors only with --quiet); each run adds its own run.log handler."""
    log.setLevel(logging.INFO)
    for h in list(log.handlers):
        if getattr(h, "_lio_console", False):
            log.removeHandler(h)
    console = logging.StreamHandler(sys.stderr)
    console._lio_console = True
    console.setLevel(logging.ERROR if quiet else logging.WARNING)
    console.setFormatter(logging.Formatter("%(levelname)s: %(message)s"))
    log.addHandler(console)
    log.propagate = False


def _load(config: Path | None):
    from lio.config import load_config

    cfg, notes = load_config(config)
    for note in notes:
        log.info(note)
    return cfg, notes


class _Progress:
    """A progress bar over bag time: scans/s, real-time factor and time left."""

    def __init__(self, quiet: bool, start_s: float | None = None, duration_s: float | None = None) -> None:
        self.quiet = quiet
        self.bar = None
        # The part of the bag --start/--duration select, in seconds from the bag's start.
        self.window_s = (start_s or 0.0, None if duration_s is None else (start_s or 0.0) + duration_s)

    def __enter__(self) -> _Progress:
        return self

    def _start(self) -> None:
        # Started on the first update, so an error while opening the bag leaves no empty bar behind.
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        console = Console()
        if not console.is_terminal:  # a log file: rich's 80 columns would cut the time left off
            console = Console(width=132)
        self.bar = Progress(
            TextColumn("[bold]mapping"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TextColumn("{task.fields[info]}"),
            TimeRemainingColumn(),
            transient=False,
            console=console,
        )
        self.bar.__enter__()
        self.task = self.bar.add_task("run", total=1.0, info="")

    def __call__(self, bag_t_s: float, bag_start_s: float, bag_end_s: float, info: dict) -> None:
        if self.quiet:
            return
        if self.bar is None:
            self._start()
        text = (
            f"{info['scans']} scans, {info['keyframes']} keyframes, {info['loops']} loops, "
            f"{info['scans_per_s']:.1f} scans/s, {info['rtf']:.1f}x real time"
        )
        lo_s, hi_s = self.window_s
        hi_s = bag_end_s - bag_start_s if hi_s is None else min(hi_s, bag_end_s - bag_start_s)
        frac = (bag_t_s - bag_start_s - lo_s) / max(hi_s - lo_s, 1e-9)
        self.bar.update(self.task, completed=min(1.0, max(frac, 0.0)), info=text)

    def __exit__(self, exc_type, *exc) -> None:
        if self.bar is not None:
            if exc_type is None:  # the last update comes up to half a second before the end
                self.bar.update(self.task, completed=1.0)
            self.bar.__exit__(exc_type, *exc)


@app.command()
def run(
    bag: Path = typer.Argument(..., help="ROS1 .bag file or ROS2 bag folder (.db3 or .mcap)"),
    config: Path | None = typer.Option(None, "--config", "-c", help="our YAML or LIO-SAM's params.yaml"),
    out: Path = typer.Option(Path("lio_out"), "--out", "-o", help="output folder"),
    overwrite: bool = typer.Option(
        False, "--overwrite", help="replace our results in --out (never deletes other files)"
    ),
    start: float | None = typer.Option(None, help="seconds into the bag to start at"),
    duration: float | None = typer.Option(None, help="seconds of bag to process"),
    gt: Path | None = typer.Option(None, "--gt", help="ground truth TUM file: score the run at the end"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar, errors only"),
    no_plots: bool = typer.Option(False, "--no-plots", help="skip the PNG plots"),
    true_map: Path | None = typer.Option(
        None, "--true-map", help="2D bags: the true grid's map.yaml; the report scores the map against it"
    ),
    frame: str | None = typer.Option(
        None, "--frame", help="map | enu | utm: the frame of the results (output.frame); enu and utm need GPS"
    ),
) -> None:
    """Map a bag: poses, maps (PCD; map.pgm/map.yaml for LaserScan bags), plots and report.json in --out."""
    from lio.errors import LaserScanBag
    from lio.runtime import bag_worker, gc_pause

    if bag_worker.worth_prestarting(bag):
        bag_worker.prestart(bag)  # its imports and its opening of the bag overlap ours
    with gc_pause.paused():
        from lio.pipeline import Pipeline

    # Every input is checked before --out is touched (the pipeline checks the bag and the folder).
    validate.window(start, duration)
    if not bag.exists():
        raise BagError(f"{bag}: path does not exist; expected a ROS1 .bag file or a ROS2 bag folder")
    cfg, notes = _load(config)
    if frame is not None:
        if frame not in ("map", "enu", "utm"):
            raise LioError(f"--frame {validate.shown(frame)}: give map, enu or utm")
        cfg.output.frame = frame
    _setup_logging(quiet)
    if true_map is not None and not true_map.is_file():
        raise LioError(f"--true-map {true_map}: no such file; pass the true grid's map.yaml")
    try:
        with _Progress(quiet, start, duration) as progress:
            result = Pipeline(cfg, progress=progress).run(
                bag,
                out,
                start_s=start,
                duration_s=duration,
                overwrite=overwrite,
                gt_path=gt,
                write_plots=not no_plots,
                notes=notes,
                config_path=config,
            )
    except LaserScanBag:
        from lio.slam2d import commands

        result = commands.run(
            bag, cfg, out, quiet, start_s=start, duration_s=duration, overwrite=overwrite, gt_path=gt,
            true_map=true_map, write_plots=not no_plots, notes=notes, config_path=config,
        )  # fmt: skip
        require_score(result.report, gt, out)
        return
    if true_map is not None:
        log.warning("--true-map is for 2D LaserScan bags; not used")
    _print_summary(result, quiet)
    require_score(result.report, gt, out)


def require_score(report: dict, gt: Path | None, out: Path) -> None:
    """A score asked for with --gt that could not be computed is an error (exit 2), after the
    results were saved."""
    if gt is not None and not validate.has_score(report) and not report.get("interrupted"):
        why = report.get("evaluation_error", "the error is not finite: the trajectory diverged")
        raise LioError(f"--gt {gt} could not score the run ({why}); the results are in {out}")


def _print_summary(result, quiet: bool) -> None:
    r = result.report
    s = r["scans"]
    t = result.timing
    lines = [
        f"mapped {s['mapped']} of {s['read']} scans into {r['keyframes']} keyframes "
        f"({r.get('loops_accepted', 0)} loops closed) in {t.get('wall_time_s', 0):.1f} s"
        + (f", {t['real_time_factor']:.1f}x real time" if t.get("real_time_factor") else "")
    ]
    if s.get("skipped"):
        lines.append("skipped: " + ", ".join(f"{k} {v}" for k, v in s["skipped"].items()))
    if "evaluation" in r:
        e = r["evaluation"]
        rpe = next((p for p in e.get("rpe", []) if p.get("trans_pct") is not None), None)
        drift = (
            f"relative error {rpe['trans_pct']:.2f} % over {rpe['segment_m']:g} m segments"
            if rpe
            else "relative error n/a (path shorter than a 100 m segment)"
        )
        lines.append(f"vs ground truth: ATE RMSE {e['ate_rmse_m']:.3f} m, {drift}")
    for w in r.get("warnings", [])[:10]:
        lines.append(f"warning: {w}")
    frame = r.get("output_frame", "map")
    if frame != "map" and result.georef is not None:
        epsg = f" (EPSG:{result.georef.epsg})" if frame == "utm" and result.georef.epsg else ""
        placed = [
            n for n in ("GlobalMap.las", "GlobalMap.laz", "georef.json", "trajectory.geojson") if n in result.files
        ]
        lines.append(
            f"frame: {frame}{epsg}: the maps, poses and keyframes are in it ({', '.join(placed)}); "
            "trajectory.png, map.png and elevation.png stay in the map frame, gps.png is in ENU"
        )
    if result.out_dir is not None:
        shown = [
            n for n in ("GlobalMap.pcd", "poses.tum", "report.json", "trajectory.png", "map.png") if n in result.files
        ]
        lines.append(f"results in {result.out_dir}/ ({', '.join(shown)}, ...; {len(result.files)} files)")
    for line in lines:
        log.info(line)  # the summary also goes to run.log
    if not quiet:
        typer.echo("\n".join(lines))


@app.command()
def info(
    bag: Path = typer.Argument(..., help="ROS1 .bag file, ROS2 bag folder, or CARMEN log (.clf, .log, .gz, .bz2)"),
    config: Path | None = typer.Option(None, "--config", "-c", help="config naming the topics"),
) -> None:
    """What is in a bag, and what that means for a run."""
    from lio.commands.info import bag_info, carmen_info, format_info
    from lio.io.carmen import is_carmen_log

    cfg, _ = _load(config) if config else (None, [])
    from lio.config import Config

    cfg = cfg or Config()
    if is_carmen_log(bag):
        typer.echo(carmen_info(bag, cfg))
        return
    typer.echo(format_info(bag_info(bag, cfg.topics if config else None, cfg.sensor, cfg.slam2d.method)))


SIM_MAX_DURATION_S = 3600.0
SIM_MAX_LAPS = 50
SIM_MAX_RINGS = 128
SIM_MAX_COLUMNS = 4096


def _simulate_staged(out: Path, overwrite: bool, **kwargs):
    """Simulate into a staging folder inside ``out`` and move the set into place once complete:
    an interrupted simulation leaves nothing, an earlier one is replaced only with --overwrite."""
    from lio.output import writers
    from lio.output.folder import ResultStage
    from lio.sim import simulate as sim

    stage = ResultStage(out, writers.SIM_FILES, overwrite, kind="simulate", family=writers.SIM_FAMILY)
    stage.open()
    try:
        res = sim(stage.path, **kwargs)
        if signals.received:  # the KeyboardInterrupt was swallowed inside a library callback
            raise KeyboardInterrupt
    except BaseException:
        stage.discard()
        raise
    stage.commit()
    return type(res)(**{k: (out / Path(v).name if isinstance(v, Path) else v) for k, v in vars(res).items()})


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="output folder for the bag, ground truth and config"),
    profile: str = typer.Option(
        "drive", help="walk | drive | corridor | tunnel | turtlebot-house | turtlebot-world | turtlebot-office"
    ),
    seed: int = typer.Option(0, help="random seed (output is deterministic per seed)"),
    duration: float | None = typer.Option(None, help="seconds to simulate"),
    laps: int | None = typer.Option(None, help="laps of the closed route"),
    format: str = typer.Option("ros1", "--format", help="ros1 | ros2 | mcap"),
    layout: str = typer.Option("velodyne", help="velodyne | ouster | hesai | xyzi"),
    n_scan: int = typer.Option(16, help="LiDAR rings"),
    horizon_scan: int = typer.Option(1800, help="LiDAR columns"),
    six_axis: bool = typer.Option(False, "--six-axis", help="IMU without orientation"),
    imu_rotated: bool = typer.Option(False, "--imu-rotated", help="IMU mounted rotated relative to the LiDAR"),
    no_gps: bool = typer.Option(False, "--no-gps", help="no GPS topic"),
    no_imu: bool = typer.Option(False, "--no-imu", help="no IMU topic (LiDAR only)"),
    rate_hz: float = typer.Option(10.0, "--rate-hz", help="LiDAR scans per second"),
    vfov: tuple[float, float] = typer.Option((-15.0, 15.0), help="vertical field of view, degrees"),
    spin: str = typer.Option("cw", help="cw | ccw, seen from above"),
    imu_clock_offset: float = typer.Option(0.0, help="IMU header stamps this many seconds ahead"),
    vegetation: bool = typer.Option(
        False, "--vegetation", help="leafy trees rays pass through, bushes, hedges, street clutter"
    ),
    traffic: int = typer.Option(0, help="moving cars and pedestrians (and more parked cars)"),
    range_noise: float | None = typer.Option(None, help="range noise sigma, m (default model: 0.02)"),
    dropout: float = typer.Option(0.0, help="share of the returns lost, partly in clusters"),
    mixed_pixels: bool = typer.Option(
        False, "--mixed-pixels", help="returns between foreground and background at edges"
    ),
    imu_noise: str = typer.Option("default", help="low | default | high | consumer"),
    self_returns: bool = typer.Option(False, "--self-returns", help="the sensor sees its own car (or operator)"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an earlier simulation in OUT"),
) -> None:
    """Write a simulated bag with ground truth and a matching config."""
    if profile.startswith("turtlebot"):
        from lio.slam2d import commands

        given_3d = [
            name
            for name, value, default in (
                ("--layout", layout, "velodyne"),
                ("--n-scan", n_scan, 16),
                ("--horizon-scan", horizon_scan, 1800),
                ("--six-axis", six_axis, False),
                ("--imu-rotated", imu_rotated, False),
                ("--no-gps", no_gps, False),
                ("--no-imu", no_imu, False),
                ("--rate-hz", rate_hz, 10.0),
                ("--vfov", tuple(vfov), (-15.0, 15.0)),
                ("--spin", spin, "cw"),
                ("--imu-clock-offset", imu_clock_offset, 0.0),
                ("--vegetation", vegetation, False),
                ("--traffic", traffic, 0),
                ("--range-noise", range_noise, None),
                ("--dropout", dropout, 0.0),
                ("--mixed-pixels", mixed_pixels, False),
                ("--imu-noise", imu_noise, "default"),
                ("--self-returns", self_returns, False),
            )  # fmt: skip
            if value != default
        ]
        if given_3d:
            raise LioError(
                f"{', '.join(given_3d)}: for the 3D profiles (walk, drive, corridor, tunnel) only; the TurtleBot3 "
                "profiles simulate their own LDS laser, wheels and IMU"
            )
        commands.simulate(out, profile, seed, duration, laps, format, overwrite)
        return
    if profile not in ("walk", "drive", "corridor", "tunnel"):
        raise LioError(
            "--profile must be walk, drive, corridor, turtlebot-house, turtlebot-world or turtlebot-office (or tunnel), "
            f"got {validate.shown(profile)}"
        )
    if spin not in ("cw", "ccw"):
        raise LioError(f"--spin must be cw or ccw, got {validate.shown(spin)}")
    validate.number("--rate-hz", rate_hz, lo=1.0, hi=20.0, unit="Hz")
    validate.number("--vfov", vfov[0], lo=-89.0, hi=89.0, unit="deg")
    validate.number("--vfov", vfov[1], lo=-89.0, hi=89.0, unit="deg")
    if not vfov[0] < vfov[1]:
        raise LioError(f"--vfov must be LOWEST HIGHEST with lowest < highest, got {vfov[0]:g} {vfov[1]:g}")
    validate.number("--imu-clock-offset", imu_clock_offset, lo=-3600.0, hi=3600.0, unit="s")
    if format not in ("ros1", "ros2", "mcap"):
        raise LioError(f"--format must be ros1, ros2 or mcap, got {validate.shown(format)}")
    if layout not in ("velodyne", "ouster", "hesai", "xyzi"):
        raise LioError(f"--layout must be velodyne, ouster, hesai or xyzi, got {validate.shown(layout)}")
    validate.number("--seed", seed, lo=0, hi=2**32 - 1, integer=True)
    validate.number("--duration", duration, lo=max(1.0, 2.0 / rate_hz), hi=SIM_MAX_DURATION_S, unit="s")
    validate.number("--laps", laps, lo=1, hi=SIM_MAX_LAPS, integer=True)
    validate.number("--n-scan", n_scan, lo=1, hi=SIM_MAX_RINGS, integer=True)
    validate.number("--horizon-scan", horizon_scan, lo=16, hi=SIM_MAX_COLUMNS, integer=True)
    validate.number("--traffic", traffic, lo=0, hi=200, integer=True)  # agents
    validate.number("--range-noise", range_noise, lo=0.0, hi=1.0, unit="m")
    validate.number("--dropout", dropout, lo=0.0, hi=0.95)
    if imu_noise not in ("low", "default", "high", "consumer"):
        raise LioError(f"--imu-noise must be low, default, high or consumer, got {validate.shown(imu_noise)}")
    if profile == "corridor" and (vegetation or traffic):
        given = ", ".join(n for n, v in (("--vegetation", vegetation), ("--traffic", traffic)) if v)
        raise LioError(f"{given}: for the street profiles (walk, drive, tunnel) only; the corridor is a bare hallway")
    t0 = time.perf_counter()
    res = _simulate_staged(
        out,
        overwrite,
        profile=profile,
        seed=seed,
        duration_s=duration,
        laps=laps,
        fmt=format,
        layout=layout,
        n_scan=n_scan,
        horizon_scan=horizon_scan,
        six_axis=six_axis,
        imu_rotated=imu_rotated,
        gps=not no_gps,
        imu=not no_imu,
        lidar_rate_hz=rate_hz,
        vfov_deg=tuple(vfov),
        spin=spin,
        imu_clock_offset_s=imu_clock_offset,
        vegetation=vegetation,
        traffic=traffic,
        range_noise_m=range_noise,
        dropout=dropout,
        mixed_pixels=mixed_pixels,
        imu_noise=imu_noise,
        self_returns=self_returns,
    )
    typer.echo(
        f"simulated {res.duration_s:.1f} s, {res.length_m:.0f} m ({profile}) in {time.perf_counter() - t0:.1f} s\n"
        f"  bag:          {res.bag_path}\n  ground truth: {res.gt_lidar_tum}\n  config:       {res.config_yaml}\n"
        f"run it with:  lio run {res.bag_path} --config {res.config_yaml} --out {Path(out) / 'run'} "
        f"--gt {res.gt_lidar_tum}"
    )


DEMO_DURATION_S = 60.0  # the town route comes back along its first street after about 50 s


def _demo_data(out: Path, duration_s: float):
    """The demo's simulated drive: reused when an earlier demo made the same one (data, data_2, ...)."""
    from lio.sim import SimResult

    k = 1
    while True:
        folder = out / ("data" if k == 1 else f"data_{k}")
        meta_path = folder / "metadata.json"
        if not folder.exists():
            return _simulate_staged(
                folder, False, profile="drive", seed=0, duration_s=duration_s, fmt="ros1", layout="velodyne"
            )
        try:
            meta = json.loads(meta_path.read_text())
            same = (meta.get("profile"), meta.get("seed"), meta.get("requested_duration_s")) == ("drive", 0, duration_s)
        except (OSError, ValueError, AttributeError):
            same = False
        if same and all((folder / n).exists() for n in ("sim.bag", "gt_lidar.tum", "config.yaml")):
            return SimResult(
                folder / "sim.bag",
                folder / "gt_lidar.tum",
                folder / "gt_imu.tum",
                meta_path,
                folder / "config.yaml",
                float(meta["duration_s"]),
                float(meta["length_m"]),
                int(meta["lidar"]["n_scans"]),
            )
        k += 1


@app.command()
def demo(
    out: Path = typer.Option(Path("demo"), "--out", "-o", help="folder for the demo bag and results"),
    duration: float | None = typer.Option(
        None,
        help="seconds of simulated drive (default 60: back along a street it drove, to close loops; 2D: the whole route)",
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar, errors only"),
    two_d: bool = typer.Option(False, "--2d", help="a TurtleBot3 in a house, mapped by graphslam and gmapping"),
) -> None:
    """Simulate a short drive, map it, and show the error against ground truth."""
    if two_d:
        from lio.slam2d import commands

        commands.demo(out, duration, quiet)
        return
    duration = DEMO_DURATION_S if duration is None else duration
    from lio.config import load_config
    from lio.output import writers
    from lio.pipeline import Pipeline

    validate.number("--duration", duration, lo=5.0, hi=SIM_MAX_DURATION_S, unit="s")
    # A demo run again keeps the earlier results: run, run_2, run_3, ...
    run_dir, k = out / "run", 1
    while run_dir.exists() and any(os.path.lexists(run_dir / n) for n in writers.RESULT_FILES):
        k += 1
        run_dir = out / f"run_{k}"
    typer.echo(f"1/2 simulating a {duration:g} s drive through a town into {out}/ ...")
    res = _demo_data(out, duration)
    cfg, notes = load_config(res.config_yaml)
    _setup_logging(quiet)
    typer.echo(f"2/2 lio run {res.bag_path} --config {res.config_yaml} --out {run_dir} --gt {res.gt_lidar_tum}")
    with _Progress(quiet) as progress:
        result = Pipeline(cfg, progress=progress).run(
            res.bag_path, run_dir, gt_path=res.gt_lidar_tum, notes=notes, config_path=res.config_yaml
        )
    _print_summary(result, quiet=False)
    pngs = sorted(Path(p).name for p in result.files.values() if str(p).endswith(".png"))
    typer.echo(
        f"maps:  {run_dir}/GlobalMap.pcd, CornerMap.pcd, SurfMap.pcd (open with `lio view {run_dir}`)\n"
        f"plots: {run_dir}/{', '.join(pngs)}"
    )
    closed = sum(r.accepted for r in result.loops)
    if closed:
        typer.echo(
            f"loops: {closed} closed where the route drives back along a street it took before; "
            f'red lines between keyframes in {run_dir}/trajectory.png, and report.json\'s "loops"'
        )
    else:
        typer.echo("loops: none closed (a drive this short does not come back to a street it took)")


@app.command()
def compare2d(
    bag: Path = typer.Argument(..., help="a bag whose LiDAR topic is a sensor_msgs/LaserScan, or a CARMEN log"),
    config: Path | None = typer.Option(None, "--config", "-c", help="our YAML (slam2d section)"),
    gt: Path | None = typer.Option(None, "--gt", help="ground truth TUM of the base frame"),
    true_map: Path | None = typer.Option(None, "--true-map", help="the true grid's map.yaml"),
    out: Path = typer.Option(Path("lio_compare2d"), "--out", "-o", help="one folder per method, and the comparison"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace this command's earlier results in --out"),
    methods: str = typer.Option("graphslam,gmapping", help="comma-separated 2D methods"),
    relations: Path | None = typer.Option(
        None, "--relations", help="a relations file (Kümmerle et al. 2009): each method's relation errors in the table"
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar, errors only"),
) -> None:
    """Run the 2D methods on one bag: ATE, loops, map agreement and run time, maps side by side."""
    from lio.slam2d import commands

    cfg, notes = _load(config)
    _setup_logging(quiet)
    commands.compare(bag, cfg, out, gt, true_map, methods, overwrite, quiet, notes, config, relations)


@app.command()
def loops(
    bag: Path = typer.Argument(..., help="a 3D bag (ROS1 .bag file or ROS2 folder)"),
    config: Path | None = typer.Option(None, "--config", "-c", help="our YAML or LIO-SAM's params.yaml"),
    gt: Path | None = typer.Option(None, "--gt", help="ground truth TUM of the LiDAR poses"),
    out: Path = typer.Option(Path("lio_loops"), "--out", "-o", help="one run folder per method, and the summary"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace this command's earlier results in --out"),
    methods: str = typer.Option("radius,scancontext,both", help="comma-separated methods to compare"),
    true_distance: float = typer.Option(10.0, help="true loops join keyframes closer than this (m, ground truth)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar, errors only"),
) -> None:
    """Compare loop-closure methods on one bag: precision, recall, time per query, ATE."""
    from lio.commands.loops import compare_loop_methods

    chosen = [m.strip() for m in methods.split(",") if m.strip()]
    if not chosen:
        raise LioError(
            f"--methods {validate.shown(methods)} names no method; give some of radius, scancontext, "
            "both, none, comma-separated"
        )
    validate.number("--true-distance", true_distance, lo=0.0, lo_open=True, unit="m")
    if not bag.exists():
        raise BagError(f"{bag}: path does not exist; expected a ROS1 .bag file or a ROS2 bag folder")
    cfg, notes = _load(config)
    _setup_logging(quiet)
    table = compare_loop_methods(
        bag,
        cfg,
        out,
        gt_path=gt,
        methods=chosen,
        overwrite=overwrite,
        quiet=quiet,
        true_distance_m=true_distance,
        config_path=config,
    )
    typer.echo(table)


@app.command()
def batch(
    bags: list[Path] = typer.Argument(..., help="ROS1 .bag files or ROS2 bag folders"),
    config: Path | None = typer.Option(None, "--config", "-c", help="our YAML or LIO-SAM's params.yaml"),
    out: Path = typer.Option(Path("lio_batch"), "--out", "-o", help="one result folder per bag in here"),
    jobs: int = typer.Option(2, help="worker processes of the local Dask cluster"),
    scheduler: str | None = typer.Option(None, help="an existing Dask scheduler, e.g. tcp://host:8786"),
    gt: list[Path] | None = typer.Option(None, "--gt", help="ground truth TUM per bag, in the bags' order"),
    overwrite: bool = typer.Option(False, "--overwrite", help="map again bags whose folder holds a complete run"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar, errors only"),
) -> None:
    """Map many bags with one config in parallel (Dask), one folder each, and summary.csv."""
    from lio.commands.batch import SUMMARY_FILE
    from lio.commands.batch import batch as run_batch

    cfg, _ = _load(config)
    _setup_logging(True)  # the workers' progress is the table below, not each run's log

    def done(row, n_done, total):
        if not quiet:
            typer.echo(f"[{n_done}/{total}] {Path(row['bag']).name}: {row['status']}", err=True)

    try:
        rows = run_batch(bags, cfg, out, jobs=jobs, scheduler=scheduler, gts=gt or None, overwrite=overwrite,
                         config_path=str(config) if config else None, on_done=done)  # fmt: skip
    except LioError as exc:
        from lio.commands.batch import BatchError

        if isinstance(exc, (BatchError, Interrupted)) and (out / SUMMARY_FILE).is_file():
            _print_batch(out / SUMMARY_FILE)
        raise
    _print_batch(out / SUMMARY_FILE)
    typer.echo(f"{len(rows)} bags; results and {SUMMARY_FILE} in {out}/")


def _print_batch(summary: Path) -> None:
    import csv

    from rich.console import Console
    from rich.table import Table

    table = Table("bag", "status", "length m", "wall s", "real time", "keyframes", "loops", "ATE m", "rel err %")
    with open(summary, newline="", encoding="utf-8") as f:
        for r in csv.DictReader(f):

            def num(key: str, fmt: str, r=r) -> str:
                return format(float(r[key]), fmt) if r[key] else "-"

            status = r["status"] if r["status"] != "failed" else f"failed: {r['error'][:80]}"
            table.add_row(
                Path(r["bag"]).name, status, num("length_m", ".0f"), num("wall_s", ".1f"),
                num("real_time_factor", ".2f") + ("x" if r["real_time_factor"] else ""),
                r["keyframes"] or "-", r["loops"] or "-", num("ate_rmse_m", ".3f"), num("rel_err_pct", ".2f"),
            )  # fmt: skip
    Console(width=140).print(table)


@app.command()
def tune(
    bags: list[Path] = typer.Argument(..., help="bags every trial maps"),
    config: Path | None = typer.Option(None, "--config", "-c", help="the base config (ours or LIO-SAM's)"),
    out: Path = typer.Option(Path("lio_tune"), "--out", "-o", help="the study folder; a second call continues it"),
    gt: list[Path] | None = typer.Option(
        None, "--gt", help="ground truth TUM per bag, in the bags' order (objective relations: a relations file)"
    ),
    validate_bag: list[Path] | None = typer.Option(
        None, "--validate", help="a bag the search never scores, mapped with the leading trials (repeatable)"
    ),
    validate_gt: list[Path] | None = typer.Option(
        None, "--validate-gt", help="ground truth TUM (or relations file) per --validate bag, in their order"
    ),
    validate_top: int = typer.Option(3, help="how many leading trials are validated"),
    space: Path | None = typer.Option(
        None,
        help="YAML of config keys, each with \\[low, high] or {low, high, log}; default: docs/TUNING.md's list "
        "(for 2D bags, the 2D method's)",
    ),
    trials: int = typer.Option(50, help="trials to run in this call (a resumed study adds them)"),
    jobs: int = typer.Option(2, help="worker processes of the local Dask cluster; trials run this many at a time"),
    objective: str = typer.Option(
        "ate",
        help="ate | rpe (need --gt) | gps (RMS to the fixes) | map (map sharpness, no reference) | relations "
        "(2D logs, --gt a relations file); add ',time' for a Pareto front of error and wall time",
    ),
    study: str = typer.Option("lio-tune", help="study name: the same name continues it"),
    storage: str | None = typer.Option(
        None, help="Optuna storage URL (sqlite:///FILE, postgresql://...) or journal:FILE; default: study.db in --out"
    ),
    scheduler: str | None = typer.Option(None, help="an existing Dask scheduler, e.g. tcp://host:8786"),
    trial_timeout: float | None = typer.Option(None, help="seconds a bag's run may take; past it the trial fails"),
    overwrite: bool = typer.Option(False, "--overwrite", help="start afresh: replace the study and results in --out"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar, errors only"),
) -> None:
    """Search config values with Optuna (TPE); trials run as tasks on Dask."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from lio.commands import tune as tuning

    cfg, _ = _load(config)
    params = tuning.load_space(space)
    _setup_logging(True)
    bar = Progress(
        TextColumn("[bold]tuning"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeRemainingColumn(),
        disable=quiet,
    )

    def report(trial, st):
        best = tuning.best_trial(st)
        best_text = f"best {best.values[0]:.4g} (trial {best.number})" if best is not None else "no trial complete yet"
        if trial.values is not None:
            state = ", ".join(f"{v:.4g}" for v in trial.values)
        else:
            why = trial.user_attrs.get("error") or trial.user_attrs.get("pruned", "")
            state = f"{trial.state.name.lower()} ({why[:60]})"
        if not quiet:
            bar.console.print(f"trial {trial.number}: {state}", style="dim")
        bar.update(task, advance=1, info=best_text)

    try:
        with bar:
            task = bar.add_task("trials", total=trials, info="")
            st = tuning.tune(
                bags, cfg, out, gts=gt or None, space=params, trials=trials, jobs=jobs, objective=objective,
                study_name=study, storage=storage, scheduler=scheduler, trial_timeout_s=trial_timeout,
                validate_bags=validate_bag or None, validate_gts=validate_gt or None, validate_top=validate_top,
                overwrite=overwrite, config_path=config, space_path=space, on_trial=report,
            )  # fmt: skip
    except Interrupted as exc:
        if getattr(exc, "study", None) is not None:
            typer.echo(tuning.summary(exc.study, cfg))
        raise
    typer.echo(tuning.summary(st, cfg))
    if tuning.best_trial(st) is None:
        raise LioError(f"no trial of study '{study}' completed: the reasons are in {out / 'trials.csv'}")
    typer.echo(f"best.yaml, best_params.yaml, trials.csv and plots in {out}/")


@app.command("eval")
def eval_cmd(
    gt: Path | None = typer.Argument(
        None, help="ground truth TUM (with --relations: the run folder or poses to score)"
    ),
    est: Path | None = typer.Argument(None, help="estimate TUM"),
    relations: Path | None = typer.Option(
        None, "--relations", help="a relations file (t1 t2 x y z roll pitch yaw, Kümmerle et al. 2009) to score against"
    ),
    align: str = typer.Option("se3", help="se3 | sim3 | origin | none"),
    segment: list[float] | None = typer.Option(
        None, "--segment", help="RPE segment length in metres (repeat for several; default 100)"
    ),
    plot: Path | None = typer.Option(None, "--plot", help="PNG of the aligned trajectories"),
    json_out: Path | None = typer.Option(None, "--json", help="write the metrics as JSON"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace existing --plot / --json files"),
) -> None:
    """Score a trajectory against ground truth with evo (ATE and relative error), or against
    the relations of a classic 2D log with --relations."""
    from lio.output.evaluation import evaluate, format_metrics, load_tum

    if relations is not None:
        _eval_relations(relations, gt, est, plot, json_out, overwrite)
        return
    if gt is None or est is None:
        raise LioError("lio eval GT EST: give the ground truth and the estimate (or --relations FILE RUN)")
    if align not in ("se3", "sim3", "origin", "none"):
        raise LioError(f"--align must be se3, sim3, origin or none, got {validate.shown(align)}")
    for s_m in segment or []:
        validate.number("--segment", s_m, lo=0.01, hi=1e7, unit="m")
    validate.not_an_input({"--plot": plot, "--json": json_out}, {"the ground truth": gt, "the estimate": est})
    validate.output_file("--plot", plot, overwrite, image=True)
    validate.output_file("--json", json_out, overwrite)
    gt_traj, est_traj = load_tum(gt, "ground truth"), load_tum(est, "estimate")
    metrics = evaluate(gt_traj, est_traj, align=align, segment_lengths_m=tuple(segment) if segment else (100.0,))
    typer.echo(format_metrics(metrics))
    if plot is not None:
        from lio.output.evaluation import plot_errors

        plot_errors(plot, gt_traj, est_traj, metrics, title_suffix=f"{est.name} vs {gt.name}")
        typer.echo(f"plot: {plot}")
    if json_out is not None:
        from lio.output.writers import write_report

        write_report(json_out, metrics)
        typer.echo(f"metrics: {json_out}")


def _eval_relations(relations: Path, run: Path | None, extra: Path | None, plot, json_out, overwrite) -> None:
    from lio.io.trajfile import read_tum
    from lio.output.relations import format_relations, read_relations, relation_errors

    if run is None or extra is not None:
        raise LioError("lio eval --relations FILE RUN: give one run folder (or its poses.tum), not two paths")
    if plot is not None:
        raise LioError("--plot is for ATE against a ground truth; --relations prints its table (and --json)")
    poses_path = run / "poses.tum" if run.is_dir() else run
    if not poses_path.is_file():
        raise LioError(f"{run}: neither a poses file nor a run folder with poses.tum")
    validate.not_an_input({"--json": json_out}, {"the relations": relations, "the estimate": poses_path})
    validate.output_file("--json", json_out, overwrite)
    rel = read_relations(relations)
    stamps_ns, poses = read_tum(poses_path)
    metrics = relation_errors(rel, stamps_ns, poses)
    if metrics["used"] == 0:
        raise LioError(
            f"none of the {metrics['relations']} relations of {relations} has both its times in {poses_path} "
            f"(within {metrics['max_diff_s'] * 1e3:g} ms): is it the same log, stamped by ipc_timestamp?"
        )
    typer.echo(format_relations(metrics))
    if json_out is not None:
        from lio.output.writers import write_report

        write_report(json_out, metrics)
        typer.echo(f"metrics: {json_out}")


@app.command()
def plot(out_dir: Path = typer.Argument(..., help="a folder written by lio run")) -> None:
    """Redraw the plots of a finished run from its files."""
    from lio.commands.plot import replot

    for p in replot(out_dir):
        typer.echo(p)


@app.command()
def view(
    out_dir: Path = typer.Argument(..., help="a folder written by lio run"),
    map_name: str = typer.Option("GlobalMap.pcd", "--map", help="which PCD to show"),
    image: Path | None = typer.Option(None, help="render to this PNG instead of opening a window"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --image file"),
) -> None:
    """Open the map in an Open3D window, or render an image when there is no display."""
    from lio.commands.view import view_map

    validate.not_an_input({"--image": image}, {"the map": out_dir / map_name})
    validate.output_file("--image", image, overwrite, image=True)
    typer.echo(view_map(out_dir, map_name, image, overwrite))


@config_app.command("show")
def config_show(config: Path | None = typer.Option(None, "--config", "-c")) -> None:
    """Print the effective config (defaults when no file is given)."""
    cfg, notes = _load(config)
    for n in notes:
        typer.echo(f"# note: {n}")
    typer.echo(cfg.to_yaml(), nl=False)


@config_app.command("convert")
def config_convert(
    params: Path = typer.Argument(..., help="LIO-SAM params.yaml"),
    out: Path | None = typer.Option(None, "--out", "-o", help="write here instead of stdout"),
    overwrite: bool = typer.Option(False, "--overwrite", help="replace an existing --out file"),
) -> None:
    """Convert LIO-SAM's params.yaml into our native YAML."""
    validate.not_an_input({"--out": out}, {"the params file": params})
    validate.output_file("--out", out, overwrite)
    cfg, notes = _load(params)
    text = "".join(f"# note: {n}\n" for n in notes) + f"# converted from {params}\n" + cfg.to_yaml()
    if out is None:
        typer.echo(text, nl=False)
        return
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise OutputError(f"--out {out} cannot be written ({exc.strerror or exc})") from None
    typer.echo(f"wrote {out}")


# --- exit codes ------------------------------------------------------------------------------


def _interrupted(signum: int) -> int:
    typer.echo(f"lio: interrupted by {signal.Signals(signum).name}", err=True)
    return 128 + signum


def main(argv: list[str] | None = None, install_handlers: bool = True) -> int:
    if install_handlers:
        signals.install()
    _signals_received = signals.received
    try:
        rc = app(args=argv, prog_name="lio", standalone_mode=False)
    except Interrupted as err:
        typer.echo(f"lio: {err}", err=True)
        return err.exit_code
    except LioError as err:
        if _signals_received:  # e.g. a bag read cut short by Ctrl-C
            return _interrupted(_signals_received[0])
        typer.echo(f"lio: error: {err}", err=True)
        return err.exit_code
    except typer.Exit as e:
        return _interrupted(_signals_received[0]) if _signals_received else e.exit_code
    except typer.Abort:
        return _interrupted(_signals_received[0] if _signals_received else signal.SIGINT)
    except typer.TyperException as err:  # usage errors (typer vendors its own click)
        command = getattr(getattr(err, "ctx", None), "command_path", None)
        hint = f" (see `{command} --help`)" if command else ""
        message = err.format_message() if hasattr(err, "format_message") else str(err)
        if message.strip():  # empty after no_args_is_help, which has printed the help already
            typer.echo(f"lio: error: {' '.join(message.split())}{hint}", err=True)
        return int(getattr(err, "exit_code", 2))
    except BaseException as exc:  # noqa: BLE001 - the last line of defence: no traceback for users
        if _signals_received or isinstance(exc, KeyboardInterrupt):
            # A signal during start-up can surface as another error (an import that failed half-way).
            return _interrupted(_signals_received[0] if _signals_received else signal.SIGINT)
        if isinstance(exc, SystemExit):
            return int(exc.code or 0) if isinstance(exc.code, int) or exc.code is None else 1
        if os.environ.get("LIO_DEBUG"):
            raise
        typer.echo(
            f"lio: internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:300]} "
            "(a bug; please report it with the command line; LIO_DEBUG=1 shows the traceback)",
            err=True,
        )
        return 1
    if _signals_received:
        return _interrupted(_signals_received[0])
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    signals.entry()
