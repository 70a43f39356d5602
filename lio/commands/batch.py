"""``lio batch``: many bags mapped with one config, in parallel, as tasks on Dask distributed.

Each bag gets its own result folder in ``--out`` (named after the bag) and is one task. The
cluster is a ``LocalCluster`` with ``jobs`` worker processes (one task each at a time), or an
existing scheduler (``lio.commands.cluster``). A bag that fails is reported with its error and the
others go on; a worker that dies has its task retried once. A bag whose folder already holds
a complete run is skipped unless ``overwrite``. ``summary.csv`` in ``--out`` has one row per
bag; it is the batch's own file (``.lio-batch.json``), and a summary.csv of the user's is
never replaced.

Everything is checked before anything runs: the bags, their result folders, the ground truth.
On SIGINT or SIGTERM the running bags are told to stop (they leave their folders as they
were), the finished ones stay in place, and summary.csv lists every bag with its status.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import signal
from dataclasses import dataclass
from pathlib import Path

from lio.commands import cluster, validate
from lio.config import Config
from lio.errors import Cancelled, ConfigError, Interrupted, LioError
from lio.io.bag import bag_kind
from lio.output import folder as outputs
from lio.output import writers
from lio.runtime import signals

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
STOP_WAIT_S = 30.0  # how long the running bags get to stop after SIGINT/SIGTERM
WORKER_MALLOC_ENV = {k: v for k, v in cluster.WORKER_ENV.items() if k.startswith("MALLOC_")}


class BatchError(LioError):
    """Some bags of a batch failed; the others' results and summary.csv were written."""


@dataclass(frozen=True)
class BagTask:
    bag: str
    out: str
    gt: str | None
    kind: str = "3d"  # "2d": a LaserScan bag, mapped by lio.slam2d


