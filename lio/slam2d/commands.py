"""The 2D side of the ``lio`` command: run on a LaserScan bag, compare2d, simulate and demo --2d.

Kept out of lio/commands/cli.py so a 3D run never imports it; the CLI's typer functions call these.
"""

from __future__ import annotations

import json
import logging
import signal
import time
from pathlib import Path

import numpy as np
import typer

from lio.commands import validate
from lio.config import Config, load_config
from lio.errors import Interrupted, LioError
from lio.output import folder as outputs
from lio.output import writers
from lio.slam2d.run2d import RESULT_FILES_2D, run_2d

log = logging.getLogger("lio")

METHODS = ("graphslam", "gmapping")
COMPARE_FILES = ("comparison.png", "comparison.json", "timing.json")
SIM2D_NAMES = writers.SIM_FILES_2D


class ScanProgress:
    """A progress bar over the scans of a 2D run (started on the first update)."""

    def __init__(self, quiet: bool, label: str = "mapping"):
        self.quiet, self.label, self.bar, self.t0 = quiet, label, None, time.perf_counter()

    def __call__(self, k: int, n: int) -> None:
        if self.quiet or k % 25:
            return
        if self.bar is None:
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            self.bar = Progress(
                TextColumn(f"[bold]{self.label}"), BarColumn(), TextColumn("{task.fields[info]}"), TimeRemainingColumn()
            )
            self.bar.__enter__()
            self.task = self.bar.add_task("run", total=n, info="")
        rate = k / max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(self.task, completed=k, info=f"{k}/{n} scans, {rate:.0f} scans/s")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=self.bar.tasks[0].total)
            self.bar.__exit__(None, None, None)
            self.bar = None


def summary_lines(result) -> list[str]:
    r, t = result.report, result.timing
    unit = "keyframes" if r["method"] == "graphslam" else "filter updates"
    n_units = r.get("keyframes", r.get("filter_updates", 0))
    lines = [
        f"mapped {r['scans']['estimated']} of {r['scans']['read']} scans with {r['method']} ({n_units} {unit}, "
        f"{r['loops_accepted']} loops closed) in {t['wall_time_s']:.1f} s, {t['real_time_factor']:.1f}x real time"
    ]
    if r["scans"]["skipped"]:
        lines.append("skipped: " + ", ".join(f"{k} {v}" for k, v in r["scans"]["skipped"].items()))
    ev = r.get("evaluation")
    if ev:
        odo = r.get("odometry_evaluation")
        lines.append(
            f"vs ground truth: ATE RMSE {ev['ate_rmse_m']:.3f} m"
            + (f" (raw wheel odometry {odo['ate_rmse_m']:.3f} m)" if odo else "")
        )
    agree = r.get("map_agreement")
    if agree:
        lines.append(
            f"map vs true grid: occupied-cell F1 {agree['f1']:.3f} at {agree['tolerance_m'] * 100:g} cm "
            f"(precision {agree['precision']:.3f}, recall {agree['recall']:.3f})"
        )
    lines += [f"warning: {w}" for w in r["warnings"][:10]]
    if result.out_dir is not None:
        shown = [n for n in ("map.pgm", "map.yaml", "poses.tum", "report.json", "map.png") if n in result.files]
        lines.append(f"results in {result.out_dir}/ ({', '.join(shown)}, ...; {len(result.files)} files)")
    return lines


def run(bag: Path, cfg: Config, out: Path, quiet: bool, **kwargs):
    """`lio run` on a LaserScan bag."""
    progress = ScanProgress(quiet)
    try:
        result = run_2d(bag, out, cfg, progress=progress, **kwargs)
    finally:
        progress.close()
    lines = summary_lines(result)
    for line in lines:
        log.info(line)
    if not quiet:
        typer.echo("\n".join(lines))
    return result


def _check_methods(methods: str) -> list[str]:
    chosen = [m.strip() for m in methods.split(",") if m.strip()]
    bad = [m for m in chosen if m not in METHODS]
    if bad or not chosen:
        raise LioError(f"--methods takes a comma-separated list of {', '.join(METHODS)}, got {validate.shown(methods)}")
    return list(dict.fromkeys(chosen))


