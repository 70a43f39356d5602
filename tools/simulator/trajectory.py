"""Analytic, smooth (C4) LiDAR trajectory in the world frame (ENU, z up).

The route is a closed polyline on the street grid, smoothed and fitted with a periodic
quintic spline P(u) of (approximately) arc length u. Progress u(t) along it is a quintic
spline of time, built from a speed profile (rest, smooth start, slow in corners). Heading is
the direction of travel, pitch and roll follow the terrain, z = terrain + sensor height.
Because every piece is a smooth function of t, the IMU is the exact derivative of the
ground truth (central differences with a 1 ms step: error ~1e-6 m/s^2, far below IMU noise).

Rotations are R_world_lidar = Rz(yaw) Ry(pitch) Rx(roll); LiDAR x forward, y left, z up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import make_interp_spline
from scipy.ndimage import gaussian_filter1d, minimum_filter1d
from scipy.spatial.transform import Rotation

from lio.sim.world import BLOCK_X_M, BLOCK_Y_M, Terrain

REST_S = 3.0  # standstill at the start: lets a LIO initialise gravity and biases
FD_STEP_S = 1e-3  # central-difference step for velocity, acceleration, angular rate


@dataclass(frozen=True)
class Profile:
    name: str
    route: tuple[tuple[float, float], ...]  # closed, in grid units (x / BLOCK_X_M, y / BLOCK_Y_M)
    smooth_sigma_m: float  # Gaussian rounding of the corners
    cruise_mps: float
    lat_acc_mps2: float  # corner speed limit: v^2 * curvature <= this
    long_acc_mps2: float
    start_s: float  # duration of the smooth start from rest
    sensor_height_m: float


# Dumbbell: two loops joined by the street x in [1, 2], y = 0, driven east then west, so the
# route revisits a street in the opposite direction (loop closure, Scan Context) and crosses
# itself at (1, 0) and (2, 0). Lap ~ 850 m.
DRIVE = Profile(
    "drive",
    ((0.5, 0), (1, 0), (2, 0), (3, 0), (3, 1), (2, 1), (2, 0), (1, 0), (1, 1), (0, 1), (0, 0)),
    smooth_sigma_m=6.0,
    cruise_mps=14.0,
    lat_acc_mps2=3.0,
    long_acc_mps2=2.0,
    start_s=8.0,
    sensor_height_m=1.8,
)
# One block, then down the street x = 0 to a small square, round it and back: that street is
# walked both ways. Lap ~ 380 m.
_SQ = 4.0 / BLOCK_X_M, 4.0 / BLOCK_Y_M
WALK = Profile(
    "walk",
    (
        (0.5, 0),
        (1, 0),
        (1, 1),
        (0, 1),
        (0, 0),
        (0, -0.25),
        (_SQ[0], -0.25 - _SQ[1]),
        (0, -0.25 - 2 * _SQ[1]),
        (-_SQ[0], -0.25 - _SQ[1]),
        (0, -0.25),
        (0, 0),
    ),
    smooth_sigma_m=2.0,
    cruise_mps=1.4,
    lat_acc_mps2=0.8,
    long_acc_mps2=0.5,
    start_s=2.5,
    sensor_height_m=1.5,
)
# Straight down the corridor world's hallway (x from 0), at walking speed, without the
# handheld yaw sweeps; the far end of the closed route is never reached in a short run.
CORRIDOR = Profile(
    "corridor",
    ((0.0, 0.0), (6.0, 0.0), (6.0, 0.02), (-1.0, 0.02), (-1.0, 0.0)),
    smooth_sigma_m=2.0,
    cruise_mps=1.4,
    lat_acc_mps2=0.8,
    long_acc_mps2=0.5,
    start_s=2.5,
    sensor_height_m=1.5,
)
# Round the tunnel world's loop (world.TUNNEL_LOOP_M): from x = 0 east along y = 0 through the
# 250 m tunnel (x 80-330; entered ~13 s, left ~31 s into the run), north, and back west on
# the street y = 140 m over open ground. Lap ~ 1.7 km.
TUNNEL = Profile(
    "tunnel",
    ((0.0, 0.0), (5.5, 0.0), (5.5, 2.0), (-1.5, 2.0), (-1.5, 0.0)),
    smooth_sigma_m=6.0,
    cruise_mps=14.0,
    lat_acc_mps2=3.0,
    long_acc_mps2=2.0,
    start_s=8.0,
    sensor_height_m=1.8,
)
PROFILES = {"drive": DRIVE, "walk": WALK, "corridor": CORRIDOR, "tunnel": TUNNEL}

# Handheld rig: step rate, bobbing and sway amplitudes, yaw sweeps (the operator looking around).
STEP_HZ = 1.9
BOB_M = 0.03
SWAY_ROLL_RAD = np.deg2rad(1.5)
SWAY_PITCH_RAD = np.deg2rad(1.0)
SWEEP_RAD = np.deg2rad(40.0)
SWEEP_S = 2.5  # peak yaw rate = 9.67 * SWEEP_RAD / SWEEP_S ~ 155 deg/s
SWEEP_EVERY_S = (12.0, 20.0)


def _rot_zyx(yaw, pitch, roll) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for arrays of angles, shape (..., 3, 3)."""
    yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (yaw, pitch, roll)))
    angles = np.stack([yaw.ravel(), pitch.ravel(), roll.ravel()], axis=-1)
    return Rotation.from_euler("ZYX", angles).as_matrix().reshape(yaw.shape + (3, 3))


