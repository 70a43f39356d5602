"""Accuracy and speed benchmark on simulated and real bags. Prints figures; asserts nothing.

    python -m tools.benchmark                       # drive + walk, odometry only (GPS, loops off)
    python -m tools.benchmark --cases drive_loops,drive_gps_loops --laps 2
    python -m tools.benchmark --cases all --work /tmp/lio_bench
    python -m tools.benchmark --cases hdl64 --duration 20     # 64 beams, xyz+intensity only, no IMU
    python -m tools.benchmark --cases kitti,kitti_2hz --real-source SOVA   # real KITTI scans
    python -m tools.benchmark --score --real-source SOVA --json now.json --baseline before.json

**The accuracy score** (``--score``): every simulated case of SCORE_CASES over ``--seeds``
(3 by default; a seed is another town and route), each ``--score-duration`` seconds, plus every
real case, combined as the geometric mean of their ATE; the worst case (the largest ATE
relative to its own case's geometric mean over seeds) is printed beside it. Single-seed ATE
moves by tens of percent for changes that are neutral on average, so a change is judged by
the score: with ``--baseline`` (an earlier ``--json``) the score may rise by at most
SCORE_TOLERANCE (3 %) and no case's geometric mean by more than CASE_TOLERANCE (15 %); the
verdict is printed. Real cases come from public repositories via ``tools.real_data``
(``--real-source``: prime-slam/sova as ``fetch`` brings it); without a source they are skipped
and the score says so.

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
import importlib.util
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
from lio.output.evaluation import evaluate

PROJECT_PACKAGES = ("lio", "features", "factors", "loop")  # what `lio run` imports from the tree
ROOT = Path(__file__).resolve().parents[1]


def stale_bytecode(root: Path = ROOT) -> list[Path]:
    """The project's modules whose cached bytecode (``__pycache__``, timestamp-checked as Python
    writes it by default) is missing or older than their source. Where Python may not write
    bytecode (PYTHONDONTWRITEBYTECODE, CI images), every process of every run compiles these
    again: 24 edited modules cost 67 ms of compiling per process, inside the start-up figures."""
    return [
        source for package in PROJECT_PACKAGES for source in sorted((root / package).rglob("*.py")) if _stale(source)
    ]


def _stale(source: Path) -> bool:
    try:
        header = Path(importlib.util.cache_from_source(str(source))).read_bytes()[:16]
    except OSError:
        return True
    if len(header) < 16 or header[:4] != importlib.util.MAGIC_NUMBER:
        return True
    flags, mtime, size = (int.from_bytes(header[k : k + 4], "little") for k in (4, 8, 12))
    st = source.stat()
    return flags == 0 and (mtime != int(st.st_mtime) & 0xFFFFFFFF or size != st.st_size & 0xFFFFFFFF)


def warn_stale_bytecode() -> None:
    if not (os.environ.get("PYTHONDONTWRITEBYTECODE") or sys.flags.dont_write_bytecode):
        return  # the first run writes what it compiled
    stale = stale_bytecode()
    if stale:
        print(
            f"note: {len(stale)} of the project's modules have stale bytecode, and Python may not write it here "
            "(PYTHONDONTWRITEBYTECODE): every process of every run compiles them again, inside the figures below. "
            f"`python -m compileall -q {' '.join(PROJECT_PACKAGES)}` first (setup.sh does).",
            flush=True,
        )


@dataclass(frozen=True)
class Case:
    name: str
    profile: str
    loops: bool
    gps: bool
    imu: bool = True
    sensor: str = "vlp16"  # a key of SENSORS
    duration_s: float | None = None  # seconds instead of --laps (a 64-beam bag of two laps is 4 GB)
    world: tuple[str, ...] = ()  # more `lio simulate` options: the harder worlds and sensors


# ``lio simulate`` options per simulated LiDAR. hdl64: an HDL-64E-like sensor whose driver
# publishes x, y, z and intensity only (no ring, no per-point time), as KITTI's bags do.
SENSORS = {
    "vlp16": (),
    "hdl64": (
        "--layout", "xyzi", "--n-scan", "64", "--horizon-scan", "2083", "--vfov", "-24.9", "2.0", "--no-imu",
    ),
    # An Ouster OS1-128-like sensor: 128 x 2048 at 10 Hz, ring and time fields, its own IMU.
    "os128": ("--layout", "ouster", "--n-scan", "128", "--horizon-scan", "2048", "--vfov", "-22.5", "22.5"),
}  # fmt: skip


REAL_CASES = {
    # name: (tools.real_data sequence folder, what it is)
    "kitti": ("kitti_sova_10hz", "KITTI odometry, HDL-64E, 101 scans at 10 Hz, LiDAR only (prime-slam/sova)"),
    "kitti_2hz": ("kitti_sova_2hz", "the same thinned to 2 Hz: 3.4 m between sweeps"),
}
CASES = {
    "drive": Case("drive", "drive", loops=False, gps=False),
    "walk": Case("walk", "walk", loops=False, gps=False),
    "drive_lidar_only": Case("drive_lidar_only", "drive", loops=False, gps=False, imu=False),
    "drive_loops": Case("drive_loops", "drive", loops=True, gps=False),
    "drive_gps_loops": Case("drive_gps_loops", "drive", loops=True, gps=True),
    "walk_loops": Case("walk_loops", "walk", loops=True, gps=False),
    "hdl64": Case("hdl64", "drive", loops=False, gps=False, imu=False, sensor="hdl64", duration_s=20.0),
    "os128": Case("os128", "drive", loops=False, gps=False, sensor="os128", duration_s=10.0),
    # The harder worlds (lio simulate's options): compare each with "drive" on the same seed.
    "traffic": Case("traffic", "drive", loops=False, gps=False, world=("--traffic", "80")),
    "vegetation": Case("vegetation", "drive", loops=False, gps=False, world=("--vegetation",)),
    "tunnel": Case("tunnel", "tunnel", loops=False, gps=False),
    "noisy": Case(
        "noisy", "drive", loops=False, gps=False, world=("--range-noise", "0.03", "--dropout", "0.1", "--mixed-pixels")
    ),
    "walk_consumer_imu": Case("walk_consumer_imu", "walk", loops=False, gps=False, world=("--imu-noise", "consumer")),
    "car_2hz": Case(
        "car_2hz",
        "drive",
        loops=False,
        gps=False,
        imu=False,
        world=("--rate-hz", "2", "--n-scan", "32", "--vfov", "-25", "15", "--self-returns", "--no-imu"),
    ),  # fmt: skip
}
DEFAULT_CASES = "drive,walk,drive_lidar_only,drive_loops,drive_gps_loops"
SCORE_CASES = (
    "drive", "walk", "drive_lidar_only", "drive_gps_loops", "hdl64", "traffic", "vegetation", "tunnel", "noisy",
    "walk_consumer_imu", "car_2hz",
)  # fmt: skip
SCORE_SEEDS = "1,2,3"
SCORE_DURATION_S = 60.0
SCORE_TOLERANCE = 0.03
CASE_TOLERANCE = 0.15


def _simulate(
    work: Path, profile: str, laps: int, seed: int, duration_s: float | None, sensor: str = "vlp16", world=()
) -> Path:
    tag = f"{profile}_laps{laps}_seed{seed}" + (f"_{duration_s:.0f}s" if duration_s else "")
    tag += f"_{sensor}" if sensor != "vlp16" else ""
    tag += ("_" + "".join(w.strip("-").replace(".", "p") for w in world)) if world else ""
    data = work / tag
    if not (data / "config.yaml").is_file():
        cmd = [sys.executable, "-m", "lio", "simulate", str(data), "--profile", profile, "--seed", str(seed)]
        cmd += ["--duration", str(duration_s)] if duration_s else ["--laps", str(laps)]
        cmd += list(SENSORS[sensor]) + list(world)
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
    data = _simulate(work, case.profile, laps, seed, duration_s, case.sensor, case.world)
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
    z_err_m = _height_error_m(data / "gt_lidar.tum", out / "poses.tum")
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
        "z_err_max_m": z_err_m,
        "imu_resets": len(report.get("imu", {}).get("resets", [])),
        "peak_rss_mb": timing.get("peak_rss_mb"),
        "peak_rss_whole_mb": peak_whole_mb,
        "startup_s": (timing.get("startup") or {}).get("process_start_to_first_scan_mapped_s"),
        "rss_at_first_scan_mb": (timing.get("startup") or {}).get("peak_rss_mb"),
        "scans_mapped": report["scans"]["mapped"],
        "ms_per_mapped_scan": {
            k: 1e3 * v / max(report["scans"]["mapped"], 1) for k, v in timing.get("time_per_stage_s", {}).items()
        },
    }


def _height_error_m(gt: Path, est: Path) -> float:
    """The largest height error with the first poses aligned (not SE(3)-fitted, which would
    tilt a climbing estimate level): how far the estimate drifts up or down."""
    import numpy as np

    from lio.output.evaluation import associate

    g, e = associate(gt, est, align="origin")
    return float(np.abs(e.positions_xyz[:, 2] - g.positions_xyz[:, 2]).max())


def real_data(work: Path, source: Path | None) -> Path | None:
    """The folder of the real sequences (tools.real_data), written from ``source`` once."""
    folder = work / "real"
    if all((folder / seq / "metadata.json").is_file() for seq, _ in REAL_CASES.values()):
        from tools.real_data import refresh_config

        for seq, _ in REAL_CASES.values():
            refresh_config(folder / seq)
        return folder
    if source is None:
        return None
    from tools.real_data import Source, kitti_sequences

    kitti_sequences(Source(source), [1, 5], folder)
    return folder


def run_real_case(name: str, work: Path, source: Path | None, plots: bool = True) -> dict:
    """A real sequence mapped with its own config.yaml, as a user would run it."""
    folder = real_data(work, source)
    if folder is None:
        return {"case": name, "error": ["no real data: give --real-source (prime-slam/sova, brought in with fetch)"]}
    data = folder / REAL_CASES[name][0]
    out = work / "runs" / f"real_{name}"
    cmd = [sys.executable, "-m", "lio", "run", str(data / "sim.bag"), "--config", str(data / "config.yaml"),
           "--out", str(out), "--overwrite", "--quiet"] + ([] if plots else ["--no-plots"])  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"case": name, "error": (proc.stderr.strip() or proc.stdout).splitlines()[-1:]}
    m = evaluate(data / "gt_lidar.tum", out / "poses.tum")
    meta = json.loads((data / "metadata.json").read_text())
    return {
        "case": name,
        "real": True,
        "length_m": m["gt_path_length_m"],
        "duration_s": meta["duration_s"],
        "wall_s": wall,
        "rtf": meta["duration_s"] / wall,
        "ate_rmse_m": m["ate_rmse_m"],
        "end_to_end_m": m["end_to_end_aligned_m"],
        "loops": 0,
        "gps_factors": 0,
    }


def kiss_icp_real(name: str, work: Path) -> dict | None:
    """KISS-ICP on a real sequence, beside ours (its poses matched to the scans in order)."""
    exe = shutil.which("kiss_icp_pipeline") or os.environ.get("KISS_ICP_PIPELINE")
    folder = work / "real"
    if exe is None or not (folder / REAL_CASES[name][0] / "sim.bag").is_file():
        return None
    return _kiss_on(exe, folder / REAL_CASES[name][0], work / "runs" / f"real_{name}_kiss_icp", f"{name} (kiss-icp)")


def score(rows: list[dict]) -> dict:
    """The accuracy score of ``rows`` (see the module docstring): geometric mean of ATE over
    every run, each case's geometric mean over its seeds, and the worst case."""
    import math

    good = [r for r in rows if "error" not in r and r.get("ate_rmse_m") and "(kiss-icp)" not in r["case"]]
    if not good:
        return {"score_m": None, "runs": 0, "cases": {}, "failed": [r["case"] for r in rows if "error" in r]}
    per_case: dict[str, list[float]] = {}
    for r in good:
        per_case.setdefault(r["case"], []).append(float(r["ate_rmse_m"]))
    gmean = {c: math.exp(sum(math.log(v) for v in vs) / len(vs)) for c, vs in per_case.items()}
    all_ate = [float(r["ate_rmse_m"]) for r in good]
    worst = max(good, key=lambda r: float(r["ate_rmse_m"]) / gmean[r["case"]])
    return {
        "score_m": math.exp(sum(math.log(v) for v in all_ate) / len(all_ate)),
        "runs": len(all_ate),
        "cases": {c: {"gmean_ate_m": g, "runs": len(per_case[c]), "ate_m": per_case[c]} for c, g in gmean.items()},
        "worst": {"case": worst["case"], "seed": worst.get("seed"), "ate_m": worst["ate_rmse_m"]},
        "failed": [r["case"] for r in rows if "error" in r],
    }


