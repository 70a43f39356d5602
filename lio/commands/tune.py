"""``lio tune``: search a config space with Optuna, trials running as tasks on Dask distributed.

A trial is one config: the base config with the sampled values set. It maps every bag given
(each bag one Dask task) and scores the run:

- ``ate`` / ``rpe``: against each bag's ground truth (``--gt``, one per bag), scored with evo
  (ATE RMSE in m; relative translation error in % over 100 m segments);
- ``gps``: the horizontal RMS between the trajectory and the GPS fixes the run accepted (m);
- ``map``: no reference at all: the mean plane variance of the keyframes' whole scans at the
  optimised poses (``lio.output.map_quality``), a map-sharpness score that feature and leaf
  settings do not move, only the poses. With ``--gt`` beside it, the summary gives how far
  it ranked the trials as ATE does (Spearman's rho);
- ``relations``: 2D logs (CARMEN, LaserScan bags) against relations files (``--gt``, one per
  bag; Kümmerle et al. 2009): the mean translational error of the relations, m;
- ``time``, beside one of those (``ate,time``): the run's wall time (s). Two objectives make
  the study multi-objective: its answer is a Pareto front of error against time.

2D bags (LaserScan, or CARMEN logs) are tuned alike, with ``ate`` or ``relations``; without
``--space`` the search is over the 2D method's own keys (``tune_space.DEFAULT_SPACE_2D``).

The trial's value is the mean over its bags (lower is better); every score that can be
computed cheaply is kept with the trial (``trials.csv``). With several bags, a trial whose
first bags already score worse than the median trial is pruned (single objective). A trial
whose run raises, maps nothing, diverges (``divergence``) or passes ``trial_timeout_s`` is
recorded as failed with its reason, and the study goes on.

Validation bags (``validate``): after each round, the leading trials on the tuning bags
(``validate_top`` of them, and trial 0) are also mapped on bags the search never scores, and
``best.yaml`` is the trial with the best validation score.

The study lives in Optuna storage (``lio.commands.tune_storage``): ``study.db`` in ``--out`` by
default, so a second call continues it. The sampler of trial n is TPE seeded with n: a study
is deterministic, and a resumed one samples as if it had never stopped (with ``jobs`` 1; with
more, each round's trials see the trials finished before the round).

Output in ``--out`` (``lio.commands.tune_results``): ``best.yaml`` (native), ``best_params.yaml``
(LIO-SAM's params.yaml), ``trials.csv``, ``history.png``, ``importances.png`` and
(multi-objective) ``pareto.png``, and each trial's ``poses.tum``, ``report.json`` and
``run.log`` per bag under ``trials/``. The folder follows the rules of every result folder
(``lio.output.folder``): files of the user's are never replaced; ``overwrite`` starts afresh.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lio.commands import cluster, validate
from lio.commands.tune_results import SUMMARY_FILES, best_trial, objectives_of, summary, validation_of, write_outputs
from lio.commands.tune_space import (
    DEFAULT_SPACE,
    Param,
    apply,
    clip,
    default_space,
    load_space,
    parse_space,
    suggest,
    to_liosam_params,
)
from lio.commands.tune_storage import (
    STUDY_FILE,
    StudyLock,
    check_storage,
    open_storage,
    owner,
    storage_path,
    take_over_running,
)
from lio.config import Config
from lio.errors import Cancelled, ConfigError, Interrupted, LioError
from lio.io.bag import bag_kind
from lio.output import folder, writers
from lio.runtime import signals

__all__ = [
    "tune",
    "parse_space",
    "load_space",
    "to_liosam_params",
    "summary",
    "best_trial",
    "parse_objectives",
    "divergence",
    "DEFAULT_SPACE",
]

DEFAULT_STUDY = "lio-tune"
OBJECTIVES = ("ate", "rpe", "gps", "map", "relations")
OBJECTIVES_2D = ("ate", "relations")  # what a 2D run can be scored by
TIME = "time"  # the run's wall time, only beside an error objective
SEED = 0
# Pruning (single objective, several bags): trials are compared once this many have finished.
PRUNER_STARTUP_TRIALS = 4
VALIDATE_TOP = 3
TRIAL_DIR = "trials"
OUT_NAMES = (*SUMMARY_FILES, TRIAL_DIR, STUDY_FILE)
STOP_WAIT_S = 30.0


class TrialTimeout(LioError):
    """A trial's run passed --trial-timeout."""


