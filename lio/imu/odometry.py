"""The odometry stage: each scan's motion prior (LIO-SAM's IMU odometry), and its correction.

``ImuOdometry`` runs LIO-SAM's imuPreintegration: start-up checks and attitude from the first
IMU samples, IMU-rate prediction of the sweep for deskew and of the pose guess for
scan-to-map, and the correction by every mapped LiDAR pose. ``ConstantVelocityOdometry`` is
the same interface without an IMU: the last two mapped poses' motion, continued.

Frames: the IMU filter lives in an "odometry" frame that never jumps; loop and GPS corrections
land in the map frame. ``T_map_odom`` bridges the two, as LIO-SAM's incremental odometry does,
so a loop closure never shocks the filter.
"""

from __future__ import annotations

import logging
from collections import deque

import gtsam
import numpy as np

from lio import geometry
from lio.config import Imu as ImuConfig
from lio.errors import SensorError
from lio.factors.imu import ImuNoise, ImuPreintegrator
from lio.factors.imu_init import check_gyro_units_at_rest, check_imu_units, initial_attitude, orientation_from_imu
from lio.features.deskew import constant_velocity_poses, deskew_points
from lio.features.voxel import voxel_downsample
from lio.io.records import ImuRun, ImuSample, Scan, SweepMotion
from lio.mapping import cloud_alignment

log = logging.getLogger("lio")

STARTUP_IMU_S = 0.5  # IMU collected before the first scan is mapped: unit checks, attitude
IMU_COVER_SLACK_S = 0.05  # a sweep whose end the IMU misses by more is predicted without it
IMU_GUESS_MAX_ACC_MPS2 = 50.0  # 5 g: an IMU guess implying more than this vs the LiDAR's motion is a glitch
ORIENTATION_MATCH_S = 0.05  # an orientation sample this close to a scan serves for imuRPYWeight
# The first two scans of a bag that starts moving: voxel, first ICP gate (0.15-0.2 s at up to
# 30 m/s), plausible speed, and the speed below which the start counts as rest.
BOOTSTRAP_LEAF_M = 0.5
BOOTSTRAP_GATE_M = 6.0
BOOTSTRAP_ICP_ITERATIONS = 100
BOOTSTRAP_MAX_SPEED_M_S = 40.0
BOOTSTRAP_REST_SPEED_M_S = 0.2
BOOTSTRAP_TRIES = 3  # scans held in turn while the next one's alignment to it fails
BOOTSTRAP_PASSES = 2  # alignments: from rest, then with both sweeps deskewed at the velocity found
DESKEW_SAMPLES = 11  # gyro rotations across a sweep, for the bootstrap's deskew
RECOVERY_S = 3.0  # after an IMU reset or an implausible guess, registrations are plain LIO-SAM's this long
FORCE_WINDOW_S = 0.05  # the specific force is kept as one mean per window, for ``up_in_map``
FORCE_UNITS = 1e9  # its sums are integers of this many per m/s^2: exact, in any order
UP_EDGE_S = 1.0  # the velocity at each end of the run, for ``up_in_map``: the mean over this long
UP_MIN_SPAN_S = 5.0  # a run shorter than this gives no gravity direction


