"""``lio tune``: search a config space with Optuna, trials running as tasks on Dask distributed.

A trial is one config: the base config with the sampled values set. It maps every bag given
(each bag one Dask task) and scores the run:

- ``ate`` / ``rpe``: against each bag's ground truth (``--gt``, one per bag), scored with evo
  (ATE RMSE in m; relative translation error in % over 100 m segments);
- ``gps``: the horizontal RMS between the trajectory and the GPS fixes the run accepted (m);
- ``map``: no reference at all: the mean plane variance of the keyframes' whole scans at the
  optimised poses (``lio.map_quality``), a map-sharpness score that feature and leaf
  settings do not move, only the poses (``tools/map_objective_study.py`` measures how well it
  ranks trials as ATE does);
- ``time``, beside one of those (``ate,time``): the run's wall time (s). Two objectives make
  the study multi-objective: its answer is a Pareto front of error against time.

The trial's value is the mean over its bags (lower is better); every score that can be
computed is kept with the trial (``trials.csv``), whichever is optimised. With several bags,
a trial whose first bags already score worse than the median trial is pruned (single
objective). A trial whose run raises, maps nothing, diverges (``divergence``) or passes
``trial_timeout_s`` is recorded as failed with its reason, and the study goes on. The study lives in
Optuna storage: ``study.db`` (SQLite) in ``--out`` by default, or any Optuna storage URL, so a
second call with the same ``--study`` continues it. TPE is seeded, and trials are asked in
rounds of ``jobs`` and told in trial order, so a rerun of a study samples the same configs.

Output in ``--out``: ``best.yaml`` (native), ``best_params.yaml`` (LIO-SAM's params.yaml),
``trials.csv``, ``history.png``, ``importances.png`` and (multi-objective) ``pareto.png``, and
each trial's ``poses.tum`` and ``report.json`` per bag under ``trials/``.
"""

from __future__ import annotations

import difflib
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from lio import export
from lio.batching import dask_client, write_csv
from lio.config import LIOSAM_KEYS, Config
from lio.errors import ConfigError, LioError

STUDY_FILE = "study.db"
DEFAULT_STUDY = "lio-tune"
OBJECTIVES = ("ate", "rpe", "gps", "map")
TIME = "time"  # the run's wall time, only beside an error objective
SEED = 0
# Pruning (single objective, several bags): trials are compared once this many have finished.
PRUNER_STARTUP_TRIALS = 4

# The parameters the README calls worth tuning, with ranges around LIO-SAM's defaults.
DEFAULT_SPACE: dict[str, dict] = {
    "mapping.keyframe_dist_m": {"low": 0.3, "high": 2.0},
    "mapping.keyframe_angle_rad": {"low": 0.1, "high": 0.5},
    "mapping.keyframe_search_radius_m": {"low": 20.0, "high": 80.0},
    "mapping.keyframe_density_m": {"low": 0.5, "high": 4.0},
    "mapping.corner_leaf_m": {"low": 0.1, "high": 0.4},
    "mapping.surf_leaf_m": {"low": 0.2, "high": 0.8},
    "features.edge_threshold": {"low": 0.5, "high": 2.0},
    "features.surf_threshold": {"low": 0.05, "high": 0.3},
    "loop.search_radius_m": {"low": 5.0, "high": 25.0},
    "loop.fitness_score": {"low": 0.1, "high": 0.6},
    "imu.acc_noise": {"low": 1e-3, "high": 1e-1, "log": True},
    "imu.gyr_noise": {"low": 1e-4, "high": 1e-2, "log": True},
}


@dataclass(frozen=True)
class Param:
    key: str  # native "section.field"
    low: float
    high: float
    log: bool
    integer: bool


def _native_key(key: str) -> str:
    """A native ``section.field`` or LIO-SAM's name (``surroundingkeyframeAddingDistThreshold``)."""
    if key in LIOSAM_KEYS and LIOSAM_KEYS[key] is not None:
        return ".".join(LIOSAM_KEYS[key])
    return key


