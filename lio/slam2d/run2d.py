"""`lio run` on a LaserScan bag: check the inputs, run graphslam or gmapping, write the results.

Results (all in --out, staged and moved into place together, as for 3D runs):
``map.pgm`` + ``map.yaml`` (ROS map_server format), ``poses.tum`` (base frame at every scan,
in the map frame = the base at the first scan), ``keyframes.tum``, ``odometry.tum`` (the raw
wheel odometry in the same frame, for reference), ``trajectory.png``, ``map.png``,
``report.json``, ``config.yaml`` and ``run.log``. Ctrl-C stops at the next scan and saves what
was estimated so far.
"""

from __future__ import annotations

import logging
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lio.commands import validate
from lio.config import Config
from lio.errors import Interrupted, LioError, NothingMapped
from lio.io.trajfile import read_tum
from lio.output import folder, writers
from lio.runtime import threads
from lio.runtime.run_control import RunLog, StopFlag
from lio.slam2d import grid as grid_mod
from lio.slam2d import pose2
from lio.slam2d.bag2d import Inputs2D, adopt_log_extrinsic, read_inputs
from lio.slam2d.graphslam import Estimate2D, GraphSlam2D
from lio.slam2d.motion import coverage_warnings, deskew, odometry_at_scans, trim_to_odometry

log = logging.getLogger("lio")

RESULT_FILES_2D = writers.RESULT_FILES_2D
MAP_AGREEMENT_TOLERANCE_M = 0.05


@dataclass
class Run2DResult:
    out_dir: Path | None
    files: list
    report: dict
    estimate: Estimate2D
    grid: np.ndarray  # int8 OCCUPIED / FREE / UNKNOWN, cropped
    spec: grid_mod.GridSpec
    odometry: np.ndarray | None  # raw wheel odometry at the scans, map frame
    stamps_ns: np.ndarray
    timing: dict = field(default_factory=dict)


DEFAULT_MAX_URANGE_M = 80.0  # GMapping's maxUrange default: beyond it a laser's range_max is not used


def usable_range_m(inputs: Inputs2D, cfg: Config) -> float:
    """slam2d.maxUrange when set, else GMapping's 80 m; never beyond the laser's range_max."""
    r_max = float(np.median(inputs.range_max))
    return min(cfg.slam2d.maxUrange if cfg.slam2d.maxUrange > 0 else DEFAULT_MAX_URANGE_M, r_max)


def make_method(cfg: Config, max_range_m: float, method: str | None = None):
    method = method or cfg.slam2d.method
    if method == "gmapping":
        from lio.slam2d.gmapping import GMapping2D

        return GMapping2D(cfg.slam2d, max_range_m)
    return GraphSlam2D(cfg.slam2d, max_range_m)


def estimate_map(inputs: Inputs2D, est: Estimate2D, cfg: Config, max_range_m: float):
    """The occupancy grid (cropped) and its spec: every scan of the method's map (graphslam: all
    of them; gmapping: its updates, as its best particle's map) laid at its estimated pose."""
    n = len(est.T_map_base)
    idx = np.arange(n) if est.map_scans is None else np.asarray(est.map_scans)
    T_map_laser = pose2.compose(est.T_map_base[idx], np.asarray(cfg.slam2d.base_T_laser))
    spec = grid_mod.GridSpec.around(T_map_laser[:, :2], max_range_m + 2 * cfg.slam2d.delta, cfg.slam2d.delta)
    count = grid_mod.CountGrid(spec)
    count.add_scans(T_map_laser, inputs.angles[idx], inputs.ranges[idx], inputs.range_min[idx], max_range_m)
    return grid_mod.crop(count.occupancy(cfg.slam2d.occ_thresh), count.spec)


def _map_frame_gt(gt_path: Path, stamps_ns: np.ndarray):
    """Ground truth (stamps, T_world_base) and T_world_map: the truth at the first scan, since
    the map frame is the base at the first scan."""
    stamps, T = read_tum(gt_path, "--gt")
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    gt = np.column_stack([T[:, 0, 3], T[:, 1, 3], yaw])
    return stamps, gt, pose2.interpolate(stamps_ns[:1], stamps, gt)[0]