def _deadline(timeout_s: float | None, where):
    """A progress callback that stops the run once it has taken ``timeout_s``; ``where(*args)``
    says how far it got, from the callback's arguments (``_bag_position`` for lio.pipeline's,
    ``_scan_position`` for lio.slam2d's)."""
    if timeout_s is None:
        return None
    t0 = time.perf_counter()

    def check(*args) -> None:
        if time.perf_counter() - t0 > timeout_s:
            raise TrialTimeout(f"passed --trial-timeout {timeout_s:g} s at {where(*args)}")

    return check


def _bag_position(bag_t_s, bag_start_s, bag_end_s, info) -> str:
    return f"bag time {bag_t_s - bag_start_s:.1f} s"


def _scan_position(k: int, n: int) -> str:
    return f"scan {k} of {n}"


def parse_objectives(objective: str | list[str] | tuple[str, ...]) -> list[str]:
    """``ate`` or ``ate,time`` (a list works too): one error objective, optionally with time."""
    names = [o.strip() for o in objective.split(",")] if isinstance(objective, str) else [str(o) for o in objective]
    errors = [o for o in names if o in OBJECTIVES]
    ok = names and len(errors) == 1 and names[0] in OBJECTIVES and set(names[1:]) <= {TIME} and len(names) <= 2
    if not ok:
        raise ConfigError(
            f"--objective must be one of {', '.join(OBJECTIVES)}, optionally followed by ',time' for a "
            f"Pareto front of error and wall time; got {validate.shown(objective)}"
        )
    return names


# --- one bag of one trial (a Dask task) ------------------------------------------------------


def score_run(result, gt: str | None, poses_tum: Path, wanted: set[str]) -> dict[str, float | None]:
    """The scores of one run: time, gps, and with ``gt`` ate and rpe; the map scores (mean plane
    variance, m², and mean map entropy) only when ``wanted``, as they cost a pass over the
    keyframes' whole scans."""
    agreement = result.report["gps"].get("agreement") or {}
    scores = {
        "time": float(result.timing["wall_time_s"]),
        "map": None,
        "map_entropy": None,
        "gps": agreement.get("horizontal_rms_m"),
        "ate": None,
        "rpe": None,
    }
    if "map" in wanted:
        from lio.output.map_quality import map_sharpness, scan_map

        sharp = map_sharpness(scan_map(result) if result.saved_scans else result.global_map[0])
        scores["map"], scores["map_entropy"] = sharp["mean_plane_variance_m2"], sharp["mean_map_entropy"]
    if gt is not None:
        from lio.output.evaluation import evaluate

        e = evaluate(gt, poses_tum)
        scores["ate"] = e["ate_rmse_m"]
        rpe = next((p for p in e.get("rpe", []) if p.get("trans_pct") is not None), None)
        scores["rpe"] = rpe["trans_pct"] if rpe is not None else None
    return scores


# A run whose registration failed on more than this share of the scans it tried has lost track
# of the map (the scans are skipped and the IMU carries the pose): the trial failed.
DIVERGED_FAILED_SHARE = 0.1


def divergence(report: dict) -> str | None:
    """Why a run counts as diverged, from its report; None when it did not."""
    scans = report.get("scans", {})
    failed = sum(n for reason, n in scans.get("skipped", {}).items() if reason.startswith("registration_failed"))
    tried = scans.get("mapped", 0) + failed
    if tried and failed > DIVERGED_FAILED_SHARE * tried:
        return f"diverged: scan-to-map registration failed on {failed} of {tried} scans"
    return None


_MISSING = {
    "gps": "objective gps: the run has no GPS agreement (no GPS, or it could not be fitted)",
    "rpe": "objective rpe: the trajectory is shorter than one 100 m segment; use ate",
    "map": "objective map: no map point has enough neighbours to score the map",
    "ate": "objective ate: no ground truth",
    "relations": "objective relations: no relation of the file falls within the run (check the --gt file and bag)",
}


