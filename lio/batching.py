"""``lio batch``: many bags mapped with one config, in parallel, as tasks on Dask distributed.

Each bag gets its own result folder in ``--out`` (named after the bag) and is one task. The
cluster is a ``LocalCluster`` with ``jobs`` worker processes (one task each at a time), or an
existing scheduler. A bag that fails is reported with its error and the others go on; a worker
that dies has its task retried once. A bag whose folder already holds a complete run is
skipped unless ``overwrite``. ``summary.csv`` in ``--out`` has one row per bag.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path

from lio import export
from lio.config import Config
from lio.errors import ConfigError, LioError

SUMMARY_FILE = "summary.csv"
SUMMARY_COLUMNS = (
    "bag",
    "status",
    "out",
    "duration_s",
    "length_m",
    "wall_s",
    "real_time_factor",
    "keyframes",
    "loops",
    "ate_rmse_m",
    "rel_err_pct",
    "error",
)
TASK_RETRIES = 1  # a task whose worker died runs once more elsewhere
# Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, and setting any of glibc's
# malloc thresholds turns off its adaptive mmap threshold: every array above 128 KiB was then
# mapped and unmapped afresh (75,000 times for one VLP-16 drive), which made a mapping run in a
# worker 45 % slower (34.9 against 24.2 s; 16.7 against 2.0 s of system time). Fixed at the
# ceiling glibc's adaptation reaches on 64-bit (32 MiB, trim at twice that), as in a plain run.
WORKER_MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": 32 << 20, "MALLOC_TRIM_THRESHOLD_": 64 << 20}


class BatchError(LioError):
    """Some bags of a batch failed; the others' results and summary.csv were written."""


@dataclass(frozen=True)
class BagTask:
    bag: str
    out: str
    gt: str | None


def _complete(out: Path) -> bool:
    """A finished, uninterrupted run is in ``out``: its report lists files that all exist."""
    try:
        report = json.loads((out / export.REPORT_FILE).read_text())
    except (OSError, ValueError):
        return False
    files = report.get("files") or []
    return not report.get("interrupted") and not report.get("error") and all((out / f).exists() for f in files)


def _row(task: BagTask, report: dict, timing: dict) -> dict:
    evaluation = report.get("evaluation") or {}
    rpe = next((p for p in evaluation.get("rpe", []) if p.get("trans_pct") is not None), None)
    return {
        "bag": task.bag,
        "status": "ok",
        "out": task.out,
        "duration_s": timing.get("bag_time_processed_s"),
        "length_m": report.get("path_length_m"),
        "wall_s": timing.get("wall_time_s"),
        "real_time_factor": timing.get("real_time_factor"),
        "keyframes": report.get("keyframes"),
        "loops": report.get("loops_accepted"),
        "ate_rmse_m": evaluation.get("ate_rmse_m"),
        "rel_err_pct": rpe["trans_pct"] if rpe else None,
        "error": "",
    }