def compare(
    bag, cfg: Config, out: Path, gt, true_map, methods: str, overwrite: bool, quiet: bool, notes, config_path,
    relations=None,
):  # fmt: skip
    """Every method on one bag, into out/<method>/, then a table and the maps side by side;
    with ``relations`` (a relations file), each method's relations metric in the table."""
    chosen = _check_methods(methods)
    relation_rows = None
    if relations is not None:
        from lio.output.relations import read_relations

        relation_rows = read_relations(relations)  # checked before anything runs
    if not Path(bag).exists():
        raise LioError(f"{bag}: path does not exist; expected a ROS1 .bag file or a ROS2 bag folder")
    for path, what in ((gt, "--gt"), (true_map, "--true-map")):
        if path is not None and not Path(path).is_file():
            raise LioError(f"{what} {path}: no such file")
    validate.out_not_in_bag(out, Path(bag))
    outputs.check_folder(out, COMPARE_FILES, overwrite, kind="compare2d")
    for m in chosen:
        outputs.check_folder(out / m, RESULT_FILES_2D, overwrite)
        validate.not_an_output(
            {"--gt": gt, "--true-map": true_map, "--config": config_path, "the bag": bag, "--relations": relations},
            out / m,
            RESULT_FILES_2D,
        )
    validate.not_an_output(
        {"--gt": gt, "--true-map": true_map, "--config": config_path, "the bag": bag}, out, COMPARE_FILES
    )
    if "gmapping" in chosen:  # what gmapping needs is checked before any method writes its folder
        _check_gmapping(bag, cfg)
    results = {}
    made = {m: not (out / m).exists() for m in chosen}
    created_out = not Path(out).exists()
    try:
        for m in chosen:
            progress = ScanProgress(quiet, m)
            try:
                results[m] = run_2d(
                    bag, out / m, cfg, gt_path=gt, true_map=true_map, overwrite=overwrite, notes=notes,
                    config_path=config_path, method=m, progress=progress,
                )  # fmt: skip
            finally:
                progress.close()
    except Interrupted as exc:  # stopped by the user: what was mapped is kept, as lio run keeps it
        done = [f"{out / m}/" for m in results]
        raise Interrupted(f"{exc}" + (f"; finished before it: {', '.join(done)}" if done else ""), exc.signum) from None
    except KeyboardInterrupt:  # between two methods
        from lio.runtime import signals

        signum = signals.received[-1] if signals.received else 2
        done = ", ".join(f"{out / m}/" for m in results) or "none"
        raise Interrupted(f"interrupted by {signal.Signals(signum).name}; methods finished: {done}", signum) from None
    except BaseException:
        # A comparison that failed half-way leaves no half: the methods this call mapped go.
        for m in results:
            outputs.remove_owned(out / m, "run", writers.RUN_FAMILY)
            for leftover in (out / m / outputs.manifest_path(out / m, "run").name,):
                Path(leftover).unlink(missing_ok=True)
            if made[m] and (out / m).is_dir() and not any((out / m).iterdir()):
                (out / m).rmdir()
        if created_out and Path(out).is_dir() and not any(Path(out).iterdir()):
            Path(out).rmdir()
        raise
    rows = comparison_rows(results)
    if relation_rows is not None:
        _add_relations(rows, results, relation_rows)
    table = format_table(rows)
    stage = outputs.ResultStage(out, COMPARE_FILES, overwrite, kind="compare2d")
    path = stage.open()
    try:
        from lio.slam2d import plots2d
        from lio.slam2d.run2d import _gt_in_map

        first = next(iter(results.values()))
        gt_map = _gt_in_map(gt, first.stamps_ns) if gt is not None else None
        plots2d.plot_comparison(path / "comparison.png", results, gt_map)
        # Wall-clock times go to timing.json, so that a rerun writes the same comparison.json.
        timed = ("run_time_s", "real_time_factor")
        writers.write_json(
            path / "comparison.json",
            {"bag": str(bag), "rows": [{k: v for k, v in r.items() if k not in timed} for r in rows]},
        )
        writers.write_json(path / "timing.json", {r["method"]: {k: r.get(k) for k in timed} for r in rows})
        stage.commit()
    except BaseException:
        stage.discard()
        raise
    if not quiet:
        typer.echo(table)
        typer.echo(
            f"maps side by side: {out / 'comparison.png'}; per method: " + ", ".join(f"{out / m}/" for m in chosen)
        )
    return rows