def score_bag(
    bag: str,
    gt: str | None,
    cfg: Config,
    out: str,
    objectives: list[str],
    timeout_s: float | None = None,
    stop: str | None = None,
    threads: int | None = None,
    kind: str = "3d",
) -> dict:
    """Map one bag with ``cfg`` and score it (runs on a Dask worker): {"values": [per
    objective], "scores": {...}} or {"error": str}. The run's log goes to ``out/run.log``.
    ``kind`` "2d": a LaserScan bag or CARMEN log, mapped by lio.slam2d."""
    from lio.runtime.run_control import RunLog

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        with RunLog(out_dir / writers.RUN_LOG_FILE):
            run = _scores_2d if kind == "2d" else _scores_3d
            scores = run(bag, gt, cfg, out_dir, objectives, timeout_s, stop, threads)
        missing = [o for o in objectives if scores.get(o) is None]
        if missing:
            raise LioError(_MISSING[missing[0]])
    except Cancelled:
        return {"bag": bag, "error": "interrupted", "cancelled": True, "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001 - a failed run is a failed trial, recorded with its reason
        return {"bag": bag, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}
    values = [float(scores[o]) for o in objectives]
    return {"bag": bag, "values": values, "scores": scores, "wall_s": time.perf_counter() - t0}


def _scores_3d(bag: str, gt, cfg: Config, out_dir: Path, objectives, timeout_s, stop, threads) -> dict:
    """score_bag's run and scores for a 3D bag (lio.pipeline); poses and report into ``out_dir``."""
    from lio.pipeline import Pipeline

    cfg = cfg.model_copy(deep=True)
    # The map score is of the keyframes' whole scans, so that leaf sizes and feature thresholds
    # (which change the feature maps' density) do not move it; only the poses do.
    cfg.output.save_scans = "map" in objectives
    progress = cluster.stop_check(stop, _deadline(timeout_s, _bag_position))
    result = Pipeline(cfg, progress=progress, threads=threads).run(bag, None, write_plots=False)
    writers.write_tum(out_dir / writers.TUM_FILE, result.stamps_ns, result.poses)
    writers.write_report(out_dir / writers.REPORT_FILE, result.report)
    diverged = divergence(result.report)
    if diverged is not None:
        raise LioError(diverged)
    return score_run(result, gt, out_dir / writers.TUM_FILE, set(objectives))


def _scores_2d(bag: str, gt, cfg: Config, out_dir: Path, objectives, timeout_s, stop, threads) -> dict:
    """The same for a 2D bag (lio.slam2d): ``ate`` against a TUM ground truth, ``relations``
    against a relations file (``gt``), ``time``."""
    from lio.slam2d import pose2
    from lio.slam2d.run2d import run_2d

    if threads is not None:  # the machine's share of one of the study's jobs (results do not depend on it)
        cfg = cfg.model_copy(deep=True)
        cfg.mapping.threads = threads
    tum_gt = gt if "ate" in objectives else None
    progress = cluster.stop_check(stop, _deadline(timeout_s, _scan_position))
    result = run_2d(Path(bag), None, cfg, gt_path=tum_gt, write_plots=False, progress=progress)
    T = pose2.to_matrix4(result.estimate.T_map_base)
    writers.write_tum(out_dir / writers.TUM_FILE, result.stamps_ns, T)
    writers.write_report(out_dir / writers.REPORT_FILE, result.report)
    scores = {"time": float(result.timing["wall_time_s"]), "ate": None, "relations": None}
    if tum_gt is not None:
        scores["ate"] = result.report["evaluation"]["ate_rmse_m"]
    if "relations" in objectives:
        from lio.output.relations import read_relations, relation_errors

        scores["relations"] = relation_errors(read_relations(gt), result.stamps_ns, T)["translation_m"]["mean"]
    return scores


# --- the inputs, checked before anything is written -------------------------------------------


@dataclass
class Inputs:
    bags: list[str]
    gts: list[str] | None
    validate_bags: list[str]
    validate_gts: list[str] | None
    objectives: list[str]
    params: list[Param]
    out_dir: Path
    storage: str
    default_storage: bool
    names: list[str] = field(default_factory=list)  # each bag's folder in a trial
    validate_names: list[str] = field(default_factory=list)  # each --validate bag's folder
    kind: str = "3d"  # of every bag: "3d" (lio.pipeline) or "2d" (lio.slam2d)


def _result_name(bag: Path) -> str:
    """The folder a bag's results take in a trial: a ROS1 bag's stem, a ROS2 bag folder's name."""
    return bag.stem if bag.is_file() else bag.name


def _bag_list(bags, option: str) -> list[Path]:
    bags = [Path(b) for b in bags or []]
    missing = [str(b) for b in bags if not b.exists()]
    if missing:
        raise ConfigError(f"{option} not found: {', '.join(missing)}")
    return bags


def _gt_list(gts, bags: list[Path], option: str, for_what: str, relations: bool = False) -> list[str] | None:
    from lio.io.trajfile import read_tum
    from lio.output.relations import read_relations

    if not gts:
        return None
    gts = [Path(g) for g in gts]
    if len(gts) != len(bags):
        raise ConfigError(f"give one {option} per {for_what} ({len(bags)}), got {len(gts)}")
    for g in gts:  # a bad ground truth fails now, not after every trial
        if relations:
            try:
                read_relations(g)
            except (OSError, LioError, ValueError) as exc:
                raise ConfigError(f"{option} {g}: not a relations file ({exc})") from None
        else:
            read_tum(g, option)
    return [str(g.absolute()) for g in gts]


def _kind(bags: list[Path], cfg: Config) -> str:
    """ "3d" (PointCloud2 bags) or "2d" (LaserScan bags, CARMEN logs); one study tunes one kind."""
    kinds = {b: bag_kind(b, cfg.topics, cfg.sensor) for b in bags}
    if len(set(kinds.values())) > 1:
        two_d = next(b for b, k in kinds.items() if k == "2d")
        three_d = next(b for b, k in kinds.items() if k == "3d")
        raise ConfigError(
            f"{two_d} is a 2D bag (LaserScan or a CARMEN log) and {three_d} a 3D one: a study tunes one kind; "
            "tune them apart"
        )
    return next(iter(kinds.values()))


def check_space_fits(base: Config, params: list[Param]) -> None:
    """Every end of every range, and the base value clipped to it, is a value the config takes
    (``mapping.keyframe_dist_m: [-2, -1]`` would fail every trial)."""
    for p in params:
        ends = (math.ceil(p.low), math.floor(p.high)) if p.integer else (p.low, p.high)
        for value in (*ends, clip(p, _value(base, p.key))):
            try:
                apply(base, {p.key: value})
            except (ValueError, LioError) as exc:
                why = " ".join(str(exc).split())[:160]
                raise ConfigError(
                    f"search space: '{p.key}' = {value:g} is not a value the config takes ({why})"
                ) from None


def check_inputs(
    bags,
    out_dir,
    *,
    base: Config | None = None,
    gts,
    validate_bags,
    validate_gts,
    space,
    objective,
    trials,
    jobs,
    trial_timeout_s,
    storage,
    overwrite,
    input_files: dict,
) -> Inputs:
    """Every input of a study, checked before anything is written (ConfigError, exit 2)."""
    bag_paths = _bag_list(bags, "bags")
    if not bag_paths:
        raise ConfigError("lio tune needs at least one bag")
    val_paths = _bag_list(validate_bags, "--validate bags")
    names = [_result_name(b) for b in bag_paths]
    seen: dict[str, Path] = {}
    for name, bag in zip(names, bag_paths):
        if name in seen:
            raise ConfigError(
                f"two bags would share a trial's result folder '{name}': {seen[name]} and {bag}; rename or link one"
            )
        seen[name] = bag
    for v in val_paths:
        for b in bag_paths:
            if v.exists() and b.exists() and (v.resolve() == b.resolve() or os.path.samefile(v, b)):
                raise ConfigError(
                    f"--validate {v} is also a bag the search tunes on ({b}): validation measures a config on bags "
                    "the search never scores; give another --validate bag"
                )
    val_names = [_result_name(b) for b in val_paths]
    if len(set(val_names)) != len(val_names):
        raise ConfigError(
            f"two --validate bags share the name of their result folder ({', '.join(val_names)}); rename one"
        )
    objectives = parse_objectives(objective)
    known = base or Config()  # the topics and 2D method the bags are read with
    kind = _kind(bag_paths + val_paths, known)
    if kind == "2d" and objectives[0] not in OBJECTIVES_2D:
        raise ConfigError(
            f"objective {objectives[0]} scores 3D runs; the bags are 2D (LaserScan or CARMEN logs): use "
            f"{' or '.join(OBJECTIVES_2D)}"
        )
    if kind == "3d" and objectives[0] == "relations":
        raise ConfigError("objective relations scores 2D logs (LaserScan or CARMEN); for these 3D bags use ate")
    relations = objectives[0] == "relations"
    gt_list = _gt_list(gts, bag_paths, "--gt", "bag", relations)
    val_gts = _gt_list(validate_gts, val_paths, "--validate-gt", "--validate bag", relations)
    needs_gt = objectives[0] in ("ate", "rpe", "relations")
    if needs_gt and gt_list is None:
        what = "relations file" if relations else "ground truth"
        raise ConfigError(
            f"objective {objectives[0]} needs one --gt ({what}) per bag ({len(bag_paths)}); without one use map or gps"
        )
    if needs_gt and val_paths and val_gts is None:
        raise ConfigError(f"objective {objectives[0]} needs one --validate-gt per --validate bag ({len(val_paths)})")
    validate.number("--trials", trials, lo=1, hi=100_000, integer=True)
    validate.number("--jobs", jobs, lo=1, hi=1024, integer=True)
    validate.number("--trial-timeout", trial_timeout_s, lo=0.0, lo_open=True, unit="s")
    params = space if space is not None else default_space(kind, known.slam2d.method)
    if base is not None:
        check_space_fits(base, params)
    out_dir = Path(out_dir).absolute()
    folder.check_path(out_dir)
    url = check_storage(storage, out_dir)
    inputs = {**input_files}
    inputs |= {f"bag {b}": b for b in bag_paths} | {f"--validate {b}": b for b in val_paths}
    inputs |= {f"--gt {g}": Path(g) for g in gt_list or []} | {f"--validate-gt {g}": Path(g) for g in val_gts or []}
    validate.not_an_output(inputs, out_dir, OUT_NAMES)
    file = storage_path(url)
    if file is not None:
        if any(
            file.exists() and Path(p).exists() and validate.same_or_within(Path(p), file) for p in inputs.values() if p
        ):
            raise ConfigError(f"--storage {file} is one of the study's inputs; name another file")
        if storage is not None and file.parent == out_dir and file.name in OUT_NAMES and file.name != STUDY_FILE:
            raise ConfigError(f"--storage {file} is one of the study's output files; name another file")
    folder.check_folder(out_dir, OUT_NAMES, overwrite, kind="tune", resume=True)
    return Inputs(
        [str(b.absolute()) for b in bag_paths],
        gt_list,
        [str(b.absolute()) for b in val_paths],
        val_gts,
        objectives,
        params,
        out_dir,
        url,
        storage is None,
        names,
        val_names,
        kind,
    )


# --- the study -------------------------------------------------------------------------------


def tune(
    bags,
    base: Config,
    out_dir,
    *,
    gts=None,
    space: list[Param] | None = None,
    trials: int = 50,
    jobs: int = 2,
    objective: str = "ate",
    study_name: str = DEFAULT_STUDY,
    storage: str | None = None,
    scheduler: str | None = None,
    trial_timeout_s: float | None = None,
    validate_bags=None,
    validate_gts=None,
    validate_top: int = VALIDATE_TOP,
    overwrite: bool = False,
    config_path=None,
    space_path=None,
    on_trial=None,
):
    """Run ``trials`` more trials of the study (created, or continued when it exists) and write
    the results into ``out_dir``; returns the Optuna study. ``objective`` is one name of
    OBJECTIVES, or it and ``time`` (``"ate,time"``) for a multi-objective study.
    ``on_trial(trial, study)`` is called as each finishes. Raises Interrupted on SIGINT or
    SIGTERM, after marking the running trials failed and writing what was finished."""
    import optuna

    inp = check_inputs(
        bags,
        out_dir,
        base=base,
        gts=gts,
        validate_bags=validate_bags,
        validate_gts=validate_gts,
        space=space,
        objective=objective,
        trials=trials,
        jobs=jobs,
        trial_timeout_s=trial_timeout_s,
        storage=storage,
        overwrite=overwrite,
        input_files={"--config": config_path, "--space": space_path},
    )
    validate.number("--validate-top", validate_top, lo=1, hi=1000, integer=True)
    setup = _setup(inp, base)
    _check_study(study_name, inp, overwrite, setup)
    client, dask_cluster = (cluster.check_scheduler(scheduler), None) if scheduler else (None, None)
    out = inp.out_dir
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock = StudyLock(out)
    lock_was_there = lock.path.exists()
    try:
        lock.acquire()
    except ConfigError:
        if client is not None:
            cluster.close(client, None)
        raise
    try:
        try:
            if overwrite:
                _start_afresh(inp, study_name)
            optuna.logging.set_verbosity(optuna.logging.WARNING)
            if inp.default_storage:
                folder.claim(out, "tune", {STUDY_FILE}, live=True)
            study = _open_study(study_name, inp.storage, inp.objectives, setup)
            take_over_running(study)
            if not study.trials:
                # Trial 0 is the base config itself: what the search has to beat.
                study.enqueue_trial({p.key: clip(p, _value(base, p.key)) for p in inp.params}, skip_if_exists=True)
            if client is None:
                client, dask_cluster = cluster.open_cluster(jobs, None)
            stop = cluster.StopSignal(out)
            stage = folder.ResultStage(out, SUMMARY_FILES, overwrite, kind="tune", resume=True)
            stage.open()
        except BaseException:
            if client is not None:
                cluster.close(client, dask_cluster)
            lock.release()
            if created:  # everything in it was made by this call, which did nothing
                folder.remove_tree(out)
            elif not lock_was_there:
                with contextlib.suppress(OSError):
                    lock.path.unlink()
            raise
        interrupted = None
        seen = len(signals.received)
        tail = contextlib.ExitStack()  # signals deferred from the end of the search on: none is lost between
        try:
            threads = cluster.task_threads(jobs, scheduler)
            interrupted = _search(
                study, base, inp, trials, jobs, trial_timeout_s, validate_top, client, stop, on_trial, threads
            )
            tail.enter_context(signals.deferred())
        except KeyboardInterrupt:  # just after the search: what it finished is written all the same
            interrupted = signals.received[-1] if signals.received else signal.SIGINT
        finally:
            with tail, signals.deferred():
                stop.set()
                _fail_own_running(study, "interrupted" if interrupted else "its call ended before it finished")
                cluster.close(client, dask_cluster)
                stop.close()
                write_outputs(study, base, inp.params, stage.path)
                stage.commit()
    finally:
        lock.release()
    if interrupted is None and len(signals.received) > seen:  # came while the results were written
        interrupted = signals.received[-1]
    if interrupted is not None:
        finished = sum(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
        error = Interrupted(
            f"interrupted by {signal.Signals(interrupted).name}: the running trials were marked failed; "
            f"{finished} trials of study '{study_name}' are complete; results in {out}",
            interrupted,
        )
        error.study = study
        raise error
    return study


def _setup(inp: Inputs, base: Config) -> dict:
    """What a study's trials were scored on: the bags and ground truth (tuning and validation),
    the base config and the search space. A study continues only with the same, or its trials
    would be ranked against scores of another problem."""
    from lio.output.folder import run_inputs

    def bags(paths, gts):
        return [
            {
                k: v
                for k, v in run_inputs(b, base, gts[i] if gts else None).items()
                if k not in ("start_s", "duration_s")
            }
            for i, b in enumerate(paths)
        ]

    ident = bags(inp.bags, inp.gts)
    return {
        "bags": [{k: v for k, v in b.items() if k != "config_sha256"} for b in ident],
        "validate_bags": [
            {k: v for k, v in b.items() if k != "config_sha256"} for b in bags(inp.validate_bags, inp.validate_gts)
        ],
        "config_sha256": run_inputs(inp.bags[0], base)["config_sha256"],
        "space": [[p.key, float(p.low), float(p.high), bool(p.log), bool(p.integer)] for p in inp.params],
    }


def _differs(was: dict, now: dict) -> str | None:
    """What of a study's setup (``_setup``) this call changes, in words; None when nothing."""
    if was.get("bags") != now["bags"]:
        return "other bags or another --gt"
    if was.get("config_sha256") != now["config_sha256"]:
        return "another config"
    if was.get("space") != now["space"]:
        return "another --space"
    if was.get("validate_bags") != now["validate_bags"]:
        return "other --validate bags or --validate-gt"
    return None


def _check_study(name: str, inp: Inputs, overwrite: bool, setup: dict) -> None:
    """An existing study of that name optimises the same objectives on the same bags, config
    and space (checked before --out is touched; a new default study.db is not made for it)."""
    import optuna

    if inp.default_storage and (overwrite or not (inp.out_dir / STUDY_FILE).is_file()):
        return
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        existing = optuna.load_study(study_name=name, storage=open_storage(inp.storage))
    except KeyError:
        return
    was = existing.user_attrs.get("objectives")
    if was is not None and was != inp.objectives:
        raise ConfigError(
            f"study '{name}' in {inp.storage} optimises {','.join(was)}, not {','.join(inp.objectives)}: give the "
            "same --objective to continue it, or another --study"
        )
    _refuse_other_setup(name, inp.storage, existing, setup)


def _refuse_other_setup(name: str, storage: str, study, setup: dict) -> None:
    was = study.user_attrs.get("setup")
    why = _differs(was, setup) if isinstance(was, dict) else None
    if why is not None:
        raise ConfigError(
            f"study '{name}' in {storage} was tuned on different inputs: this call gives {why}, so its scores could "
            "not be ranked with the study's; give the study's bags, config and --space to continue it, or another "
            "--study (--overwrite starts afresh in --out)"
        )


def _start_afresh(inp: Inputs, study_name: str) -> None:
    """--overwrite: the earlier study of this folder goes, as a set (never a file of the user's)."""
    if not inp.default_storage:
        import optuna

        try:
            optuna.load_study(study_name=study_name, storage=open_storage(inp.storage))
        except KeyError:
            pass
        else:
            raise ConfigError(
                f"study '{study_name}' exists in --storage {inp.storage}; --overwrite deletes only the study in --out's "
                f"{STUDY_FILE}: give another --study to start afresh"
            )
    folder.remove_owned(inp.out_dir, "tune", OUT_NAMES)


def _search(
    study, base, inp: Inputs, trials, jobs, timeout_s, validate_top, client, stop, on_trial, threads
) -> int | None:
    """The rounds of ``jobs`` trials; returns the signal that stopped them, or None."""
    import optuna

    left = trials
    rounds = []
    try:
        while left > 0:
            pending = []
            for _ in range(min(jobs, left)):
                # The sampler of trial n is seeded with n: a resumed study samples as if it had never stopped.
                study.sampler = optuna.samplers.TPESampler(seed=SEED + len(study.trials))
                trial = study.ask()
                trial.set_user_attr("owner", owner())
                values = suggest(trial, inp.params)
                try:
                    cfg = apply(base, values)
                except (ValueError, LioError) as exc:
                    pending.append((trial, None, f"config rejected: {' '.join(str(exc).split())[:300]}"))
                    continue
                where = inp.out_dir / TRIAL_DIR / f"{trial.number:05d}"
                folder.claim(inp.out_dir, "tune", {TRIAL_DIR, f"{TRIAL_DIR}/{trial.number:05d}/**"})
                futures = [
                    client.submit(
                        score_bag,
                        bag,
                        inp.gts[k] if inp.gts else None,
                        cfg,
                        str(where / inp.names[k]),
                        inp.objectives,
                        timeout_s,
                        stop.name,
                        threads,
                        inp.kind,
                        retries=1,
                        pure=False,
                    )  # fmt: skip
                    for k, bag in enumerate(inp.bags)
                ]
                pending.append((trial, futures, None))
            left -= len(pending)
            rounds.append(pending)
            for trial, futures, error in pending:
                _finish(study, trial, futures, error)
                if on_trial is not None:
                    on_trial(study.trials[trial.number], study)
            if inp.validate_bags:
                _validate_leaders(study, base, inp, validate_top, timeout_s, client, stop, threads)
    except KeyboardInterrupt:
        return signals.received[-1] if signals.received else signal.SIGINT
    return None


def _fail_own_running(study, why: str) -> None:
    """Trials this call started and did not finish are marked failed now, not at the next call."""
    import optuna

    me = owner()
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        if t.user_attrs.get("owner") == me:
            with contextlib.suppress(Exception):  # noqa: BLE001 - a storage gone away: the next call takes them over
                study._storage.set_trial_user_attr(t._trial_id, "error", why)
                study._storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)


def _validate_leaders(study, base, inp: Inputs, top: int, timeout_s, client, stop, threads) -> None:
    """Map the leading trials (and trial 0) on the validation bags; the scores are kept in the
    study (its user attribute ``validation``), the mean over the bags of the first objective."""
    import optuna

    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    leaders = sorted(done, key=lambda t: (t.values[0], t.number))[:top]
    leaders += [t for t in done if t.number == 0 and t not in leaders]
    validation = {str(k): v for k, v in validation_of(study).items()}
    todo = [t for t in leaders if str(t.number) not in validation]
    objective = inp.objectives[:1]
    jobs = []
    for t in todo:
        cfg = apply(base, t.params)
        where = inp.out_dir / TRIAL_DIR / f"{t.number:05d}" / "validate"
        futures = [
            client.submit(
                score_bag,
                bag,
                inp.validate_gts[k] if inp.validate_gts else None,
                cfg,
                str(where / inp.validate_names[k]),
                objective,
                timeout_s,
                stop.name,
                threads,
                inp.kind,
                retries=1,
                pure=False,
            )  # fmt: skip
            for k, bag in enumerate(inp.validate_bags)
        ]
        jobs.append((t, futures))
    for t, futures in jobs:
        results = []
        for f in futures:
            try:
                results.append(f.result())
            except Exception as exc:  # noqa: BLE001 - the task's worker died twice
                results.append({"error": f"worker lost: {exc!r}"})
        if any(r.get("cancelled") for r in results):
            raise KeyboardInterrupt
        errors = [r["error"] for r in results if "error" in r]
        entry = {"error": "; ".join(errors)} if errors else {}
        entry["value"] = None if errors else float(np.mean([r["values"][0] for r in results]))
        entry["per_bag"] = {Path(r["bag"]).name: r["values"][0] for r in results if "values" in r}
        validation[str(t.number)] = entry
        study.set_user_attr("validation", validation)


def _open_study(name: str, storage_url: str, objectives: list[str], setup: dict | None = None):
    """The study ``name`` in ``storage_url``, created for ``objectives`` or continued when it
    was created for the same ones."""
    import optuna

    storage = open_storage(storage_url)
    try:
        existing = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        existing = None
    if existing is not None:
        was = existing.user_attrs.get("objectives")
        if was is not None and was != objectives:
            raise ConfigError(
                f"study '{name}' in {storage_url} optimises {','.join(was)}, not {','.join(objectives)}: "
                "give the same --objective to continue it, or another --study"
            )
        if setup is not None:
            _refuse_other_setup(name, storage_url, existing, setup)
    study = optuna.create_study(
        study_name=name,
        storage=storage,
        directions=["minimize"] * len(objectives),
        sampler=optuna.samplers.TPESampler(seed=SEED),
        pruner=optuna.pruners.MedianPruner(n_startup_trials=PRUNER_STARTUP_TRIALS),
        load_if_exists=True,
    )
    study.set_user_attr("objectives", objectives)
    if setup is not None and "setup" not in study.user_attrs:
        study.set_user_attr("setup", setup)
    return study


def _value(cfg: Config, key: str) -> float:
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def _finish(study, trial, futures, error: str | None) -> None:
    """Collect a trial's bags in bag order and tell the study. With one objective, the mean
    over the bags so far is reported after each bag, and a trial the pruner calls hopeless
    stops there (its other bags are cancelled). A trial whose runs were stopped by the
    command's interrupt raises KeyboardInterrupt (the caller marks it failed)."""
    import optuna

    results = []
    single = len(study.directions) == 1
    for k, future in enumerate(futures or []):
        try:
            results.append(future.result())
        except Exception as exc:  # noqa: BLE001 - the task's worker died twice
            results.append({"error": f"worker lost: {exc!r}"})
        if results[-1].get("cancelled"):
            raise KeyboardInterrupt
        if "error" in results[-1] or not single or len(futures) < 2 or k == len(futures) - 1:
            continue
        trial.report(float(np.mean([r["values"][0] for r in results])), step=k)
        if trial.should_prune():
            for rest in futures[k + 1 :]:
                rest.cancel()
            trial.set_user_attr("pruned", f"after {k + 1} of {len(futures)} bags")
            study.tell(trial, state=optuna.trial.TrialState.PRUNED)
            return
    errors = [r["error"] for r in results if "error" in r]
    if error is not None or errors:
        trial.set_user_attr("error", error or "; ".join(errors))
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return
    trial.set_user_attr("wall_s", float(sum(r["wall_s"] for r in results)))
    trial.set_user_attr("per_bag", {Path(r["bag"]).name: r["values"] for r in results})
    scores = {}
    for name in results[0]["scores"]:
        got = [r["scores"][name] for r in results]
        scores[name] = float(np.mean(got)) if all(v is not None for v in got) else None
    trial.set_user_attr("scores", scores)
    values = [float(v) for v in np.mean([r["values"] for r in results], axis=0)]
    if not all(math.isfinite(v) for v in values):
        trial.set_user_attr("error", f"a score is not finite: {values}")
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return
    study.tell(trial, values if not single else values[0])


__all__ += ["objectives_of", "write_outputs", "TrialTimeout"]
