"""IMU readings as exact derivatives of the trajectory, plus LIO-SAM-style noise.

Mounting, in LIO-SAM's conventions (see docs/DESIGN.md):
  R_lidar_imu = extrinsicRot      (v_lidar = R_lidar_imu v_imu, so R_world_imu = R_world_lidar R_lidar_imu)
  p_world_imu = p_world_lidar + R_world_lidar extrinsicTrans
  9-axis orientation q reported so that R_world_lidar = R(q) R_rpy^T, i.e. R(q) = R_world_lidar R_rpy,
  with extrinsicRPY = extrinsicRot here (so R(q) is the true R_world_imu, up to a small error).
Specific force f_imu = R_world_imu^T (a_world - g_world) at the IMU's own position (lever arm).
Noise figures are continuous-time densities: per-sample sigma = density * sqrt(rate).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from lio.sim.trajectory import Trajectory

GRAVITY_MPS2 = 9.80511  # LIO-SAM's imuGravity
# LIO-SAM walking dataset mounting: IMU x backward, z down relative to the LiDAR.
ROTATED_EXTRINSIC_ROT = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
ROTATED_EXTRINSIC_TRANS = np.array([0.05, -0.03, -0.08])  # m, LiDAR frame
ORIENTATION_ERROR_RAD = np.deg2rad(0.5)  # 9-axis attitude error scale (AHRS quality)


@dataclass(frozen=True)
class ImuModel:
    rate_hz: float = 200.0
    acc_noise: float = 3.9939570888238808e-03  # m/s^2/sqrt(Hz), lio.config.Imu defaults
    gyr_noise: float = 1.5636343949698187e-03  # rad/s/sqrt(Hz)
    acc_bias_n: float = 6.4356659353532566e-05  # m/s^3/sqrt(Hz)
    gyr_bias_n: float = 3.5640318696367613e-05  # rad/s^2/sqrt(Hz)
    R_lidar_imu: np.ndarray = field(default_factory=lambda: np.eye(3))  # extrinsicRot (also used as extrinsicRPY)
    t_lidar_imu: np.ndarray = field(default_factory=lambda: np.zeros(3))  # extrinsicTrans, m, LiDAR frame
    noise: bool = True
    acc_bias0_sigma: float = 0.01  # m/s^2, constant turn-on bias (per axis)
    gyr_bias0_sigma: float = 3e-4  # rad/s
    orientation_error_rad: float = ORIENTATION_ERROR_RAD  # 9-axis attitude error scale


# Noise levels of ``simulate(imu_noise=...)``: factors on (white noise, bias random walk,
# turn-on bias) of the defaults (LIO-SAM's figures, already generous for its MicroStrain), and the
# 9-axis attitude error. "consumer" is a cheap MEMS part (MPU-6050/BMI088 class in a vibrating
# mount): noisier, and above all with large, quickly wandering biases and a poor AHRS attitude.
IMU_NOISE_LEVELS = {
    "low": (0.3, 0.3, 0.5, np.deg2rad(0.2)),
    "default": (1.0, 1.0, 1.0, ORIENTATION_ERROR_RAD),
    "high": (3.0, 5.0, 3.0, np.deg2rad(1.0)),
    "consumer": (4.0, 20.0, 8.0, np.deg2rad(2.0)),
}


def imu_model(level: str = "default", **kwargs) -> ImuModel:
    """An ImuModel at one of IMU_NOISE_LEVELS; kwargs set the other fields (rate_hz, noise, extrinsics)."""
    if level not in IMU_NOISE_LEVELS:
        raise ValueError(f"imu_noise must be one of {list(IMU_NOISE_LEVELS)}, got {level!r}")
    if level == "default":  # exactly the dataclass defaults
        return ImuModel(**kwargs)
    white, walk, turn_on, ori = IMU_NOISE_LEVELS[level]
    d = ImuModel()
    return ImuModel(
        acc_noise=d.acc_noise * white,
        gyr_noise=d.gyr_noise * white,
        acc_bias_n=d.acc_bias_n * walk,
        gyr_bias_n=d.gyr_bias_n * walk,
        acc_bias0_sigma=d.acc_bias0_sigma * turn_on,
        gyr_bias0_sigma=d.gyr_bias0_sigma * turn_on,
        orientation_error_rad=float(ori),
        **kwargs,
    )


@dataclass
class ImuData:
    t_s: np.ndarray  # (K,) seconds from the start of the run
    acc_imu: np.ndarray  # (K,3) m/s^2 specific force, IMU frame
    gyr_imu: np.ndarray  # (K,3) rad/s, IMU frame
    quat_xyzw: np.ndarray  # (K,4) reported orientation (world ENU), with its error
    R_world_imu: np.ndarray  # (K,3,3) true
    p_world_imu: np.ndarray  # (K,3) true
    v_world_imu: np.ndarray  # (K,3) true
    acc_bias: np.ndarray  # (K,3) true bias in the readings
    gyr_bias: np.ndarray  # (K,3)


def imu_times(duration_s: float, rate_hz: float) -> np.ndarray:
    """Sample k at k / rate (stamps are exact multiples of the period)."""
    k = np.arange(int(np.floor(duration_s * rate_hz + 1e-9)) + 1)
    return k / rate_hz


def simulate_imu(traj: Trajectory, model: ImuModel, rng: np.random.Generator) -> ImuData:
    t = imu_times(traj.duration_s, model.rate_hz)
    R_wl, p, v, a, omega_lidar = traj.kinematics(t, lever_lidar=model.t_lidar_imu)
    R_wi = R_wl @ model.R_lidar_imu
    g_world = np.array([0.0, 0.0, -GRAVITY_MPS2])
    acc_true = np.einsum("kji,kj->ki", R_wi, a - g_world)
    gyr_true = omega_lidar @ model.R_lidar_imu  # R_lidar_imu^T omega_lidar, row-wise
    n, dt = len(t), 1.0 / model.rate_hz
    if model.noise:
        # A small constant turn-on bias, then a random walk at LIO-SAM's bias densities.
        acc_b = rng.normal(0.0, model.acc_bias0_sigma, 3) + np.cumsum(
            rng.normal(0.0, model.acc_bias_n * np.sqrt(dt), (n, 3)), axis=0
        )
        gyr_b = rng.normal(0.0, model.gyr_bias0_sigma, 3) + np.cumsum(
            rng.normal(0.0, model.gyr_bias_n * np.sqrt(dt), (n, 3)), axis=0
        )
        acc = acc_true + acc_b + rng.normal(0.0, model.acc_noise * np.sqrt(model.rate_hz), (n, 3))
        gyr = gyr_true + gyr_b + rng.normal(0.0, model.gyr_noise * np.sqrt(model.rate_hz), (n, 3))
        # Slowly wandering attitude error of a few tenths of a degree (periods of tens of seconds).
        freq = rng.uniform(0.01, 0.05, (3, 2))
        phase = rng.uniform(0.0, 2 * np.pi, (3, 2))
        err = (
            model.orientation_error_rad * 0.5 * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(-1)
        )
        R_rep = Rotation.from_rotvec(err).as_matrix() @ R_wi
    else:
        acc_b, gyr_b = np.zeros((n, 3)), np.zeros((n, 3))
        acc, gyr, R_rep = acc_true, gyr_true, R_wi
    quat = Rotation.from_matrix(R_rep).as_quat()  # x, y, z, w; R(q) = R_world_lidar R_rpy
    return ImuData(t, acc, gyr, quat, R_wi, p, v, acc_b, gyr_b)
