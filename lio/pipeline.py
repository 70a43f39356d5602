"""The offline LIO-SAM pipeline: bag → deskew → features → scan-to-map → iSAM2 → map files.

``Pipeline(config).run(bag, out_dir)`` is the whole job, used by ``lio run`` and from Python
alike. Messages stream in bag order through LIO-SAM's stages, one module each, talking
through the small records of ``lio.io.records``:

1. sensor sync (``lio.sync``): the process-interval gate and the wait for IMU coverage;
2. odometry (``lio.imu.odometry``): the sweep's motion and the pose guess, from the IMU or from
   constant velocity (``SweepMotion``);
3. image projection and deskew (``lio.features.image_projection``), then LOAM features
   (``lio.features.extraction``): ``CloudInfo``;
4. map optimisation (``lio.mapping.optimization``): scan-to-map registration, keyframes, the iSAM2 graph
   with GPS factors;
5. loop closure (``lio.loop.closure``): a ``LoopConstraint`` joins the graph.

Where each piece runs is ``lio.runtime.processes``' choice, not the stages': with
numberOfCores above 1, the bag read, the gate and each scan's range image and feature choice
run in a helper process and loop ICP in another; the records and loop answers join the run
at the same points as in one process, so the result is the same. This module wires the
stages, owns the stop flag and the timers, and returns a ``RunResult``.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import time
from pathlib import Path

import numpy as np

from lio.commands import validate
from lio.config import Config
from lio.errors import Cancelled, ConfigError, Interrupted, NothingMapped, OutputError, SensorError
from lio.features.extraction import cloud_info
from lio.features.image_projection import deskew_cloud
from lio.frontend import prepare_scan, timed
from lio.imu.odometry import make_odometry
from lio.io import self_returns
from lio.io.bag import BagReader
from lio.io.records import GpsFix, GpsOdom, ImuRun, ImuSample, Scan
from lio.io.trajfile import read_tum
from lio.loop.closure import LoopClosure
from lio.mapping.large_motion import refine_lidar_only
from lio.mapping.optimization import MapOptimizer
from lio.output import folder, georef, results, writers
from lio.output.report import ScanReport, build_result, nothing_mapped_reason
from lio.output.results import RunResult
from lio.runtime import threads as parallel
from lio.runtime.plot_worker import PlotWorker
from lio.runtime.processes import Processes
from lio.runtime.run_control import RunLog, StopFlag, Timers
from lio.sync import SensorSync, preflight

log = logging.getLogger("lio")

IMU_LEAD_S = 0.5  # IMU read before --start, so the first scan's sweep is covered
DESKEW_POSE_SAMPLES = 11  # poses predicted across a sweep for deskew interpolation
ROBUST_MIN_KEYFRAMES = 5


class Pipeline:
    """Runs a bag through LIO-SAM's stages with one config. Reusable: each run starts fresh.

    ``loop_detector`` and ``loop_verifier`` replace the loop stage's candidate search
    (a ``lio.loop.detector.LoopDetector``) and its ICP verification (``lio.loop.icp.verify_loop``).
    """

    def __init__(
        self, config: Config | None = None, *, progress=None, loop_detector=None, loop_verifier=None, threads=None
    ) -> None:
        self.config = config or Config()
        # Cores this run may use (helpers, parallel kernels): the config's numberOfCores unless
        # the caller shares the machine among runs (lio batch, lio tune). Results do not depend on it.
        self.threads = self.config.mapping.threads if threads is None else int(threads)
        self.progress = progress  # callable(bag_t_s, bag_start_s, bag_end_s, info: dict) or None
        self.loop_detector = loop_detector
        self.loop_verifier = loop_verifier

    def run(
        self,
        bag_path: str | Path,
        out_dir: str | Path | None = None,
        *,
        start_s: float | None = None,
        duration_s: float | None = None,
        overwrite: bool = False,
        gt_path: str | Path | None = None,
        write_plots: bool = True,
        notes: list[str] | None = None,
        config_path: str | Path | None = None,
    ) -> RunResult:
        """Map one bag. With ``out_dir``, every result file is written there (also when interrupted).

        Everything is checked before ``out_dir`` is touched: the options, the ground truth, the
        bag and its topics, the first scan's fields. Results are staged inside ``out_dir`` and
        moved into place as one set (``lio.output.folder``). A run that maps nothing raises
        ``NothingMapped`` and writes nothing; an interrupted one saves what it mapped, then
        raises ``Interrupted``.
        """
        validate.window(start_s, duration_s)
        parallel.use_threads(self.threads)
        out = Path(out_dir) if out_dir is not None else None
        names = writers.run_names(self.config, write_plots)
        if out is not None:
            validate.out_not_in_bag(out, Path(bag_path))
            folder.check_folder(out, names, overwrite)
            validate.not_an_output(
                {"--gt": gt_path, "--config": config_path, "the bag": bag_path}, out, writers.RESULT_FILES
            )
        gt_stamps_ns = read_tum(gt_path, "--gt")[0] if gt_path is not None else None  # fails now, not after the run
        wall0 = time.perf_counter()
        stage = folder.ResultStage(out, names, overwrite, family=writers.RUN_FAMILY) if out is not None else None
        with (
            StopFlag() as stop,
            BagReader(bag_path, self.config.topics, self.config.sensor) as reader,
            Processes(self.threads) as processes,
        ):
            validate.window(start_s, duration_s, reader.duration_s)
            if gt_stamps_ns is not None:
                lo_s = reader.start_s + (start_s or 0.0)
                hi_s = (
                    reader.start_s + reader.duration_s
                    if duration_s is None
                    else min(lo_s + duration_s, reader.start_s + reader.duration_s)
                )
                validate.gt_overlaps(gt_stamps_ns, (lo_s, hi_s), path=gt_path)
            processes.read_bag_beside(reader, start_s, duration_s)  # started before the checks
            preflight(reader, self.config, start_s)
            cfg, vehicle = self_returns.adapt(reader, self.config, start_s, duration_s)
            georef.check_frame(cfg, reader.has_gps, reader.gps_type, cfg.topics.gps)
            georef.check_fixes(reader, cfg, start_s, duration_s)
            if stop.signal is not None:
                raise Interrupted(
                    f"interrupted by {signal.Signals(stop.signal).name} before mapping started; nothing was written",
                    stop.signal,
                )
            if stage is not None:
                stage.open()
            with (
                processes.start_helpers(plots=stage is not None and write_plots, loops=cfg.loop.enable),
                RunLog(stage.path / writers.RUN_LOG_FILE if stage is not None else None),
            ):
                log.info("lio run %s --config %s --out %s", bag_path, config_path, out)
                # Keyframe features wait on disk in the staging folder (lio.mapping.keyframes.FeatureArchive).
                spill_dir = stage.path if stage is not None else None
                run = _Run(cfg, reader, self.loop_detector, self.loop_verifier, processes.loop_worker, spill_dir)
                run.vehicle_returns = vehicle
                if vehicle is not None and vehicle.get("warning"):
                    run.warnings.append(vehicle["warning"])
                run.after_first_scan = processes.launchers()
                run.warnings.extend(notes or [])
                interrupted, error = self._read(run, reader, stop, stage, start_s, duration_s, wall0, processes)
                result = build_result(
                    cfg=run.cfg,
                    mapper=run.mapper,
                    odometry=run.odometry,
                    loops=run.loops,
                    scans=run.scans.to_dict(run.sync),
                    mapped=run.scans.mapped,
                    warnings=run.warnings,
                    timers=run.timers,
                    processed_s=run.processed_s(),
                    vehicle_returns=run.vehicle_returns,
                    reader=reader,
                    bag_path=bag_path,
                    config_path=config_path,
                    wall_s=time.perf_counter() - wall0,
                    interrupted=interrupted,
                    error=error,
                )
                result.report["input"] = folder.run_inputs(bag_path, self.config, gt_path, start_s, duration_s)
                log.info(
                    "mapped %d of %d scans into %d keyframes, %d loops closed, in %.1f s (%.1fx real time)",
                    run.scans.mapped,
                    run.sync.read,
                    len(result.keyframe_poses),
                    result.report["loops_accepted"],
                    result.timing["wall_time_s"],
                    result.timing["real_time_factor"],
                )
                if stage is not None:
                    result.out_dir = out
                    _save(stage, result, gt_path, write_plots, stop, processes.plotter)
            if stage is not None:
                result.files = {name: str(out / name) for name in stage.commit()}
        if error is not None:
            raise error
        if interrupted is None and result.frame != cfg.output.frame:
            where = f" in {out}" if out is not None else ""
            raise georef.GeorefError(
                f"output.frame is '{cfg.output.frame}', but the GPS did not place the map "
                f"({result.report['gps'].get('georeference_error', 'no fit')}); the results{where} "
                "are in the map frame"
            )
        if interrupted is not None:
            where = f"; results for the part processed are in {out}" if out is not None else ""
            raise Interrupted(
                f"run interrupted by {signal.Signals(interrupted).name} at bag time "
                f"{run.bag_t_s - run.bag_start_s:.1f} s{where}",
                interrupted,
            )
        if stop.signal is not None:  # after the whole bag was mapped, while the results were saved
            left_out = "; the evaluation and plots not yet drawn were left out" if stop.again else ""
            where = f"; the results are in {out}" if out is not None else ""
            raise Interrupted(
                f"interrupted by {signal.Signals(stop.signal).name} while saving, after the whole bag was "
                f"mapped{left_out}{where}",
                stop.signal,
            )
        return result

    def _read(self, run: _Run, reader: BagReader, stop: StopFlag, stage, start_s, duration_s, wall0: float, processes):
        """Stream the bag through the run; returns (signal or None, error or None). A run that
        mapped nothing raises here, with the staging folder removed."""
        interrupted = error = None
        try:
            if start_s:
                run.sync.first_scan_s = reader.start_s + start_s
            lead_s = min(IMU_LEAD_S, start_s) if start_s else 0.0  # IMU from before --start
            read_s = duration_s + lead_s if duration_s is not None else None
            start = (start_s - lead_s) if start_s else start_s
            messages = processes.messages(reader, run.cfg, run.sync, start, read_s)
            with contextlib.closing(messages):  # a loop left early closes the bag's reader
                for msg in timed(messages):
                    run.on_message(msg)
                    if self.progress is not None and run.progressed():
                        self.progress(run.bag_t_s, run.bag_start_s, run.bag_end_s, run.progress_info(wall0))
                    if stop.signal is not None:
                        interrupted = stop.signal
                        break
            run.finish(flush=interrupted is None)
            if self.progress is not None:  # the last counts, so the bar ends on what the summary says
                self.progress(run.bag_t_s, run.bag_start_s, run.bag_end_s, run.progress_info(wall0))
        except (SensorError, ConfigError, Cancelled):  # the data contradicts the config, or the caller stopped us
            if stage is not None:
                stage.discard()
            raise
        except Exception as exc:  # noqa: BLE001 - save what was computed, then re-raise
            error = exc
        interrupted = interrupted if interrupted is not None else stop.signal
        if run.scans.mapped == 0:
            if stage is not None:
                stage.discard()
            if error is not None:
                raise error
            if interrupted is not None:
                raise Interrupted(
                    f"interrupted by {signal.Signals(interrupted).name} before any scan was mapped; "
                    "nothing was written",
                    interrupted,
                )
            raise NothingMapped(
                nothing_mapped_reason(run.scans, run.sync, reader.stats.skipped, run.cfg.topics.pointcloud)
            )
        return interrupted, error


def _save(
    stage: folder.ResultStage, result: RunResult, gt_path, write_plots: bool, stop: StopFlag, plotter: PlotWorker
) -> None:
    try:
        results.save_run(
            stage.path,
            result,
            gt_path=gt_path,
            write_plots=write_plots,
            skip_optional=lambda: stop.again,
            plot_worker=plotter,
        )
    except OSError as exc:  # disk full, folder removed or made read-only during the run
        raise OutputError(
            f"writing results to {stage.out_dir} failed ({exc.strerror or exc}); saved: "
            f"{', '.join(stage.written()) or 'nothing'} in {stage.path} (the earlier results in "
            f"{stage.out_dir} are untouched); free space or choose another --out"
        ) from exc


class _Run:
    """One run's stages and the scan chain between them, fed message by message."""

    def __init__(
        self, cfg: Config, reader: BagReader, loop_detector=None, loop_verifier=None, loop_worker=None, spill_dir=None
    ) -> None:
        self.cfg = cfg
        self.timers = Timers()
        self.sync = SensorSync(cfg.mapping.process_interval_s)
        self.odometry, self.warnings = make_odometry(cfg, reader.has_imu, reader.topic_count("imu"))
        self.mapper = MapOptimizer(cfg, gps_enabled=reader.has_gps, spill_dir=spill_dir)
        verifier = {} if loop_verifier is None else {"verifier": loop_verifier}
        self.loops = LoopClosure(
            cfg.loop,
            cfg.mapping.surf_leaf_m,
            reader.start_s,
            loop_detector,
            worker=loop_worker,
            # Beside the run, the helper's normals take one core: on two, the run's own kernels
            # and the bag helper need the other (the two-lap drive with loops, median of three
            # alternating runs: 17.5 -> 16.5 s; the normals are the same on any number of threads).
            icp_threads=1 if loop_worker is not None else parallel.threads(),
            **verifier,
        )
        self.bag_start_s, self.bag_end_s = reader.start_s, reader.start_s + reader.duration_s
        self.bag_t_s, self.bag_first_s = 0.0, None
        self.scans = ScanReport()
        self._last_progress = 0.0
        self._heading_seeded = False
        self.after_first_scan: list = []  # called once the first scan is mapped
        self.vehicle_returns: dict | None = None  # lio.io.self_returns' finding, for the report

    # -- stream ------------------------------------------------------------------------------
    def on_message(self, msg) -> None:
        if type(msg) is ImuRun:
            self._on_imu_run(msg)
            return
        if self.bag_first_s is None:
            self.bag_first_s = msg.stamp_s
        self.bag_t_s = max(self.bag_t_s, msg.stamp_s)
        if isinstance(msg, ImuSample):
            with self.timers.clock("imu"):
                self.odometry.on_imu(msg)
        elif isinstance(msg, Scan):
            self.timers.add("bag_read", msg.read_s)
            self.sync.add(msg)
        elif isinstance(msg, (GpsFix, GpsOdom)):
            self.mapper.add_gps(msg)
        self._run_ready(
            self.sync.ready(self.odometry.has_imu, self.odometry.started, self.odometry.last_imu_s, self.bag_t_s)
        )

    def _on_imu_run(self, run: ImuRun) -> None:
        """The samples of ``run`` (the bag helper's), as ``on_message`` would take them one by
        one, in pieces: each piece ends at the sample after which the oldest waiting scan's
        turn comes, and that scan is mapped before the next piece. The per-sample Python of
        ~40 calls was 3 % of a VLP-16 drive."""
        stamps_s = [ns * 1e-9 for ns in run.stamps_ns]
        n, i = len(stamps_s), 0
        increasing = all(b > a for a, b in zip(stamps_s, stamps_s[1:]))
        while i < n:
            if not (increasing and self.odometry.has_imu and self.odometry.started):  # start-up: one by one
                quat = None if run.quat_xyzw is None else run.quat_xyzw[i]
                self.on_message(ImuSample(run.stamps_ns[i], run.acc_imu[i], run.gyr_imu[i], quat))
                i += 1
                continue
            end = self.sync.imu_piece_end(stamps_s, i, self.bag_t_s)
            if self.bag_first_s is None:
                self.bag_first_s = stamps_s[i]
            self.bag_t_s = max(self.bag_t_s, stamps_s[end - 1])
            with self.timers.clock("imu"):
                self.odometry.on_imu_run(run, slice(i, end), stamps_s[i:end])
            self._run_ready(
                self.sync.ready(self.odometry.has_imu, self.odometry.started, self.odometry.last_imu_s, self.bag_t_s)
            )
            i = end

    def finish(self, flush: bool) -> None:
        if flush:
            self.odometry.start()  # a bag shorter than the IMU start-up window
            self._run_ready(self.sync.flush())
        else:
            self.sync.drop_pending()
        if len(self.mapper.store):
            for _ in range(self.loops.pending):  # the answers still out, oldest first
                self._close_loop(force=True)
            self._close_loop(force=True)  # the last keyframe's own query

    def _run_ready(self, scans) -> None:
        for scan in scans:
            self._process(scan)
            self.timers.end_scan()

    def progressed(self) -> bool:
        if self.bag_t_s - self._last_progress >= 0.5:
            self._last_progress = self.bag_t_s
            return True
        return False

    def processed_s(self) -> float:
        """Bag time from the first message read to the last."""
        first_s = self.bag_first_s if self.bag_first_s is not None else self.bag_t_s
        return max(self.bag_t_s - first_s, 0.0)

    def progress_info(self, wall0: float) -> dict:
        wall = max(time.perf_counter() - wall0, 1e-9)
        return {
            "scans": self.scans.mapped,
            "keyframes": len(self.mapper.store),
            "scans_per_s": self.sync.read / wall,
            "rtf": (self.bag_t_s - self.bag_start_s) / wall,
            "loops": sum(1 for r in self.loops.records if r.accepted),
        }

    # -- the scan chain ----------------------------------------------------------------------
    def _process(self, scan: Scan) -> None:
        cfg, t0 = self.cfg, scan.stamp_s
        if len(scan) == 0:
            self.scans.skip("empty")
            return
        t_lo, t_hi = min(float(scan.t_rel_s.min()), 0.0), max(float(scan.t_rel_s.max()), 0.0)
        times_rel = np.unique(np.concatenate([np.linspace(t_lo, t_hi, DESKEW_POSE_SAMPLES), [0.0]]))
        first = len(self.mapper.store) == 0
        with self.timers.clock("deskew"):
            motion, why = self.odometry.predict(scan, times_rel)
        if motion is None:
            self.scans.skip(why)
            return
        info = self.cloud_info(scan, motion)
        if len(info.corner_xyz) <= cfg.features.edge_min_valid or len(info.surf_xyz) <= cfg.features.surf_min_valid:
            self.scans.skip("few_features")
            return
        T, res = motion.T_map_lidar, None
        if not first:
            with self.timers.clock("local_map"):
                local_map = self.mapper.local_map(t0)
            res = self.register(info, local_map, motion.T_map_lidar)
            if not self.odometry.has_imu:
                # Its own stage: the start alignment and coarse ICPs (its registrations and
                # deskews count for theirs).
                with self.timers.clock("lidar_only"):
                    res, info = refine_lidar_only(
                        self.odometry,
                        self.cloud_info,
                        self.register,
                        self.scans.lidar_only,
                        scan,
                        motion,
                        res,
                        info,
                        local_map,
                    )
            if not res.ok:
                self.scans.skip(f"registration_failed:{res.reason}")
                return
            T = self.mapper.transform_update(res, self.odometry.roll_pitch(t0))
            # Points the robust gate took for things that moved stay out of the map.
            info = info.without(res.outlier_corner, res.outlier_surf)
        self.scans.mapped += 1
        self.timers.first_scan_mapped()
        if self.after_first_scan:
            for start in self.after_first_scan:
                start()
            self.after_first_scan = []
        if not self._heading_seeded and getattr(self.odometry, "heading_from_imu", False):
            # The map frame has the IMU's (magnetic, ENU) heading: GPS alignment starts from yaw 0
            # and refines it once the track has spread.
            self.mapper.seed_gps_heading(0.0)
        self._heading_seeded = True
        with self.timers.clock("graph"):
            T, is_kf, correction = self.mapper.add_scan(info, T)
        if correction is not None:
            self.odometry.on_map_correction(*correction)
        with self.timers.clock("imu"):
            self.odometry.correct(t0, T, res)
        if is_kf:
            self.loops.add_keyframe(len(self.mapper.store) - 1, info.cloud.xyz, info.cloud.intensity, T)
            self._close_loop(force=False)

    def cloud_info(self, scan: Scan, motion):
        """Feature extraction of one scan deskewed with its sweep's motion; the range image and
        the feature choice come from the front end (lio.frontend)."""
        prepared = scan.prepared  # made once: the LiDAR-only re-deskew (lio.mapping.large_motion) reuses it
        if prepared is None:
            prepared = scan.prepared = prepare_scan(scan, self.cfg)
            self.timers.add("projection", prepared.projection_s)
        with self.timers.clock("deskew"):
            cloud = deskew_cloud(prepared.cloud, scan, motion)
        with self.timers.clock("features"):
            return cloud_info(scan.stamp_ns, cloud, self.cfg.features, self.cfg.mapping, prepared.chosen)

    def register(self, info, local_map, guess):
        with self.timers.clock("registration"):
            # Outlying matches are judged against a map of a few keyframes, and not while the run
            # recovers from a bad motion guess (lio.mapping.registration's robust refinement).
            robust = len(self.mapper.store) >= ROBUST_MIN_KEYFRAMES and not self.odometry.recovering(self.bag_t_s)
            return self.mapper.register(info, local_map, guess, robust=robust)

    def _close_loop(self, force: bool) -> None:
        with self.timers.clock("loop"):
            last_t = self.odometry.last_t
            constraint = self.loops.check(self.mapper.store, last_t if last_t is not None else -np.inf, force=force)
            if constraint is not None:
                self.odometry.on_map_correction(*self.mapper.add_loop(constraint))

    # -- the result --------------------------------------------------------------------------
