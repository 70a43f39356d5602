"""IMU preintegration in the style of LIO-SAM's imuPreintegration.cpp, without threads.

The pipeline calls, in time order: ``add_imu`` for every sample, ``predict`` for the
scan-to-map initial guess and for deskew, and ``correct`` with every mapped LiDAR pose.
``correct`` adds the pose as a prior on the IMU pose, an ImuFactor from the previous key and a
bias random-walk factor to an iSAM2 window of at most ``WINDOW_KEYS`` keys.

Frames: IMU vectors arrive rotated into the LiDAR axes (``acc_lidar = R_lidar_imu @ acc_imu``),
so the graph's "IMU" body has the LiDAR's orientation and sits at
``T_map_imu = T_map_lidar ∘ translation(t_lidar_imu)`` (LIO-SAM's extrinsicTrans). Every
input and output of this class is a LiDAR pose / LiDAR-origin velocity in the map frame; the
lever arm is applied inside.

Time: sample k's measurement holds over (t_{k-1}, t_k] (LIO-SAM integrates it with
dt = t_k - t_{k-1}); pieces are clipped at correction and prediction times, and past the last
sample the last measurement is held.
"""

from __future__ import annotations

import bisect
import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from lio.geometry import to_pose3

log = logging.getLogger(__name__)

# LIO-SAM's figures.
INTEGRATION_COV = 1e-8  # m^2: error committed integrating position from velocity
PRIOR_POSE_SIGMA = 1e-2  # rad and m, at initialisation
PRIOR_VEL_SIGMA = 1e4  # m/s: velocity effectively unknown at initialisation
PRIOR_BIAS_SIGMA = 1e-3  # acc (m/s^2) and gyro (rad/s): stiff, so LIO-SAM learns biases slowly
CORRECTION_SIGMAS = np.array([0.05, 0.05, 0.05, 0.1, 0.1, 0.1])  # rad, rad, rad, m, m, m
DEGENERATE_SIGMAS = np.ones(6)
WINDOW_KEYS = 100  # iSAM2 window is restarted (marginals carried over) after this many keys
MAX_VELOCITY_M_S = 30.0
MAX_BIAS = 1.0  # norm of the accelerometer (m/s^2) or gyro (rad/s) bias
# Beyond LIO-SAM: the optimised pose may not sit further than this many correction sigmas from
# the LiDAR pose. A jump the smoother spreads over the window keeps |v| < 30 m/s yet leaves
# the state metres off; that is a failure too.
MAX_DISAGREEMENT_SIGMAS = 10.0
GAP_PERIODS = 5.0  # an IMU gap longer than this many median sample periods resets
MIN_GAP_S = 0.02

_RESET_LARGE = "Large velocity or bias, reset IMU preintegration"


@dataclass
class ImuNoise:
    """LIO-SAM's IMU noise figures (continuous-time densities) and local gravity."""

    acc_noise: float  # imuAccNoise, m/s^2/sqrt(Hz)
    gyr_noise: float  # imuGyrNoise, rad/s/sqrt(Hz)
    acc_bias_n: float  # imuAccBiasN, m/s^3/sqrt(Hz) (bias random walk)
    gyr_bias_n: float  # imuGyrBiasN, rad/s^2/sqrt(Hz)
    gravity: float = 9.80511  # imuGravity, m/s^2