def run_2d(
    bag_path: Path,
    out_dir: Path | None,
    cfg: Config,
    *,
    start_s: float | None = None,
    duration_s: float | None = None,
    overwrite: bool = False,
    gt_path: Path | None = None,
    true_map: Path | None = None,
    write_plots: bool = True,
    notes: list | None = None,
    config_path: Path | None = None,
    method: str | None = None,
    progress=None,
) -> Run2DResult:
    """Map a LaserScan bag; every input is checked before ``out_dir`` is touched."""
    wall0 = time.perf_counter()
    method = method or cfg.slam2d.method
    threads.use_threads(cfg.mapping.threads)
    bag_path = Path(bag_path)
    out_dir = Path(out_dir) if out_dir is not None else None
    gt_path = Path(gt_path) if gt_path is not None else None
    true_map = Path(true_map) if true_map is not None else None
    names = tuple(n for n in RESULT_FILES_2D if write_plots or n not in writers.PLOT_FILES_2D)
    if out_dir is not None:
        validate.out_not_in_bag(out_dir, bag_path)
        folder.check_folder(out_dir, names, overwrite)
        validate.not_an_output(
            {"--gt": gt_path, "--true-map": true_map, "--config": config_path, "the bag": bag_path},
            out_dir,
            RESULT_FILES_2D,
        )
    gt_stamps_ns = read_tum(gt_path, "--gt")[0] if gt_path is not None else None
    if true_map is not None:
        _read_true_map(true_map)
    with StopFlag() as stop:
        inputs = read_inputs(bag_path, cfg.topics, start_s, duration_s)
        adopt_log_extrinsic(inputs, cfg)
        if gt_stamps_ns is not None and len(inputs.stamps_ns):
            span_s = (inputs.stamps_ns[0] * 1e-9, inputs.stamps_ns[-1] * 1e-9)
            validate.gt_overlaps(gt_stamps_ns, span_s, path=gt_path)
        if cfg.slam2d.laser_upside_down:  # z down: a beam counter-clockwise in the laser is clockwise above
            inputs.angles = -inputs.angles
        if method == "gmapping":
            trim_to_odometry(inputs)
        inputs.warnings.extend(coverage_warnings(inputs))
        deskew(inputs, cfg.slam2d.base_T_laser)
        for w in list(notes or []) + inputs.warnings:
            log.warning(w)
        max_range_m = usable_range_m(inputs, cfg)
        runner = make_method(cfg, max_range_m, method)
        if stop.signal is not None:
            raise Interrupted(f"interrupted by {signal.Signals(stop.signal).name}; nothing was written", stop.signal)
        t_method = time.perf_counter()

        def stopped(k: int, n: int) -> bool:
            if progress is not None:
                progress(k, n)
            return stop.signal is not None

        est = runner.run(inputs, stopped)
        method_s = time.perf_counter() - t_method
        if len(est.T_map_base) == 0:
            signum = stop.signal or signal.SIGINT
            raise Interrupted(f"interrupted by {signal.Signals(signum).name} before the first scan", signum)
        t_map = time.perf_counter()
        grid, spec = estimate_map(inputs, est, cfg, max_range_m)
        map_s = time.perf_counter() - t_map
        if not np.any(grid == 100) and stop.signal is None:
            b = inputs.beams
            raise NothingMapped(
                f"{bag_path}: the map has no occupied cell: of {b['total']} beams {b['valid']} returned within the "
                f"laser's limits and none within the usable range ({max_range_m:g} m, slam2d.maxUrange); check "
                "range_min/range_max of the scans and slam2d.maxUrange"
            )
        result = _result(inputs, est, grid, spec, cfg, method, gt_path, true_map, notes, config_path)
        result.report["input"] = folder.run_inputs(bag_path, cfg, gt_path, start_s, duration_s)
        wall_s = time.perf_counter() - wall0
        processed_s = (int(inputs.stamps_ns[len(est.T_map_base) - 1]) - int(inputs.stamps_ns[0])) * 1e-9
        result.timing = {
            "wall_time_s": wall_s,
            "method_s": method_s,
            "map_s": map_s,
            "processed_s": processed_s,
            "real_time_factor": processed_s / wall_s if wall_s > 0 else None,
        }
        if stop.signal is not None:
            result.report["interrupted"] = {
                "signal": signal.Signals(stop.signal).name,
                "scans_estimated": len(est.T_map_base),
            }
        if out_dir is not None:
            _save(result, out_dir, cfg, overwrite, write_plots, gt_path, stop)
        if stop.signal is not None:
            raise Interrupted(
                f"run interrupted by {signal.Signals(stop.signal).name} after {len(est.T_map_base)} of "
                f"{len(inputs.stamps_ns)} scans; what was estimated is saved in {out_dir}",
                stop.signal,
            )
    return result