def parse_space(space: dict) -> list[Param]:
    """The search space, checked before any trial: every key a numeric config value, every
    range non-empty. Values: ``[low, high]`` or ``{low, high, log}``."""
    if not isinstance(space, dict) or not space:
        raise ConfigError("the search space is empty: give config keys with [low, high] ranges")
    fields = {f"{s}.{k}": f for s, sec in Config.model_fields.items() for k, f in sec.annotation.model_fields.items()}
    params = []
    for key, spec in space.items():
        native = _native_key(str(key))
        if native not in fields:
            close = difflib.get_close_matches(native, list(fields) + list(LIOSAM_KEYS), n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ConfigError(f"search space: unknown config key '{key}'{hint}")
        annotation = fields[native].annotation
        if annotation not in (int, float):
            raise ConfigError(f"search space: '{key}' is not a number ({annotation}); only numeric keys can be tuned")
        if isinstance(spec, (list, tuple)) and len(spec) == 2:
            spec = {"low": spec[0], "high": spec[1]}
        if not isinstance(spec, dict) or not {"low", "high"} <= set(spec):
            raise ConfigError(f"search space: '{key}' needs [low, high] or {{low: .., high: ..}}, got {spec!r}")
        unknown = set(spec) - {"low", "high", "log"}
        if unknown:
            raise ConfigError(f"search space: '{key}' has unknown fields {sorted(unknown)} (low, high, log)")
        try:
            low, high = float(spec["low"]), float(spec["high"])
        except (TypeError, ValueError):
            raise ConfigError(f"search space: '{key}' low/high must be numbers, got {spec!r}") from None
        log = bool(spec.get("log", False))
        if not (math.isfinite(low) and math.isfinite(high)) or not low < high:
            raise ConfigError(f"search space: '{key}' has an empty range [{low:g}, {high:g}]: low must be below high")
        if log and low <= 0:
            raise ConfigError(f"search space: '{key}' is log-scaled, so low must be above 0, got {low:g}")
        params.append(Param(native, low, high, log, annotation is int))
    return params


def load_space(path: Path | None) -> list[Param]:
    if path is None:
        return parse_space(DEFAULT_SPACE)
    try:
        return parse_space(yaml.safe_load(Path(path).read_text()))
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"--space {path}: not readable as YAML ({exc})") from None


def _suggest(trial, params: list[Param]) -> dict[str, float]:
    values = {}
    for p in params:
        if p.integer:
            values[p.key] = trial.suggest_int(p.key, int(math.ceil(p.low)), int(math.floor(p.high)), log=p.log)
        else:
            values[p.key] = trial.suggest_float(p.key, p.low, p.high, log=p.log)
    return values


def apply(cfg: Config, values: dict[str, float]) -> Config:
    """A copy of ``cfg`` with the values set (each checked as the config loader does)."""
    out = cfg.model_copy(deep=True)
    for key, value in values.items():
        section, name = key.split(".")
        setattr(getattr(out, section), name, value)
    return out


def to_liosam_params(cfg: Config) -> str:
    """The config as LIO-SAM's params.yaml (``lio_sam:`` block): every key LIO-SAM has."""
    params = {}
    for liosam_key, target in LIOSAM_KEYS.items():
        if target is None:
            continue
        value = getattr(getattr(cfg, target[0]), target[1])
        params[liosam_key] = list(value) if isinstance(value, tuple) else value
    return yaml.safe_dump({"lio_sam": params}, sort_keys=False)


# --- one bag of one trial (a Dask task) ------------------------------------------------------


class TrialTimeout(LioError):
    """A trial's run passed --trial-timeout."""


def _deadline(timeout_s: float | None):
    """A Pipeline progress callback that stops the run once it has taken ``timeout_s``."""
    if timeout_s is None:
        return None
    t0 = time.perf_counter()

    def check(bag_t_s, bag_start_s, bag_end_s, info) -> None:
        if time.perf_counter() - t0 > timeout_s:
            raise TrialTimeout(f"passed --trial-timeout {timeout_s:g} s at bag time {bag_t_s - bag_start_s:.1f} s")

    return check


def parse_objectives(objective: str | list[str] | tuple[str, ...]) -> list[str]:
    """``ate`` or ``ate,time`` (a list works too): what the study minimises, in order."""
    names = [o.strip() for o in objective.split(",")] if isinstance(objective, str) else [str(o) for o in objective]
    known = (*OBJECTIVES, TIME)
    bad = [o for o in names if o not in known]
    if not names or bad or len(set(names)) != len(names) or not any(o in OBJECTIVES for o in names):
        raise ConfigError(
            f"--objective must be one of {', '.join(OBJECTIVES)}, optionally with ',time' for a "
            f"Pareto front of error and wall time; got {objective!r}"
        )
    return names


