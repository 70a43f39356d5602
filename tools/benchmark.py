"""Accuracy and speed benchmark on simulated bags. Prints figures; asserts nothing.

    python -m tools.benchmark                       # drive + walk, odometry only (GPS, loops off)
    python -m tools.benchmark --cases drive_loops,drive_gps_loops --laps 2
    python -m tools.benchmark --cases all --work /tmp/lio_bench
    python -m tools.benchmark --cases hdl64 --duration 20     # 64 beams, xyz+intensity only, no IMU

Each case simulates a bag (kept in --work and reused), runs ``lio run`` as a user would (a
subprocess, so the wall time includes start-up, bag reading and writing results), and scores
``poses.tum`` against the ground truth with evo (SE(3) alignment). Real-time factor = bag
duration / wall time of the whole command, plots included unless --no-plots; cpu_s is the
command's CPU time (user + system, its plot helper included), steadier than wall time on a
shared machine. Below each row:
start-up (process start to the first scan mapped), peak RSS (while mapping, from
``timing.json``, and over the whole command, results written included: the run's largest
process), the memory the map adds per km of route (that whole-command peak above the peak
held when the first scan was mapped), and milliseconds per mapped scan for each stage, from
``timing.json``. When kiss-icp is installed, it runs on the same bag and its row is printed
beside ours.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from lio.config import LIOSAM_GPS_OFF_TOPIC
from lio.evaluation import evaluate


@dataclass(frozen=True)
class Case:
    name: str
    profile: str
    loops: bool
    gps: bool
    imu: bool = True
    sensor: str = "vlp16"  # a key of SENSORS
    duration_s: float | None = None  # seconds instead of --laps (a 64-beam bag of two laps is 4 GB)


# ``lio simulate`` options per simulated LiDAR. hdl64: an HDL-64E-like sensor whose driver
# publishes x, y, z and intensity only (no ring, no per-point time), as KITTI's bags do.
SENSORS = {
    "vlp16": (),
    "hdl64": (
        "--layout", "xyzi", "--n-scan", "64", "--horizon-scan", "2083", "--vfov", "-24.9", "2.0", "--no-imu",
    ),
}  # fmt: skip


CASES = {
    "drive": Case("drive", "drive", loops=False, gps=False),
    "walk": Case("walk", "walk", loops=False, gps=False),
    "drive_lidar_only": Case("drive_lidar_only", "drive", loops=False, gps=False, imu=False),
    "drive_loops": Case("drive_loops", "drive", loops=True, gps=False),
    "drive_gps_loops": Case("drive_gps_loops", "drive", loops=True, gps=True),
    "walk_loops": Case("walk_loops", "walk", loops=True, gps=False),
    "hdl64": Case("hdl64", "drive", loops=False, gps=False, imu=False, sensor="hdl64", duration_s=20.0),
}
DEFAULT_CASES = "drive,walk,drive_lidar_only,drive_loops,drive_gps_loops"


def _simulate(work: Path, profile: str, laps: int, seed: int, duration_s: float | None, sensor: str = "vlp16") -> Path:
    tag = f"{profile}_laps{laps}_seed{seed}" + (f"_{duration_s:.0f}s" if duration_s else "")
    tag += f"_{sensor}" if sensor != "vlp16" else ""
    data = work / tag
    if not (data / "config.yaml").is_file():
        cmd = [sys.executable, "-m", "lio", "simulate", str(data), "--profile", profile, "--seed", str(seed)]
        cmd += ["--duration", str(duration_s)] if duration_s else ["--laps", str(laps)]
        cmd += list(SENSORS[sensor])
        print(f"simulating {tag} ...", flush=True)
        subprocess.run(cmd, check=True)
    return data


def _case_config(data: Path, case: Case, out: Path) -> Path:
    cfg = yaml.safe_load((data / "config.yaml").read_text())
    cfg.setdefault("loop", {})["enable"] = case.loops
    if not case.gps:
        cfg["topics"]["gps"] = LIOSAM_GPS_OFF_TOPIC
    if not case.imu:
        cfg["topics"]["imu"] = "/no_imu_in_this_run"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{case.name}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


_PEAK_WRAPPER = (
    "import json, resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
    "print(json.dumps({'peak_rss_kib': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}), file=sys.stderr); "
    "sys.exit(r.returncode)"
)


def run_case(case: Case, work: Path, laps: int, seed: int, duration_s: float | None, plots: bool = True) -> dict:
    data = _simulate(work, case.profile, laps, seed, duration_s, case.sensor)
    meta = json.loads((data / "metadata.json").read_text())
    out = work / "runs" / f"{data.name}_{case.name}"
    cfg_path = _case_config(data, case, work / "runs")
    bag = data / "sim.bag"
    cmd = [
        sys.executable,
        "-m",
        "lio",
        "run",
        str(bag),
        "--config",
        str(cfg_path),
        "--out",
        str(out),
        "--overwrite",
        "--quiet",
    ] + ([] if plots else ["--no-plots"])
    # Through a small wrapper whose children are this run's processes only: its ru_maxrss is
    # the peak RSS of the run's largest process over the whole command, results written
    # included (timing.json's peak is taken before they are written).
    cmd = [sys.executable, "-c", _PEAK_WRAPPER, *cmd]
    t0, r0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu_s = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)  # the helpers included
    *stderr, peak = proc.stderr.strip().splitlines() or [""]
    if proc.returncode != 0:
        return {"case": case.name, "error": ("\n".join(stderr) or proc.stdout).strip().splitlines()[-1:]}
    peak_whole_mb = json.loads(peak)["peak_rss_kib"] / 1024
    m = evaluate(data / "gt_lidar.tum", out / "poses.tum")
    report = json.loads((out / "report.json").read_text())
    timing = json.loads((out / "timing.json").read_text())
    duration = float(meta.get("duration_s", 0.0))
    rpe = next((r for r in m.get("rpe", []) if r.get("segment_m") == 100.0), {})
    return {
        "case": case.name,
        "length_m": m["gt_path_length_m"],
        "duration_s": duration,
        "wall_s": wall,
        "cpu_s": cpu_s,
        "rtf": duration / wall,
        "rel_err_pct": rpe.get("trans_pct"),
        "ate_rmse_m": m["ate_rmse_m"],
        "end_to_end_m": m["end_to_end_aligned_m"],
        "loops": report.get("loops_accepted", 0),
        "gps_factors": report.get("gps", {}).get("factors_added", 0),
        "peak_rss_mb": timing.get("peak_rss_mb"),
        "peak_rss_whole_mb": peak_whole_mb,
        "startup_s": (timing.get("startup") or {}).get("process_start_to_first_scan_mapped_s"),
        "rss_at_first_scan_mb": (timing.get("startup") or {}).get("peak_rss_mb"),
        "scans_mapped": report["scans"]["mapped"],
        "ms_per_mapped_scan": {
            k: 1e3 * v / max(report["scans"]["mapped"], 1) for k, v in timing.get("time_per_stage_s", {}).items()
        },
    }


def run_kiss_icp(work: Path, laps: int, seed: int, duration_s: float | None, profile: str) -> dict | None:
    """KISS-ICP on the same bag, when its command is on PATH (``pip install kiss-icp``).

    KISS-ICP stamps poses with the bag's record time (here 0.1 s after the header stamp) and
    4 decimals, so its poses are matched to the ground truth by order, one per scan.
    """
    exe = shutil.which("kiss_icp_pipeline")
    if exe is None:
        return None
    from lio.export import read_tum, write_tum

    data = _simulate(work, profile, laps, seed, duration_s)
    out = work / "runs" / f"{data.name}_kiss_icp"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.run(
        [exe, "--topic", "/points_raw", str(data / "sim.bag")],
        capture_output=True,
        text=True,
        cwd=out,
        env={**os.environ, "kiss_icp_out_dir": str(out / "results")},
    )
    wall = time.perf_counter() - t0
    tums = sorted(out.rglob("*_tum.txt"))
    meta = json.loads((data / "metadata.json").read_text())
    if proc.returncode != 0 or not tums:
        return {"case": f"{profile} (kiss-icp)", "error": [(proc.stderr or "no TUM file written").strip()[-200:]]}
    gt_ns, _ = read_tum(data / "gt_lidar.tum")
    _, poses = read_tum(tums[-1])
    if len(poses) != len(gt_ns):
        return {"case": f"{profile} (kiss-icp)", "error": [f"{len(poses)} poses for {len(gt_ns)} scans"]}
    est = out / "poses_header_stamps.tum"
    write_tum(est, gt_ns, poses)
    m = evaluate(data / "gt_lidar.tum", est)
    rpe = next((r for r in m.get("rpe", []) if r.get("segment_m") == 100.0), {})
    return {
        "case": f"{profile} (kiss-icp)",
        "length_m": m["gt_path_length_m"],
        "duration_s": meta["duration_s"],
        "wall_s": wall,
        "rtf": meta["duration_s"] / wall,
        "rel_err_pct": rpe.get("trans_pct"),
        "ate_rmse_m": m["ate_rmse_m"],
        "end_to_end_m": m["end_to_end_aligned_m"],
        "loops": 0,
        "gps_factors": 0,
    }


def format_rows(rows: list[dict]) -> str:
    cols = [
        ("case", "{:<18}"),
        ("length_m", "{:>8.0f}"),
        ("duration_s", "{:>7.0f}"),
        ("wall_s", "{:>7.1f}"),
        ("cpu_s", "{:>7.1f}"),
        ("rtf", "{:>5.2f}"),
        ("rel_err_pct", "{:>8.2f}"),
        ("ate_rmse_m", "{:>7.3f}"),
        ("end_to_end_m", "{:>8.3f}"),
        ("loops", "{:>5}"),
        ("gps_factors", "{:>5}"),
    ]
    head = " ".join(f"{k:>{max(len(k), 5)}}" if k != "case" else f"{k:<18}" for k, _ in cols)
    lines = [head]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['case']:<18} ERROR {r['error']}")
            continue
        cells = []
        for k, f in cols:
            v = r.get(k)
            cells.append(f.format(v) if v is not None else f"{'-':>8}")
        lines.append(" ".join(cells))
        if r.get("ms_per_mapped_scan"):
            startup = f"{r['startup_s']:.2f} s" if r.get("startup_s") is not None else "-"
            rss = f"{r['peak_rss_mb']:.0f} MB" if r.get("peak_rss_mb") is not None else "-"
            whole = f"{r['peak_rss_whole_mb']:.0f} MB" if r.get("peak_rss_whole_mb") is not None else "-"
            stages = ", ".join(f"{k} {v:.1f}" for k, v in r["ms_per_mapped_scan"].items() if v >= 0.05)
            lines.append(
                f"{'':<18} start-up {startup}, peak RSS {rss} mapping / {whole} with results written, "
                f"{r['scans_mapped']} scans mapped"
            )
            if r.get("rss_at_first_scan_mb") is not None and r.get("peak_rss_whole_mb") and r.get("length_m"):
                growth = (r["peak_rss_whole_mb"] - r["rss_at_first_scan_mb"]) / (r["length_m"] / 1000.0)
                lines.append(
                    f"{'':<18} memory: {growth:.0f} MB per km of route above the "
                    f"{r['rss_at_first_scan_mb']:.0f} MB held at the first scan"
                )
            lines.append(f"{'':<18} ms per mapped scan: {stages}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=DEFAULT_CASES, help=f"comma-separated, or 'all' ({', '.join(CASES)})")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_bench"))
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--walk-laps", type=int, default=1, help="laps of the walk route (385 m each)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None, help="seconds instead of laps")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ap.add_argument("--no-plots", action="store_true", help="run without the PNG plots")
    args = ap.parse_args(argv)
    names = list(CASES) if args.cases == "all" else [c.strip() for c in args.cases.split(",") if c.strip()]
    rows = []
    for name in names:
        if name not in CASES:
            ap.error(f"unknown case {name}; known: {', '.join(CASES)}")
        case = CASES[name]
        laps = args.laps if case.profile == "drive" else args.walk_laps
        duration_s = args.duration if args.duration is not None else case.duration_s
        rows.append(run_case(case, args.work, laps, args.seed, duration_s, plots=not args.no_plots))
        print(format_rows(rows[-1:]), flush=True)
    for profile in sorted({CASES[n].profile for n in names if CASES[n].sensor == "vlp16"}):
        row = run_kiss_icp(
            args.work, args.laps if profile == "drive" else args.walk_laps, args.seed, args.duration, profile
        )
        if row is not None:
            rows.append(row)
    print("\n" + format_rows(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