def _cross(a, b) -> np.ndarray:
    # np.cross costs ~20 us per call on 3-vectors; this sits in predict()'s per-time loop.
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class ImuBuffer:
    """The IMU samples (LiDAR axes) from the last corrected state on, in time order."""

    def __init__(self) -> None:
        self._t: list[float] = []
        self._acc: list[np.ndarray] = []
        self._gyr: list[np.ndarray] = []

    def add(self, t_s: float, acc_lidar, gyr_lidar) -> None:
        t_s = float(t_s)
        if self._t and t_s <= self._t[-1]:
            return
        self._t.append(t_s)
        self._acc.append(np.asarray(acc_lidar, dtype=float).reshape(3))
        self._gyr.append(np.asarray(gyr_lidar, dtype=float).reshape(3))

    def add_batch(self, t_s, acc, gyr) -> None:
        t_s = np.asarray(t_s, dtype=float).ravel()
        acc = np.asarray(acc, dtype=float).reshape(-1, 3)
        gyr = np.asarray(gyr, dtype=float).reshape(-1, 3)
        last = self._t[-1] if self._t else -np.inf
        # Keep only strictly increasing stamps after the buffered ones.
        keep = t_s > np.maximum.accumulate(np.concatenate(([last], t_s[:-1])))
        self._t.extend(t_s[keep].tolist())
        self._acc.extend(list(acc[keep]))
        self._gyr.extend(list(gyr[keep]))

    def largest_gap(self, t_from: float, t_to: float) -> tuple[float, float]:
        """(longest stretch of (t_from, t_to) without a sample, the limit), both in s."""
        if not self._t:
            return t_to - t_from, MIN_GAP_S
        t = np.asarray(self._t)
        inside = t[(t > t_from) & (t < t_to)]
        edges = np.concatenate(([t_from], inside, [t_to]))
        period = float(np.median(np.diff(t))) if t.size > 1 else MIN_GAP_S
        return float(np.diff(edges).max()), max(GAP_PERIODS * period, MIN_GAP_S)

    def samples_from(self, t_s: float):
        """Arrays (t, acc, gyr) from the last sample at/before t_s onward (at least one sample)."""
        if not self._t:
            raise RuntimeError("ImuPreintegrator has no IMU samples; call add_imu first")
        i0 = max(bisect.bisect_right(self._t, t_s) - 1, 0)
        return np.asarray(self._t[i0:]), np.asarray(self._acc[i0:]), np.asarray(self._gyr[i0:])

    def prune(self, t_s: float) -> None:
        i0 = bisect.bisect_right(self._t, t_s) - 1  # keep the sample covering the state time
        if i0 > 0:
            del self._t[:i0], self._acc[:i0], self._gyr[:i0]

    def omega_at(self, t_s: float) -> np.ndarray | None:
        """Raw gyro measurement holding at t_s (bias not removed), or None without samples."""
        if not self._t:
            return None
        return self._gyr[min(bisect.bisect_left(self._t, t_s), len(self._t) - 1)]


class ImuWindow:
    """LIO-SAM's iSAM2 window of IMU states X, V, B: priors at key 0, then one ImuFactor, a
    bias random-walk factor and the LiDAR pose prior per correction, WINDOW_KEYS at most."""

    def __init__(self, pose_imu: gtsam.Pose3, v_imu, bias, noises) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.1)
        params.relinearizeSkip = 1
        # LIO-SAM's loose priors (velocity 1e4, degenerate pose 1.0) next to tight IMU factors
        # make Cholesky report an indeterminate system on the first degenerate correction; QR
        # solves it (the same choice as the keyframe graph in lio/mapping/graph.py).
        params.setFactorization("QR")
        self.isam = gtsam.ISAM2(params)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(0), pose_imu, noises[0]))
        graph.add(gtsam.PriorFactorVector(V(0), v_imu, noises[1]))
        graph.add(gtsam.PriorFactorConstantBias(B(0), bias, noises[2]))
        values = gtsam.Values()
        values.insert(X(0), pose_imu)
        values.insert(V(0), v_imu)
        values.insert(B(0), bias)
        self.isam.update(graph, values)
        self.key = 1

    @property
    def full(self) -> bool:
        return self.key >= WINDOW_KEYS

    def add(self, pim, bias_walk, pose_imu: gtsam.Pose3, pose_noise, state: gtsam.NavState, bias):
        """One correction; returns the new key's (pose, velocity, bias). Raises RuntimeError
        when iSAM2 fails (an indeterminant system)."""
        key = self.key
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.ImuFactor(X(key - 1), V(key - 1), X(key), V(key), B(key - 1), pim))
        graph.add(
            gtsam.BetweenFactorConstantBias(
                B(key - 1),
                B(key),
                gtsam.imuBias.ConstantBias(),
                gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(pim.deltaTij()) * bias_walk),
            )
        )
        graph.add(gtsam.PriorFactorPose3(X(key), pose_imu, pose_noise))
        guess = pim.predict(state, bias)
        values = gtsam.Values()
        values.insert(X(key), guess.pose())
        values.insert(V(key), guess.velocity())
        values.insert(B(key), bias)
        self.isam.update(graph, values)
        self.isam.update()
        est = self.isam.calculateEstimate()
        self.key = key + 1
        return est.atPose3(X(key)), est.atVector(V(key)), est.atConstantBias(B(key))

    def marginals(self):
        """(pose, velocity, bias) marginal covariances of the newest key."""
        k = self.key - 1
        return tuple(self.isam.marginalCovariance(s(k)) for s in (X, V, B))