class SpecificForceLog:
    """The accelerometer's mean reading (LiDAR frame) over each FORCE_WINDOW_S of the IMU
    stream: with the run's attitudes it gives the direction of gravity in the map frame.

    The sums are kept in integer nano-units (m/s^2 x 1e9), so that they do not depend on
    whether the samples came one by one or in runs (the bag read in the run or in its helper)."""

    def __init__(self) -> None:
        self.windows: list[int] = []
        self.sums: list[np.ndarray] = []  # int64, FORCE_UNITS per m/s^2
        self.counts: list[int] = []

    def add(self, stamp_s: float, acc_lidar: np.ndarray) -> None:
        acc = np.asarray(acc_lidar, dtype=float)
        if not np.all(np.isfinite(acc)):
            return
        window = int(np.floor(stamp_s / FORCE_WINDOW_S))
        units = np.rint(acc * FORCE_UNITS).astype(np.int64)
        if self.windows and self.windows[-1] == window:
            self.sums[-1] = self.sums[-1] + units
            self.counts[-1] += 1
        else:
            self.windows.append(window)
            self.sums.append(units)
            self.counts.append(1)

    def add_batch(self, stamps_s, acc_lidar: np.ndarray) -> None:
        acc = np.asarray(acc_lidar, dtype=float).reshape(-1, 3)
        finite = np.all(np.isfinite(acc), axis=1)
        windows = np.floor(np.asarray(stamps_s, dtype=float)[finite] / FORCE_WINDOW_S).astype(np.int64)
        if len(windows) == 0:
            return
        units = np.rint(acc[finite] * FORCE_UNITS).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, windows[1:] != windows[:-1]])
        sums = np.add.reduceat(units, starts, axis=0)
        counts = np.diff(np.r_[starts, len(windows)])
        for window, total, n in zip(windows[starts].tolist(), sums, counts.tolist()):
            if self.windows and self.windows[-1] == window:
                self.sums[-1] = self.sums[-1] + total
                self.counts[-1] += n
            else:
                self.windows.append(window)
                self.sums.append(total)
                self.counts.append(n)

    def up_in_map(self, stamps_s: np.ndarray, poses: np.ndarray) -> np.ndarray | None:
        """The unit vector opposite to gravity in the map frame, from the whole run: the
        accelerometer rotated by the estimated attitudes (T_map_lidar ``poses`` at ``stamps_s``)
        and averaged, less the change of velocity. The map frame starts gravity-aligned; an
        attitude error after the start tilts it, and heights are measured along this instead.
        None for a run shorter than UP_MIN_SPAN_S or with too few IMU windows."""
        stamps_s = np.asarray(stamps_s, dtype=float)
        if len(stamps_s) < 4 or not self.windows:
            return None
        t_a, t_b = stamps_s[0] + 0.5 * UP_EDGE_S, stamps_s[-1] - 0.5 * UP_EDGE_S
        if t_b - t_a < UP_MIN_SPAN_S:
            return None
        centre_s = (np.asarray(self.windows, dtype=float) + 0.5) * FORCE_WINDOW_S
        inside = (centre_s >= t_a) & (centre_s <= t_b)
        if inside.sum() < 0.5 * (t_b - t_a) / FORCE_WINDOW_S:
            return None
        counts = np.asarray(self.counts, dtype=float)[inside]
        mean_f = np.asarray(self.sums, dtype=float)[inside] / FORCE_UNITS / counts[:, None]
        force_map = np.average(_slerped(stamps_s, poses[:, :3, :3], centre_s[inside], mean_f), axis=0, weights=counts)

        def position(t: float) -> np.ndarray:
            return np.array([np.interp(t, stamps_s, poses[:, k, 3]) for k in range(3)])

        v_a = (position(stamps_s[0] + UP_EDGE_S) - position(stamps_s[0])) / UP_EDGE_S
        v_b = (position(stamps_s[-1]) - position(stamps_s[-1] - UP_EDGE_S)) / UP_EDGE_S
        up = force_map - (v_b - v_a) / (t_b - t_a)
        norm = float(np.linalg.norm(up))
        return up / norm if norm > 0.5 * 9.8 else None