def _check_gmapping(bag, cfg: Config) -> None:
    from lio.slam2d.bag2d import read_inputs
    from lio.slam2d.gmapping import map_spec, needs_odometry
    from lio.slam2d.motion import chain, scan_increments
    from lio.slam2d.run2d import usable_range_m

    inputs = read_inputs(bag, cfg.topics)
    inc = scan_increments(inputs)
    if inc is None or not inputs.has_odometry:
        raise needs_odometry(inputs.bag_path)
    map_spec(inputs, chain(inc), cfg.slam2d, usable_range_m(inputs, cfg))


def comparison_rows(results: dict) -> list[dict]:
    rows = []
    first = next(iter(results.values()))
    odo = first.report.get("odometry_evaluation")
    if odo is not None:
        rows.append({"method": "wheel odometry", "ate_rmse_m": odo["ate_rmse_m"], "loops": None, "map_f1": None})
    for m, res in results.items():
        r = res.report
        rows.append(
            {
                "method": m,
                "ate_rmse_m": r.get("evaluation", {}).get("ate_rmse_m"),
                "loops": r["loops_accepted"],
                "map_f1": r.get("map_agreement", {}).get("f1"),
                "map_precision": r.get("map_agreement", {}).get("precision"),
                "map_recall": r.get("map_agreement", {}).get("recall"),
                "run_time_s": res.timing["wall_time_s"],
                "real_time_factor": res.timing["real_time_factor"],
            }
        )
    return rows


def _add_relations(rows: list[dict], results: dict, relations) -> None:
    """Each row's relations metric (lio.output.relations): the methods' poses, and the wheel
    odometry (a row of its own when there is no --gt row for it)."""
    from lio.output.relations import relation_errors

    first = next(iter(results.values()))
    by_method = {
        m: (res.stamps_ns[: len(res.estimate.T_map_base)], _as_T(res.estimate.T_map_base)) for m, res in results.items()
    }
    if first.odometry is not None and len(first.odometry):
        by_method["wheel odometry"] = (first.stamps_ns[: len(first.odometry)], _as_T(first.odometry))
        if not any(r["method"] == "wheel odometry" for r in rows):
            rows.insert(0, {"method": "wheel odometry", "ate_rmse_m": None, "loops": None, "map_f1": None})
    for r in rows:
        if r["method"] in by_method:
            stamps, T = by_method[r["method"]]
            r["relations"] = relation_errors(relations, stamps, T)


def _as_T(planar) -> np.ndarray:
    planar = np.asarray(planar, dtype=float)
    T = np.tile(np.eye(4), (len(planar), 1, 1))
    c, s = np.cos(planar[:, 2]), np.sin(planar[:, 2])
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = planar[:, 0], planar[:, 1]
    return T


def format_table(rows: list[dict]) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    with_rel = any("relations" in r for r in rows)
    head = f"{'method':<16}{'ATE (m)':>10}{'loops':>7}{'map F1':>9}{'run (s)':>10}{'x real time':>13}"
    if with_rel:
        head += f"{'relations: trans. (m)':>26}{'rot. (deg)':>16}{'used':>11}"
    lines = [head]
    for r in rows:
        line = (
            f"{r['method']:<16}{f(r['ate_rmse_m'], '.3f'):>10}{f(r['loops'], 'd'):>7}{f(r['map_f1'], '.3f'):>9}"
            f"{f(r.get('run_time_s'), '.1f'):>10}{f(r.get('real_time_factor'), '.1f'):>13}"
        )
        rel = r.get("relations")
        if with_rel and rel is not None and rel["used"]:
            t, a = rel["translation_m"], rel["rotation_deg"]
            line += f"{t['mean']:>17.3f} ± {t['std']:.3f}{a['mean']:>9.2f} ± {a['std']:.2f}"
            line += f"{rel['used']:>6}/{rel['relations']}"
        elif with_rel:
            line += f"{'-':>26}{'-':>16}{'-':>11}"
        lines.append(line)
    return "\n".join(lines)