class ImuPreintegrator:
    """LiDAR-corrected IMU state: bias estimate, IMU-rate prediction, resets on failure."""

    def __init__(
        self, noise: ImuNoise, t_lidar_imu=(0.0, 0.0, 0.0), prior_bias_sigmas=(PRIOR_BIAS_SIGMA, PRIOR_BIAS_SIGMA)
    ):
        """``prior_bias_sigmas``: (acc m/s^2, gyro rad/s) sigma of the bias prior at (re)initialisation."""
        self.noise = noise
        self._prior_bias_sigmas = np.repeat(np.asarray(prior_bias_sigmas, dtype=float), 3)
        self.t_lidar_imu = np.asarray(t_lidar_imu, dtype=float).reshape(3)
        self._has_lever = bool(self.t_lidar_imu.any())
        params = gtsam.PreintegrationParams.MakeSharedU(noise.gravity)
        params.setAccelerometerCovariance(np.eye(3) * noise.acc_noise**2)
        params.setGyroscopeCovariance(np.eye(3) * noise.gyr_noise**2)
        params.setIntegrationCovariance(np.eye(3) * INTEGRATION_COV)
        self._params = params
        self._bias_walk = np.array([noise.acc_bias_n] * 3 + [noise.gyr_bias_n] * 3)
        self._correction_noise = gtsam.noiseModel.Diagonal.Sigmas(CORRECTION_SIGMAS)
        self._degenerate_noise = gtsam.noiseModel.Diagonal.Sigmas(DEGENERATE_SIGMAS)
        # Sample buffer, pruned at every correction to one sample at/before the state time.
        self._buffer = ImuBuffer()
        self._window: ImuWindow | None = None
        self._state: gtsam.NavState | None = None  # IMU state at _state_time_s
        self._bias = gtsam.imuBias.ConstantBias()
        self._state_time_s = float("nan")
        self._last_input: tuple[float, np.ndarray] | None = None  # (t_s, p_map_imu) last corrected
        self.resets: list[tuple[float, str]] = []

    # ---- IMU stream --------------------------------------------------------------------
    def add_imu(self, t_s: float, acc_lidar, gyr_lidar) -> None:
        """One sample, already in LiDAR axes (m/s^2 specific force, rad/s). Out-of-order stamps are dropped."""
        self._buffer.add(t_s, acc_lidar, gyr_lidar)

    def add_imu_batch(self, t_s, acc, gyr) -> None:
        self._buffer.add_batch(t_s, acc, gyr)

    # ---- state -------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self._state is not None

    @property
    def bias(self) -> tuple[np.ndarray, np.ndarray]:
        """(accelerometer bias m/s^2, gyro bias rad/s), LiDAR axes; measurement = truth + bias."""
        return np.array(self._bias.accelerometer()), np.array(self._bias.gyroscope())

    @property
    def velocity(self) -> np.ndarray:
        """LiDAR-origin velocity in the map frame at ``state_time_s`` (m/s)."""
        self._require_init()
        omega = self._buffer.omega_at(self._state_time_s)
        return self._lidar_velocity(self._state, None if omega is None else omega - self._bias.gyroscope())

    @property
    def state_time_s(self) -> float:
        return self._state_time_s

    def initialize(self, t_s: float, T_map_lidar, velocity_map=(0.0, 0.0, 0.0), bias=None) -> None:
        """Start a new window at this LiDAR pose with LIO-SAM's initial priors.

        ``bias`` is (acc_bias, gyr_bias) or a gtsam ConstantBias; None keeps zero.
        """
        T_map_lidar = np.asarray(T_map_lidar, dtype=float)
        pose_imu = self._imu_pose(T_map_lidar)
        omega = self._buffer.omega_at(t_s)
        if bias is not None and not isinstance(bias, gtsam.imuBias.ConstantBias):
            bias = gtsam.imuBias.ConstantBias(np.asarray(bias[0], float), np.asarray(bias[1], float))
        bias = bias if bias is not None else gtsam.imuBias.ConstantBias()
        if omega is not None:
            omega = omega - bias.gyroscope()
        v_imu = np.asarray(velocity_map, dtype=float).reshape(3)
        if omega is not None:
            v_imu = v_imu + T_map_lidar[:3, :3] @ _cross(omega, self.t_lidar_imu)
        self._start_window(t_s, pose_imu, v_imu, bias, None)
        self._last_input = (float(t_s), pose_imu.translation())

    def _start_window(self, t_s, pose_imu: gtsam.Pose3, v_imu, bias, marginals) -> None:
        """iSAM2 with key 0 = this state. ``marginals`` = (pose, vel, bias) covariances or None."""
        if marginals is None:
            noises = (
                gtsam.noiseModel.Isotropic.Sigma(6, PRIOR_POSE_SIGMA),
                gtsam.noiseModel.Isotropic.Sigma(3, PRIOR_VEL_SIGMA),
                gtsam.noiseModel.Diagonal.Sigmas(self._prior_bias_sigmas),
            )
        else:
            noises = tuple(gtsam.noiseModel.Gaussian.Covariance(c) for c in marginals)
        self._window = ImuWindow(pose_imu, v_imu, bias, noises)
        self._state = gtsam.NavState(pose_imu, v_imu)
        self._bias = bias
        self._state_time_s = float(t_s)
        self._buffer.prune(t_s)

    # ---- prediction --------------------------------------------------------------------
    def predict(self, times_s) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR poses (K,4,4) and LiDAR velocities (K,3) in the map frame at sorted ``times_s``.

        Integrates the buffered IMU from the last corrected state with the current bias.
        Times at/before the state time are extrapolated backwards with constant rates.
        """
        self._require_init()
        times = np.asarray(times_s, dtype=float).ravel()
        K = times.size
        T_out = np.empty((K, 4, 4))
        v_out = np.empty((K, 3))
        ts, acc, gyr = self._buffer.samples_from(self._state_time_s)
        n_before = int(np.searchsorted(times, self._state_time_s, side="right"))
        if n_before:
            self._extrapolate_back(times[:n_before], acc[0], gyr[0], T_out[:n_before], v_out[:n_before])
        if n_before == K:
            return T_out, v_out
        pim = gtsam.PreintegratedImuMeasurements(self._params, self._bias)
        # ts[0] is the last sample at/before the state time (or the first after it), so pieces
        # start at the state time; index j runs over samples strictly after the state time.
        t_prev = self._state_time_s
        j = int(np.searchsorted(ts, t_prev, side="right"))
        n = ts.size
        for k in range(n_before, K):
            t_out = times[k]
            while j < n and ts[j] <= t_out:
                pim.integrateMeasurement(acc[j], gyr[j], ts[j] - t_prev)
                t_prev = ts[j]
                j += 1
            m = min(j, n - 1)  # sample covering t_out, or hold the last one
            if t_out > t_prev:
                pim.integrateMeasurement(acc[m], gyr[m], t_out - t_prev)
                t_prev = t_out
            state = pim.predict(self._state, self._bias)
            omega = gyr[m] - self._bias.gyroscope()
            T_out[k] = self._lidar_pose_matrix(state)
            v_out[k] = self._lidar_velocity(state, omega)
        return T_out, v_out

    def _extrapolate_back(self, times, acc0, gyr0, T_out, v_out) -> None:
        # Rare (a pose wanted before the last correction): constant body rate and world
        # acceleration from the sample at the state time, first order in rotation.
        pose = self._state.pose()
        R0 = pose.rotation().matrix()
        p0 = pose.translation()
        v0 = self._state.velocity()
        omega = gyr0 - self._bias.gyroscope()
        a_world = R0 @ (acc0 - self._bias.accelerometer()) + np.array([0.0, 0.0, -self.noise.gravity])
        for k, t in enumerate(times):
            dt = t - self._state_time_s  # <= 0
            R = R0 @ gtsam.Rot3.Expmap(omega * dt).matrix()
            p = p0 + v0 * dt + 0.5 * a_world * dt * dt
            state = gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R), p), v0 + a_world * dt)
            T_out[k] = self._lidar_pose_matrix(state)
            v_out[k] = self._lidar_velocity(state, omega)

    # ---- correction --------------------------------------------------------------------
    def correct(
        self, t_s: float, T_map_lidar, degenerate: bool = False, weak_directions_map: np.ndarray | None = None
    ) -> bool:
        """Fuse a mapped LiDAR pose; returns False when the preintegration had to reset.

        Not initialised yet: initialises here (velocity from the previous input pose if any).
        A stamp at or before the state time is ignored. ``degenerate``: LIO-SAM's loose prior
        (1.0 on every axis). With ``weak_directions_map`` (6,k), the pose perturbations
        (map-frame rotation about the LiDAR, then translation) the scan did not constrain, only
        those are loosened: a corridor's axis is left to the IMU while roll, pitch, yaw and the
        cross-corridor position stay pinned, so gravity cannot leak into the free direction.
        """
        t_s = float(t_s)
        T_map_lidar = np.asarray(T_map_lidar, dtype=float)
        pose_imu = self._imu_pose(T_map_lidar)
        if not self.initialized:
            self._reinitialize(t_s, pose_imu, self._bias)
            return True
        if t_s <= self._state_time_s:
            return True
        gap_s, max_gap_s = self._buffer.largest_gap(self._state_time_s, t_s)
        if gap_s > max_gap_s:
            self._reset(t_s, pose_imu, f"IMU gap of {gap_s:.3f} s (> {max_gap_s:.3f} s), reset IMU preintegration")
            return False
        if self._window.full:
            self._restart_window()

        pim = self._integrate(self._state_time_s, t_s)
        if degenerate and weak_directions_map is not None and np.size(weak_directions_map):
            noise = partly_degenerate_noise(T_map_lidar, np.asarray(weak_directions_map, float))
        else:
            noise = self._degenerate_noise if degenerate else self._correction_noise
        good_bias = self._bias
        try:
            pose, vel, bias = self._window.add(pim, self._bias_walk, pose_imu, noise, self._state, self._bias)
        except RuntimeError as exc:  # e.g. an indeterminant linear system
            detail = " ".join(str(exc).split())[:100]
            self._reset(t_s, pose_imu, f"iSAM2 failed ({detail}), reset IMU preintegration", good_bias)
            return False
        speed = float(np.linalg.norm(vel))
        ba = float(np.linalg.norm(bias.accelerometer()))
        bg = float(np.linalg.norm(bias.gyroscope()))
        if speed > MAX_VELOCITY_M_S or ba > MAX_BIAS or bg > MAX_BIAS:
            reason = f"{_RESET_LARGE} (|v| {speed:.1f} m/s, |b_acc| {ba:.2f}, |b_gyr| {bg:.2f})"
            self._reset(t_s, pose_imu, reason, good_bias)
            return False
        off_m = float(np.linalg.norm(pose.translation() - pose_imu.translation()))
        sigma_m = (DEGENERATE_SIGMAS if degenerate else CORRECTION_SIGMAS)[3]
        if off_m > MAX_DISAGREEMENT_SIGMAS * sigma_m:
            reason = f"IMU state {off_m:.2f} m from the LiDAR pose, reset IMU preintegration"
            self._reset(t_s, pose_imu, reason, good_bias)
            return False
        self._state = gtsam.NavState(pose, vel)
        self._bias = bias
        self._state_time_s = t_s
        self._last_input = (t_s, pose_imu.translation())
        self._buffer.prune(t_s)
        return True

    def _restart_window(self) -> None:
        # LIO-SAM restarts iSAM2 for speed, carrying the last key's marginals as priors.
        marginals = self._window.marginals()
        self._start_window(self._state_time_s, self._state.pose(), self._state.velocity(), self._bias, marginals)

    def _reset(self, t_s, pose_imu: gtsam.Pose3, reason: str, bias=None) -> None:
        log.warning("t=%.3f s: %s", t_s, reason)
        self.resets.append((t_s, reason))
        self._reinitialize(t_s, pose_imu, self._bias if bias is None else bias)

    def _reinitialize(self, t_s, pose_imu: gtsam.Pose3, bias) -> None:
        # Better than LIO-SAM's zero velocity: the velocity of the last two input poses, when sane.
        v_imu = np.zeros(3)
        if self._last_input is not None and t_s > self._last_input[0]:
            t0, p0 = self._last_input
            v = (pose_imu.translation() - p0) / (t_s - t0)
            if np.linalg.norm(v) <= MAX_VELOCITY_M_S:
                v_imu = v
        sane = np.linalg.norm(bias.accelerometer()) <= MAX_BIAS and np.linalg.norm(bias.gyroscope()) <= MAX_BIAS
        self._start_window(t_s, pose_imu, v_imu, bias if sane else gtsam.imuBias.ConstantBias(), None)
        self._last_input = (t_s, pose_imu.translation())

    # ---- helpers -----------------------------------------------------------------------
    def _integrate(self, t_from: float, t_to: float) -> gtsam.PreintegratedImuMeasurements:
        pim = gtsam.PreintegratedImuMeasurements(self._params, self._bias)
        ts, acc, gyr = self._buffer.samples_from(t_from)
        t_prev = t_from
        j = int(np.searchsorted(ts, t_from, side="right"))
        while j < ts.size and ts[j] <= t_to:
            pim.integrateMeasurement(acc[j], gyr[j], ts[j] - t_prev)
            t_prev = ts[j]
            j += 1
        if t_to > t_prev:
            m = min(j, ts.size - 1)
            pim.integrateMeasurement(acc[m], gyr[m], t_to - t_prev)
        return pim

    def _imu_pose(self, T_map_lidar: np.ndarray) -> gtsam.Pose3:
        T = T_map_lidar.copy()
        T[:3, 3] = T_map_lidar[:3, 3] + T_map_lidar[:3, :3] @ self.t_lidar_imu
        return to_pose3(T)

    def _lidar_pose_matrix(self, state: gtsam.NavState) -> np.ndarray:
        T = state.pose().matrix()
        T[:3, 3] -= T[:3, :3] @ self.t_lidar_imu
        return T

    def _lidar_velocity(self, state: gtsam.NavState, omega) -> np.ndarray:
        v = np.asarray(state.velocity(), dtype=float)
        if omega is None or not self._has_lever:
            return v
        return v - state.attitude().matrix() @ _cross(omega, self.t_lidar_imu)

    def _require_init(self) -> None:
        if self._state is None:
            raise RuntimeError("ImuPreintegrator is not initialised; call initialize() or correct() first")


def partly_degenerate_noise(T_map_lidar: np.ndarray, weak_map: np.ndarray):
    """Gaussian noise of a LiDAR pose prior: CORRECTION_SIGMAS, loosened to DEGENERATE_SIGMAS
    along the map-frame perturbations ``weak_map`` (6,k) the scan did not constrain.

    A map-frame perturbation (w, v) (R <- Exp(w) R, t <- t + v) is (R^T w, R^T v) in the
    Pose3 tangent (rotation, translation) of the prior, to first order.
    """
    cov_map = np.diag(CORRECTION_SIGMAS**2)
    for u in weak_map.T:
        u = u / max(np.linalg.norm(u), 1e-12)
        cov_map = cov_map + np.outer(u, u) * DEGENERATE_SIGMAS[0] ** 2
    R = np.asarray(T_map_lidar, float)[:3, :3]
    J = np.zeros((6, 6))
    J[:3, :3] = R.T
    J[3:, 3:] = R.T
    cov = J @ cov_map @ J.T
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
