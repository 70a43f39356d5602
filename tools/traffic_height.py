"""Does moving traffic pull the estimate? Prints figures; asserts nothing.

    python -m tools.traffic_height --work /tmp/lio_traffic [--seeds 1,2,3] [--duration 60]

Per seed, four bags of one route (the benchmark's drive):

- ``drive``: the street without traffic;
- ``traffic``: the same route with 80 moving cars and pedestrians (``lio simulate --traffic
  80``, which also parks more cars along the kerbs);
- ``unseen``: the traffic bag again, with every return from a moving agent left out of the
  scan. The agents still block the rays behind them, so this is what a perfect moving-object
  filter would hand the run: the occlusion and the parked cars of the traffic world, and no
  point on anything that moves;
- ``parked``: the traffic world's kerbs full of parked cars, and no moving agent at all (no
  returns and no occlusion from them).

Each runs through ``lio run`` with the benchmark's config (GPS and loops off). Printed per bag:
ATE (SE(3) fit), RMS of the height error after that fit, the largest height error along
gravity (``report.json`` imu.up_in_map) with the first poses aligned, and IMU resets.
If ``traffic`` is close to ``unseen``, the points on moving things do not move the estimate,
and what separates ``traffic`` from ``drive`` is what the traffic hides; ``parked`` against
``drive`` is the part the extra parked cars play.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import yaml

from lio.config import LIOSAM_GPS_OFF_TOPIC
from lio.output.evaluation import associate

TRAFFIC = 80
KINDS = (("drive", 0, False), ("parked", 0, False), ("traffic", TRAFFIC, False), ("unseen", TRAFFIC, True))


def _simulate(out: Path, seed: int, duration_s: float, traffic: int, unseen: bool, parked: bool = False) -> Path:
    if (out / "config.yaml").is_file():
        return out
    import lio.sim as sim

    build_world = sim.build_world
    if parked:
        sim.build_world = lambda seed, vegetation=False, more_parked=False: build_world(seed, vegetation, True)

    if unseen:
        render = sim.render_scan

        def without_agents(*args, **kwargs):
            pts = render(*args, **kwargs)
            if pts.agent_id is not None:
                keep = pts.agent_id < 0
                for name in ("xyz_lidar", "intensity", "ring", "t_rel_s", "range_m", "class_id", "agent_id", "column"):
                    value = getattr(pts, name)
                    if value is not None:
                        setattr(pts, name, value[keep])
            return pts

        sim.render_scan = without_agents
    try:
        print(f"simulating {out.name} ...", flush=True)
        sim.simulate(out, profile="drive", seed=seed, duration_s=duration_s, traffic=traffic)
    finally:
        sim.build_world = build_world
        if unseen:
            sim.render_scan = render
    return out


def _run(data: Path, out: Path) -> None:
    cfg = yaml.safe_load((data / "config.yaml").read_text())
    cfg.setdefault("loop", {})["enable"] = False
    cfg["topics"]["gps"] = LIOSAM_GPS_OFF_TOPIC
    cfg_path = data / "traffic_height.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    cmd = [sys.executable, "-m", "lio", "run", str(data / "sim.bag"), "--config", str(cfg_path), "--out", str(out)]
    subprocess.run(cmd + ["--overwrite", "--quiet", "--no-plots"], check=True)


def _figures(data: Path, run: Path) -> dict:
    gt, est = associate(data / "gt_lidar.tum", run / "poses.tum", align="se3")
    err = est.positions_xyz - gt.positions_xyz
    report = json.loads((run / "report.json").read_text())
    up = np.asarray(report["imu"].get("up_in_map") or [0.0, 0.0, 1.0])
    gt0, est0 = associate(data / "gt_lidar.tum", run / "poses.tum", align="none")
    height = (est0.positions_xyz - est0.positions_xyz[0]) @ up - (gt0.positions_xyz[:, 2] - gt0.positions_xyz[0, 2])
    return {
        "ate_m": float(np.sqrt((err**2).sum(axis=1).mean())),
        "z_rms_m": float(np.sqrt((err[:, 2] ** 2).mean())),
        "height_max_m": float(np.abs(height).max()),
        "imu_resets": len(report["imu"].get("resets", [])),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the bags and runs (kept and reused)")
    ap.add_argument("--seeds", default="1,2,3")
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args(argv)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        for kind, traffic, unseen in KINDS:
            data = _simulate(args.work / f"seed{seed}_{kind}", seed, args.duration, traffic, unseen, kind == "parked")
            run = args.work / "runs" / f"seed{seed}_{kind}"
            _run(data, run)
            rows.append({"seed": seed, "bag": kind, **_figures(data, run)})
    print(f"{'seed':>4} {'bag':8} {'ATE m':>7} {'z RMS m':>8} {'height max m':>12} {'resets':>6}")
    for r in rows:
        print(
            f"{r['seed']:>4} {r['bag']:8} {r['ate_m']:7.3f} {r['z_rms_m']:8.3f} {r['height_max_m']:12.2f} {r['imu_resets']:6d}"
        )
    for kind, *_ in KINDS:
        ate = [r["ate_m"] for r in rows if r["bag"] == kind]
        print(f"{kind:8} ATE geometric mean {float(np.exp(np.mean(np.log(ate)))):.4f} m over {len(ate)} seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