def verdict(now: dict, before: dict) -> list[str]:
    """The acceptance rule against a baseline score: the score up at most 3 %, no case's
    geometric mean up more than 15 %, no case lost."""
    import math

    lines = []
    ok = True
    if now["score_m"] is None or before.get("score_m") is None:
        return ["no score to compare"]
    common = sorted(set(now["cases"]) & set(before["cases"]))

    def common_score(result: dict) -> float:  # over the cases both runs have: new cases would move it
        ate = [v for c in common for v in result["cases"][c]["ate_m"]]
        return math.exp(sum(math.log(v) for v in ate) / len(ate))

    b, n = common_score(before), common_score(now)
    change = n / b - 1.0
    ok &= change <= SCORE_TOLERANCE
    lines.append(
        f"score over the {len(common)} cases both have: {b:.4f} -> {n:.4f} m ({change:+.1%}; at most "
        f"+{SCORE_TOLERANCE:.0%})"
    )
    for case, c in sorted(now["cases"].items()):
        b = before["cases"].get(case)
        if b is None:
            lines.append(f"  {case:<18} {c['gmean_ate_m']:.4f} m (new case)")
            continue
        ch = c["gmean_ate_m"] / b["gmean_ate_m"] - 1.0
        bad = ch > CASE_TOLERANCE
        ok &= not bad
        lines.append(
            f"  {case:<18} {b['gmean_ate_m']:.4f} -> {c['gmean_ate_m']:.4f} m ({ch:+.1%}){'  WORSE' if bad else ''}"
        )
    lost = [c for c in before["cases"] if c not in now["cases"]]
    if lost or now.get("failed"):
        ok = False
        lines.append(f"  failed now: {sorted(set(lost) | set(now.get('failed', [])))}")
    lines.append("verdict: " + ("acceptable" if ok else "NOT acceptable (the score or a case got worse than allowed)"))
    return lines