def _slerped(stamps_s: np.ndarray, R: np.ndarray, times_s: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Each of ``vectors`` (M,3) rotated by the attitude at its time in ``times_s`` (within
    ``stamps_s``): the slerp between the rotations ``R`` (N,3,3) at the stamps around it."""
    last = len(stamps_s) - 2
    out = np.empty_like(vectors)
    for m, t in enumerate(times_s):
        i = min(max(int(np.searchsorted(stamps_s, t, side="right")) - 1, 0), last)
        f = (t - stamps_s[i]) / (stamps_s[i + 1] - stamps_s[i])
        out[m] = gtsam.Rot3(R[i]).slerp(f, gtsam.Rot3(R[i + 1])).matrix() @ vectors[m]
    return out


class ConstantVelocityOdometry:
    """LiDAR-only motion prior: the last two mapped poses' motion, continued over the sweep."""

    def __init__(self) -> None:
        self.last_T: np.ndarray | None = None  # last mapped pose, map frame
        self.last_t: float | None = None
        self.prev_T: np.ndarray | None = None
        self.prev_t: float | None = None

    def sweep(self, t0: float, times_rel: np.ndarray, T_now: np.ndarray | None = None) -> SweepMotion:
        """The guess at ``t0`` and the sweep's poses; with ``T_now`` (this scan's registered
        pose), the motion from the last mapped pose to it instead."""
        if self.last_T is None:
            return SweepMotion(np.eye(4), times_rel, np.repeat(np.eye(4)[None], len(times_rel), axis=0))
        T_prev_curr, dt_prev = self._motion(t0, T_now)
        return SweepMotion(
            self._continued(T_prev_curr, dt_prev, t0),
            times_rel,
            constant_velocity_poses(T_prev_curr, dt_prev, times_rel),
        )

    def guess(self, t0: float) -> np.ndarray:
        """The pose guess at ``t0`` alone (``sweep(t0, ...).T_map_lidar`` to rounding); needs a
        mapped pose. For the IMU guess's plausibility check, once per scan: gtsam's SE(3)
        exponential of the scaled twist, the same motion model as ``constant_velocity_poses``
        at a fiftieth of its cost (scipy's rotation conversions)."""
        T_prev_curr, dt_prev = self._motion(t0, None)
        if dt_prev <= 0:
            raise SensorError(f"constant-velocity guess needs a positive previous interval, got {dt_prev} s")
        twist = gtsam.Pose3.Logmap(gtsam.Pose3(T_prev_curr)) * ((t0 - self.last_t) / dt_prev)
        return self.last_T @ gtsam.Pose3.Expmap(twist).matrix()

    def _continued(self, T_prev_curr: np.ndarray, dt_prev: float, t0: float) -> np.ndarray:
        """The last mapped pose moved on by the motion ``T_prev_curr`` (over ``dt_prev`` s) to ``t0``."""
        return self.last_T @ constant_velocity_poses(T_prev_curr, dt_prev, np.array([t0 - self.last_t]))[0]

    def _motion(self, t0: float, T_now: np.ndarray | None) -> tuple[np.ndarray, float]:
        """The motion to continue, over its interval (s)."""
        if T_now is not None:
            return geometry.inv(self.last_T) @ T_now, max(t0 - self.last_t, 1e-3)
        if self.prev_T is None:
            return np.eye(4), 1.0
        return geometry.inv(self.prev_T) @ self.last_T, self.last_t - self.prev_t

    # -- the odometry interface ---------------------------------------------------------------
    has_imu = False
    started = True
    last_imu_s = -np.inf

    def on_imu(self, imu: ImuSample) -> None:  # pragma: no cover - no IMU in this mode
        pass

    def start(self) -> None:
        pass

    def predict(self, scan: Scan, times_rel: np.ndarray) -> tuple[SweepMotion | None, str | None]:
        return self.sweep(scan.stamp_s, times_rel), None

    def correct(self, t_s: float, T_map_lidar: np.ndarray, registration=None) -> None:
        self.prev_T, self.prev_t = self.last_T, self.last_t
        self.last_T, self.last_t = T_map_lidar, t_s

    def recovering(self, t_s: float) -> bool:
        """The motion prior failed lately (an IMU reset, an implausible guess): no (only the IMU's)."""
        return False

    def last_step_m(self) -> float:
        """How far the LiDAR moved between the last two mapped scans (0 before two)."""
        if self.prev_T is None or self.last_T is None:
            return 0.0
        return float(np.linalg.norm(self.last_T[:3, 3] - self.prev_T[:3, 3]))

    def on_map_correction(self, T_before: np.ndarray, T_after: np.ndarray) -> None:
        pass

    def roll_pitch(self, t_s: float) -> tuple[float, float] | None:
        return None

    def up_in_map(self, stamps_s: np.ndarray, poses: np.ndarray) -> None:
        return None  # no IMU: gravity is not seen

    def report(self) -> dict:
        return {"samples": 0, "mode": "lidar-only", "resets": []}


class ImuOdometry:
    """LIO-SAM's IMU odometry over one run; see the module docstring."""

    has_imu = True

    def __init__(self, cfg: ImuConfig) -> None:
        self.cfg = cfg
        self.R_lidar_imu = cfg.R_lidar_imu
        self.cv = ConstantVelocityOdometry()  # for a scan the IMU does not cover, and for glitches
        self.preint: ImuPreintegrator | None = None
        self.T_init: np.ndarray | None = None  # attitude (map frame) for the first scan
        self.T_map_odom = np.eye(4)
        self.last_imu_s = -np.inf
        self._startup: list[ImuSample] = []
        self._recent_quats: deque[tuple[float, np.ndarray]] = deque(maxlen=400)
        self._blend = True  # imuRPYWeight may use the orientation
        self._trouble_s = (
            -np.inf
        )  # the last IMU reset or implausible guess (lio.mapping.registration's robust refinement waits)
        self._boot: tuple[float, np.ndarray] | None = None  # the first scan, held for the velocity
        self._boot_tries = 0
        self.nine_axis: bool | None = None
        self.attitude = None
        self.warnings: list[str] = []
        self._report = {"samples": 0, "mode": "imu", "resets": []}
        self.force = SpecificForceLog()

    @property
    def started(self) -> bool:
        return self.preint is not None

    @property
    def last_t(self) -> float | None:
        """Header stamp (s) of the last mapped scan."""
        return self.cv.last_t

    # -- IMU stream ------------------------------------------------------------------------
    def on_imu(self, imu: ImuSample) -> None:
        self._report["samples"] += 1
        if self.nine_axis is None:
            self.nine_axis = imu.quat_xyzw is not None
            self._report["axes"] = 9 if self.nine_axis else 6
        if imu.quat_xyzw is not None:
            self._recent_quats.append((imu.stamp_s, imu.quat_xyzw))
        self.last_imu_s = imu.stamp_s
        self.force.add(imu.stamp_s, self.R_lidar_imu @ imu.acc_imu)
        if self.preint is None:
            self._startup.append(imu)
            if imu.stamp_s - self._startup[0].stamp_s >= STARTUP_IMU_S:
                self.start()
            return
        self.preint.add_imu(imu.stamp_s, self.R_lidar_imu @ imu.acc_imu, self.R_lidar_imu @ imu.gyr_imu)

    def on_imu_run(self, run: ImuRun, piece: slice, stamps_s: list[float]) -> None:
        """``on_imu`` for the samples ``piece`` of ``run`` at once (stamps ``stamps_s``,
        increasing), once the IMU has started; the same state, sample for sample."""
        self._report["samples"] += len(stamps_s)
        if run.quat_xyzw is not None:
            self._recent_quats.extend(zip(stamps_s, run.quat_xyzw[piece]))
        self.last_imu_s = stamps_s[-1]
        # R @ each sample, as on_imu does: the stacked product runs numpy's kernel per 3-vector
        # (acc @ R.T, one matrix product, differs in the last bit for half the samples).
        R = self.R_lidar_imu
        acc = np.matmul(R, run.acc_imu[piece, :, None])[:, :, 0]
        gyr = np.matmul(R, run.gyr_imu[piece, :, None])[:, :, 0]
        self.force.add_batch(stamps_s, acc)
        self.preint.add_imu_batch(stamps_s, acc, gyr)

    def start(self) -> None:
        """Unit and extrinsic checks, then the initial attitude, from the first IMU samples."""
        if self.preint is not None or not self._startup:
            return
        samples = self._startup
        t = np.array([s.stamp_s for s in samples])
        acc_imu = np.array([s.acc_imu for s in samples])
        gyr_imu = np.array([s.gyr_imu for s in samples])
        check_imu_units(acc_imu, gyr_imu, self.cfg.gravity)
        check_gyro_units_at_rest(acc_imu, gyr_imu)
        acc_lidar = acc_imu @ self.R_lidar_imu.T
        gyr_lidar = gyr_imu @ self.R_lidar_imu.T
        quat0 = samples[0].quat_xyzw if self.nine_axis else None
        self.attitude = initial_attitude(t, acc_lidar, gyr_lidar, quat0, self.cfg.R_rpy, self.cfg.use_heading_init)
        self._blend = self.attitude.blend_orientation
        self._report["attitude_from"] = self.attitude.source
        if self.attitude.orientation_vs_gravity_deg is not None:
            self._report["orientation_vs_gravity_deg"] = self.attitude.orientation_vs_gravity_deg
        for message in self.attitude.warnings:
            self.warnings.append(message)
            log.warning(message)
        self.T_init = geometry.make_pose(self.attitude.R_map_lidar)
        noise = ImuNoise(
            self.cfg.acc_noise, self.cfg.gyr_noise, self.cfg.acc_bias_n, self.cfg.gyr_bias_n, self.cfg.gravity
        )
        self.preint = ImuPreintegrator(noise, np.asarray(self.cfg.extrinsic_trans))
        # Buffered now, before any later sample: the filter keeps them for the first scan even
        # when that scan ends after the start-up window.
        self.preint.add_imu_batch(t, acc_lidar, gyr_lidar)
        self._startup = []

    @property
    def heading_from_imu(self) -> bool:
        """The map frame has the IMU's (magnetic, ENU) heading (useImuHeadingInitialization)."""
        return bool(self.cfg.use_heading_init and self.nine_axis)

    # -- prediction ------------------------------------------------------------------------
    def predict(self, scan: Scan, times_rel: np.ndarray) -> tuple[SweepMotion | None, str | None]:
        """The scan's motion prior, or (None, reason) when it cannot be mapped yet."""
        if self.preint is None:
            return None, "before_imu"
        t0 = scan.stamp_s
        first = self.cv.last_T is None
        if first and not self._bootstrap_velocity(scan, t0):
            return None, "velocity_bootstrap"
        imu_covers = self.last_imu_s >= t0 + times_rel[-1] - IMU_COVER_SLACK_S
        if not imu_covers and self.cv.last_T is not None:
            # The IMU stream stopped (or has a long gap): holding its last sample would turn the
            # vehicle at a stale rate, so the LiDAR's own recent motion carries this scan.
            self._count("scans_without_imu")
            return self.cv.sweep(t0, times_rel), None
        T_odom, _ = self.preint.predict(t0 + times_rel)
        k0 = int(np.argmin(np.abs(times_rel)))
        T_ref = np.einsum("ij,kjl->kil", geometry.inv(T_odom[k0]), T_odom)
        if first or self.cv.last_T is None:
            return SweepMotion(self.T_init.copy(), times_rel, T_ref), None
        # As LIO-SAM's incremental IMU odometry: only the motion the IMU predicts since the
        # last mapped scan is applied to that scan's registered pose. The filter's absolute
        # attitude wanders by tenths of a degree (the LiDAR prior is loose, 0.05 rad), but
        # its increment over 0.1-0.2 s is as good as the gyro.
        T_state, _ = self.preint.predict(np.array([self.preint.state_time_s]))
        T_guess = self.cv.last_T @ geometry.inv(T_state[0]) @ T_odom[k0]
        # A knock or a blown-up velocity/bias: the IMU guess departs from the LiDAR's recent
        # motion by more than any vehicle or hand accelerates. Register from the constant-
        # velocity guess instead; correct() then resets the preintegration at that pose.
        # (Only once two mapped poses give the constant-velocity guess a velocity at all.)
        dt_s = t0 - self.cv.last_t
        if self.cv.prev_T is not None and np.linalg.norm(T_guess[:3, 3] - self.cv.guess(t0)[:3, 3]) > max(
            1.0, 0.5 * IMU_GUESS_MAX_ACC_MPS2 * dt_s**2
        ):
            self._count("implausible_predictions")
            self._trouble_s = t0
            return self.cv.sweep(t0, times_rel), None
        return SweepMotion(T_guess, times_rel, T_ref), None

    def _bootstrap_velocity(self, scan: Scan, t0: float) -> bool:
        """A bag that starts while moving: LIO-SAM starts the IMU filter at zero velocity, and
        at car speed the first guesses are then metres off, beyond what scan matching recovers.
        The first scan is held back; the next is aligned to it by coarse-to-fine ICP from the
        IMU's prediction, and the filter starts at this scan with the velocity that gives.
        Twice: the first alignment, from rest, gives the velocity at the held scan; then both
        sweeps are deskewed with the IMU's motion from that velocity (a handheld sensor turns
        and bobs within a sweep) and aligned again. The velocity at this scan's time is the
        one at the held scan, corrected by the second alignment, carried on by the IMU (the
        average over the interval is not the velocity at its end when the sensor
        accelerates). An alignment that fails holds this scan instead and tries the next,
        BOOTSTRAP_TRIES times, before the filter starts at rest. (An IMU cannot tell cruising
        at constant velocity from rest: the scans tell.) True when mapping starts with this scan."""
        if self._boot is None:
            self.preint.initialize(t0, self.T_init)
            self._boot = (t0, scan)
            return False
        t_boot, held = self._boot
        dt_s = max(t0 - t_boot, 1e-3)
        v_boot = np.zeros(3)
        result = None
        for _ in range(BOOTSTRAP_PASSES):
            self.preint.initialize(t_boot, self.T_init, velocity_map=v_boot)
            target = self._deskewed(held, t_boot)
            T_pred, v_pred = self.preint.predict(np.array([t0]))
            T_pred, v_now = T_pred[0], v_pred[0]
            source = self._deskewed(scan, t0, T_pred)
            # Two single sweeps overlap only partly: judged on the inliers at the fine gate
            # (overlap and RMSE), not on LIO-SAM's fitness score over the coarse one.
            result = cloud_alignment.align(
                source,
                target,
                np.eye(4),
                coarse_gate_m=BOOTSTRAP_GATE_M,
                iterations=BOOTSTRAP_ICP_ITERATIONS,
                leaf_m=BOOTSTRAP_LEAF_M,
            )
            if not cloud_alignment.good_overlap(result):
                break
            T_now = result.T_correction @ T_pred
            v_boot = v_boot + (T_now[:3, 3] - T_pred[:3, 3]) / dt_s
        velocity = (
            v_now + (T_now[:3, 3] - T_pred[:3, 3]) / dt_s if cloud_alignment.good_overlap(result) else np.zeros(3)
        )
        speed = float(np.linalg.norm(velocity))
        message = None
        if not cloud_alignment.good_overlap(result) or speed > BOOTSTRAP_MAX_SPEED_M_S:
            why = (
                "too few points"
                if result is None
                else f"inlier RMSE {result.inlier_rmse_m:.3f} m, overlap {result.overlap:.2f}"
            )
            self.preint.initialize(t_boot, self.T_init)
            T_rest = self.preint.predict(np.array([t0]))[0][0]
            self._boot_tries += 1
            if self._boot_tries < BOOTSTRAP_TRIES:  # hold this scan instead and align the next to it
                self.T_init = geometry.make_pose(T_rest[:3, :3])
                self.preint.initialize(t0, self.T_init)
                self._boot = (t0, scan)
                return False
            message = (
                f"the first {BOOTSTRAP_TRIES + 1} scans could not be aligned ({why}, {speed:.1f} m/s): the IMU filter "
                "starts at zero velocity, which fails if the bag starts while moving"
            )
            velocity, T_now = np.zeros(3), T_rest
        elif speed < BOOTSTRAP_REST_SPEED_M_S:
            velocity = np.zeros(3)  # at rest: zero is exact, ICP noise is not
        else:
            message = f"the bag starts while moving: initial velocity {speed:.1f} m/s from the first scans"
        self._report["initial_velocity_m_s"] = velocity.tolist()
        if message is not None:
            self.warnings.append(message)
            log.warning(message)
        # The map frame stays the LiDAR frame at the first mapped scan (this one), levelled.
        self.T_init = geometry.make_pose(T_now[:3, :3])
        self.preint.initialize(t0, self.T_init, velocity_map=velocity)
        return True

    def _deskewed(self, scan: Scan, t0: float, T_at_t0: np.ndarray | None = None) -> np.ndarray:
        """The scan's points, voxelised, in the filter's frame (posed at ``T_at_t0``, its
        prediction at the stamp, or the filter's state when ``t0`` is its time), deskewed
        with the filter's prediction across the sweep from its current state. Stamps at the
        sweep's end (point times before the stamp) are posed without deskew: the filter does
        not predict backwards."""
        T0 = self.T_init if T_at_t0 is None else T_at_t0
        full = scan.xyz.astype(np.float64)
        t_rel = np.asarray(scan.t_rel_s, dtype=np.float64)
        if len(t_rel) and t_rel.min() >= 0.0 and t_rel.max() > 0.0:
            sample_t = np.linspace(0.0, float(t_rel.max()), DESKEW_SAMPLES)
            T, _ = self.preint.predict(t0 + sample_t)
            T_ref = np.einsum("ij,kjl->kil", geometry.inv(T[0]), T)
            full = deskew_points(full, t_rel, sample_t, T_ref)
        xyz = voxel_downsample(full, scan.intensity, BOOTSTRAP_LEAF_M)[0]
        return geometry.transform(T0, xyz)

    def recovering(self, t_s: float) -> bool:
        """Within RECOVERY_S of an IMU reset or an implausible guess: a keyframe may have been
        misplaced meanwhile, and the registration must be free to move away from it."""
        return t_s - self._trouble_s < RECOVERY_S

    # -- correction ------------------------------------------------------------------------
    def correct(self, t_s: float, T_map_lidar: np.ndarray, registration=None) -> None:
        """Fuse a mapped pose (map frame): the filter sees it in its own odometry frame. A
        degenerate ``registration`` (lio.mapping.registration.RegistrationResult) loosens the prior
        along its free directions only."""
        self.cv.correct(t_s, T_map_lidar)
        degenerate = registration is not None and registration.degenerate
        weak = registration.weak_directions if degenerate else None
        ok = self.preint.correct(t_s, geometry.inv(self.T_map_odom) @ T_map_lidar, degenerate, weak)
        if not ok:
            self._trouble_s = t_s
            reason = self.preint.resets[-1][1] if self.preint.resets else "reset"
            self._report["resets"].append({"t_s": t_s, "reason": reason})
            log.warning("IMU preintegration reset at t = %.2f s: %s", t_s, reason)

    def on_map_correction(self, T_before: np.ndarray, T_after: np.ndarray) -> None:
        """A loop or GPS factor moved the newest keyframe: the odometry bridge moves with it."""
        self.T_map_odom = T_after @ geometry.inv(T_before) @ self.T_map_odom

    def roll_pitch(self, t_s: float) -> tuple[float, float] | None:
        """The 9-axis orientation's roll and pitch at ``t_s``, for imuRPYWeight; None without."""
        if not self.nine_axis or not self._recent_quats or not self._blend:
            return None
        # The nearest sample (the earlier of two as near), searched from the newest back: the
        # scan's stamp is a sweep or two behind the IMU stream.
        best_gap, quat = np.inf, None
        for stamp_s, q in reversed(self._recent_quats):
            gap = abs(stamp_s - t_s)
            if gap <= best_gap:
                best_gap, quat = gap, q
            elif stamp_s < t_s:
                break
        if best_gap > ORIENTATION_MATCH_S:
            return None
        roll, pitch, _ = geometry.rpy_from_rotation(orientation_from_imu(quat, self.cfg.R_rpy, keep_yaw=True))
        return roll, pitch

    def up_in_map(self, stamps_s: np.ndarray, poses: np.ndarray) -> np.ndarray | None:
        """Gravity's upward direction in the map frame over the run (``SpecificForceLog``)."""
        return self.force.up_in_map(stamps_s, poses)

    def _count(self, key: str) -> None:
        self._report[key] = self._report.get(key, 0) + 1

    def report(self) -> dict:
        out = dict(self._report)
        if self.preint is not None:
            acc_b, gyr_b = self.preint.bias
            out["final_bias"] = {"acc": np.asarray(acc_b).tolist(), "gyr": np.asarray(gyr_b).tolist()}
        return out


def make_odometry(cfg, imu_topic: bool, imu_messages: int) -> tuple[ImuOdometry | ConstantVelocityOdometry, list[str]]:
    """The run's odometry, and the warnings its choice gives (``cfg`` is the whole Config;
    ``imu_topic``: the bag has the configured IMU topic, with ``imu_messages`` messages)."""
    if imu_topic and imu_messages > 0:
        return ImuOdometry(cfg.imu), []
    if cfg.imu.required:
        raise SensorError(
            f"the bag has no IMU messages on '{cfg.topics.imu}' and imu.required is set; set topics.imu to the "
            "bag's sensor_msgs/Imu topic (see `lio info BAG`)"
        )
    warnings = [f"IMU topic '{cfg.topics.imu}' has no messages"] if imu_topic else []
    return ConstantVelocityOdometry(), [*warnings, "no IMU: running LiDAR-only with a constant-velocity motion prior"]
