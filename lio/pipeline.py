"""The offline LIO-SAM pipeline: bag → deskew → features → scan-to-map → iSAM2 → map files.

``Pipeline(config).run(bag, out_dir)`` is the whole job, used by the ``lio run`` command and
from Python alike. Messages are streamed in time order; a scan waits in a short queue until
the IMU covers its sweep, then runs through LIO-SAM's four stages:

1. deskew with the IMU-predicted motion (rotation and translation) and project into the
   range image (``features.deskew``, ``features.projection``);
2. LOAM corner and surface features (``features.extraction``);
3. IMU preintegration for the initial guess and biases (``factors.imu``);
4. scan-to-map registration against the local keyframe map (``lio.registration``), keyframe
   selection, and the iSAM2 pose graph with GPS and loop factors (``lio.graph``).

Frames: the IMU filter lives in an "odometry" frame that never jumps; the map frame is where
loop and GPS corrections land. ``T_map_odom`` bridges them, as LIO-SAM's incremental
odometry does, so a loop closure never shocks the IMU filter.
"""
from __future__ import annotations

import logging
import resource
import signal
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lio.factors.gps import GpsFactorizer
from lio.factors.imu import ImuNoise, ImuPreintegrator
from lio.factors.imu_init import (
    check_gravity_direction,
    check_imu_units,
    detect_standstill,
    gravity_alignment,
    orientation_from_imu,
)
from lio.factors.loop import loop_factor
from lio.factors.odometry import ODOMETRY_SIGMAS, PRIOR_SIGMAS, between_factor, prior_factor
from lio.features.deskew import constant_velocity_poses, deskew_points
from lio.features.extraction import extract_features
from lio.features.projection import project
from lio.features.voxel import voxel_downsample
from lio.bag import BagReader
from lio.config import Config
from lio import outputs, validate
from lio.errors import ConfigError, Interrupted, NothingMapped, OutputError, SensorError
from lio.trajfile import read_tum
from lio.graph import PoseGraph
from lio.keyframes import Keyframe, KeyframeStore, assemble_map
from lio.records import GpsFix, GpsOdom, ImuSample, Scan
from lio.registration import blend_with_imu, register_scan, rotation_from_rpy, rpy_from_rotation
from lio.loop.detector import LoopDetector, LoopRecord
from lio.loop.icp import build_submap, loop_noise_sigmas, relative_loop_pose, verify_loop
from lio.loop.icp import verify_loop as align_scans  # the same coarse-to-fine ICP, for the first two scans

log = logging.getLogger("lio")

STARTUP_IMU_S = 0.5  # IMU collected before the first scan is mapped: unit checks, attitude
IMU_LEAD_S = 0.5  # IMU read before --start
PREFLIGHT_MAX_RING_BEYOND = 0.05  # share of a first scan's points with ring >= N_SCAN that is a config error
# A 9-axis orientation whose gravity is this far off the accelerometer's at rest is not trusted.
# (20 deg: a wrong extrinsicRPY is typically a 90 or 180 deg axis error, while a "standstill" the
# IMU alone detects may be a steady acceleration of a few m/s^2, which tilts gravity by 10-15 deg.)
ORIENTATION_GRAVITY_MAX_DEG = 20.0
IMU_WAIT_S = 0.5
IMU_COVER_SLACK_S = 0.05  # a sweep whose end the IMU misses by more is predicted without it
MAX_SCANS_WAITING_FOR_IMU = 50
BOOTSTRAP_LEAF_M = 0.5  # voxel of the two scans aligned for a moving start's velocity
BOOTSTRAP_GATE_M = 6.0  # first ICP gate: 0.15-0.2 s at up to 30 m/s
BOOTSTRAP_MAX_SPEED_M_S = 40.0
BOOTSTRAP_REST_SPEED_M_S = 0.2  # slower than this between the first two scans counts as rest  # scans held while the IMU has not started; older ones are dropped  # a scan whose sweep the IMU has not covered after this long runs anyway
DESKEW_POSE_SAMPLES = 11  # poses predicted across a sweep for deskew interpolation
# LiDAR-only: a registration this far from the constant-velocity guess calls for a coarse ICP
# first, and the sweep is deskewed again (at most twice) while its motion changes by more.
COARSE_TRIGGER_M = 1.0
COARSE_TRIGGER_RAD = np.deg2rad(5.0)
DESKEW_REFINEMENTS = 2
DESKEW_REFINE_M = 0.05
SCAN_CONTEXT_LEAF_M = 0.5
SAVED_SCAN_LEAF_M = 0.1
# LIO-SAM gates loop ICP at 2 x historyKeyframeSearchRadius (30 m); point-to-plane ICP needs a
# tighter start, then loop.icp refines at 1 m and 0.5 m.
LOOP_ICP_COARSE_GATE_M = 5.0
LOOP_ICP_RANGE_M = 40.0  # points kept around the query and candidate keyframes for loop ICP
LOOP_ICP_ITERATIONS = 30  # per stage of the coarse-to-fine schedule
IMU_GUESS_MAX_ACC_MPS2 = 50.0  # 5 g: an IMU guess implying more than this vs the LiDAR's motion is a glitch
ACC_REST_SPREAD_MAX_MPS2 = 0.25  # accelerometer spread at rest (as factors.imu_init.detect_standstill)
GYRO_REST_SPREAD_MAX_RAD_S = 0.3  # 17 deg/s of gyro noise at rest: the gyro reports deg/s


@dataclass
class ScanPose:
    """A mapped scan, stored relative to its keyframe so loop corrections carry over."""

    stamp_ns: int
    keyframe: int
    T_kf_scan: np.ndarray


@dataclass
class RunResult:
    stamps_ns: np.ndarray  # (N,) int64, header stamps of the mapped scans
    poses: np.ndarray  # (N,4,4) T_map_lidar
    keyframe_stamps_ns: np.ndarray
    keyframe_poses: np.ndarray  # (K,4,4)
    odometry_keyframe_poses: np.ndarray  # (K,4,4) before loop and GPS corrections
    corner_map: tuple[np.ndarray, np.ndarray]  # (xyz (N,3) float32 map frame, intensity (N,))
    surf_map: tuple[np.ndarray, np.ndarray]

    @property
    def global_map(self) -> tuple[np.ndarray, np.ndarray]:
        """Corner and surface maps together, as GlobalMap.pcd."""
        return (np.concatenate([self.corner_map[0], self.surf_map[0]]),
                np.concatenate([self.corner_map[1], self.surf_map[1]]))
    report: dict
    out_dir: Path | None = None
    files: dict[str, str] = field(default_factory=dict)
    loops: list[LoopRecord] = field(default_factory=list)
    timing: dict = field(default_factory=dict)  # wall-clock measurements (timing.json)


class Timers:
    def __init__(self) -> None:
        self.total_s: dict[str, float] = {}
        self.per_scan_ms: dict[str, list[float]] = {}
        self._current: dict[str, float] = {}

    def add(self, stage: str, dt_s: float) -> None:
        self.total_s[stage] = self.total_s.get(stage, 0.0) + dt_s
        self._current[stage] = self._current.get(stage, 0.0) + dt_s

    def end_scan(self) -> None:
        for stage in set(self.per_scan_ms) | set(self._current):
            self.per_scan_ms.setdefault(stage, []).append(1e3 * self._current.get(stage, 0.0))
        self._current = {}


