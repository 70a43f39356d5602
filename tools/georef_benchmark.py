"""Absolute accuracy of georeferenced outputs on simulated bags with known geodetic truth.

    python -m tools.georef_benchmark                        # 1-lap drive, GPS sigma 0.8 m, frame utm
    python -m tools.georef_benchmark --sigma 0.8 --laps 1 --seeds 1,2,3 --work /tmp/lio_georef

For each seed it simulates a drive whose GPS fixes have horizontal noise ``--sigma`` (vertical
twice that), runs ``lio run`` with ``output.frame: utm`` as a user would, converts the written
``poses.tum`` (UTM easting/northing) back to latitude/longitude with pyproj, and compares it
with the true latitude/longitude of the LiDAR at each scan (the simulator's ENU ground truth
through its geodetic origin, pymap3d). No alignment is applied: the figure is absolute.
Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pymap3d
import yaml
from pyproj import Transformer

from lio.io.trajfile import read_tum


def _simulate(work: Path, laps: float, seed: int, sigma: float) -> Path:
    from lio.sim import simulate

    data = work / f"drive_laps{laps:g}_seed{seed}_gps{sigma:g}"
    if not (data / "config.yaml").is_file():
        print(f"simulating {data.name} ...", flush=True)
        simulate(data, profile="drive", seed=seed, laps=laps, gps_sigma_m=sigma)
    return data


def _run(data: Path, out: Path, frame: str) -> float:
    cfg = yaml.safe_load((data / "config.yaml").read_text())
    cfg.setdefault("output", {})["frame"] = frame
    cfg_path = out.parent / f"{out.name}.yaml"
    cfg_path.parent.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(yaml.safe_dump(cfg))
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "lio", "run", str(data / "sim.bag"), "--config", str(cfg_path), "--out", str(out)]
    subprocess.run([*cmd, "--overwrite", "--no-plots"], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def score(data: Path, out: Path) -> dict:
    meta = json.loads((data / "metadata.json").read_text())
    lat0, lon0, h0 = meta["world"]["origin_lat_lon_alt"]
    georef = json.loads((out / "georef.json").read_text())
    stamps, poses = read_tum(out / "poses.tum")
    xyz = poses[:, :3, 3]
    to_geo = Transformer.from_crs(f"EPSG:{georef['epsg']}", "EPSG:4326", always_xy=True)
    lon, lat = to_geo.transform(xyz[:, 0], xyz[:, 1])
    gt_stamps, gt_poses = read_tum(data / "gt_lidar.tum")
    gt_xyz = gt_poses[:, :3, 3]
    index = {int(s): k for k, s in enumerate(gt_stamps)}
    keep = np.array([int(s) in index for s in stamps])
    truth_enu = gt_xyz[[index[int(s)] for s in stamps[keep]]]
    true_lat, true_lon, true_h = pymap3d.enu2geodetic(*truth_enu.T, lat0, lon0, h0)
    # Both in metres about the true origin, to measure the distance between the lat/lon pairs.
    e, n, _ = pymap3d.geodetic2enu(lat[keep], lon[keep], true_h, lat0, lon0, h0)
    te, tn, _ = pymap3d.geodetic2enu(true_lat, true_lon, true_h, lat0, lon0, h0)
    d = np.hypot(e - te, n - tn)
    return {
        "poses": int(keep.sum()),
        "horizontal_rms_m": float(np.sqrt(np.mean(d**2))),
        "horizontal_max_m": float(d.max()),
        "vertical_rms_m": float(np.sqrt(np.mean((xyz[keep, 2] - true_h) ** 2))),
        "fit_sigma_xy_m": georef["uncertainty"]["sigma_xy_m"],
        "fit_sigma_yaw_deg": georef["uncertainty"]["sigma_yaw_deg"],
        "gps_residual_rms_m": georef["uncertainty"]["residual_horizontal_rms_m"],
        "fixes_used": georef["fixes_used"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_georef"))
    ap.add_argument("--laps", type=float, default=1)
    ap.add_argument("--sigma", type=float, default=0.8, help="GPS horizontal noise, m")
    ap.add_argument("--seeds", default="1")
    ap.add_argument("--frame", default="utm", choices=("utm", "enu"))
    args = ap.parse_args(argv)
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        data = _simulate(args.work, args.laps, seed, args.sigma)
        out = args.work / "runs" / f"{data.name}_{args.frame}"
        wall = _run(data, out, args.frame)
        row = {"case": data.name, "wall_s": wall, **score(data, out)}
        rows.append(row)
        print(
            f"{row['case']:<28} poses {row['poses']:5d}  horizontal RMS {row['horizontal_rms_m']:.3f} m  "
            f"max {row['horizontal_max_m']:.3f} m  vertical RMS {row['vertical_rms_m']:.3f} m  "
            f"(fit sigma xy {row['fit_sigma_xy_m']:.3f} m, yaw {row['fit_sigma_yaw_deg']:.3f} deg; "
            f"GPS residual RMS {row['gps_residual_rms_m']:.2f} m over {row['fixes_used']} fixes; {wall:.0f} s)",
            flush=True,
        )
    if len(rows) > 1:
        print(f"mean horizontal RMS {np.mean([r['horizontal_rms_m'] for r in rows]):.3f} m over {len(rows)} seeds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