def _smoothstep5(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _closed_path(profile: Profile, spacing_m: float = 0.5):
    """Densified, corner-rounded closed route; returns the periodic spline P(u) and lap length."""
    way = np.array(profile.route, float) * [BLOCK_X_M, BLOCK_Y_M]
    way = np.vstack([way, way[:1]])
    pts = []
    for a, b in zip(way[:-1], way[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / spacing_m)), 1)
        pts.append(a + (b - a) * (np.arange(n) / n)[:, None])
    pts = np.vstack(pts)
    sigma = profile.smooth_sigma_m / spacing_m
    # Smoothing twice rounds corners into clothoid-like turns (curvature rises gradually).
    for _ in range(2):
        pts = gaussian_filter1d(pts, sigma, axis=0, mode="wrap")
    seg = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    u = np.concatenate([[0.0], np.cumsum(seg)])
    closed = np.vstack([pts, pts[:1]])
    spline = make_interp_spline(u, closed, k=5, bc_type="periodic")
    spline.extrapolate = "periodic"
    return spline, float(u[-1])


def _speed_profile(profile: Profile, path, lap_m: float, du: float = 0.25):
    """Speed limit along one lap: cruise, slow in corners, bounded braking and acceleration."""
    u = np.arange(0.0, lap_m, du)
    d1, d2 = path(u, 1), path(u, 2)
    curv = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.linalg.norm(d1, axis=1) ** 3
    v = np.minimum(profile.cruise_mps, np.sqrt(profile.lat_acc_mps2 / np.maximum(curv, 1e-9)))
    # Widen each corner's limit first, so the final smoothing cannot lift speeds inside a turn.
    v = minimum_filter1d(v, size=int(12.0 / du), mode="wrap")
    v2 = v**2
    n = len(u)
    for _ in range(2):  # forward (acceleration) and backward (braking) passes, periodic
        for k in range(1, 2 * n):
            v2[k % n] = min(v2[k % n], v2[(k - 1) % n] + 2 * profile.long_acc_mps2 * du)
        for k in range(2 * n - 2, -1, -1):
            v2[k % n] = min(v2[k % n], v2[(k + 1) % n] + 2 * profile.long_acc_mps2 * du)
    v = gaussian_filter1d(np.sqrt(v2), 8.0 / du, mode="wrap")
    return u, v