def score_run(result, gt: str | None, poses_tum: Path) -> dict[str, float | None]:
    """Every score of one run that can be computed: ate and rpe (with ``gt``), gps, map (mean
    plane variance, m²) and map_entropy (mean map entropy), and time (the run's wall time, s). The map
    scores are of the keyframes' whole scans when the run kept them (``output.save_scans``,
    which trials set), else of the GlobalMap."""
    from lio.map_quality import map_sharpness, scan_map

    sharp = map_sharpness(scan_map(result) if result.saved_scans else result.global_map[0])
    agreement = result.report["gps"].get("agreement") or {}
    scores = {
        "time": float(result.timing["wall_time_s"]),
        "map": sharp["mean_plane_variance_m2"],
        "map_entropy": sharp["mean_map_entropy"],
        "gps": agreement.get("horizontal_rms_m"),
        "ate": None,
        "rpe": None,
    }
    if gt is not None:
        from lio.evaluation import evaluate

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
}


def score_bag(
    bag: str, gt: str | None, cfg: Config, out: str, objectives: list[str], timeout_s: float | None = None
) -> dict:
    """Map one bag with ``cfg`` and score it: {"values": [per objective], "scores": {...}}
    or {"error": str}."""
    from lio.pipeline import Pipeline

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # The map score is of the keyframes' whole scans, so that leaf sizes and feature thresholds
    # (which change the feature maps' density) do not move it; only the poses do.
    cfg = cfg.model_copy(deep=True)
    cfg.output.save_scans = True
    try:
        result = Pipeline(cfg, progress=_deadline(timeout_s)).run(bag, None, write_plots=False)
        export.write_tum(out_dir / export.TUM_FILE, result.stamps_ns, result.poses)
        export.write_report(out_dir / export.REPORT_FILE, result.report)
        diverged = divergence(result.report)
        if diverged is not None:
            raise LioError(diverged)
        scores = score_run(result, gt, out_dir / export.TUM_FILE)
        missing = [o for o in objectives if scores[o] is None]
        if missing:
            raise LioError(_MISSING[missing[0]])
    except Exception as exc:  # noqa: BLE001 - a failed run is a failed trial, recorded with its reason
        return {"bag": bag, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}
    values = [float(scores[o]) for o in objectives]
    return {"bag": bag, "values": values, "scores": scores, "wall_s": time.perf_counter() - t0}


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
    on_trial=None,
):
    """Run ``trials`` more trials of the study (created, or continued when it exists) and write
    the results into ``out_dir``; returns the Optuna study. ``objective`` is one name of
    OBJECTIVES, or two with ``time`` (``"ate,time"``) for a multi-objective study.
    ``on_trial(trial, study)`` is called as each finishes."""
    import optuna

    bags = [str(Path(b)) for b in bags]
    if not bags:
        raise ConfigError("lio tune needs at least one bag")
    missing = [b for b in bags if not Path(b).exists()]
    if missing:
        raise ConfigError(f"bags not found: {', '.join(missing)}")
    objectives = parse_objectives(objective)
    gts = [str(Path(g)) for g in gts] if gts else None
    if gts is not None and len(gts) != len(bags):
        raise ConfigError(f"give one --gt per bag ({len(bags)} bags), got {len(gts)}")
    needs_gt = [o for o in objectives if o in ("ate", "rpe")]
    if needs_gt and gts is None:
        raise ConfigError(f"objective {needs_gt[0]} needs one --gt per bag ({len(bags)}); without one use map or gps")
    if trials < 1 or jobs < 1:
        raise ConfigError(f"--trials and --jobs must be at least 1, got {trials} and {jobs}")
    if trial_timeout_s is not None and not trial_timeout_s > 0:
        raise ConfigError(f"--trial-timeout must be above 0 s, got {trial_timeout_s:g}")
    params = space if space is not None else parse_space(DEFAULT_SPACE)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    storage = storage or f"sqlite:///{(out_dir / STUDY_FILE).resolve()}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = _open_study(study_name, storage, objectives)
    _fail_stale(study)
    if not study.trials:
        # Trial 0 is the base config itself: what the search has to beat.
        study.enqueue_trial({p.key: _clip(p, _value(base, p.key)) for p in params}, skip_if_exists=True)
    client, cluster = dask_client(jobs, scheduler)
    try:
        left = trials
        while left > 0:
            batch = [study.ask() for _ in range(min(jobs, left))]
            left -= len(batch)
            pending = []
            for trial in batch:
                values = _suggest(trial, params)
                try:
                    cfg = apply(base, values)
                except (ValueError, LioError) as exc:
                    pending.append((trial, None, f"config rejected: {exc}"))
                    continue
                where = out_dir / "trials" / f"{trial.number:05d}"
                futures = [
                    client.submit(
                        score_bag,
                        bag,
                        gts[k] if gts else None,
                        cfg,
                        str(where / Path(bag).stem),
                        objectives,
                        trial_timeout_s,
                        retries=1,
                        pure=False,
                    )  # fmt: skip
                    for k, bag in enumerate(bags)
                ]
                pending.append((trial, futures, None))
            for trial, futures, error in pending:
                _finish(study, trial, futures, error)
                if on_trial is not None:
                    on_trial(study.trials[trial.number], study)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        write_outputs(study, base, params, out_dir)
    return study


