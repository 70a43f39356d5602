"""Peak memory of ``lio run`` on a long simulated drive, and how it grows. Prints figures; asserts nothing.

    python -m tools.memory_benchmark                  # 5 min drive (~2.4 GB of bag at ~8 MB/s)
    python -m tools.memory_benchmark --minutes 1 --laps 2 --work /tmp/lio_mem
    python -m tools.memory_benchmark --standstill 60  # also a bag standing still for 60 s

``lio run`` runs in a subprocess; psutil samples its resident memory (RSS) every --interval
seconds, together with how far into the bag file the process has read (its file offset), which
maps to bag time. The keyframe count at that bag time comes from the run's keyframes.tum, so the
printed table shows whether memory follows keyframes (expected: the map is held in memory) or
bag time (a leak: something kept per scan). The standstill bag repeats the drive's 3 s rest at
the start, shifted in time, so it has many scans and almost no keyframes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil


def _simulate(work: Path, minutes: float, laps: int | None, seed: int) -> Path:
    data = work / (f"drive_{minutes:g}min_seed{seed}" + (f"_laps{laps}" if laps else ""))
    if not (data / "config.yaml").is_file():
        cmd = [
            sys.executable,
            "-m",
            "lio",
            "simulate",
            str(data),
            "--profile",
            "drive",
            "--seed",
            str(seed),
            "--duration",
            str(60.0 * minutes),
        ]
        if laps:
            cmd += ["--laps", str(laps)]
        print(f"simulating {data.name} ...", flush=True)
        subprocess.run(cmd, check=True)
    return data


def _standstill_bag(drive: Path, seconds: float) -> Path:
    """The drive's first 3 s (at rest) repeated to ``seconds``, stamps shifted; ROS1, same config."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    out = drive / f"standstill_{seconds:g}s.bag"
    if out.is_file():
        return out
    store = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([drive / "sim.bag"]) as reader:
        t0 = reader.start_time
        rest = [(c.topic, c.msgtype, t, raw) for c, t, raw in reader.messages() if t < t0 + 3 * 10**9]
        period_ns = 3 * 10**9
    print(f"writing {out.name} ...", flush=True)
    with Writer(out) as writer:
        conns = {}
        for rep in range(int(np.ceil(seconds / 3.0))):
            for topic, msgtype, t, raw in rest:
                msg = store.deserialize_ros1(raw, msgtype)
                shift = rep * period_ns
                stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec + shift
                msg.header.stamp.sec, msg.header.stamp.nanosec = stamp // 10**9, stamp % 10**9
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=store)
                writer.write(conns[topic], t + shift, store.serialize_ros1(msg, msgtype))
    return out


def _bag_offset(proc: psutil.Process, bag: Path) -> int | None:
    """How far into the bag the run has read: the furthest file offset of the run and its bag
    helper (the run itself stops reading after its first checks when the helper reads)."""
    offsets = []
    try:
        for p in (proc, *proc.children()):
            offsets += [f.position for f in p.open_files() if Path(f.path) == bag.resolve()]
    except (psutil.Error, AttributeError):
        return None
    return max(offsets) if offsets else None


def measure(bag: Path, config: Path, out: Path, interval_s: float) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "lio",
        "run",
        str(bag),
        "--config",
        str(config),
        "--out",
        str(out),
        "--overwrite",
        "--no-plots",
        "-q",
    ]
    t_start = time.perf_counter()
    child = subprocess.Popen(cmd)
    proc = psutil.Process(child.pid)
    size = bag.stat().st_size
    samples, peak = [], 0
    while child.poll() is None:
        try:
            rss = proc.memory_info().rss
        except psutil.Error:
            break
        peak = max(peak, rss)
        offset = _bag_offset(proc, bag)
        samples.append((time.perf_counter() - t_start, rss / 2**20, None if offset is None else offset / size))
        time.sleep(interval_s)
    if child.wait() != 0:
        raise SystemExit(f"lio run failed with exit code {child.returncode}")
    report = json.loads((out / "report.json").read_text())
    timing = json.loads((out / "timing.json").read_text())
    kf_t = np.loadtxt(out / "keyframes.tum", ndmin=2)[:, 0] if (out / "keyframes.tum").stat().st_size else np.zeros(0)
    duration = timing["bag_time_processed_s"]
    t0 = kf_t[0] if len(kf_t) else 0.0
    rows = []
    for wall, rss_mb, frac in samples:
        bag_t = None if frac is None else frac * duration
        kfs = None if bag_t is None else int(np.searchsorted(kf_t - t0, bag_t, side="right"))
        rows.append((wall, rss_mb, bag_t, kfs))
    return {"report": report, "timing": timing, "rows": rows, "peak_sampled_mb": peak / 2**20}


def _print(name: str, res: dict, length_m: float | None, every: int) -> None:
    rep, timing = res["report"], res["timing"]
    print(
        f"\n== {name}: {timing['bag_time_processed_s']:.0f} s of bag, {rep['scans']['read']} scans, "
        f"{rep['keyframes']} keyframes, wall {timing['wall_time_s']:.0f} s"
    )
    print(f"{'wall s':>8} {'RSS MB':>8} {'bag s':>8} {'keyframes':>10}")
    for k, (wall, rss, bag_t, kfs) in enumerate(res["rows"]):
        if k % every == 0 or k == len(res["rows"]) - 1:
            print(
                f"{wall:8.1f} {rss:8.0f} {'?' if bag_t is None else f'{bag_t:8.1f}':>8} {'?' if kfs is None else kfs:>10}"
            )
    peak = max(timing.get("peak_rss_mb") or 0.0, res["peak_sampled_mb"])
    first = (timing.get("startup") or {}).get("peak_rss_mb")
    print(f"peak RSS {timing.get('peak_rss_mb', 0):.0f} MB (timing.json), {res['peak_sampled_mb']:.0f} MB (sampled)")
    if first is not None:
        print(f"{first:.0f} MB held when the first scan was mapped; the run added {peak - first:.0f} MB after that")
    if length_m:
        print(f"{peak / (length_m / 1000.0):.0f} MB per km over {length_m:.0f} m in all", end="")
        print(f", {(peak - first) / (length_m / 1000.0):.0f} MB per km above the first scan's" if first else "", end="")
        print(f"; {peak / max(rep['keyframes'], 1):.2f} MB per keyframe")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=5.0, help="bag time of the drive (the simulator writes ~8 MB/s)")
    ap.add_argument("--laps", type=int, default=None, help="laps of the closed route (default: as --minutes allows)")
    ap.add_argument("--standstill", type=float, default=0.0, help="also run a bag standing still this many seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--interval", type=float, default=1.0, help="RSS sampling interval, s")
    ap.add_argument("--work", type=Path, default=Path("/tmp/lio_memory"))
    args = ap.parse_args(argv)
    data = _simulate(args.work, args.minutes, args.laps, args.seed)
    meta = json.loads((data / "metadata.json").read_text())
    res = measure(data / "sim.bag", data / "config.yaml", args.work / "run_drive", args.interval)
    _print("drive", res, meta["length_m"], max(1, len(res["rows"]) // 15))
    if args.standstill > 0:
        bag = _standstill_bag(data, args.standstill)
        res = measure(bag, data / "config.yaml", args.work / "run_standstill", args.interval)
        _print("standstill", res, None, max(1, len(res["rows"]) // 15))


if __name__ == "__main__":
    main()