class Trajectory:
    """LiDAR pose as a smooth function of time t (seconds from the start of the run)."""

    def __init__(self, profile: str, terrain: Terrain, seed: int, laps: float | None, duration_s: float | None):
        if profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {profile!r}")
        self.profile = PROFILES[profile]
        self.terrain = terrain
        rng = np.random.default_rng([seed, 2])
        self.path, self.lap_m = _closed_path(self.profile)
        self._build_progress(laps, duration_s)
        self.handheld = profile == "walk"
        self.step_phase = rng.uniform(0, 2 * np.pi, 3)
        self.sweeps = self._sweep_times(rng) if self.handheld else np.zeros(0)

    # -- progress u(t) ---------------------------------------------------------------------
    def _build_progress(self, laps, duration_s):
        p = self.profile
        u_grid, v_grid = _speed_profile(p, self.path, self.lap_m)
        v_at = lambda u: np.interp(u % self.lap_m, u_grid, v_grid, period=self.lap_m)  # noqa: E731
        dt = 0.005
        # 1. rest, then a smooth start: v(t) = S(tau) v_profile(u), RK4 in time (short phase).
        ts, us = [0.0], [0.0]
        t, u = REST_S, 0.0
        ts.append(t), us.append(u)
        f = lambda t, u: _smoothstep5((t - REST_S) / p.start_s) * v_at(u)  # noqa: E731
        while t < REST_S + p.start_s - 1e-9:
            k1 = f(t, u)
            k2 = f(t + dt / 2, u + dt / 2 * k1)
            k3 = f(t + dt / 2, u + dt / 2 * k2)
            k4 = f(t + dt, u + dt * k3)
            u, t = u + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + dt
            ts.append(t), us.append(u)
        # 2. after the start, time from distance: t(u) = t0 + integral du / v(u), vectorised.
        if laps is None and duration_s is not None:
            u_end = u + p.cruise_mps * (duration_s + 1.0)  # the duration decides where we stop
        else:
            u_end = (1.0 if laps is None else float(laps)) * self.lap_m
        uu = np.arange(u, max(u_end, u) + 5 * p.cruise_mps, 0.1)  # a few seconds past the end
        vv = v_at(uu)
        tt = t + np.concatenate([[0.0], np.cumsum(0.1 * 0.5 * (1 / vv[1:] + 1 / vv[:-1]))])
        t_all = np.concatenate([ts, tt[1:]])
        u_all = np.concatenate([us, uu[1:]])
        self.duration_s = float(np.interp(u_end, u_all, t_all)) if u_end > u else float(t)
        if duration_s is not None:
            self.duration_s = min(self.duration_s, float(duration_s))
        # 3. uniform resampling and a quintic spline of time: C4 progress.
        t_knots = np.arange(0.0, t_all[-1], 0.02)
        self.u_of_t = make_interp_spline(t_knots, np.interp(t_knots, t_all, u_all), k=5)
        self.length_m = float(self.u_of_t(self.duration_s) - self.u_of_t(0.0))

    def _sweep_times(self, rng) -> np.ndarray:
        starts, t = [], REST_S + self.profile.start_s + 4.0
        while t < self.duration_s:
            starts.append(t)
            t += SWEEP_S + rng.uniform(*SWEEP_EVERY_S)
        return np.array(starts)

    # -- pose ------------------------------------------------------------------------------
    def _progress(self, t):
        t = np.clip(np.asarray(t, float), 0.0, None)
        u = self.u_of_t(t)
        return np.where(t < REST_S, self.u_of_t(0.0), u)

    def pose(self, t) -> tuple[np.ndarray, np.ndarray]:
        """R_world_lidar (N,3,3) and p_world_lidar (N,3) at times t (N,) in seconds."""
        t = np.atleast_1d(np.asarray(t, float))
        u = self._progress(t)
        xy = self.path(u)
        d = self.path(u, 1)
        yaw = np.arctan2(d[:, 1], d[:, 0])
        fwd = d / np.linalg.norm(d, axis=1, keepdims=True)
        gx, gy = self.terrain.gradient(xy[:, 0], xy[:, 1])
        slope_fwd = gx * fwd[:, 0] + gy * fwd[:, 1]
        slope_left = -gx * fwd[:, 1] + gy * fwd[:, 0]
        pitch = -np.arctan(slope_fwd)
        roll = np.arctan(slope_left)
        z = self.terrain.height(xy[:, 0], xy[:, 1]) + self.profile.sensor_height_m
        if self.handheld:
            # Gait effects scale with walking speed so they vanish at rest.
            gait = np.clip(self.u_of_t(np.clip(t, REST_S, None), 1) / self.profile.cruise_mps, 0.0, 1.5)
            gait = np.where(t < REST_S, 0.0, gait)
            w = 2 * np.pi * STEP_HZ * t
            z = z + BOB_M * gait * np.sin(w + self.step_phase[0])
            roll = roll + SWAY_ROLL_RAD * gait * np.sin(0.5 * w + self.step_phase[1])
            pitch = pitch + SWAY_PITCH_RAD * gait * np.sin(w + self.step_phase[2])
            yaw = yaw + self._sweep_yaw(t)
        return _rot_zyx(yaw, pitch, roll), np.column_stack([xy, z])

    def _sweep_yaw(self, t):
        if len(self.sweeps) == 0:
            return np.zeros_like(t)
        tau = (t[:, None] - self.sweeps[None, :]) / SWEEP_S
        inside = (tau > 0) & (tau < 1)
        # sin(2 pi tau) sin^2(pi tau): look left then right and back, C2 at both ends.
        f = np.where(inside, np.sin(2 * np.pi * tau) * np.sin(np.pi * tau) ** 2, 0.0) / 0.6495190528
        return SWEEP_RAD * f.sum(axis=1)

    def kinematics(self, t, lever_lidar: np.ndarray | None = None):
        """Pose, velocity, acceleration (world) of the point lidar + lever, and body angular rate.

        Returns R_world_lidar (N,3,3), p (N,3), v (N,3), a (N,3), omega_lidar (N,3) rad/s.
        """
        t = np.atleast_1d(np.asarray(t, float))
        h = FD_STEP_S
        R, p = self.pose(np.concatenate([t - h, t, t + h]))
        if lever_lidar is not None:
            p = p + R @ np.asarray(lever_lidar, float)
        n = len(t)
        Rm, R0, Rp = R[:n], R[n : 2 * n], R[2 * n :]
        pm, p0, pp = p[:n], p[n : 2 * n], p[2 * n :]
        v = (pp - pm) / (2 * h)
        a = (pp - 2 * p0 + pm) / (h * h)
        # omega^ = R^T dR/dt (body frame); antisymmetric part removes the O(h^2) symmetric error.
        W = np.einsum("nji,njk->nik", R0, (Rp - Rm) / (2 * h))
        omega = 0.5 * np.column_stack([W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]])
        return R0, p0, v, a, omega
