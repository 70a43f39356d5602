"""Does the reference-free ``map`` objective rank configs as ATE does? Prints figures; asserts nothing.

    python -m tools.map_objective_study                         # 30 trials, 40 s drive, seed 1
    python -m tools.map_objective_study --trials 30 --duration 40 --profile walk --work /tmp/lio_mapobj

It simulates a bag, runs a ``lio tune`` study of ``--trials`` trials on the default search
space with objective ``ate`` (ground truth given), and reads every completed trial's scores
back from the study: the ATE and the two map-sharpness scores (mean plane variance, which the
``map`` objective minimises, and mean map entropy). It prints Spearman's rank correlation
of each map score with ATE over the trials (scipy.stats.spearmanr), and the same with the
top-ranked trials only, which is what a search cares about.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_mapobj"))
    ap.add_argument("--profile", default="drive")
    ap.add_argument("--duration", type=float, default=40.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)

    from lio.config import load_config
    from lio.sim import simulate
    from lio.tuning import tune

    data = args.work / f"{args.profile}_{args.duration:g}s_seed{args.seed}"
    if not (data / "config.yaml").is_file():
        print(f"simulating {data.name} ...", flush=True)
        simulate(data, profile=args.profile, seed=args.seed, duration_s=args.duration)
    cfg, _ = load_config(data / "config.yaml")
    out = args.work / f"study_{data.name}_{args.trials}"
    shutil.rmtree(out, ignore_errors=True)
    study = tune([data / "sim.bag"], cfg, out, gts=[data / "gt_lidar.tum"], trials=args.trials, jobs=args.jobs)
    rows = [t.user_attrs["scores"] for t in study.trials if t.value is not None]
    ate = np.array([r["ate"] for r in rows])
    print(f"{len(rows)} of {len(study.trials)} trials complete; ATE {ate.min():.3f} .. {ate.max():.3f} m")
    half = np.argsort(ate)[: max(len(rows) // 2, 3)]
    for name in ("map", "map_entropy"):
        score = np.array([r[name] for r in rows])
        rho_all = spearmanr(score, ate).statistic
        rho_best = spearmanr(score[half], ate[half]).statistic
        print(f"{name:<24} Spearman rho with ATE: {rho_all:.3f} (all {len(rows)}), {rho_best:.3f} (best {len(half)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