def _read_true_map(path: Path):
    try:
        return grid_mod.read_map(path)
    except (OSError, KeyError, TypeError, ValueError, IndexError) as err:
        raise LioError(f"--true-map: {err} (give a map_server map.yaml and its image)") from None


def _result(inputs, est, grid, spec, cfg, method, gt_path, true_map, notes, config_path) -> Run2DResult:
    n = len(est.T_map_base)
    stamps = inputs.stamps_ns[:n]
    odom = odometry_at_scans(inputs)
    odom_map = pose2.between(odom[:1], odom[:n]) if odom is not None else None
    counts = np.bincount((grid.ravel().astype(np.int16) + 1), minlength=102)
    report = {
        "mode": "2d",
        "method": method,
        "bag": str(inputs.bag_path),
        "config": str(config_path) if config_path else None,
        "topics": {"scan": inputs.scan_topic, "wheel_odom": inputs.odom_topic, "imu": inputs.imu_topic},
        "laser_frame": inputs.frame_id,
        "scans": {
            "read": inputs.scans_read,
            "used": int(len(inputs.stamps_ns)),
            "estimated": n,
            "skipped": inputs.skipped,
        },
        "beams": inputs.beams,
        "deskewed_scans": inputs.deskewed,
        "usable_range_m": usable_range_m(inputs, cfg),
        "keyframes" if method == "graphslam" else "filter_updates": int(len(est.keyframe_scans)),
        "loops_accepted": len(est.loops),
        "loops": [[int(i), int(j)] for i, j in est.loops],
        "counts": est.counts,
        "map": {
            "resolution_m": spec.resolution_m,
            "width": spec.shape[1],
            "height": spec.shape[0],
            "origin": [spec.origin_xy[0], spec.origin_xy[1], 0.0],
            "occupied_cells": int(counts[101]),
            "free_cells": int(counts[1]),
            "unknown_cells": int(counts[0]),
        },
        "path_length_m": float(np.sum(np.hypot(*np.diff(est.T_map_base[:, :2], axis=0).T))) if n > 1 else 0.0,
        "warnings": list(notes or []) + list(inputs.warnings),
    }
    result = Run2DResult(None, [], report, est, grid, spec, odom_map, stamps)
    if gt_path is not None:
        try:
            _evaluate(result, gt_path, true_map)
        except LioError as exc:  # a ground truth that does not fit the run must not lose its results
            report["warnings"].append(f"evaluation against {gt_path} failed: {exc}")
            report["evaluation_error"] = str(exc)
            log.warning(report["warnings"][-1])
    elif true_map is not None:
        report["map_agreement"] = _agreement(grid, spec, true_map, np.zeros(3))
        report["map_agreement"]["note"] = "no --gt: the map frame is taken as the true map's frame"
    return result


