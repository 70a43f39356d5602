"""What a ``lio tune`` study gives the user: the best config, the table of trials, the plots
and the one-screen summary, from the study as it stands (also after an interrupted call).

With validation bags (``--validate``), the leading trials were also mapped on bags the search
never saw; ``best.yaml`` is then the trial with the best validation score, since a user tunes
to map new bags.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lio.commands.batch import write_csv
from lio.commands.tune_space import Param, apply, to_liosam_params, value_of
from lio.config import Config
from lio.output import writers

SUMMARY_FILES = ("trials.csv", "best.yaml", "best_params.yaml", "history.png", "importances.png", "pareto.png")
SCORE_COLUMNS = ("ate", "rpe", "gps", "map", "map_entropy", "relations", "time")
LABELS = {
    "ate": "ATE RMSE (m)",
    "rpe": "relative error (%)",
    "gps": "GPS horizontal RMS (m)",
    "map": "mean plane variance (m²)",
    "relations": "relation error, mean (m)",
    "time": "wall time (s)",
}
MIN_TRIALS_TO_RANK = 4  # complete trials before parameter importances mean anything


def objectives_of(study) -> list[str]:
    return list(study.user_attrs.get("objectives", ["value"]))


def validation_of(study) -> dict[int, dict]:
    """{trial number: {"value": mean validation score, "per_bag": {...}}} of validated trials."""
    return {int(k): v for k, v in (study.user_attrs.get("validation") or {}).items()}


def _complete(study) -> list:
    import optuna

    return [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]


def best_by_training(study):
    """The best complete trial on the tuning bags; in a multi-objective study, the Pareto
    trial with the lowest first objective (the error). None when no trial completed."""
    if not _complete(study):
        return None
    if len(study.directions) == 1:
        return study.best_trial
    return min(study.best_trials, key=lambda t: (t.values[0], t.number))


def best_trial(study):
    """The trial best.yaml holds: by validation score when the study has validated trials,
    else by the tuning bags' score."""
    validated = {n: v for n, v in validation_of(study).items() if v.get("value") is not None}
    if validated:
        number = min(validated, key=lambda n: (validated[n]["value"], n))
        return study.trials[number]
    return best_by_training(study)


def write_outputs(study, base: Config, params: list[Param], folder: Path) -> dict[str, Path]:
    """trials.csv, best.yaml, best_params.yaml and the plots into ``folder`` (a staging folder)."""
    names = objectives_of(study)
    validation = validation_of(study)
    pareto = {t.number for t in study.best_trials} if len(names) > 1 and best_by_training(study) else set()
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
                "validation": (validation.get(t.number) or {}).get("value"),
                **{f"score_{c}": scores.get(c) for c in SCORE_COLUMNS},
                "wall_s": t.user_attrs.get("wall_s"),
                "error": t.user_attrs.get("error", t.user_attrs.get("pruned", "")),
                **{f"params_{k}": v for k, v in t.params.items()},
            }
        )
    head = ["number", "state", *(f"value_{n}" for n in names), *(["pareto"] if len(names) > 1 else [])]
    head += ["validation"] if validation else []
    head += [f"score_{c}" for c in SCORE_COLUMNS] + ["wall_s", "error"]
    files = {"trials.csv": write_csv(folder / "trials.csv", rows, head + [f"params_{p.key}" for p in params])}
    best = best_trial(study)
    if best is not None:
        cfg = apply(base, best.params)
        writers.write_text(folder / "best.yaml", cfg.to_yaml())
        writers.write_text(folder / "best_params.yaml", to_liosam_params(cfg))
        files.update({"best.yaml": folder / "best.yaml", "best_params.yaml": folder / "best_params.yaml"})
    if study.trials:
        files.update(_plots(study, folder, names))
    return files


def _plots(study, folder: Path, names: list[str]) -> dict[str, Path]:
    import warnings

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = {}

    def save(fig, name: str) -> None:
        fig.savefig(folder / name, dpi=110, bbox_inches="tight")
        plt.close(fig)
        files[name] = folder / name

    # Optuna's plots switch the process to its "ggplot" style (plt.style.use): contained here, or
    # every figure drawn after them in this process (the next trial's, lio plot's) would change.
    with matplotlib.rc_context():
        save(_history(study, names, plt), "history.png")
        if len(names) > 1 and best_by_training(study) is not None:
            from optuna.exceptions import ExperimentalWarning
            from optuna.visualization import matplotlib as ovm

            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ExperimentalWarning)
                ax = ovm.plot_pareto_front(study, target_names=[LABELS.get(n, n) for n in names])
            ax = ax if not isinstance(ax, np.ndarray) else ax.flat[0]
            save(ax.figure, "pareto.png")
        save(_importances(study, names, plt), "importances.png")
    return files