JOURNAL_PREFIX = "journal:"


def storage_of(url: str):
    """An Optuna storage: an RDB URL as Optuna takes it (``sqlite:///...``,
    ``postgresql://...``), or ``journal:PATH``, a journal file (for file systems where SQLite
    locking is unreliable, such as NFS)."""
    if url.startswith(JOURNAL_PREFIX):
        from optuna.storages import JournalStorage
        from optuna.storages.journal import JournalFileBackend

        path = Path(url[len(JOURNAL_PREFIX) :]).expanduser()
        path.parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(str(path)))
    return url


def _open_study(name: str, storage_url: str, objectives: list[str]):
    """The study ``name`` in ``storage_url``, created for ``objectives`` or continued when it
    was created for the same ones."""
    import optuna

    storage = storage_of(storage_url)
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
    study = optuna.create_study(
        study_name=name,
        storage=storage,
        directions=["minimize"] * len(objectives),
        sampler=optuna.samplers.TPESampler(seed=SEED),
        pruner=optuna.pruners.MedianPruner(n_startup_trials=PRUNER_STARTUP_TRIALS),
        load_if_exists=True,
    )
    study.set_user_attr("objectives", objectives)
    return study


def objectives_of(study) -> list[str]:
    return list(study.user_attrs.get("objectives", ["value"]))


def _value(cfg: Config, key: str) -> float:
    section, name = key.split(".")
    return getattr(getattr(cfg, section), name)


def _clip(p: Param, value: float) -> float:
    return min(max(value, p.low), p.high)


def _fail_stale(study) -> None:
    """Trials left RUNNING by an interrupted call are marked failed, so the study can go on."""
    import optuna

    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        study._storage.set_trial_user_attr(t._trial_id, "error", "interrupted before it finished")
        study._storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)


def _finish(study, trial, futures, error: str | None) -> None:
    """Collect a trial's bags in bag order and tell the study. With one objective, the mean
    over the bags so far is reported after each bag, and a trial the pruner calls hopeless
    stops there (its other bags are cancelled)."""
    import optuna

    results = []
    single = len(study.directions) == 1
    for k, future in enumerate(futures or []):
        try:
            results.append(future.result())
        except Exception as exc:  # noqa: BLE001 - the task's worker died twice
            results.append({"error": f"worker lost: {exc!r}"})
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
    study.tell(trial, values if not single else values[0])


SCORE_COLUMNS = ("ate", "rpe", "gps", "map", "map_entropy", "time")
LABELS = {
    "ate": "ATE RMSE (m)",
    "rpe": "relative error (%)",
    "gps": "GPS horizontal RMS (m)",
    "map": "mean plane variance (m²)",
    "time": "wall time (s)",
}


def best_trial(study):
    """The best complete trial; in a multi-objective study, the Pareto trial with the lowest
    first objective (the error). None when no trial completed."""
    import optuna

    if not any(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials):
        return None
    if len(study.directions) == 1:
        return study.best_trial
    return min(study.best_trials, key=lambda t: (t.values[0], t.number))