def _complete(out: Path) -> bool:
    """A finished, uninterrupted run is in ``out``: its report lists files that all exist."""
    try:
        report = json.loads((out / writers.REPORT_FILE).read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(report, dict):
        return False
    files = report.get("files") or []
    return not report.get("interrupted") and not report.get("error") and all((out / f).exists() for f in files)


def _same_inputs(out: Path, bag: Path, cfg: Config, gt: Path | None) -> None:
    """A complete run in ``out`` is kept only when it was made from this bag, config and
    ground truth; one of anything else is refused (it would be listed as this bag's)."""
    report = json.loads((out / writers.REPORT_FILE).read_text())
    made = report.get("input")
    now = outputs.run_inputs(bag, cfg, gt)
    hint = "pass --overwrite to map this bag into it again, or choose another --out"
    if not isinstance(made, dict):  # written before runs recorded their inputs: the bag's path is all there is
        was = Path(str(report.get("bag", "")))
        if was.is_absolute() and str(was) != now["bag"]:
            raise ConfigError(f"{out} holds a complete run of another bag ({was}), not of {bag}; {hint}")
        return
    if (made.get("bag"), made.get("bag_bytes")) != (now["bag"], now["bag_bytes"]):
        raise ConfigError(
            f"{out} holds a complete run of another bag ({made.get('bag')}, {made.get('bag_bytes')} bytes), not of "
            f"{bag} ({now['bag_bytes']} bytes); {hint}"
        )
    if made.get("start_s") is not None or made.get("duration_s") is not None:
        raise ConfigError(f"{out} holds a run of part of {bag} (--start/--duration), not of the whole bag; {hint}")
    if made.get("config_sha256") != now["config_sha256"]:
        raise ConfigError(f"{out} holds a complete run of {bag} made with another config; {hint}")
    if gt is not None and (made.get("gt"), made.get("gt_sha256")) != (now["gt"], now["gt_sha256"]):
        given = f"with --gt {made['gt']}" if made.get("gt") else "without --gt"
        raise ConfigError(f"{out} holds a complete run of {bag} scored {given}, not with this call's; {hint}")


def _row(task: BagTask, report: dict, timing: dict) -> dict:
    evaluation = report.get("evaluation") or {}
    rpe = next((p for p in evaluation.get("rpe", []) if p.get("trans_pct") is not None), None)
    row = {
        "bag": task.bag,
        "status": "ok",
        "out": task.out,
        "duration_s": timing.get("bag_time_processed_s", timing.get("processed_s")),
        "length_m": report.get("path_length_m"),
        "wall_s": timing.get("wall_time_s"),
        "real_time_factor": timing.get("real_time_factor"),
        "keyframes": report.get("keyframes", report.get("filter_updates")),
        "loops": report.get("loops_accepted"),
        "ate_rmse_m": evaluation.get("ate_rmse_m"),
        "rel_err_pct": rpe["trans_pct"] if rpe else None,
        "error": "",
    }
    if task.gt is not None and not validate.has_score(report):  # a score asked for that could not be computed
        why = report.get("evaluation_error", "the error is not finite: the trajectory diverged")
        row.update(status="failed", error=f"mapped into {task.out}, but --gt could not score it: {why}")
    return row


def map_bag(
    task: BagTask, cfg: Config, config_path: str | None, overwrite: bool, stop: str | None = None, threads=None
) -> dict:
    """One batch task (runs on a Dask worker): map the bag into its folder; a summary row."""
    try:
        if task.kind == "2d":
            from lio.slam2d.run2d import run_2d

            check = cluster.stop_check(stop)
            result = run_2d(task.bag, task.out, cfg, gt_path=task.gt, overwrite=overwrite, config_path=config_path,
                            progress=(lambda k, n: check()) if check is not None else None)  # fmt: skip
        else:
            from lio.pipeline import Pipeline

            result = Pipeline(cfg, progress=cluster.stop_check(stop), threads=threads).run(
                task.bag, task.out, overwrite=overwrite, gt_path=task.gt, write_plots=True, config_path=config_path
            )
    except Cancelled:
        return {"bag": task.bag, "status": "interrupted", "out": task.out, "error": "stopped before it finished"}
    except LioError as exc:
        return {"bag": task.bag, "status": "failed", "out": task.out, "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - one bag's bug must not end the batch: report it
        return {"bag": task.bag, "status": "failed", "out": task.out, "error": f"{type(exc).__name__}: {exc}"}
    return _row(task, result.report, result.timing)


def _skipped_row(task: BagTask) -> dict:
    out = Path(task.out)
    report = json.loads((out / writers.REPORT_FILE).read_text())
    timing = json.loads((out / writers.TIMING_FILE).read_text()) if (out / writers.TIMING_FILE).exists() else {}
    return {**_row(task, report, timing), "status": "skipped (complete)"}


def plan(bags, out_dir: Path, gts=None, cfg: Config | None = None, overwrite: bool = False) -> list[BagTask]:
    """The tasks, one folder per bag (its file or folder name without suffix), with absolute
    paths (a scheduler's workers run elsewhere). Checked before anything runs: every bag
    exists, names do not collide, one readable --gt per bag when given, and no bag, ground
    truth or summary is another's output."""
    from lio.io.trajfile import read_tum

    bags = [Path(b) for b in bags]
    if not bags:
        raise ConfigError("lio batch needs at least one bag")
    outputs.check_path(out_dir)
    missing = [str(b) for b in bags if not b.exists()]
    if missing:
        raise ConfigError(f"bags not found: {', '.join(missing)}")
    gts = [Path(g) for g in gts] if gts else None
    if gts is not None and len(gts) != len(bags):
        raise ConfigError(f"{len(gts)} --gt files for {len(bags)} bags: give one per bag, in the same order")
    for gt in gts or []:
        read_tum(gt, "--gt")  # a bad ground truth fails now, not after every bag was mapped
    out_dir = Path(out_dir).absolute()
    names = [b.stem if b.is_file() else b.name for b in bags]
    seen: dict[str, Path] = {}
    for name, bag in zip(names, bags):
        if name in seen:
            raise ConfigError(f"two bags would share the result folder '{name}': {seen[name]} and {bag}; rename one")
        seen[name] = bag
    for name, bag in zip(names, bags):
        if name == SUMMARY_FILE or name.startswith(outputs.MANIFEST_PREFIX):
            raise ConfigError(
                f"{bag} would be mapped into {out_dir / name}, a name the batch keeps for itself; rename or link the bag"
            )
    inputs = {f"bag {b}": b for b in bags} | {f"--gt {g}": g for g in gts or []}
    validate.not_an_output(inputs, out_dir, (SUMMARY_FILE,))
    outputs.check_folder(out_dir, (SUMMARY_FILE,), overwrite, kind="batch", resume=True)
    tasks = []
    for k, (bag, name) in enumerate(zip(bags, names)):
        task_out = out_dir / name
        if bag.is_dir() and validate.same_or_within(task_out, bag):
            raise ConfigError(
                f"the result folder {task_out} of {bag} would be inside the bag itself; choose another --out"
            )
        validate.not_an_output(inputs, task_out, writers.RUN_FAMILY)
        kind = bag_kind(bag, cfg.topics, cfg.sensor) if cfg is not None else "3d"  # a bag that cannot be read fails now
        if cfg is not None and not overwrite and _complete(task_out):
            _same_inputs(task_out, bag, cfg, gts[k] if gts else None)
        if cfg is not None and (overwrite or not _complete(task_out)):
            names_written = writers.run_names(cfg) if kind == "3d" else writers.RESULT_FILES_2D
            outputs.check_folder(task_out, names_written, overwrite)
        tasks.append(BagTask(str(bag.absolute()), str(task_out), str(gts[k].absolute()) if gts else None, kind))
    return tasks


def dask_client(jobs: int, scheduler: str | None):
    """(client, LocalCluster or None); see ``lio.commands.cluster.open_cluster``."""
    return cluster.open_cluster(jobs, scheduler)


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
    bag failed, Interrupted when stopped by a signal. ``on_done(row, done, total)`` is called
    as each bag finishes."""
    validate.number("--jobs", jobs, lo=1, hi=1024, integer=True)
    out_dir = Path(out_dir).absolute()
    tasks = plan(bags, out_dir, gts, cfg, overwrite)
    rows: dict[int, dict] = {}
    todo = []
    for k, task in enumerate(tasks):
        if not overwrite and _complete(Path(task.out)):
            rows[k] = _skipped_row(task)
        else:
            todo.append(k)
    before = {k: _staging_folders(Path(tasks[k].out)) for k in todo}  # an earlier crash's may hold results: kept
    client = dask_cluster = None
    if todo:
        client, dask_cluster = dask_client(jobs, scheduler)  # before anything is written: a bad scheduler is refused
    stage = outputs.ResultStage(out_dir, (SUMMARY_FILE,), overwrite, kind="batch", resume=True)
    stage.open()
    for done, k in enumerate(sorted(rows), 1):
        if on_done is not None:
            on_done(rows[k], done, len(tasks))
    stopped_by = None
    seen = len(signals.received)
    tail = contextlib.ExitStack()  # signals deferred from the end of the try on: none is lost between
    try:
        if todo:
            threads = cluster.task_threads(jobs, scheduler)
            stopped_by = _run_tasks(client, tasks, todo, rows, cfg, config_path, overwrite, on_done, threads)
        tail.enter_context(signals.deferred())
    except KeyboardInterrupt:  # between the last bag and here: the rows are complete
        stopped_by = signals.received[-1] if signals.received else signal.SIGINT
    finally:
        with tail, signals.deferred():  # what finished is kept and listed, whatever signal comes now
            if client is not None:
                cluster.close(client, dask_cluster)
            for k in todo:
                rows.setdefault(k, {"bag": tasks[k].bag, "status": "interrupted", "out": tasks[k].out, "error": ""})
                if rows[k]["status"] == "interrupted":
                    _leave_as_it_was(Path(tasks[k].out), before[k])
            ordered = [rows[k] for k in range(len(tasks))]
            write_summary(stage.path / SUMMARY_FILE, ordered)
            stage.commit()
    if stopped_by is None and len(signals.received) > seen:  # came while the results were put in place
        stopped_by = signals.received[-1]
    if stopped_by is not None:
        done = sum(r["status"] == "ok" for r in ordered)
        raise Interrupted(
            f"interrupted by {signal.Signals(stopped_by).name}: {done} of {len(ordered)} bags mapped; the unfinished "
            f"ones left their folders as they were; {out_dir / SUMMARY_FILE} lists all",
            stopped_by,
        )
    failed = [r for r in ordered if r["status"] == "failed"]
    if failed:
        raise BatchError(
            f"{len(failed)} of {len(ordered)} bags failed ("
            + "; ".join(f"{Path(r['bag']).name}: {r['error']}" for r in failed)
            + f"); the others are in {out_dir}, and {out_dir / SUMMARY_FILE} lists all"
        )
    return ordered


def _run_tasks(client, tasks, todo, rows, cfg, config_path, overwrite, on_done, threads) -> int | None:
    """Submit the bags and collect them as they finish; on SIGINT/SIGTERM tell the running
    ones to stop and wait for them. Returns the signal, or None."""

    stop = cluster.StopSignal(Path(tasks[0].out).parent)
    try:
        return _collect(client, tasks, todo, rows, cfg, config_path, overwrite, on_done, stop, threads)
    finally:
        stop.close()


def _collect(client, tasks, todo, rows, cfg, config_path, overwrite, on_done, stop, threads) -> int | None:
    from dask.distributed import as_completed

    futures = {
        client.submit(
            map_bag, tasks[k], cfg, config_path, overwrite, stop.name, threads, retries=TASK_RETRIES, pure=False
        ): k
        for k in todo
    }

    def collect(future) -> None:
        k = futures[future]
        try:
            rows[k] = future.result()
        except Exception as exc:  # noqa: BLE001 - the task's worker died twice, or the cluster failed
            rows[k] = {"bag": tasks[k].bag, "status": "failed", "out": tasks[k].out, "error": repr(exc)}
        if on_done is not None:
            on_done(rows[k], len(rows), len(tasks))

    try:
        for future in as_completed(futures, loop=client.loop):
            collect(future)
        return None
    except KeyboardInterrupt:
        signum = signals.received[-1] if signals.received else signal.SIGINT
    with signals.deferred():  # a second Ctrl-C must not cut the stopping short
        stop.set()
        pending = [f for f in futures if futures[f] not in rows]
        try:
            for future in as_completed(pending, timeout=STOP_WAIT_S, loop=client.loop):
                collect(future)
        except Exception:  # noqa: BLE001 - TimeoutError: the cluster is closed on them
            pass
    return signum


def _staging_folders(folder: Path) -> set[str] | None:
    """The staging folders in a bag's result folder; None when the folder does not exist."""
    if not folder.is_dir():
        return None
    return {p.name for p in folder.iterdir() if p.name.startswith(outputs.STAGING_PREFIX)}


def _leave_as_it_was(folder: Path, before: set[str] | None) -> None:
    """After a run was stopped or its worker killed: no staging folder this batch made is
    left, nor the folder itself when the batch made it and it is empty."""
    now = _staging_folders(folder)
    if now is None:
        return
    for name in now - (before or set()):
        path = folder / name
        if path.is_dir() and not path.is_symlink():
            outputs.remove_tree(path)
    try:
        if before is None and not any(folder.iterdir()):
            folder.rmdir()
    except OSError:
        pass


def write_summary(path: Path, rows: list[dict]) -> Path:
    return write_csv(path, rows, SUMMARY_COLUMNS)


def write_csv(path: Path, rows: list[dict], columns) -> Path:
    """A CSV of ``rows`` (missing values empty), written atomically."""
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(columns), lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: "" if row.get(c) is None else row.get(c) for c in columns})
    writers.write_text(path, text.getvalue())
    return path
