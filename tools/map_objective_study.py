"""Does the reference-free ``map`` objective rank configs as ATE does? Prints figures; asserts nothing.

    python -m tools.map_objective_study                                  # 3 seeds of a 40 s drive, 12 trials each
    python -m tools.map_objective_study --profiles drive,walk --seeds 1,2,3 --trials 12 --work /tmp/lio_mapobj

For each profile and seed it simulates a bag and runs a ``lio tune`` study on the default
search space with objective ``map`` and the ground truth given, so that every complete trial
carries both its map scores (mean plane variance, which the objective minimises, and mean
map entropy) and its ATE. It prints Spearman's rank correlation of each map score with ATE
per study: over all complete trials, over the distinct configs, and over the trials below
1 m of ATE (the ones a search chooses among); then the mean and spread over the studies.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr


def _rho(score: np.ndarray, ate: np.ndarray) -> float:
    if len(score) < 3 or np.ptp(score) == 0 or np.ptp(ate) == 0:
        return float("nan")
    return float(spearmanr(score, ate).statistic)


def study_figures(study) -> dict:
    rows = [(t.params, t.user_attrs["scores"]) for t in study.trials if t.value is not None]
    ate = np.array([s["ate"] for _, s in rows])
    out = {"complete": len(rows), "trials": len(study.trials), "ate_min": ate.min(), "ate_max": ate.max()}
    distinct = {}
    for params, s in rows:
        distinct.setdefault(tuple(sorted(params.items())), s)
    good = ate < 1.0
    for name in ("map", "map_entropy"):
        score = np.array([s[name] for _, s in rows])
        d_score = np.array([s[name] for s in distinct.values()])
        d_ate = np.array([s["ate"] for s in distinct.values()])
        out[name] = {
            "all": _rho(score, ate),
            "distinct": _rho(d_score, d_ate),
            "below_1m": _rho(score[good], ate[good]),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_mapobj"))
    ap.add_argument("--profiles", default="drive")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)

    from lio.commands.tune import tune
    from lio.config import load_config
    from lio.sim import simulate

    figures = []
    for profile in args.profiles.split(","):
        for seed in [int(s) for s in args.seeds.split(",")]:
            data = args.work / f"{profile}_{args.duration:g}s_seed{seed}"
            if not (data / "config.yaml").is_file():
                print(f"simulating {data.name} ...", flush=True)
                simulate(data, profile=profile, seed=seed, duration_s=args.duration)
            cfg, _ = load_config(data / "config.yaml")
            out = args.work / f"study_{data.name}_{args.trials}"
            shutil.rmtree(out, ignore_errors=True)
            study = tune([data / "sim.bag"], cfg, out, gts=[data / "gt_lidar.tum"], trials=args.trials, jobs=args.jobs,
                         objective="map")  # fmt: skip
            f = study_figures(study)
            figures.append(f)
            print(f"{data.name}: {f['complete']} of {f['trials']} trials complete, ATE {f['ate_min']:.3f} .. "
                  f"{f['ate_max']:.3f} m")  # fmt: skip
            for name in ("map", "map_entropy"):
                r = f[name]
                print(f"  {name:<12} Spearman rho with ATE: all {r['all']:.2f}, distinct configs {r['distinct']:.2f}, "
                      f"below 1 m {r['below_1m']:.2f}", flush=True)  # fmt: skip
    for name in ("map", "map_entropy"):
        for subset in ("all", "distinct", "below_1m"):
            v = np.array([f[name][subset] for f in figures], dtype=float)
            v = v[np.isfinite(v)]
            if len(v):
                print(f"{name:<12} {subset:<9} rho over {len(v)} studies: mean {v.mean():.2f}, "
                      f"min {v.min():.2f}, max {v.max():.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