def write_outputs(study, base: Config, params: list[Param], out_dir: Path) -> dict[str, Path]:
    """best.yaml, best_params.yaml, trials.csv and the plots, from the study as it stands."""
    import optuna

    names = objectives_of(study)
    pareto = {t.number for t in study.best_trials} if len(names) > 1 and best_trial(study) else set()
    files = {}
    rows = []
    for t in study.trials:
        values = t.values or [None] * len(names)
        scores = t.user_attrs.get("scores", {})
        rows.append(
            {
                "number": t.number,
                "state": t.state.name,
                **{f"value_{n}": v for n, v in zip(names, values)},
                **({"pareto": t.number in pareto} if len(names) > 1 else {}),
                **{f"score_{c}": scores.get(c) for c in SCORE_COLUMNS},
                "wall_s": t.user_attrs.get("wall_s"),
                "error": t.user_attrs.get("error", t.user_attrs.get("pruned", "")),
                **{f"params_{k}": v for k, v in t.params.items()},
            }
        )
    head = ["number", "state", *(f"value_{n}" for n in names), *(["pareto"] if len(names) > 1 else [])]
    head += [f"score_{c}" for c in SCORE_COLUMNS] + ["wall_s", "error"]
    files["trials.csv"] = write_csv(out_dir / "trials.csv", rows, head + [f"params_{p.key}" for p in params])
    best = best_trial(study)
    if best is not None:
        cfg = apply(base, best.params)
        export.write_text(out_dir / "best.yaml", cfg.to_yaml())
        export.write_text(out_dir / "best_params.yaml", to_liosam_params(cfg))
        files.update({"best.yaml": out_dir / "best.yaml", "best_params.yaml": out_dir / "best_params.yaml"})
        n_complete = sum(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
        files.update(_plots(study, out_dir, n_complete, names))
    return files


def _plots(study, out_dir: Path, n_complete: int, names: list[str]) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import warnings

    import matplotlib.pyplot as plt
    from optuna.exceptions import ExperimentalWarning
    from optuna.visualization import matplotlib as ovm

    warnings.filterwarnings("ignore", category=ExperimentalWarning)

    def save(ax, name: str) -> None:
        ax.figure.savefig(out_dir / name, dpi=110, bbox_inches="tight")
        plt.close(ax.figure)
        files[name] = out_dir / name

    files = {}
    # Multi-objective: history and importances of the error (the first objective).
    target = (lambda t: t.values[0]) if len(names) > 1 else None
    labels = [LABELS.get(n, n) for n in names]
    save(ovm.plot_optimization_history(study, target=target, target_name=labels[0]), "history.png")
    if len(names) > 1:
        ax = ovm.plot_pareto_front(study, target_names=labels)
        save(ax if not isinstance(ax, np.ndarray) else ax.flat[0], "pareto.png")
    if n_complete >= 2 and len(study.trials[0].params) >= 2:
        try:
            with warnings.catch_warnings():  # "importances are for low target values": they are
                warnings.simplefilter("ignore", UserWarning)
                ax = ovm.plot_param_importances(study, target=target, target_name=labels[0])
        except (RuntimeError, ValueError):  # too few distinct trials to rank parameters
            return files
        save(ax, "importances.png")
    return files


def summary(study, base: Config) -> str:
    """One screen: best value, best parameters and their change from the base config; the
    Pareto front when multi-objective."""
    import optuna

    names = objectives_of(study)
    states = [t.state for t in study.trials]
    done = states.count(optuna.trial.TrialState.COMPLETE)
    failed = states.count(optuna.trial.TrialState.FAIL)
    pruned = states.count(optuna.trial.TrialState.PRUNED)
    lines = [
        f"study '{study.study_name}' ({', '.join(names)}): {len(states)} trials, {done} complete, "
        f"{failed} failed, {pruned} pruned"
    ]
    best = best_trial(study)
    if best is None:
        return "\n".join(lines + ["no trial completed: see the errors in trials.csv"])

    def shown(t) -> str:
        return ", ".join(f"{n} {v:.4g}" for n, v in zip(names, t.values))

    line = f"best: trial {best.number}, {shown(best)}"
    base_trial = next((t for t in study.trials if t.number == 0 and t.values is not None), None)
    if base_trial is not None:
        clipped = any(v != _value(base, k) for k, v in base_trial.params.items())
        line += f" (trial 0, the base config{' clipped to the space' if clipped else ''}: {shown(base_trial)})"
    lines.append(line)
    for key, value in best.params.items():
        was = _value(base, key)
        lines.append(f"  {key}: {value:.4g} (base {was:.4g})")
    if len(names) > 1:
        front = sorted(study.best_trials, key=lambda t: tuple(t.values))
        lines.append(f"Pareto front ({len(front)} trials): " + "; ".join(f"#{t.number} {shown(t)}" for t in front[:8]))
    return "\n".join(lines)