def map_bag(task: BagTask, cfg: Config, config_path: str | None, overwrite: bool) -> dict:
    """One batch task (runs on a Dask worker): map the bag into its folder; a summary row."""
    from lio.pipeline import Pipeline

    try:
        result = Pipeline(cfg).run(
            task.bag, task.out, overwrite=overwrite, gt_path=task.gt, write_plots=True, config_path=config_path
        )
    except LioError as exc:
        return {"bag": task.bag, "status": "failed", "out": task.out, "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - one bag's bug must not end the batch: report it
        return {"bag": task.bag, "status": "failed", "out": task.out, "error": f"{type(exc).__name__}: {exc}"}
    return _row(task, result.report, result.timing)


def _skipped_row(task: BagTask) -> dict:
    out = Path(task.out)
    report = json.loads((out / export.REPORT_FILE).read_text())
    timing = json.loads((out / export.TIMING_FILE).read_text()) if (out / export.TIMING_FILE).exists() else {}
    return {**_row(task, report, timing), "status": "skipped (complete)"}


def plan(bags, out_dir: Path, gts=None) -> list[BagTask]:
    """The tasks, one folder per bag (its file or folder name without suffix); checked before
    anything runs: every bag exists, names do not collide, one --gt per bag when given."""
    bags = [Path(b) for b in bags]
    if not bags:
        raise ConfigError("lio batch needs at least one bag")
    missing = [str(b) for b in bags if not b.exists()]
    if missing:
        raise ConfigError(f"bags not found: {', '.join(missing)}")
    gts = [Path(g) for g in gts] if gts else None
    if gts is not None and len(gts) != len(bags):
        raise ConfigError(f"{len(gts)} --gt files for {len(bags)} bags: give one per bag, in the same order")
    names = [b.stem if b.is_file() else b.name for b in bags]
    seen: dict[str, Path] = {}
    for name, bag in zip(names, bags):
        if name in seen:
            raise ConfigError(f"two bags would share the result folder '{name}': {seen[name]} and {bag}; rename one")
        seen[name] = bag
    return [
        BagTask(str(bag), str(out_dir / name), str(gts[k]) if gts else None)
        for k, (bag, name) in enumerate(zip(bags, names))
    ]


def dask_client(jobs: int, scheduler: str | None):
    """A Dask client: of the cluster at ``scheduler``, or of a new LocalCluster with ``jobs``
    single-threaded worker processes (started with ``WORKER_MALLOC_ENV``); (client, that
    cluster or None)."""
    import dask
    from dask.distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler), None
    # The nannies read the environment their workers start with when they are made.
    with dask.config.set({"distributed.nanny.pre-spawn-environ": WORKER_MALLOC_ENV}):
        # Dashboard on any free port: two studies on one machine must not fight over 8787.
        cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=":0")
    return Client(cluster), cluster


def batch(
    bags,
    cfg: Config,
    out_dir,
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    gts=None,
    overwrite: bool = False,
    config_path: str | None = None,
    on_done=None,
) -> list[dict]:
    """Map ``bags`` with ``cfg``, one result folder each in ``out_dir``; returns the summary rows
    (also in ``out_dir/summary.csv``) in bag order. Raises BatchError after writing them when a
    bag failed. ``on_done(row, done, total)`` is called as each bag finishes."""
    if jobs < 1:
        raise ConfigError(f"--jobs must be at least 1, got {jobs}")
    out_dir = Path(out_dir)
    tasks = plan(bags, out_dir, gts)
    rows: dict[int, dict] = {}
    todo = []
    for k, task in enumerate(tasks):
        if not overwrite and _complete(Path(task.out)):
            rows[k] = _skipped_row(task)
        else:
            todo.append(k)
    out_dir.mkdir(parents=True, exist_ok=True)
    for k in sorted(rows):
        if on_done is not None:
            on_done(rows[k], len(rows), len(tasks))
    if todo:
        from dask.distributed import as_completed

        client, cluster = dask_client(jobs, scheduler)
        try:
            futures = {
                client.submit(map_bag, tasks[k], cfg, config_path, overwrite, retries=TASK_RETRIES, pure=False): k
                for k in todo
            }
            for future in as_completed(futures):
                k = futures[future]
                try:
                    rows[k] = future.result()
                except Exception as exc:  # noqa: BLE001 - the task's worker died twice, or the cluster failed
                    rows[k] = {"bag": tasks[k].bag, "status": "failed", "out": tasks[k].out, "error": repr(exc)}
                if on_done is not None:
                    on_done(rows[k], len(rows), len(tasks))
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    ordered = [rows[k] for k in range(len(tasks))]
    write_summary(out_dir / SUMMARY_FILE, ordered)
    failed = [r for r in ordered if r["status"] == "failed"]
    if failed:
        raise BatchError(
            f"{len(failed)} of {len(ordered)} bags failed ("
            + "; ".join(f"{Path(r['bag']).name}: {r['error']}" for r in failed)
            + f"); the others are in {out_dir}, and {out_dir / SUMMARY_FILE} lists all"
        )
    return ordered


def write_summary(path: Path, rows: list[dict]) -> Path:
    return write_csv(path, rows, SUMMARY_COLUMNS)


def write_csv(path: Path, rows: list[dict], columns) -> Path:
    """A CSV of ``rows`` (missing values empty), written atomically."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(columns), lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: "" if row.get(c) is None else row.get(c) for c in columns})
    export.write_text(path, text.getvalue())
    return path