def _agreement(grid, spec, true_map: Path, T_world_map) -> dict:
    true_grid, true_spec = _read_true_map(true_map)
    est_xy = pose2.transform(T_world_map, grid_mod.occupied_xy(grid, spec))
    agreement = grid_mod.map_agreement(est_xy, grid_mod.occupied_xy(true_grid, true_spec), MAP_AGREEMENT_TOLERANCE_M)
    agreement["true_map"] = str(true_map)
    return agreement


def _evaluate(result: Run2DResult, gt_path: Path, true_map: Path | None) -> None:
    from lio.output.evaluation import evaluate

    gt_stamps, gt, T_world_map = _map_frame_gt(gt_path, result.stamps_ns)
    est_world = pose2.compose(T_world_map, result.estimate.T_map_base)
    result.report["evaluation"] = _ate(evaluate, gt_path, result.stamps_ns, est_world)
    if result.odometry is not None:
        result.report["odometry_evaluation"] = _ate(
            evaluate, gt_path, result.stamps_ns, pose2.compose(T_world_map, result.odometry)
        )
    if true_map is not None:
        result.report["map_agreement"] = _agreement(result.grid, result.spec, true_map, T_world_map)


def _ate(evaluate, gt_path: Path, stamps_ns, poses_world) -> dict:
    from evo.core.trajectory import PoseTrajectory3D

    T = pose2.to_matrix4(poses_world)
    traj = PoseTrajectory3D(poses_se3=list(T), timestamps=np.asarray(stamps_ns, dtype=np.float64) * 1e-9)
    m = evaluate(gt_path, traj, align="se3", segment_lengths_m=())  # ATE only: RPE costs seconds in evo
    return {k: m[k] for k in ("align", "matched_poses", "ate_rmse_m", "ate_mean_m", "ate_max_m", "gt_path_length_m")}


def _save(result: Run2DResult, out_dir: Path, cfg: Config, overwrite: bool, write_plots: bool, gt_path, stop) -> None:
    names = tuple(n for n in RESULT_FILES_2D if write_plots or n not in writers.PLOT_FILES_2D)
    stage = folder.ResultStage(out_dir, names, overwrite, family=writers.RUN_FAMILY)
    path = stage.open()
    try:
        with RunLog(path / writers.RUN_LOG_FILE):
            log.info("lio run (2d, %s) %s", result.report["method"], result.report["bag"])
            for w in result.report["warnings"]:
                log.warning(w)
            est = result.estimate
            grid_mod.write_map(path / "map.yaml", result.grid, result.spec)
            writers.write_tum(path / "poses.tum", result.stamps_ns, pose2.to_matrix4(est.T_map_base))
            writers.write_tum(
                path / "keyframes.tum", result.stamps_ns[est.keyframe_scans], pose2.to_matrix4(est.T_map_keyframe)
            )
            if result.odometry is not None:
                writers.write_tum(path / "odometry.tum", result.stamps_ns, pose2.to_matrix4(result.odometry))
            writers.write_text(path / writers.CONFIG_FILE, cfg.to_yaml())
            if write_plots and not stop.again:
                from lio.slam2d import plots2d

                gt = _gt_in_map(gt_path, result.stamps_ns) if gt_path is not None else None
                plots2d.plot_trajectory(path / "trajectory.png", result, gt)
                plots2d.plot_map(path / "map.png", result, gt)
            writers.write_report(path / writers.TIMING_FILE, result.timing)  # wall-clock times: not in report.json
            result.report["manifest"] = (
                ".lio-run.json"  # where the folder records what the run wrote (lio.output.folder)
            )
            writers.write_report(path / "report.json", result.report)
        result.files = stage.commit()
    except BaseException:
        if stage.path is not None:
            log.error("results kept in %s", stage.path)
        raise
    result.out_dir = Path(out_dir)


def _gt_in_map(gt_path: Path, stamps_ns) -> np.ndarray:
    _, gt, T_world_map = _map_frame_gt(gt_path, stamps_ns)
    return pose2.compose(pose2.inverse(T_world_map), gt)