def _history(study, names: list[str], plt):
    """The first objective per trial on a log axis: complete trials and the best so far, failed
    and pruned trials marked along the bottom; the axis ends at the last finished trial."""
    import optuna

    S = optuna.trial.TrialState
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    done = [(t.number, t.values[0]) for t in study.trials if t.state == S.COMPLETE]
    finished = [t.number for t in study.trials if t.state in (S.COMPLETE, S.FAIL, S.PRUNED)]
    if done:
        x, y = np.array(done, dtype=float).T
        ax.plot(x, y, "o", ms=5, color="tab:blue", label="trial")
        ax.step(x, np.minimum.accumulate(y), where="post", color="tab:red", label="best so far")
        if np.all(y > 0):
            ax.set_yscale("log")
    bottom = 0.02  # in axes coordinates: marks at the foot of the plot, whatever the scale
    for state, marker, color, label in ((S.FAIL, "x", "black", "failed"), (S.PRUNED, "v", "tab:gray", "pruned")):
        xs = [t.number for t in study.trials if t.state == state]
        if xs:
            ax.plot(xs, [bottom] * len(xs), marker, color=color, transform=ax.get_xaxis_transform(), label=label)
    validated = validation_of(study)
    if validated:
        vx = sorted(validated)
        vy = [validated[n].get("value") for n in vx]
        keep = [(a, b) for a, b in zip(vx, vy) if b is not None]
        if keep:
            ax.plot(*zip(*keep), "s", mfc="none", color="tab:green", ms=8, label="validation")
    ax.set_xlim(-0.5, (max(finished) if finished else 0) + 0.5)
    ax.set_xlabel("trial")
    ax.set_ylabel(LABELS.get(names[0], names[0]))
    ax.set_title(f"study '{study.study_name}': {len(done)} complete of {len(finished)} finished")
    ax.grid(True, alpha=0.3, which="both")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(loc="best", fontsize=8)
    return fig


def _importances(study, names: list[str], plt):
    """Optuna's parameter importances, or a figure that says why they cannot be ranked yet."""
    import warnings

    n = len(_complete(study))
    distinct = len({tuple(sorted(t.params.items())) for t in _complete(study)})
    why = None
    if n < MIN_TRIALS_TO_RANK or distinct < 2:
        why = f"{n} complete trials ({distinct} distinct configs): too few to rank parameters (needs {MIN_TRIALS_TO_RANK})"
    else:
        from optuna.exceptions import ExperimentalWarning
        from optuna.visualization import matplotlib as ovm

        target = (lambda t: t.values[0]) if len(names) > 1 else None
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                warnings.simplefilter("ignore", ExperimentalWarning)
                ax = ovm.plot_param_importances(study, target=target, target_name=LABELS.get(names[0], names[0]))
            return ax.figure
        except (RuntimeError, ValueError) as exc:
            why = f"parameters could not be ranked: {exc}"
    fig, ax = plt.subplots(figsize=(7.5, 2.0))
    ax.axis("off")
    ax.text(0.5, 0.5, why, ha="center", va="center", wrap=True)
    return fig


def map_rank_agreement(study) -> dict | None:
    """How well the no-reference map score ranks the complete trials as ATE does: Spearman's
    rho over trials with both scores (None when fewer than 3)."""
    from scipy.stats import spearmanr

    pairs = [(t.user_attrs["scores"].get("map"), t.user_attrs["scores"].get("ate")) for t in _complete(study)]
    pairs = [(m, a) for m, a in pairs if m is not None and a is not None]
    if len(pairs) < 3:
        return None
    m, a = np.array(pairs).T
    if np.ptp(m) == 0 or np.ptp(a) == 0:
        return None
    return {"rho": float(spearmanr(m, a).statistic), "trials": len(pairs)}


def summary(study, base: Config) -> str:
    """One screen: the best trial against trial 0 (the base config), its parameters beside
    the base values, validation scores, the Pareto front when multi-objective, and how far the
    map score agrees with ATE when both were computed."""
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

    validation = validation_of(study)

    def val(t) -> str:
        v = (validation.get(t.number) or {}).get("value")
        return f"; validation {names[0]} {v:.4g}" if v is not None else ""

    line = f"best: trial {best.number}, {shown(best)}{val(best)}"
    base_trial = next((t for t in study.trials if t.number == 0 and t.values is not None), None)
    if base_trial is not None:
        clipped = any(v != value_of(base, k) for k, v in base_trial.params.items())
        line += f" (trial 0, the base config{' clipped to the space' if clipped else ''}: {shown(base_trial)}{val(base_trial)})"
    lines.append(line)
    if validation:
        lines.append(f"train and validation {names[0]}, validated trials (best.yaml is chosen by validation):")
        for n in sorted(validation, key=lambda k: (validation[k].get("value") is None, validation[k].get("value"), k)):
            v = validation[n].get("value")
            lines.append(
                f"  trial {n}: train {study.trials[n].values[0]:.4g}, validation "
                + (f"{v:.4g}" if v is not None else f"failed ({validation[n].get('error', '')[:60]})")
            )
    for key, value in best.params.items():
        lines.append(f"  {key}: {value:.4g} (base {value_of(base, key):.4g})")
    if len(names) > 1:
        front = sorted(study.best_trials, key=lambda t: tuple(t.values))
        lines.append(f"Pareto front ({len(front)} trials): " + "; ".join(f"#{t.number} {shown(t)}" for t in front[:8]))
    if names[0] == "map":
        agreement = map_rank_agreement(study)
        if agreement is not None:
            lines.append(
                f"map score against ATE over {agreement['trials']} trials: Spearman rho {agreement['rho']:.2f} "
                "(1 ranks the configs as ATE does; trust the map objective as far as this says)"
            )
    return "\n".join(lines)