def run_kiss_icp(work: Path, laps: int, seed: int, duration_s: float | None, profile: str) -> dict | None:
    """KISS-ICP on the same bag, when its command is on PATH (``pip install kiss-icp``).

    KISS-ICP stamps poses with the bag's record time (here 0.1 s after the header stamp) and
    4 decimals, so its poses are matched to the ground truth by order, one per scan.
    """
    return run_kiss_icp_case(Case(profile, profile, loops=False, gps=False), work, laps, seed, duration_s)


def run_kiss_icp_case(case: Case, work: Path, laps: int, seed: int, duration_s: float | None) -> dict | None:
    """KISS-ICP on a case's own bag (its sensor and world), when it is installed."""
    exe = shutil.which("kiss_icp_pipeline") or os.environ.get("KISS_ICP_PIPELINE")
    if exe is None:
        return None
    data = _simulate(work, case.profile, laps, seed, duration_s, case.sensor, case.world)
    return _kiss_on(exe, data, work / "runs" / f"{data.name}_kiss_icp", f"{case.name} (kiss-icp)")


def _kiss_on(exe: str, data: Path, out: Path, label: str) -> dict:
    from lio.output.writers import read_tum, write_tum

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
        return {"case": label, "error": [(proc.stderr or "no TUM file written").strip()[-200:]]}
    gt_ns, _ = read_tum(data / "gt_lidar.tum")
    _, poses = read_tum(tums[-1])
    if len(poses) != len(gt_ns):
        return {"case": label, "error": [f"{len(poses)} poses for {len(gt_ns)} scans"]}
    est = out / "poses_header_stamps.tum"
    write_tum(est, gt_ns, poses)
    m = evaluate(data / "gt_lidar.tum", est)
    rpe = next((r for r in m.get("rpe", []) if r.get("segment_m") == 100.0), {})
    return {
        "case": label,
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
            if r.get("z_err_max_m") is not None:
                lines.append(
                    f"{'':<18} height error at most {r['z_err_max_m']:.2f} m (first poses aligned), "
                    f"{r.get('imu_resets', 0)} IMU resets"
                )
    return "\n".join(lines)


def compare(now_json: Path, before_json: Path) -> None:
    """The verdict of one --json against another, without running anything."""
    now = json.loads(Path(now_json).read_text())["score"]
    before = json.loads(Path(before_json).read_text())["score"]
    print("\n".join(verdict(now, before)))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    known = ", ".join([*CASES, *REAL_CASES])
    ap.add_argument(
        "--cases",
        default=None,
        help=f"comma-separated, or 'all' ({known}); default {DEFAULT_CASES}, or with --score the score's cases "
        "(a subset given with --score scores just those: a quick look, not the score)",
    )
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_bench"))
    ap.add_argument("--laps", type=int, default=2)
    ap.add_argument("--walk-laps", type=int, default=1, help="laps of the walk route (385 m each)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", default=None, help="comma-separated seeds: each simulated case once per seed")
    ap.add_argument("--duration", type=float, default=None, help="seconds instead of laps")
    ap.add_argument("--score", action="store_true", help=f"the accuracy score: {', '.join(SCORE_CASES)} + real cases")
    ap.add_argument("--score-duration", type=float, default=SCORE_DURATION_S, help="seconds of each scored sim bag")
    ap.add_argument("--real-source", type=Path, default=None, help="prime-slam/sova (fetch's git dir or a checkout)")
    ap.add_argument("--baseline", type=Path, default=None, help="an earlier --json: print the verdict against it")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows (and the score) here")
    ap.add_argument("--no-plots", action="store_true", help="run without the PNG plots")
    ap.add_argument("--no-kiss", action="store_true", help="do not run KISS-ICP beside (when it is installed)")
    ap.add_argument("--compare", type=Path, default=None, help="with --baseline: the verdict of this --json, no runs")
    args = ap.parse_args(argv)
    if args.compare is not None:
        compare(args.compare, args.baseline)
        return 0
    if args.score:
        names = [*SCORE_CASES, *REAL_CASES] if args.cases is None else [c.strip() for c in args.cases.split(",") if c]
        seeds = [int(v) for v in (args.seeds or SCORE_SEEDS).split(",")]
        duration = args.score_duration
    else:
        cases = args.cases or DEFAULT_CASES
        names = [*CASES, *REAL_CASES] if cases == "all" else [c.strip() for c in cases.split(",") if c]
        seeds = [int(v) for v in args.seeds.split(",")] if args.seeds else [args.seed]
        duration = args.duration
    warn_stale_bytecode()
    rows = []
    for name in names:
        if name in REAL_CASES:
            rows.append(run_real_case(name, args.work, args.real_source, plots=not args.no_plots))
            print(format_rows(rows[-1:]), flush=True)
            if not args.no_kiss and (row := kiss_icp_real(name, args.work)) is not None:
                rows.append(row)
                print(format_rows(rows[-1:]), flush=True)
            continue
        if name not in CASES:
            ap.error(f"unknown case {name}; known: {known}")
        case = CASES[name]
        laps = args.laps if case.profile == "drive" else args.walk_laps
        duration_s = duration if duration is not None else case.duration_s
        if case.duration_s is not None and args.score:
            duration_s = min(case.duration_s, duration)  # the 64-beam case stays short
        for seed in seeds:
            row = run_case(case, args.work, laps, seed, duration_s, plots=not args.no_plots)
            row["seed"] = seed
            rows.append(row)
            print(format_rows(rows[-1:]), flush=True)
    if not args.no_kiss and not args.score:
        for profile in sorted({CASES[n].profile for n in names if n in CASES and CASES[n].sensor == "vlp16"}):
            row = run_kiss_icp(
                args.work, args.laps if profile == "drive" else args.walk_laps, args.seed, args.duration, profile
            )
            if row is not None:
                rows.append(row)
        for name in [n for n in names if n in CASES and CASES[n].sensor != "vlp16"]:  # 64 and 128 beams
            case = CASES[name]
            duration_s = args.duration if args.duration is not None else case.duration_s
            row = run_kiss_icp_case(case, args.work, args.laps, args.seed, duration_s)
            if row is not None:
                rows.append(row)
    print("\n" + format_rows(rows))
    result = score(rows)
    if result["score_m"] is not None:
        print(f"\naccuracy score: {result['score_m']:.4f} m, geometric mean of ATE over {result['runs']} runs")
        for case, c in result["cases"].items():
            print(
                f"  {case:<18} {c['gmean_ate_m']:.4f} m over {c['runs']} ({', '.join(f'{v:.3f}' for v in c['ate_m'])})"
            )
        w = result["worst"]
        print(
            f"  worst: {w['case']}"
            + (f" seed {w['seed']}" if w.get("seed") is not None else "")
            + f", {w['ate_m']:.3f} m"
        )
        if result["failed"]:
            print(f"  failed: {', '.join(result['failed'])}")
        missing = [n for n in names if n in REAL_CASES and not any(r["case"] == n and "error" not in r for r in rows)]
        if missing:
            print(f"  without the real cases {', '.join(missing)}: the score is not comparable to one with them")
    if args.baseline is not None:
        before = json.loads(args.baseline.read_text()).get("score") or {}
        print("\n" + "\n".join(verdict(result, before)))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "score": result}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
