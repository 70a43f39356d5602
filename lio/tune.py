"""``lio tune``: search a config space with Optuna, trials running as tasks on Dask distributed.

A trial is one config: the base config with the sampled values set. It maps every bag given
(each bag one Dask task) and scores the run:

- ``ate`` / ``rpe``: against each bag's ground truth (``--gt``, one per bag), scored with evo
  (ATE RMSE in m; relative translation error in % over 100 m segments);
- ``gps``: the horizontal RMS between the trajectory and the GPS fixes the run accepted (m).

The trial's value is the mean over its bags (lower is better). A trial whose run raises or
maps nothing is recorded as failed with its reason, and the study goes on. The study lives in
Optuna storage: ``study.db`` (SQLite) in ``--out`` by default, or any Optuna storage URL, so a
second call with the same ``--study`` continues it. TPE is seeded, and trials are asked in
rounds of ``jobs`` and told in trial order, so a rerun of a study samples the same configs.

Output in ``--out``: ``best.yaml`` (native), ``best_params.yaml`` (LIO-SAM's params.yaml),
``trials.csv``, ``history.png`` and ``importances.png``, and each trial's ``poses.tum`` and
``report.json`` per bag under ``trials/``.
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
from lio.batch import dask_client, write_csv
from lio.config import LIOSAM_KEYS, Config
from lio.errors import ConfigError, LioError

STUDY_FILE = "study.db"
DEFAULT_STUDY = "lio-tune"
OBJECTIVES = ("ate", "rpe", "gps")
SEED = 0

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


def score_bag(bag: str, gt: str | None, cfg: Config, out: str, objective: str) -> dict:
    """Map one bag with ``cfg`` and score it; {"value": float} or {"error": str}."""
    from lio.pipeline import Pipeline

    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        result = Pipeline(cfg).run(bag, None, write_plots=False)
        export.write_tum(out_dir / export.TUM_FILE, result.stamps_ns, result.poses)
        export.write_report(out_dir / export.REPORT_FILE, result.report)
        if objective == "gps":
            agreement = result.report["gps"].get("agreement")
            if not agreement:
                raise LioError("objective gps: the run has no GPS agreement (no GPS, or it could not be fitted)")
            value = agreement["horizontal_rms_m"]
        else:
            from lio.evaluation import evaluate

            e = evaluate(gt, out_dir / export.TUM_FILE)
            if objective == "ate":
                value = e["ate_rmse_m"]
            else:
                rpe = next((p for p in e.get("rpe", []) if p.get("trans_pct") is not None), None)
                if rpe is None:
                    raise LioError("objective rpe: the trajectory is shorter than one 100 m segment; use ate")
                value = rpe["trans_pct"]
    except Exception as exc:  # noqa: BLE001 - a failed run is a failed trial, recorded with its reason
        return {"bag": bag, "error": f"{type(exc).__name__}: {exc}", "wall_s": time.perf_counter() - t0}
    return {"bag": bag, "value": float(value), "wall_s": time.perf_counter() - t0}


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
    on_trial=None,
):
    """Run ``trials`` more trials of the study (created, or continued when it exists) and write
    the results into ``out_dir``; returns the Optuna study. ``on_trial(trial, study)`` is
    called as each finishes."""
    import optuna

    bags = [str(Path(b)) for b in bags]
    if not bags:
        raise ConfigError("lio tune needs at least one bag")
    missing = [b for b in bags if not Path(b).exists()]
    if missing:
        raise ConfigError(f"bags not found: {', '.join(missing)}")
    if objective not in OBJECTIVES:
        raise ConfigError(f"--objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    gts = [str(Path(g)) for g in gts] if gts else None
    if objective in ("ate", "rpe") and (gts is None or len(gts) != len(bags)):
        raise ConfigError(f"objective {objective} needs one --gt per bag ({len(bags)}), got {len(gts or [])}")
    if trials < 1 or jobs < 1:
        raise ConfigError(f"--trials and --jobs must be at least 1, got {trials} and {jobs}")
    params = space if space is not None else parse_space(DEFAULT_SPACE)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    storage = storage or f"sqlite:///{(out_dir / STUDY_FILE).resolve()}"
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(
        study_name=study_name,
        storage=storage,
        direction="minimize",
        sampler=optuna.samplers.TPESampler(seed=SEED),
        load_if_exists=True,
    )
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
                        objective,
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
    import optuna

    results = []
    if futures is not None:
        for future in futures:
            try:
                results.append(future.result())
            except Exception as exc:  # noqa: BLE001 - the task's worker died twice
                results.append({"error": f"worker lost: {exc!r}"})
    errors = [r["error"] for r in results if "error" in r]
    if error is not None or errors:
        trial.set_user_attr("error", error or "; ".join(errors))
        study.tell(trial, state=optuna.trial.TrialState.FAIL)
        return
    trial.set_user_attr("wall_s", float(sum(r["wall_s"] for r in results)))
    trial.set_user_attr("per_bag", {Path(r["bag"]).name: r["value"] for r in results})
    study.tell(trial, float(np.mean([r["value"] for r in results])))


def write_outputs(study, base: Config, params: list[Param], out_dir: Path) -> dict[str, Path]:
    """best.yaml, best_params.yaml, trials.csv and the plots, from the study as it stands."""
    import optuna

    files = {}
    rows = []
    for t in study.trials:
        rows.append(
            {
                "number": t.number,
                "state": t.state.name,
                "value": t.value,
                "wall_s": t.user_attrs.get("wall_s"),
                "error": t.user_attrs.get("error", ""),
                **{f"params_{k}": v for k, v in t.params.items()},
            }
        )
    head = ["number", "state", "value", "wall_s", "error"]
    files["trials.csv"] = write_csv(out_dir / "trials.csv", rows, head + [f"params_{p.key}" for p in params])
    complete = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if complete:
        best = apply(base, study.best_trial.params)
        export.write_text(out_dir / "best.yaml", best.to_yaml())
        export.write_text(out_dir / "best_params.yaml", to_liosam_params(best))
        files.update({"best.yaml": out_dir / "best.yaml", "best_params.yaml": out_dir / "best_params.yaml"})
        files.update(_plots(study, out_dir, len(complete)))
    return files


def _plots(study, out_dir: Path, n_complete: int) -> dict[str, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import warnings

    import matplotlib.pyplot as plt
    from optuna.exceptions import ExperimentalWarning
    from optuna.visualization import matplotlib as ovm

    warnings.filterwarnings("ignore", category=ExperimentalWarning)

    files = {}
    ax = ovm.plot_optimization_history(study)
    ax.figure.savefig(out_dir / "history.png", dpi=110, bbox_inches="tight")
    plt.close(ax.figure)
    files["history.png"] = out_dir / "history.png"
    if n_complete >= 2 and len(study.best_trial.params) >= 2:
        try:
            ax = ovm.plot_param_importances(study)
        except (RuntimeError, ValueError):  # too few distinct trials to rank parameters
            return files
        ax.figure.savefig(out_dir / "importances.png", dpi=110, bbox_inches="tight")
        plt.close(ax.figure)
        files["importances.png"] = out_dir / "importances.png"
    return files


def summary(study, base: Config) -> str:
    """One screen: best value, best parameters and their change from the base config."""
    import optuna

    states = [t.state for t in study.trials]
    done = states.count(optuna.trial.TrialState.COMPLETE)
    failed = states.count(optuna.trial.TrialState.FAIL)
    lines = [f"study '{study.study_name}': {len(states)} trials, {done} complete, {failed} failed"]
    if not done:
        return "\n".join(lines + ["no trial completed: see the errors in trials.csv"])
    best = study.best_trial
    base_trial = next((t for t in study.trials if t.number == 0 and t.value is not None), None)
    line = f"best: trial {best.number}, value {best.value:.4g}"
    if base_trial is not None:
        clipped = any(v != _value(base, k) for k, v in base_trial.params.items())
        line += f" (trial 0, the base config{' clipped to the space' if clipped else ''}: {base_trial.value:.4g})"
    lines.append(line)
    for key, value in best.params.items():
        was = _value(base, key)
        lines.append(f"  {key}: {value:.4g} (base {was:.4g})")
    return "\n".join(lines)