def simulate(out: Path, profile: str, seed: int, duration, laps, fmt: str, overwrite: bool):
    """`lio simulate --profile turtlebot-house | turtlebot-world | turtlebot-office`."""
    from lio.sim.turtlebot import PROFILES_2D

    if profile not in PROFILES_2D:
        raise LioError(f"--profile must be one of {', '.join(PROFILES_2D)} for 2D, got {validate.shown(profile)}")
    if fmt != "ros1":
        raise LioError("--format: the 2D simulator writes ROS1 bags only; leave --format at ros1")
    validate.number("--seed", seed, lo=0, hi=2**32 - 1, integer=True)
    validate.number("--duration", duration, lo=1.0, hi=3600.0, unit="s")  # at least a few scans of 5 Hz
    validate.number("--laps", laps, lo=1, hi=50, integer=True)
    t0 = time.perf_counter()
    res = simulate_staged(out, overwrite, profile=profile, seed=seed, duration_s=duration, laps=laps)
    typer.echo(
        f"simulated {res.duration_s:.1f} s, {res.length_m:.0f} m ({profile}) in {time.perf_counter() - t0:.1f} s\n"
        f"  bag:          {res.bag_path}\n  ground truth: {res.gt_tum}\n  true grid:    {res.true_map_yaml}\n"
        f"  config:       {res.config_yaml}\n"
        f"run it with:  lio run {res.bag_path} --config {res.config_yaml} --out {Path(out) / 'run'} "
        f"--gt {res.gt_tum} --true-map {res.true_map_yaml}\n"
        f"or compare:   lio compare2d {res.bag_path} --config {res.config_yaml} --gt {res.gt_tum} "
        f"--true-map {res.true_map_yaml} --out {Path(out) / 'compare'}"
    )
    return res


def simulate_staged(out: Path, overwrite: bool, **kwargs):
    """Simulate into a staging folder and move the set into place once complete."""
    from lio.sim.turtlebot import simulate_2d

    stage = outputs.ResultStage(out, SIM2D_NAMES, overwrite, kind="simulate", family=writers.SIM_FAMILY)
    stage.open()
    try:
        res = simulate_2d(stage.path, **kwargs)
    except BaseException:
        stage.discard()
        raise
    stage.commit()
    return type(res)(**{k: (Path(out) / Path(v).name if isinstance(v, Path) else v) for k, v in vars(res).items()})


def _demo_data(out: Path, duration_s: float | None):
    """The 2D demo's house route: reused when an earlier demo made the same one."""
    from lio.sim.turtlebot import Sim2DResult

    k = 1
    while True:
        folder = out / ("data2d" if k == 1 else f"data2d_{k}")
        if not folder.exists():
            return simulate_staged(folder, False, profile="turtlebot-house", seed=0, duration_s=duration_s)
        try:
            meta = json.loads((folder / "metadata.json").read_text())
            same = (meta.get("profile"), meta.get("seed"), meta.get("requested_duration_s")) == (
                "turtlebot-house",
                0,
                duration_s,
            )
        except (OSError, ValueError, AttributeError):
            same = False
        if same and all((folder / n).exists() for n in SIM2D_NAMES):
            return Sim2DResult(
                folder / "sim.bag",
                folder / "gt_base.tum",
                folder / "true_map.yaml",
                folder / "metadata.json",
                folder / "config.yaml",
                float(meta["duration_s"]),
                float(meta["length_m"]),
                int(meta["n_scans"]),
            )
        k += 1


def demo(out: Path, duration_s: float | None, quiet: bool) -> None:
    """`lio demo --2d`: a TurtleBot3 house route mapped by both methods, compared with the truth."""
    if duration_s is not None:
        validate.number("--duration", duration_s, lo=10.0, hi=3600.0, unit="s")
    run_dir, k = out / "compare2d", 1
    while run_dir.exists() and any((run_dir / n).exists() for n in COMPARE_FILES + METHODS):
        k += 1
        run_dir = out / f"compare2d_{k}"
    what = "the whole house route" if duration_s is None else f"{duration_s:g} s of the house route"
    typer.echo(f"1/2 simulating a TurtleBot3 driving {what} into {out}/ ...")
    res = _demo_data(out, duration_s)
    cfg, notes = load_config(res.config_yaml)
    typer.echo(
        f"2/2 lio compare2d {res.bag_path} --config {res.config_yaml} --gt {res.gt_tum} "
        f"--true-map {res.true_map_yaml} --out {run_dir}"
    )
    compare(res.bag_path, cfg, run_dir, res.gt_tum, res.true_map_yaml, ",".join(METHODS), False, quiet, notes,
            res.config_yaml)  # fmt: skip
    typer.echo(f"maps: {run_dir}/graphslam/map.pgm, {run_dir}/gmapping/map.pgm (ROS map_server format)")
