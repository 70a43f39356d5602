"""2D benchmark: GraphSLAM and GMapping on simulated TurtleBot3 routes. Prints figures; asserts nothing.

    python -m tools.benchmark2d                                   # house, 3 laps, seed 0
    python -m tools.benchmark2d --profiles turtlebot-house,turtlebot-world --seeds 0,1
    python -m tools.benchmark2d --profiles turtlebot-office --seeds 0,1,2   # bare corridor, look-alike offices
    python -m tools.benchmark2d --work /tmp/lio_bench2d --laps 4

Each case simulates a bag (kept in --work and reused), runs ``lio run`` once per method as a
user would (a subprocess: the wall time includes start-up, reading the bag and writing the
results), and prints from each report.json: ATE RMSE against the ground truth (SE(3)
alignment, evo), loops closed and how many of them are off (their two keyframes placed
relative to each other more than 0.3 m from the truth: a loop between look-alike places that
the graph followed), occupied-cell F1 of map.pgm against the true grid (tolerance
5 cm per axis), wall time and real-time factor (bag time / wall time). The raw wheel
odometry's ATE is printed for reference. The issue's acceptance figures: on a house route
with at least three loops, graphslam ATE <= 0.05 m, gmapping <= 0.10 m, F1 >= 0.8 for both,
both faster than real time on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import yaml

METHODS = ("graphslam", "gmapping")


def simulate(work: Path, profile: str, seed: int, laps: int) -> Path:
    from lio.sim.turtlebot import simulate_2d

    folder = work / f"{profile}_seed{seed}_laps{laps}"
    if not (folder / "metadata.json").is_file():
        simulate_2d(folder, profile, seed=seed, laps=laps)
    return folder


def run(folder: Path, method: str, out: Path) -> dict:
    cfg = yaml.safe_load((folder / "config.yaml").read_text())
    cfg.setdefault("slam2d", {})["method"] = method
    cfg_path = out.parent / f"{out.name}.yaml"
    out.parent.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    cmd = [
        sys.executable, "-m", "lio", "run", str(folder / "sim.bag"), "--config", str(cfg_path), "--out", str(out),
        "--overwrite", "--quiet", "--gt", str(folder / "gt_base.tum"), "--true-map", str(folder / "true_map.yaml"),
    ]  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    report = json.loads((out / "report.json").read_text())
    report["command_wall_s"] = wall
    return report


LOOP_OFF_M = 0.3


def loops_off(folder: Path, out: Path, report: dict) -> int:
    """Loops whose two keyframes end up placed relative to each other more than LOOP_OFF_M from
    the truth: a loop between two look-alike places that the graph followed."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    if not report.get("loops"):
        return 0
    kf = np.loadtxt(out / "keyframes.tum", ndmin=2)
    gt = np.loadtxt(folder / "gt_base.tum", ndmin=2)
    at = {round(t, 6): row for t, row in zip(gt[:, 0], gt)}

    def relative(a, b):
        R = Rotation.from_quat(a[4:8])
        return R.inv().apply(b[1:4] - a[1:4])

    off = 0
    for i, j in report["loops"]:
        gi, gj = at.get(round(kf[i, 0], 6)), at.get(round(kf[j, 0], 6))
        if gi is None or gj is None:
            continue
        off += int(np.linalg.norm(relative(kf[i], kf[j]) - relative(gi, gj)) > LOOP_OFF_M)
    return off


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profiles", default="turtlebot-house")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--laps", type=int, default=3)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_bench2d"))
    args = ap.parse_args(argv)
    header = (
        f"{'case':<34}{'method':<16}{'ATE (m)':>9}{'loops':>7}{'off':>5}{'map F1':>8}{'P':>7}{'R':>7}{'wall (s)':>10}"
        f"{'x RT':>7}"
    )
    print(header)
    for profile in args.profiles.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            folder = simulate(args.work, profile, seed, args.laps)
            meta = json.loads((folder / "metadata.json").read_text())
            bag_s = float(meta["duration_s"])
            case = f"{profile} s{seed} {meta['laps']} laps {meta['length_m']:.0f} m"
            for k, method in enumerate(METHODS):
                out = args.work / "runs" / f"{folder.name}_{method}"
                r = run(folder, method, out)
                if k == 0 and "odometry_evaluation" in r:
                    print(f"{case:<34}{'wheel odometry':<16}{r['odometry_evaluation']['ate_rmse_m']:>9.3f}")
                agree = r.get("map_agreement", {})
                wall = r["command_wall_s"]
                print(
                    f"{case:<34}{method:<16}{r['evaluation']['ate_rmse_m']:>9.3f}{r['loops_accepted']:>7d}"
                    f"{loops_off(folder, out, r):>5d}"
                    f"{agree.get('f1', float('nan')):>8.3f}{agree.get('precision', float('nan')):>7.3f}"
                    f"{agree.get('recall', float('nan')):>7.3f}{wall:>10.1f}{bag_s / wall:>7.1f}"
                )
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