class _Clock:
    def __init__(self, timers: Timers, stage: str) -> None:
        self.timers, self.stage = timers, stage

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.timers.add(self.stage, time.perf_counter() - self.t0)


class _StopFlag:
    """SIGINT/SIGTERM only set a flag: the run stops at the next message, and saving, which
    checks ``again`` between files, skips what is left of the optional outputs (plots) on a
    second signal. Nothing is interrupted half-way through a file."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self.count = 0
        self._old: dict[int, object] = {}

    def __enter__(self) -> "_StopFlag":
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread: no signal handling
            self._old = {}
        return self

    @property
    def again(self) -> bool:
        return self.count > 1

    def _handle(self, signum, frame) -> None:
        self.count += 1
        if self.signal is None:
            self.signal = signum
            log.warning("%s received: finishing the current scan, then saving results", signal.Signals(signum).name)
        else:
            log.warning("%s received again: saving only the essential files", signal.Signals(signum).name)

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


class _RunLog:
    """run.log in the staging folder: INFO and above from the ``lio`` logger, for one run."""

    def __init__(self, path: Path | None) -> None:
        self.handler = None
        if path is not None:
            self.handler = logging.FileHandler(path, mode="w", encoding="utf-8")
            self.handler.setLevel(logging.INFO)
            self.handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))

    def __enter__(self) -> "_RunLog":
        if self.handler is not None:
            if log.level == logging.NOTSET or log.level > logging.INFO:
                self._old_level = log.level
                log.setLevel(logging.INFO)
            log.addHandler(self.handler)
        return self

    def __exit__(self, *exc) -> None:
        if self.handler is not None:
            log.removeHandler(self.handler)
            self.handler.close()
            if hasattr(self, "_old_level"):
                log.setLevel(self._old_level)


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R = T[:3, :3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def _check_gyro_units_at_rest(acc_imu: np.ndarray, gyr_imu: np.ndarray) -> None:
    """A gyro in deg/s that never turns passes factors.imu_init's rate check; at rest it still
    shows: its noise is 57x too large. A still accelerometer with a gyro spread above
    GYRO_REST_SPREAD_MAX_RAD_S (MEMS gyros are ~0.005-0.03 rad/s at 100-400 Hz) means deg/s."""
    acc_spread = np.sqrt(np.trace(np.atleast_2d(np.cov(acc_imu.T)))) if len(acc_imu) > 10 else np.inf
    gyr_spread = np.sqrt(np.trace(np.atleast_2d(np.cov(gyr_imu.T)))) if len(gyr_imu) > 10 else 0.0
    if acc_spread < ACC_REST_SPREAD_MAX_MPS2 and gyr_spread > GYRO_REST_SPREAD_MAX_RAD_S:
        raise SensorError(
            f"IMU gyro noise is {gyr_spread:.2f} rad/s while the accelerometer is at rest ({acc_spread:.3f} m/s^2): "
            f"the gyro likely reports deg/s, not rad/s; multiply angular_velocity by pi/180 = {np.pi / 180:.6f} "
            "(convert the IMU topic)")


def _pose_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) between two poses."""
    dT = _inv(T_a) @ T_b
    angle = float(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    return float(np.linalg.norm(dT[:3, 3])), angle


def _sweep_difference_m(T_a: np.ndarray, T_b: np.ndarray, range_m: float = 20.0) -> float:
    """Largest displacement of a point at ``range_m`` between two deskew motions (K,4,4)."""
    worst = 0.0
    for A, B in zip(T_a, T_b):
        moved_m, moved_rad = _pose_change(A, B)
        worst = max(worst, moved_m + moved_rad * range_m)
    return worst


def _level(T_map_lidar: np.ndarray) -> np.ndarray:
    """Rotation taking LiDAR-frame vectors into a gravity-aligned frame with the LiDAR's yaw."""
    roll, pitch, _ = rpy_from_rotation(T_map_lidar[:3, :3])
    return rotation_from_rpy(roll, pitch, 0.0)


class Pipeline:
    """Runs a bag through LIO-SAM's stages with one config. Reusable: each run starts fresh."""

    def __init__(self, config: Config | None = None, *, progress=None) -> None:
        self.config = config or Config()
        self.progress = progress  # callable(bag_t_s, bag_start_s, bag_end_s, info: dict) or None

    # -- public ----------------------------------------------------------------------

    def run(self, bag_path: str | Path, out_dir: str | Path | None = None, *, start_s: float | None = None,
            duration_s: float | None = None, overwrite: bool = False, gt_path: str | Path | None = None,
            write_plots: bool = True, notes: list[str] | None = None,
            config_path: str | Path | None = None) -> RunResult:
        """Map one bag. With ``out_dir``, every result file is written there (also when interrupted).

        Everything is checked before ``out_dir`` is touched: the options, the ground truth, the
        bag and its topics, the first scan's fields. Results are staged inside ``out_dir`` and
        moved into place as one set (``lio.outputs``). A run that maps nothing raises
        ``NothingMapped`` and writes nothing; an interrupted one saves what it mapped, then
        raises ``Interrupted``.
        """
        from lio import export, results

        validate.window(start_s, duration_s)
        out = Path(out_dir) if out_dir is not None else None
        if out is not None:
            outputs.check_folder(out, export.RESULT_FILES, overwrite)
            validate.not_an_output({"--gt": gt_path, "--config": config_path, "the bag": bag_path}, out,
                                   export.RESULT_FILES)
        if gt_path is not None:
            read_tum(gt_path, "--gt")  # a bad ground truth fails now, not after the run
        wall0 = time.perf_counter()
        state = _RunState(self.config)
        state.report["bag"] = str(bag_path)
        state.report["config"] = str(config_path) if config_path is not None else "defaults"
        state.report["warnings"].extend(notes or [])
        stage = outputs.ResultStage(out, export.RESULT_FILES, overwrite) if out is not None else None
        interrupted = None
        error: Exception | None = None
        with _StopFlag() as stop:
            with BagReader(bag_path, self.config.topics, self.config.sensor) as reader:
                validate.window(start_s, duration_s, reader.duration_s)
                preflight(reader, self.config, start_s)
                if stop.signal is not None:
                    raise Interrupted(f"interrupted by {signal.Signals(stop.signal).name} before mapping started; "
                                      "nothing was written", stop.signal)
                if stage is not None:
                    stage.open()
                with _RunLog(stage.path / export.RUN_LOG_FILE if stage is not None else None):
                    log.info("lio run %s --config %s --out %s", bag_path, config_path, out)
                    try:
                        state.begin(reader)
                        # IMU from a little before --start, so the first scan's sweep is covered.
                        lead_s = min(IMU_LEAD_S, start_s) if start_s else 0.0
                        if start_s:
                            state.first_scan_s = reader.start_s + start_s
                        read_s = duration_s + lead_s if duration_s is not None else None
                        for msg in reader.messages(start_s=(start_s - lead_s) if start_s else start_s,
                                                   duration_s=read_s, scan_gate=state.scan_gate):
                            state.on_message(msg)
                            if self.progress is not None and state.progressed():
                                self.progress(state.bag_t_s, state.bag_start_s, state.bag_end_s,
                                              state.progress_info(wall0))
                            if stop.signal is not None:
                                interrupted = stop.signal
                                break
                        state.finish(flush=interrupted is None)
                    except (SensorError, ConfigError) as exc:  # the data contradicts the config: no result
                        if stage is not None:
                            stage.discard()
                        raise exc from None
                    except Exception as exc:  # save what was computed, then re-raise
                        error = exc
                    state.absorb_reader_stats(reader)
                    if interrupted is None and stop.signal is not None:
                        interrupted = stop.signal
                    if state.report["scans"]["mapped"] == 0:
                        if stage is not None:
                            stage.discard()
                        if error is not None:
                            raise error
                        if interrupted is not None:
                            raise Interrupted(f"interrupted by {signal.Signals(interrupted).name} before any scan "
                                              "was mapped; nothing was written", interrupted)
                        raise NothingMapped(state.nothing_mapped_reason())
                    wall = time.perf_counter() - wall0
                    timing = state.timing(wall)
                    if interrupted is not None:
                        state.report["interrupted"] = signal.Signals(interrupted).name
                    if error is not None:
                        state.report["error"] = f"{type(error).__name__}: {error}"
                    result = state.result(timing)
                    log.info("mapped %d of %d scans into %d keyframes, %d loops closed, in %.1f s (%.1fx real time)",
                             state.report["scans"]["mapped"], state.report["scans"]["read"], len(state.store),
                             state.report["loops_accepted"], wall, timing["real_time_factor"])
                    if stage is not None:
                        result.out_dir = out
                        try:
                            names = results.save_run(stage.path, state, result, self.config, gt_path=gt_path,
                                                     write_plots=write_plots, skip_optional=lambda: stop.again)
                        except OSError as exc:  # disk full, folder removed or made read-only during the run
                            raise OutputError(f"writing results to {out} failed ({exc.strerror or exc}); saved: "
                                              f"{', '.join(stage.written()) or 'nothing'} in {stage.path} (the "
                                              f"earlier results in {out} are untouched); free space or choose another "
                                              "--out") from exc
                if stage is not None:
                    committed = stage.commit()
                    result.files = {name: str(out / name) for name in committed}
        if error is not None:
            raise error
        if interrupted is not None:
            where = f"; results for the part processed are in {out}" if out is not None else ""
            raise Interrupted(f"run interrupted by {signal.Signals(interrupted).name} at bag time "
                              f"{state.bag_t_s - state.bag_start_s:.1f} s{where}", interrupted)
        return result


def preflight(reader: BagReader, cfg: Config, start_s: float | None) -> None:
    """Check the first scan in the window against the config before anything is written:
    a ring field beyond N_SCAN maps nothing (LIO-SAM drops those points silently)."""
    scan = reader.first_scan(start_s)
    reader.measure_clock_offset(scan, start_s)
    if scan is None:
        return
    n_scan = cfg.sensor.n_scan
    valid = scan.ring[scan.ring < np.iinfo(np.uint16).max]
    beyond = scan.ring >= n_scan
    if len(scan) and "ring" not in scan.filled and beyond.mean() > PREFLIGHT_MAX_RING_BEYOND:
        top = int(valid.max()) if len(valid) else -1
        raise ConfigError(f"{100 * beyond.mean():.0f} % of the points of the first scan have a ring >= N_SCAN "
                          f"({n_scan}); the ring field reaches {top}: set sensor.n_scan (LIO-SAM N_SCAN) to the "
                          f"sensor's beam count, {top + 1} or more")


class _RunState:
    """Everything one run accumulates, fed message by message."""

    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.timers = Timers()
        self.report: dict = {
            "scans": {"read": 0, "mapped": 0, "skipped": {}},
            "imu": {"samples": 0, "mode": None, "resets": []},
            "keyframes": 0,
            "warnings": [],
        }
        self.R_lidar_imu = cfg.imu.R_lidar_imu
        self.R_rpy = cfg.imu.R_rpy
        self.has_imu = False
        self.nine_axis: bool | None = None
        self.rpy_blend = True  # blend roll/pitch with the IMU orientation (imuRPYWeight)
        self.moving_start = False  # no standstill at the start: velocity from the first two scans
        self._boot: tuple[float, np.ndarray] | None = None
        self.startup_imu: list[ImuSample] = []
        self.imu_ready = False
        self.last_imu_t = -np.inf
        self.recent_quats: deque[tuple[float, np.ndarray]] = deque(maxlen=400)
        self.preint: ImuPreintegrator | None = None
        self.pending: deque[Scan] = deque()
        self.bag_t_s = 0.0
        self.bag_first_s: float | None = None
        self.first_scan_s = -np.inf  # --start: scans before this are read past (IMU is kept)
        self.bag_start_s = 0.0
        self.bag_end_s = 0.0
        self._last_progress = 0.0
        self.last_gate_s = -np.inf  # header stamp of the last scan let through scan_gate
        self.T_map_odom = np.eye(4)
        self.T_init = None  # initial attitude (map frame) for the first scan
        self.last_T = None  # last mapped pose, map frame
        self.prev_T = None
        self.last_t = None
        self.prev_t = None
        self.store = KeyframeStore(cfg.mapping)
        self.graph = PoseGraph()
        self.odom_between: list[np.ndarray] = []
        self.scan_poses: list[ScanPose] = []
        self.scan_times_s: list[float] = []
        self.gps = GpsFactorizer(cfg.gps)
        self.gps_enabled = False
        self.loop = LoopDetector(cfg.loop)
        self.loops: list[LoopRecord] = []
        self.loop_queries: list[int] = []
        self.loop_query_times_s: list[float] = []
        self.loop_rel_poses: dict[int, np.ndarray] = {}
        self.last_loop_check_t = -np.inf
        self.sc_clouds: dict[int, np.ndarray] = {}
        self.weak_translation = np.zeros((3, 3))  # sum over degenerate scans of their free directions
        self.saved_scans: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    # -- stream ------------------------------------------------------------------------

    def begin(self, reader: BagReader) -> None:
        self.has_imu = reader.has_imu
        if self.has_imu and reader.topic_count("imu") == 0:
            self.has_imu = False
            self.report["warnings"].append(f"IMU topic '{self.cfg.topics.imu}' has no messages")
        self.gps_enabled = reader.has_gps
        self.bag_start_s = reader.start_s
        self.bag_end_s = reader.start_s + reader.duration_s
        self.report["imu"]["mode"] = "imu" if self.has_imu else "lidar-only"
        if not self.has_imu:
            if self.cfg.imu.required:
                raise SensorError(f"the bag has no IMU topic '{self.cfg.topics.imu}' and imu.required is set; "
                                  "set topics.imu to the bag's sensor_msgs/Imu topic (see `lio info BAG`)")
            self.report["warnings"].append("no IMU: running LiDAR-only with a constant-velocity motion prior")

    def scan_gate(self, stamp_ns: int) -> bool:
        """LIO-SAM's mappingProcessInterval, applied before a scan is even decoded: a scan
        closer than the interval to the last one let through is counted and read past. As in
        LIO-SAM, the clock restarts at every scan let through, mapped or not."""
        stamp_s = stamp_ns * 1e-9
        if stamp_s < self.first_scan_s:
            return False
        if stamp_s <= self.last_gate_s:
            self.report["scans"]["read"] += 1
            self._skip("stamp_not_increasing")
            return False
        if stamp_s - self.last_gate_s < self.cfg.mapping.process_interval_s:
            self.report["scans"]["read"] += 1
            self._skip("process_interval")
            return False
        self.last_gate_s = stamp_s
        return True

    def on_message(self, msg) -> None:
        if self.bag_first_s is None:
            self.bag_first_s = msg.stamp_s
        self.bag_t_s = max(self.bag_t_s, msg.stamp_s)
        if isinstance(msg, ImuSample):
            self._on_imu(msg)
        elif isinstance(msg, Scan):
            if msg.stamp_s < self.first_scan_s:
                return
            self.report["scans"]["read"] += 1
            self.pending.append(msg)
        elif isinstance(msg, (GpsFix, GpsOdom)):
            self.gps.add_measurement(msg)
        self._drain(force=False)

    def finish(self, flush: bool) -> None:
        if flush:
            if self.has_imu and not self.imu_ready and self.startup_imu:
                self._start_imu()
            self._drain(force=True)
        else:
            self.pending.clear()
        if self.graph.num_keys:
            self._loop_closure(force=True)

    def progressed(self) -> bool:
        if self.bag_t_s - self._last_progress >= 0.5:
            self._last_progress = self.bag_t_s
            return True
        return False

    def progress_info(self, wall0: float) -> dict:
        wall = max(time.perf_counter() - wall0, 1e-9)
        done = self.bag_t_s - self.bag_start_s
        return {"scans": self.report["scans"]["mapped"], "keyframes": len(self.store),
                "scans_per_s": self.report["scans"]["read"] / wall, "rtf": done / wall,
                "loops": sum(1 for r in self.loops if r.accepted)}

    def absorb_reader_stats(self, reader: BagReader) -> None:
        stats = reader.stats
        self.report["bag_stats"] = {"messages": dict(stats.messages), "skipped": dict(stats.skipped),
                                    "repaired": dict(stats.repaired), "points": dict(reader.decode.counts),
                                    "truncated_at_s": stats.truncated_at_s}
        measured = reader.decode.measured()
        if reader.imu_clock_offset_ns:
            self.report["imu"]["clock_offset_s"] = reader.imu_clock_offset_ns * 1e-9
        if measured:
            self.report["sensor_measured"] = measured
        self.report["warnings"].extend(stats.warnings)
        self.report["warnings"].extend(reader.decode.warnings)

    def effective_config(self) -> Config:
        """The run's config with what was measured from the data (field of view, spin) filled in,
        so config.yaml reproduces the run without the caller's config being changed."""
        cfg = self.cfg.model_copy(deep=True)
        measured = self.report.get("sensor_measured", {})
        if "vertical_fov_deg" in measured:
            cfg.sensor.vertical_fov_deg = tuple(measured["vertical_fov_deg"])
        if "spin" in measured:
            cfg.sensor.spin = measured["spin"]
        return cfg

    def nothing_mapped_reason(self) -> str:
        """Why no scan was mapped, with what to change, for the NothingMapped error."""
        scans = self.report["scans"]
        bag_skipped = self.report.get("bag_stats", {}).get("skipped", {})
        reasons = {**{k: v for k, v in bag_skipped.items() if k.startswith("scan")}, **scans["skipped"]}
        read = scans["read"] + bag_skipped.get("scan_empty", 0)
        if read == 0:
            return ("no scan was mapped: no PointCloud2 message in the part of the bag read (check --start and "
                    f"--duration, and that topics.pointcloud '{self.cfg.topics.pointcloud}' has messages: "
                    "`lio info BAG`)")
        shown = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or "none"
        top = max(reasons, key=reasons.get) if reasons else ""
        hints = {
            "few_features": "too few LOAM features per scan: check sensor.n_scan / horizon_scan (N_SCAN, "
                            "Horizon_SCAN), lidarMinRange / lidarMaxRange and the ring field (`lio info BAG`)",
            "before_imu": "the IMU never started: check topics.imu and its stamps against the LiDAR's",
            "scan_empty": "the clouds have no usable points (non-finite, zero or beyond lidarMaxRange)",
            "velocity_bootstrap": "the bag holds a single usable scan",
        }
        hint = next((h for k, h in hints.items() if top.startswith(k)), "see report reasons above")
        return f"no scan was mapped: {read} scans read, skipped: {shown}; {hint}"

    def timing(self, wall_s: float) -> dict:
        """Wall-clock measurements of this run (timing.json): they differ between reruns, so they
        are kept out of report.json, which a rerun reproduces byte for byte."""
        processed = max(self.bag_t_s - (self.bag_first_s if self.bag_first_s is not None else self.bag_t_s), 0.0)
        return {
            "wall_time_s": wall_s,
            "bag_time_processed_s": processed,
            "real_time_factor": processed / max(wall_s, 1e-9),
            # ru_maxrss is in KiB on Linux: the high-water mark of the whole process, this run included.
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "time_per_stage_s": dict(self.timers.total_s),
            "loop_query_times_s": list(self.loop_query_times_s),
            "loop_verify_times_s": [r.verify_time_s for r in self.loops],
            "per_scan_ms": self.timers.per_scan_ms,
        }

    # -- IMU ---------------------------------------------------------------------------

    def _on_imu(self, imu: ImuSample) -> None:
        self.report["imu"]["samples"] += 1
        if self.nine_axis is None:
            self.nine_axis = imu.quat_xyzw is not None
            self.report["imu"]["axes"] = 9 if self.nine_axis else 6
        if imu.quat_xyzw is not None:
            self.recent_quats.append((imu.stamp_s, imu.quat_xyzw))
        self.last_imu_t = imu.stamp_s
        if not self.imu_ready:
            self.startup_imu.append(imu)
            if imu.stamp_s - self.startup_imu[0].stamp_s >= STARTUP_IMU_S:
                self._start_imu()
            return
        with _Clock(self.timers, "imu"):
            self.preint.add_imu(imu.stamp_s, self.R_lidar_imu @ imu.acc_imu, self.R_lidar_imu @ imu.gyr_imu)

    def _start_imu(self) -> None:
        """Unit and extrinsic checks, then the initial attitude, from the first IMU samples."""
        samples = self.startup_imu
        t = np.array([s.stamp_s for s in samples])
        acc_imu = np.array([s.acc_imu for s in samples])
        gyr_imu = np.array([s.gyr_imu for s in samples])
        check_imu_units(acc_imu, gyr_imu, self.cfg.imu.gravity)
        _check_gyro_units_at_rest(acc_imu, gyr_imu)
        acc_lidar = acc_imu @ self.R_lidar_imu.T
        gyr_lidar = gyr_imu @ self.R_lidar_imu.T
        still = detect_standstill(t, acc_lidar, gyr_lidar)
        # An IMU cannot tell cruising at constant velocity from rest: the first two scans tell.
        self.moving_start = True
        window = slice(None) if still is None else (t >= still[0]) & (t <= still[1])
        check_gravity_direction(acc_lidar[window].mean(axis=0))
        if self.nine_axis and samples[0].quat_xyzw is not None:
            R0 = orientation_from_imu(samples[0].quat_xyzw, self.R_rpy, keep_yaw=self.cfg.imu.use_heading_init)
            self.report["imu"]["attitude_from"] = "orientation (9-axis)"
            if still is not None:
                R0 = self._check_orientation_against_gravity(R0, acc_lidar[window])
            if self.cfg.imu.use_heading_init:
                # The map frame then has the IMU's (magnetic, ENU) heading: GPS alignment starts
                # from yaw 0 and refines it once the track has spread.
                self.gps.alignment.seed_yaw(0.0)
        else:
            R0 = gravity_alignment(acc_lidar[window])
            self.report["imu"]["attitude_from"] = "gravity at standstill (6-axis)" if still is not None \
                else "gravity, no standstill found (6-axis)"
            if still is None:
                self.report["warnings"].append("6-axis IMU and no standstill at the start: roll and pitch "
                                               "initialised from the mean acceleration, which motion biases")
        self.T_init = np.eye(4)
        self.T_init[:3, :3] = R0
        noise = ImuNoise(self.cfg.imu.acc_noise, self.cfg.imu.gyr_noise, self.cfg.imu.acc_bias_n,
                         self.cfg.imu.gyr_bias_n, self.cfg.imu.gravity)
        self.preint = ImuPreintegrator(noise, np.asarray(self.cfg.imu.extrinsic_trans))
        # Buffered now, before any later sample: the filter keeps them for the first scan even
        # when that scan ends after the start-up window.
        self.preint.add_imu_batch(t, acc_lidar, gyr_lidar)
        self.imu_ready = True
        self.startup_imu = []

    def _check_orientation_against_gravity(self, R0: np.ndarray, acc_lidar_still: np.ndarray) -> np.ndarray:
        """At rest, the IMU's orientation (through extrinsicRPY) must put the measured gravity
        reaction along +z of the map. If it does not, extrinsicRPY and extrinsicRot disagree
        (LIO-SAM's most common set-up error): roll and pitch then come from the accelerometer,
        and the orientation is not blended in (imuRPYWeight) for the rest of the run."""
        up = R0 @ acc_lidar_still.mean(axis=0)
        tilt_deg = float(np.degrees(np.arccos(np.clip(up[2] / max(np.linalg.norm(up), 1e-9), -1.0, 1.0))))
        self.report["imu"]["orientation_vs_gravity_deg"] = tilt_deg
        # At rest the accelerometer levels the map better than an AHRS does (a 0.01 m/s^2 bias
        # is 0.06 deg, an AHRS is off by tenths of a degree, and every 0.1 deg of tilt is
        # 0.017 m/s^2 of false acceleration where scans cannot see the motion, as in a corridor):
        # the orientation gives the heading only.
        R = rotation_from_rpy(0.0, 0.0, rpy_from_rotation(R0)[2]) @ gravity_alignment(acc_lidar_still)
        if tilt_deg <= ORIENTATION_GRAVITY_MAX_DEG:
            self.report["imu"]["attitude_from"] = "gravity at standstill, heading from the orientation (9-axis)"
            return R
        self.rpy_blend = False
        msg = (f"the IMU orientation, through extrinsicRPY, tilts gravity by {tilt_deg:.1f} deg at rest: "
               "extrinsicRPY likely disagrees with extrinsicRot (check both; LIO-SAM's walking dataset uses "
               "extrinsicRot [-1,0,0, 0,1,0, 0,0,-1] with extrinsicRPY [0,-1,0, 1,0,0, 0,0,1]). Roll and pitch are "
               "taken from the accelerometer and the IMU orientation is not blended in")
        self.report["warnings"].append(msg)
        log.warning(msg)
        self.report["imu"]["attitude_from"] = "gravity at standstill (9-axis orientation disagreed)"
        return R

    def _imu_roll_pitch(self, t_s: float) -> tuple[float, float] | None:
        if not self.nine_axis or not self.recent_quats or not self.rpy_blend:
            return None
        times = np.fromiter((q[0] for q in self.recent_quats), float)
        k = int(np.argmin(np.abs(times - t_s)))
        if abs(times[k] - t_s) > 0.05:
            return None
        R = orientation_from_imu(self.recent_quats[k][1], self.R_rpy, keep_yaw=True)
        roll, pitch, _ = rpy_from_rotation(R)
        return roll, pitch

    # -- scans ---------------------------------------------------------------------------

    def _drain(self, force: bool) -> None:
        while self.pending:
            scan = self.pending[0]
            if not force and self.has_imu:
                if not self.imu_ready:
                    if len(self.pending) > MAX_SCANS_WAITING_FOR_IMU:
                        self.pending.popleft()
                        self._skip("before_imu")
                        continue
                    return
                sweep_end = scan.stamp_s + (float(scan.t_rel_s.max()) if len(scan) else 0.0)
                if self.last_imu_t < sweep_end and self.bag_t_s < sweep_end + IMU_WAIT_S:
                    return
            self.pending.popleft()
            self._process_scan(scan)
            self.timers.end_scan()

    def _skip(self, reason: str) -> None:
        skipped = self.report["scans"]["skipped"]
        skipped[reason] = skipped.get(reason, 0) + 1

    def _process_scan(self, scan: Scan) -> None:
        cfg = self.cfg
        t0 = scan.stamp_s
        if len(scan) == 0:
            self._skip("empty")
            return
        if self.has_imu and self.preint is None:
            self._skip("before_imu")
            return
        first = self.last_T is None
        if first and self.has_imu:
            if self.moving_start:
                if not self._bootstrap_velocity(scan, t0):
                    return
            else:
                self.preint.initialize(t0, self.T_init)

        # 1. motion over the sweep, in the frame of the LiDAR at the header stamp
        t_lo = min(float(scan.t_rel_s.min()), 0.0)
        t_hi = max(float(scan.t_rel_s.max()), 0.0)
        times_rel = np.unique(np.concatenate([np.linspace(t_lo, t_hi, DESKEW_POSE_SAMPLES), [0.0]]))
        with _Clock(self.timers, "deskew"):
            T_guess, T_ref_pose = self._predict_sweep(t0, times_rel, first)
        cloud, corner, corner_i, surf, surf_i = self._deskewed_features(scan, times_rel, T_ref_pose)
        if len(corner) <= cfg.features.edge_min_valid or len(surf) <= cfg.features.surf_min_valid:
            self._skip("few_features")
            if first:
                self.last_T = None
            return

        # 3./4. scan-to-map
        degenerate = False
        weak_directions = None
        if first:
            T = T_guess
        else:
            with _Clock(self.timers, "local_map"):
                local_map = self.store.local_map(t0)
            res = self._register(corner, surf, local_map, T_guess)
            if not self.has_imu:
                res, (cloud, corner, corner_i, surf, surf_i) = self._refine_lidar_only(
                    scan, t0, times_rel, T_ref_pose, T_guess, res, local_map, (cloud, corner, corner_i, surf, surf_i))
            if res.ok:
                T = blend_with_imu(res.T_map_lidar, self._imu_roll_pitch(t0), cfg.imu.rpy_weight,
                                   cfg.mapping.z_tolerance_m, cfg.mapping.rotation_tolerance_rad)
                degenerate = res.degenerate
                weak_directions = res.weak_directions
                if degenerate:
                    self.report.setdefault("degenerate_scans", 0)
                    self.report["degenerate_scans"] += 1
                    if weak_directions is not None:
                        v = weak_directions[3:]  # translation part of each weak direction
                        self.weak_translation += v @ v.T
            else:
                self._skip(f"registration_failed:{res.reason}")
                return

        self.report["scans"]["mapped"] += 1
        self.prev_T, self.prev_t = self.last_T, self.last_t
        self.last_T, self.last_t = T, t0

        with _Clock(self.timers, "graph"):
            is_kf = first or self.store.is_keyframe(self.store[-1].T_map_lidar, T)
            if is_kf:
                T = self._add_keyframe(scan, t0, T, corner, corner_i, surf, surf_i, cloud)
                self.last_T = T
        if self.has_imu:
            with _Clock(self.timers, "imu"):
                ok = self.preint.correct(t0, _inv(self.T_map_odom) @ T, degenerate=degenerate,
                                         weak_directions_map=weak_directions)
                if not ok:
                    reason = self.preint.resets[-1][1] if self.preint.resets else "reset"
                    self.report["imu"]["resets"].append({"t_s": t0, "reason": reason})
                    log.warning("IMU preintegration reset at %.2f s: %s", t0 - self.bag_start_s, reason)
        kf = len(self.store) - 1
        self.scan_poses.append(ScanPose(scan.stamp_ns, kf, _inv(self.store[kf].T_map_lidar) @ T))
        self.scan_times_s.append(t0)
        if not is_kf:
            return
        with _Clock(self.timers, "loop"):
            self._loop_closure(force=False)

    def _deskewed_features(self, scan: Scan, times_rel: np.ndarray, T_ref_pose: np.ndarray):
        """Range image, deskew by ``T_ref_pose`` (the sweep's poses at ``times_rel`` in the frame
        at the header stamp), LOAM features and their voxelised corner and surface clouds."""
        cfg = self.cfg
        with _Clock(self.timers, "deskew"):
            # As LIO-SAM: the range image is built from the raw ranges, then the kept points are deskewed.
            cloud = project(scan.xyz, scan.intensity, scan.ring, n_scan=cfg.sensor.n_scan,
                            horizon_scan=cfg.sensor.horizon_scan, min_range_m=cfg.sensor.min_range_m,
                            max_range_m=cfg.sensor.max_range_m, downsample_rate=cfg.sensor.downsample_rate)
            cloud.xyz = deskew_points(cloud.xyz.astype(np.float64), scan.t_rel_s[cloud.index], times_rel,
                                      T_ref_pose).astype(np.float32)
        with _Clock(self.timers, "features"):
            feats = extract_features(cloud, edge_threshold=cfg.features.edge_threshold,
                                     surf_threshold=cfg.features.surf_threshold,
                                     surf_leaf_m=cfg.features.odometry_surf_leaf_m)
            corner, corner_i = voxel_downsample(feats.corner_xyz, feats.corner_intensity, cfg.mapping.corner_leaf_m)
            surf, surf_i = voxel_downsample(feats.surf_xyz, feats.surf_intensity, cfg.mapping.surf_leaf_m)
        return cloud, corner, corner_i, surf, surf_i

    def _register(self, corner, surf, local_map, T_guess):
        cfg = self.cfg
        with _Clock(self.timers, "registration"):
            return register_scan(corner, surf, local_map, T_guess, max_iterations=cfg.mapping.max_iterations,
                                 edge_min_valid=cfg.features.edge_min_valid, surf_min_valid=cfg.features.surf_min_valid,
                                 degeneracy_eigen_threshold=cfg.mapping.degeneracy_eigen_threshold,
                                 threads=cfg.mapping.threads)

    def _refine_lidar_only(self, scan, t0, times_rel, T_ref_pose, T_guess, res, local_map, features):
        """Without an IMU the guess and the deskew come from the last two poses' motion. When
        the scans are far apart (a 2 Hz LiDAR, a sudden start) that motion is wrong by metres:
        1. a guess the registration rejects, or moves by more than COARSE_TRIGGER_*, is replaced
           by a coarse-to-fine ICP of the scan onto the local map, and registered again;
        2. the sweep is deskewed again with the motion the registration found (up to
           DESKEW_REFINEMENTS times, while it moves a point at 20 m by more than DESKEW_REFINE_M);
           with the previous interval's motion, errors alternate from scan to scan."""
        if self.last_T is None:
            return res, features
        moved_m, moved_rad = _pose_change(T_guess, res.T_map_lidar) if res.ok else (np.inf, np.inf)
        if moved_m > COARSE_TRIGGER_M or moved_rad > COARSE_TRIGGER_RAD:
            with _Clock(self.timers, "registration"):
                cloud = features[0]
                xyz = voxel_downsample(cloud.xyz.astype(np.float64), cloud.intensity, BOOTSTRAP_LEAF_M)[0]
                source = xyz @ T_guess[:3, :3].T + T_guess[:3, 3]
                target = np.concatenate([local_map.corner_xyz, local_map.surf_xyz])
                v = align_scans(source, target, np.eye(4), max_correspondence_m=BOOTSTRAP_GATE_M,
                                fitness_threshold=np.inf, max_rmse_m=self.cfg.loop.max_inlier_rmse_m,
                                leaf_m=BOOTSTRAP_LEAF_M)
            self.report["scans"]["coarse_alignments"] = self.report["scans"].get("coarse_alignments", 0) + 1
            if v.accepted:
                coarse = self._register(features[1], features[3], local_map, v.T_correction @ T_guess)
                if coarse.ok:
                    res = coarse
        for _ in range(DESKEW_REFINEMENTS):
            if not res.ok:
                break
            T_ref_new = self._constant_velocity_sweep(t0, times_rel, T_now=res.T_map_lidar)[1]
            if _sweep_difference_m(T_ref_pose, T_ref_new) < DESKEW_REFINE_M:
                break
            T_ref_pose = T_ref_new
            features = self._deskewed_features(scan, times_rel, T_ref_pose)
            again = self._register(features[1], features[3], local_map, res.T_map_lidar)
            self.report["scans"]["deskew_refinements"] = self.report["scans"].get("deskew_refinements", 0) + 1
            if not again.ok:
                break
            res = again
        return res, features

    def _bootstrap_velocity(self, scan: Scan, t0: float) -> bool:
        """A bag that starts while moving: LIO-SAM starts the IMU filter at zero velocity, and
        at car speed the first guesses are then metres off, beyond what scan matching recovers.
        The first scan is held back; the second is aligned to it by coarse-to-fine ICP from the
        gyro's rotation, and the filter starts at the second scan with the velocity that gives.
        Returns True when mapping can start with this scan."""
        xyz = voxel_downsample(scan.xyz.astype(np.float64), scan.intensity, BOOTSTRAP_LEAF_M)[0]
        if self._boot is None:
            self.preint.initialize(t0, self.T_init)
            self._boot = (t0, xyz @ self.T_init[:3, :3].T + self.T_init[:3, 3])
            self._skip("velocity_bootstrap")
            return False
        t_boot, target = self._boot
        T_pred = self.preint.predict(np.array([t0]))[0][0]  # gyro rotation, no velocity yet
        source = xyz @ T_pred[:3, :3].T + T_pred[:3, 3]
        # Two single sweeps, not deskewed, overlap only partly: judged on the inliers at the fine
        # gate (overlap and RMSE), not on LIO-SAM's fitness score over the coarse one.
        v = align_scans(source, target, np.eye(4), max_correspondence_m=BOOTSTRAP_GATE_M,
                        fitness_threshold=np.inf, max_rmse_m=self.cfg.loop.max_inlier_rmse_m,
                        leaf_m=BOOTSTRAP_LEAF_M)
        T_now = v.T_correction @ T_pred
        velocity = (T_now[:3, 3] - self.T_init[:3, 3]) / max(t0 - t_boot, 1e-3)
        speed = float(np.linalg.norm(velocity))
        msg = None
        if not v.accepted or speed > BOOTSTRAP_MAX_SPEED_M_S:
            msg = (f"the first two scans could not be aligned ({v.reason}, {speed:.1f} m/s): the IMU filter "
                   "starts at zero velocity, which fails if the bag starts while moving")
            velocity = np.zeros(3)
        elif speed < BOOTSTRAP_REST_SPEED_M_S:
            velocity = np.zeros(3)  # at rest: zero is exact, ICP noise is not
        else:
            msg = f"the bag starts while moving: initial velocity {speed:.1f} m/s from the first two scans"
        self.report["imu"]["initial_velocity_m_s"] = velocity.tolist()
        if msg is not None:
            self.report["warnings"].append(msg)
            log.warning(msg)
        # The map frame stays the LiDAR frame at the first mapped scan (this one), levelled.
        self.T_init = np.eye(4)
        self.T_init[:3, :3] = T_now[:3, :3]
        self.preint.initialize(t0, self.T_init, velocity_map=velocity)
        self.moving_start = False
        return True

    def _predict_sweep(self, t0: float, times_rel: np.ndarray, first: bool) -> tuple[np.ndarray, np.ndarray]:
        """The pose guess at the header stamp (map frame) and the sweep's poses relative to it."""
        imu_covers = self.last_imu_t >= t0 + times_rel[-1] - IMU_COVER_SLACK_S
        if self.has_imu and not imu_covers and self.last_T is not None:
            # The IMU stream stopped (or has a long gap): holding its last sample would turn the
            # vehicle at a stale rate, so the LiDAR's own recent motion carries this scan.
            self.report["imu"]["scans_without_imu"] = self.report["imu"].get("scans_without_imu", 0) + 1
            return self._constant_velocity_sweep(t0, times_rel)
        if self.has_imu:
            T_odom, _ = self.preint.predict(t0 + times_rel)
            k0 = int(np.argmin(np.abs(times_rel)))
            T_ref = np.einsum("ij,kjl->kil", _inv(T_odom[k0]), T_odom)
            if first or self.last_T is None:
                return self.T_init.copy(), T_ref
            # As LIO-SAM's incremental IMU odometry: only the motion the IMU predicts since the
            # last mapped scan is applied to that scan's registered pose. The filter's absolute
            # attitude wanders by tenths of a degree (the LiDAR prior is loose, 0.05 rad), but
            # its increment over 0.1-0.2 s is as good as the gyro.
            T_state, _ = self.preint.predict(np.array([self.preint.state_time_s]))
            T_guess = self.last_T @ _inv(T_state[0]) @ T_odom[k0]
            # A knock or a blown-up velocity/bias: the IMU guess departs from the LiDAR's recent
            # motion by more than any vehicle or hand accelerates. Register from the constant-
            # velocity guess instead; correct() then resets the preintegration at that pose.
            T_cv, T_ref_cv = self._constant_velocity_sweep(t0, times_rel)
            dt_s = t0 - self.last_t
            # (Only once two mapped poses give the constant-velocity guess a velocity at all.)
            if self.prev_T is not None and \
                    np.linalg.norm(T_guess[:3, 3] - T_cv[:3, 3]) > max(1.0, 0.5 * IMU_GUESS_MAX_ACC_MPS2 * dt_s**2):
                self.report["imu"]["implausible_predictions"] = self.report["imu"].get("implausible_predictions", 0) + 1
                return T_cv, T_ref_cv
            return T_guess, T_ref
        return self._constant_velocity_sweep(t0, times_rel)

    def _constant_velocity_sweep(self, t0: float, times_rel: np.ndarray,
                                 T_now: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR-only motion prior: the last two mapped poses' motion, continued; with ``T_now``
        (this scan's registered pose), the motion from the last mapped pose to it."""
        if self.last_T is None:
            return np.eye(4), np.repeat(np.eye(4)[None], len(times_rel), axis=0)
        if T_now is not None:
            T_prev_curr, dt_prev = _inv(self.last_T) @ T_now, max(t0 - self.last_t, 1e-3)
        elif self.prev_T is None:
            T_prev_curr, dt_prev = np.eye(4), 1.0
        else:
            T_prev_curr, dt_prev = _inv(self.prev_T) @ self.last_T, self.last_t - self.prev_t
        dt = t0 - self.last_t
        T_step = constant_velocity_poses(T_prev_curr, dt_prev, np.array([dt]))[0]
        T_guess = self.last_T @ T_step
        T_ref = constant_velocity_poses(T_prev_curr, dt_prev, times_rel)
        return T_guess, T_ref

    def _add_keyframe(self, scan: Scan, t0: float, T: np.ndarray, corner, corner_i, surf, surf_i,
                      cloud) -> np.ndarray:
        i = len(self.store)
        self.graph.add_keyframe(i, T)
        if i == 0:
            self.graph.add_factor(prior_factor(0, T, PRIOR_SIGMAS), "prior", 0, 0)
            self.odom_between.append(T.copy())
        else:
            T_last = self.store[i - 1].T_map_lidar
            T_rel = _inv(T_last) @ T
            info = np.diag(1.0 / np.asarray(ODOMETRY_SIGMAS) ** 2)
            self.graph.add_factor(between_factor(i - 1, i, T_rel, ODOMETRY_SIGMAS), "odometry", i - 1, i, T_rel, info)
            self.odom_between.append(T_rel)
        kf = Keyframe(index=i, stamp_ns=scan.stamp_ns, T_map_lidar=T.copy(), corner_lidar=corner.astype(np.float32),
                      corner_intensity=corner_i.astype(np.float32), surf_lidar=surf.astype(np.float32),
                      surf_intensity=surf_i.astype(np.float32))
        self.store.add(kf)
        # Scan Context uses the whole deskewed scan, levelled by the keyframe's roll and pitch.
        sc_xyz, _ = voxel_downsample(cloud.xyz.astype(np.float64), cloud.intensity, SCAN_CONTEXT_LEAF_M)
        self.sc_clouds[i] = (sc_xyz @ _level(T).T).astype(np.float32)
        if self.cfg.output.save_scans:
            self.saved_scans[i] = voxel_downsample(cloud.xyz.astype(np.float64), cloud.intensity, SAVED_SCAN_LEAF_M)
        if self.gps_enabled and i > 0:
            cov = self.graph.position_covariance(i - 1) if self.graph.num_keys > 1 else np.eye(3) * 1e3
            factor = self.gps.factor_for_keyframe(i, t0, T[:3, 3], cov)
            if factor is not None:
                self.graph.add_factor(factor, "gps", i, i)
        corrected = self.graph.update()
        if corrected:
            self._refresh_poses()
        else:
            poses = self.store.poses()
            poses[i] = self.graph.pose(i)
            self.store.update_poses(poses)
        return self.store[i].T_map_lidar.copy()

    def _refresh_poses(self) -> None:
        """After a loop or GPS factor: every keyframe pose from the graph, the odometry bridge moved."""
        poses = self.graph.poses()
        last = len(poses) - 1
        T_before = self.store[last].T_map_lidar
        self.store.update_poses(poses)
        # The IMU filter keeps its own frame; the correction of the newest keyframe moves the bridge.
        self.T_map_odom = poses[last] @ _inv(T_before) @ self.T_map_odom

    # -- loop closure ----------------------------------------------------------------------

    def _loop_closure(self, force: bool) -> None:
        cfg = self.cfg.loop
        if not cfg.enable or len(self.store) < 2:
            return
        i = len(self.store) - 1
        if i in self.sc_clouds:
            self.loop.add_keyframe(i, self.sc_clouds.pop(i))
        if not force and self.last_t - self.last_loop_check_t < 1.0 / cfg.frequency_hz:
            return
        self.last_loop_check_t = self.last_t
        stamps = self.store.stamps_s
        candidates = self.loop.find_candidates(i, self.store.positions(), stamps)
        self.loop_queries.append(i)
        self.loop_query_times_s.append(self.loop.last_query_time_s)
        # As SC-LIO-SAM, only the best candidate of each method is verified (ICP is the cost), and
        # Scan Context candidates obey historyKeyframeSearchTimeDiff like radius ones.
        best: dict[str, object] = {}
        for cand in candidates:
            if stamps[cand.query] - stamps[cand.match] < cfg.time_diff_s:
                continue
            best.setdefault(cand.method, cand)
        for cand in best.values():
            if self._verify_and_add(cand):
                break  # as LIO-SAM: one loop per query

    def _keyframe_cloud_map(self, k: int) -> np.ndarray:
        kf = self.store[k]
        xyz = np.concatenate([kf.corner_lidar, kf.surf_lidar]).astype(np.float64)
        return xyz @ kf.T_map_lidar[:3, :3].T + kf.T_map_lidar[:3, 3]

    def _verify_and_add(self, cand) -> bool:
        cfg = self.cfg.loop
        q, m = cand.query, cand.match
        T_q = self.store[q].T_map_lidar
        T_m = self.store[m].T_map_lidar
        lo, hi = max(0, m - cfg.search_num), min(len(self.store) - 1, m + cfg.search_num)
        # The submap never includes the query's own recent keyframes, or the loop would close on itself.
        target = build_submap([self._keyframe_cloud_map(k) for k in range(lo, hi + 1) if q - k > cfg.search_num],
                              leaf_m=self.cfg.mapping.surf_leaf_m)
        T_init = self.loop.initial_correction(cand, T_q, T_m)
        # Far points are sparse and rarely overlap between two visits; they cost normal
        # estimation and ICP time without adding constraint.
        source = self._keyframe_cloud_map(q)
        source = source[np.linalg.norm(source - T_q[:3, 3], axis=1) < LOOP_ICP_RANGE_M]
        target = target[np.linalg.norm(target - T_m[:3, 3], axis=1) < LOOP_ICP_RANGE_M + LOOP_ICP_COARSE_GATE_M]
        v = verify_loop(source, target, T_init, max_correspondence_m=LOOP_ICP_COARSE_GATE_M,
                        fitness_threshold=cfg.fitness_score, max_rmse_m=cfg.max_inlier_rmse_m,
                        leaf_m=self.cfg.mapping.surf_leaf_m, T_map_source_est=T_q, iterations=LOOP_ICP_ITERATIONS)
        record = LoopRecord.from_verification(cand, v, self.loop.last_query_time_s)
        record.t_query_s = float(cand.t_query_s - self.bag_start_s)
        self.loops.append(record)
        if not v.accepted:
            return False
        T_m_q = relative_loop_pose(T_m, T_q, v.T_correction)
        sigmas = loop_noise_sigmas(v)
        info = np.diag(1.0 / np.asarray(sigmas) ** 2)
        self.graph.add_factor(loop_factor(m, q, T_m_q, sigmas, robust=cfg.robust_kernel), "loop", m, q, T_m_q, info)
        self.loop.mark_closed(q, m)
        self.loop_rel_poses[len(self.loops) - 1] = T_m_q
        self.graph.update()
        self._refresh_poses()
        log.info("loop closed: keyframe %d -> %d (%s, fitness %.3f)", q, m, cand.method, v.fitness_score)
        return True

    # -- results ---------------------------------------------------------------------------

    def _report_degeneracy(self) -> None:
        """Scans whose registration left a direction free (LIO-SAM's eigenvalue test): how many,
        and the map-frame axis most often free. There the motion is the IMU's (or constant
        velocity without one), and the map is only as long or short as that says."""
        n = self.report.get("degenerate_scans", 0)
        mapped = max(self.report["scans"]["mapped"], 1)
        if not n:
            return
        entry = {"scans": n, "share": n / mapped}
        values, vectors = np.linalg.eigh(self.weak_translation)
        if values[-1] > 0:
            axis = vectors[:, -1] * np.sign(vectors[np.argmax(np.abs(vectors[:, -1])), -1])
            entry["free_translation_axis_map"] = np.round(axis, 3).tolist()
        self.report["degeneracy"] = entry
        if n / mapped > DEGENERATE_WARN_SHARE:
            free = (f" along the map axis {entry['free_translation_axis_map']}" if "free_translation_axis_map" in entry
                    else "")
            source = "the IMU alone" if self.has_imu else "constant velocity alone"
            self.report["warnings"].append(
                f"{n} of {mapped} mapped scans were degenerate (too few surfaces facing some direction, as in a "
                f"corridor or an open field): their motion{free} comes from {source}, so the map may be stretched "
                "or shortened there")

    def odometry_poses(self) -> np.ndarray:
        poses, T = [], np.eye(4)
        for k, step in enumerate(self.odom_between):
            T = step.copy() if k == 0 else T @ step
            poses.append(T)
        return np.array(poses).reshape(-1, 4, 4)

    def _map_cloud(self, kind: str, kf_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every keyframe's features of one kind in its optimised pose, voxelised at
        output.map_resolution_m when set: CornerMap/SurfMap, built once for export, plots and API."""
        return assemble_map(kf_poses, [getattr(kf, f"{kind}_lidar") for kf in self.store],
                            [getattr(kf, f"{kind}_intensity") for kf in self.store], self.cfg.output.map_resolution_m)

    def result(self, timing: dict) -> RunResult:
        kf_poses = self.store.poses() if len(self.store) else np.zeros((0, 4, 4))
        stamps = np.array([p.stamp_ns for p in self.scan_poses], dtype=np.int64)
        poses = np.array([kf_poses[p.keyframe] @ p.T_kf_scan for p in self.scan_poses]).reshape(-1, 4, 4)
        kf_stamps = np.array([kf.stamp_ns for kf in self.store], dtype=np.int64)
        self.report["keyframes"] = len(self.store)
        self.report["scans"]["skipped_total"] = sum(self.report["scans"]["skipped"].values())
        self._report_degeneracy()
        if self.preint is not None:
            acc_b, gyr_b = self.preint.bias
            self.report["imu"]["final_bias"] = {"acc": np.asarray(acc_b).tolist(), "gyr": np.asarray(gyr_b).tolist()}
        self.report["gps"] = dict(self.gps.counts) if self.gps_enabled else {"enabled": False}
        self.report["loops"] = [_loop_entry(r, self.loop_rel_poses.get(k)) for k, r in enumerate(self.loops)]
        self.report["loop_queries"] = list(self.loop_queries)
        self.report["loops_accepted"] = sum(1 for r in self.loops if r.accepted)
        return RunResult(stamps_ns=stamps, poses=poses, keyframe_stamps_ns=kf_stamps, keyframe_poses=kf_poses,
                         odometry_keyframe_poses=self.odometry_poses(),
                         corner_map=self._map_cloud("corner", kf_poses), surf_map=self._map_cloud("surf", kf_poses),
                         report=self.report, loops=list(self.loops), timing=timing)


DEGENERATE_WARN_SHARE = 0.2  # share of mapped scans that were degenerate worth a warning


def _loop_entry(record: LoopRecord, T_match_query: np.ndarray | None) -> dict:
    """A loop record for report.json: what was decided, without the wall-clock times (timing.json)."""
    entry = {k: v for k, v in vars(record).items() if k not in ("query_time_s", "verify_time_s")}
    if T_match_query is not None:
        entry["T_match_query"] = T_match_query.tolist()
    return entry
