"""A 2D TurtleBot3 Waffle simulator: indoor worlds of wall segments, an LDS-01 laser, wheel odometry, a 6-axis IMU.

``simulate_2d(out_dir, profile)`` drives a unicycle around a closed route with pure pursuit at
200 Hz, casts the laser against the walls, integrates noisy wheel odometry and writes a ROS1 bag
(/scan, /odom, /imu), the base_footprint ground truth (TUM), the true occupancy grid of what the
route observed, the rasterised world, metadata.json and a config.yaml. The world frame is the map
frame and the odom frame at t = 0: origin at the start pose, x along the start heading, metres.
Geometry and route are fixed per profile; the seed drives the noise only (sensors and actuators).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from PIL import Image
from rosbags.rosbag1 import Writer as Writer1
from rosbags.typesys import Stores, get_typestore
from scipy.signal import lfilter

from lio.sim import EPOCH_NS, write_tum

__all__ = ["PROFILES_2D", "Sim2DResult", "World2D", "cast_rays", "segment_distance", "simulate_2d", "world_2d"]

PROFILES_2D = ("turtlebot-house", "turtlebot-world", "turtlebot-office")
DEFAULT_LAPS = 3

# Clocks: all stamps are integer nanoseconds after EPOCH_NS.
SIM_DT_NS = 5_000_000  # 200 Hz motion simulation
SCAN_PERIOD_NS = 200_000_000  # 5 Hz
IMU_PERIOD_NS = 10_000_000  # 100 Hz
ODOM_RATE_HZ = 30
SCAN_LATENCY_NS, ODOM_LATENCY_NS, IMU_LATENCY_NS = 2_000_000, 1_000_000, 500_000
REST_S = 2.0  # at rest before moving
END_REST_S = 1.0  # at rest after the last lap

# LDS-01 as Gazebo's TurtleBot3 model publishes it: instantaneous, 360 beams counter-clockwise.
SCAN_TOPIC, ODOM_TOPIC, IMU_TOPIC = "/scan", "/odom", "/imu"
SCAN_FRAME, ODOM_FRAME, BASE_FRAME, IMU_FRAME = "base_scan", "odom", "base_footprint", "imu_link"
N_BEAMS = 360
ANGLE_MIN_RAD = 0.0
ANGLE_INCREMENT_RAD = float(np.float32(2.0 * np.pi / N_BEAMS))  # as the float32 field carries it
RANGE_MIN_M, RANGE_MAX_M = 0.12, 3.5
RANGE_SIGMA_M = 0.01
DROPOUT_P = 0.01  # the driver publishes 0.0 for no return
BASE_T_LASER = (-0.064, 0.0, 0.0)  # x, y, yaw of base_scan in base_footprint (Waffle)

# Motion: TurtleBot3 Waffle limits, pure pursuit on the route.
V_CRUISE_MPS = 0.2
OMEGA_MAX_RPS = 1.2
ACC_MAX_MPS2, ALPHA_MAX_RPS2 = 0.5, 3.0
TAU_V_S, TAU_W_S = 0.3, 0.1  # first-order response of the wheel controllers
LOOKAHEAD_M = 0.3
OMEGA_TURN_RPS = 0.3  # in turns v <= OMEGA_TURN / |curvature|: slower in tight corners
V_TURN_MIN_MPS = 0.06
STOP_DECEL_MPS2 = 0.1
WHEEL_SEPARATION_M = 0.287
ROBOT_RADIUS_M = 0.26  # circumscribed Waffle footprint about base_footprint (rear overhang 0.205 m)
ROUTE_CLEARANCE_M = 0.35
ROUTE_DS_M = 0.01
ACTUATOR_OU = {"v_rel_sigma": 0.03, "v_tau_s": 2.0, "w_sigma_rps": 0.03, "w_tau_s": 1.0}

# Wheel odometry and IMU noise.
ODOM_V_SIGMA_MPS, ODOM_W_SIGMA_RPS = 0.005, 0.01
SLIP_RATE_HZ, SLIP_S, SLIP_FACTOR = 1.0 / 60.0, 0.5, (0.10, 0.25)
IMU_GYR_SIGMA_RPS, IMU_ACC_SIGMA_MPS2 = 0.002, 0.02
GRAVITY_MPS2 = 9.80665

MAP_RES_M = 0.05
MAP_MARGIN_M = 0.25
FREE, UNKNOWN, OCCUPIED = 254, 205, 0


@dataclass
class Sim2DResult:
    bag_path: Path  # out_dir / "sim.bag"
    gt_tum: Path  # base_footprint pose in the world at every scan header stamp
    true_map_yaml: Path  # + true_map.pgm
    metadata_json: Path
    config_yaml: Path
    duration_s: float
    length_m: float
    n_scans: int


@dataclass(frozen=True)
class World2D:
    name: str
    segments: np.ndarray  # (S, 4) walls x0 y0 x1 y1 in the world frame, m
    waypoints: np.ndarray  # (W, 2) corners of one closed lap; waypoints[0] is the start, heading to [1]
    radii_m: np.ndarray  # (W,) fillet radius of each corner (0: pass straight)


# --- worlds ---------------------------------------------------------------------------------


def _polygon(xy) -> list[tuple[float, float, float, float]]:
    xy = np.asarray(xy, dtype=float)
    nxt = np.roll(xy, -1, axis=0)
    return [(a[0], a[1], b[0], b[1]) for a, b in zip(xy, nxt)]


def _box(x0: float, y0: float, x1: float, y1: float):
    return _polygon([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def _ngon(cx: float, cy: float, r: float, n: int = 16, phase_rad: float = 0.0):
    a = phase_rad + 2.0 * np.pi * np.arange(n) / n
    return _polygon(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], axis=1))


def _rect(cx: float, cy: float, length: float, width: float, yaw_rad: float):
    """A box of length along yaw_rad and width across it, centred at (cx, cy)."""
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [length, width]
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return _polygon(corners @ np.array([[c, s], [-s, c]]) + [cx, cy])


def _house() -> tuple[list, list, list]:
    """10 m x 8 m: rooms A (SW), B (SE), C (NW), D (NE) around an east-west corridor."""
    walls = []
    # Outer walls 0.1 m thick, inner faces at x = 0, 10 and y = 0, 8.
    walls += _box(-0.1, -0.1, 10.1, 0.0) + _box(-0.1, 8.0, 10.1, 8.1)
    walls += _box(-0.1, 0.0, 0.0, 8.0) + _box(10.0, 0.0, 10.1, 8.0)
    # Corridor walls centred on y = 3.3 and 5.1; 0.95 m doorways centred on x = 2.475 and 7.525.
    for yc in (3.3, 5.1):
        for xa, xb in ((0.0, 2.0), (2.95, 7.05), (8.0, 10.0)):
            walls += _box(xa, yc - 0.05, xb, yc + 0.05)
    # Walls between the rooms on x = 5.0; doorways centred on y = 1.675 (A-B) and 6.575 (C-D).
    for ya, yb in ((0.0, 1.2), (2.15, 3.25), (5.15, 6.1), (7.05, 8.0)):
        walls += _box(4.95, ya, 5.05, yb)
    walls += _ngon(1.5, 1.5, 0.45)  # round table, room A
    walls += _box(7.4, 1.3, 8.2, 1.9)  # cabinet, room B
    walls += _box(6.6, 6.35, 8.3, 6.75)  # sofa, room D
    walls += _box(1.6, 6.45, 2.8, 6.9)  # desk, room C
    walls += _box(0.0, 6.0, 0.35, 7.0)  # bookshelf, room C
    walls += _box(0.0, 3.7, 0.4, 4.7)  # shoe cabinet, corridor west end
    walls += _box(9.55, 3.85, 9.95, 4.35)  # plant stand, corridor east end
    # Counter-clockwise: A -> B (loop round the cabinet) -> corridor -> D (round the sofa) -> C
    # (round the desk) -> corridor -> A (round the table).
    route = [
        (3.9, 1.675),
        (6.3, 1.675),
        (6.9, 0.65),
        (9.0, 0.65),
        (9.0, 2.55),
        (7.525, 2.55),
        (7.525, 5.9),
        (9.0, 5.9),
        (9.0, 7.3),
        (6.2, 7.3),
        (5.6, 6.575),
        (3.9, 6.575),
        (3.4, 7.4),
        (0.9, 7.4),
        (0.9, 5.85),
        (2.475, 5.85),
        (2.475, 2.6),
        (0.55, 2.6),
        (0.55, 0.55),
        (2.6, 0.55),
        (3.3, 1.675),
    ]
    radii = [0.0] + [0.5] * (len(route) - 1)
    radii[15] = radii[16] = 0.45  # the turns next to doorways C and A
    return walls, route, radii


def _arena() -> tuple[list, list, list]:
    """TurtleBot3-world-like: a hexagon 5 m across the flats, 3 x 3 pillars, a few wall stubs."""
    a = np.deg2rad(np.arange(6) * 60.0)
    apothem = 2.5
    corners = np.stack([np.cos(a), np.sin(a)], 1) / math.cos(math.pi / 6)
    # A 0.1 m thick ring: the inner face runs clockwise so that its normals point out of the wall.
    walls = _polygon(corners[::-1] * apothem) + _polygon(corners * (apothem + 0.1))
    for px in (-1.1, 0.0, 1.1):
        for py in (-1.1, 0.0, 1.1):
            walls += _ngon(px, py, 0.15)
    # Stubs break the hexagon's symmetry so a scan matcher can tell the sides apart.
    walls += _rect(0.6, 2.5 - 0.175, 0.35, 0.1, math.pi / 2)  # from the north flat
    walls += _rect(-0.9, -2.5 + 0.2, 0.4, 0.1, math.pi / 2)  # from the south flat
    walls += _rect(-2.887 + 0.3, 0.0, 0.6, 0.1, 0.0)  # from the west corner
    # A serpentine: round the south row, back west between the rows, east again, round the north row.
    route = [
        (-0.5, -1.65),
        (1.65, -1.65),
        (1.65, -0.55),
        (-0.55, -0.55),
        (-0.55, 0.55),
        (1.65, 0.55),
        (1.65, 1.65),
        (-1.65, 1.65),
        (-1.65, -1.65),
    ]
    radii = [0.0, 0.55, 0.55, 0.5, 0.5, 0.55, 0.55, 0.55, 0.55]
    return walls, route, radii


def _office() -> tuple[list, list, list]:
    """A corridor 26 m x 1.8 m, its west 10 m bare, with four identical offices (4 m x 3.5 m,
    the same door, desk and cabinet in each) along the east 16 m, joined by doors in a row.
    Along the bare stretch the laser (3.5 m) sees two parallel walls and nothing that fixes the
    position along them; the offices look alike to a scan matcher, 4 m apart."""
    walls = []
    walls += _box(-10.1, -0.1, 16.1, 0.0)  # corridor, south
    walls += _box(-10.1, 0.0, -10.0, 1.8) + _box(16.0, 0.0, 16.1, 1.8)  # corridor ends
    doors = [(x0 + 1.525, x0 + 2.475) for x0 in (0.0, 4.0, 8.0, 12.0)]  # each office's door, 0.95 m
    edges = [-10.1] + [e for d in doors for e in d] + [16.1]
    for xa, xb in zip(edges[0::2], edges[1::2]):
        walls += _box(xa, 1.8, xb, 1.9)  # corridor, north: the offices' front wall
    walls += _box(-0.1, 1.9, 0.0, 5.4) + _box(16.0, 1.9, 16.1, 5.4) + _box(-0.1, 5.4, 16.1, 5.5)
    for x in (4.0, 8.0, 12.0):  # between offices: a door centred on y = 4.375
        walls += _box(x - 0.05, 1.9, x + 0.05, 3.9) + _box(x - 0.05, 4.85, x + 0.05, 5.4)
    for x0 in (0.0, 4.0, 8.0, 12.0):
        walls += _box(x0 + 0.4, 2.4, x0 + 1.2, 3.2)  # desk
        walls += _box(x0 + 2.7, 5.0, x0 + 3.5, 5.4)  # cabinet
    # East along the bare corridor and the offices' doors, into the last office, west through
    # the row of offices, out of the first, west along the corridor and back round.
    route = [(-8.0, 0.6), (14.0, 0.6), (14.0, 4.375), (2.0, 4.375), (2.0, 1.2), (-9.3, 1.2), (-9.3, 0.6)]
    radii = [0.0, 0.5, 0.5, 0.5, 0.5, 0.3, 0.3]
    return walls, route, radii


def world_2d(profile: str) -> World2D:
    """The profile's walls and route in the world frame (origin at the start, x along its heading)."""
    if profile not in PROFILES_2D:
        raise ValueError(f"profile must be one of {PROFILES_2D}, got {profile!r}")
    walls, route, radii = {"turtlebot-house": _house, "turtlebot-world": _arena, "turtlebot-office": _office}[profile]()
    route_xy = np.asarray(route, dtype=float)
    start = route_xy[0]
    yaw0 = math.atan2(*(route_xy[1] - start)[::-1])
    c, s = math.cos(yaw0), math.sin(yaw0)
    R_start_local = np.array([[c, s], [-s, c]])  # local -> start frame, applied to row vectors below
    seg = np.asarray(walls, dtype=float).reshape(-1, 2, 2)
    seg = ((seg - start) @ R_start_local.T).reshape(-1, 4)
    wp = (route_xy - start) @ R_start_local.T
    wp[0] = 0.0
    return World2D(profile, seg, wp, np.asarray(radii, dtype=float))


# --- geometry -------------------------------------------------------------------------------


def cast_rays(origin_xy: np.ndarray, angles_rad: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Range (m) from origin_xy (K, 2) along angles_rad (K, B) to the nearest segment; inf if none."""
    dx, dy = np.cos(angles_rad)[..., None], np.sin(angles_rad)[..., None]  # K,B,1
    ex, ey = segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]  # S
    wx = segments[None, :, 0] - origin_xy[:, 0, None]  # K,S: segment start seen from the origin
    wy = segments[None, :, 1] - origin_xy[:, 1, None]
    denom = dx * ey - dy * ex  # K,B,S: cross(d, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (wx * ey - wy * ex)[:, None, :] / denom  # cross(w, e) / cross(d, e)
        t = (wx[:, None, :] * dy - wy[:, None, :] * dx) / denom  # cross(w, d) / cross(d, e)
    hit = (r > 1e-9) & (t >= 0.0) & (t <= 1.0)
    return np.where(hit, r, np.inf).min(axis=-1)


def segment_distance(xy: np.ndarray, segments: np.ndarray, reduce: bool = True) -> np.ndarray:
    """Distance (m) from each point xy (N, 2) to the nearest of the segments (S, 4); (N, S) if not reduce."""
    p0, e = segments[:, :2], segments[:, 2:] - segments[:, :2]
    w = xy[:, None, :] - p0[None]  # N,S,2
    u = np.clip((w * e).sum(-1) / np.maximum((e * e).sum(-1), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(w - u[..., None] * e, axis=-1)
    return dist.min(axis=1) if reduce else dist


@dataclass(frozen=True)
class _Route:
    xy: np.ndarray  # (N, 2) samples every ~ROUTE_DS_M along all laps, then a straight tail
    s_m: np.ndarray  # (N,) arc length
    kappa: np.ndarray  # (N,) signed curvature, 1/m
    lap_m: float
    end_m: float  # arc length where the last lap ends


def _lap(world: World2D) -> tuple[np.ndarray, np.ndarray]:
    """One closed lap sampled every <= ROUTE_DS_M: corners rounded with circular arcs."""
    P, radii = world.waypoints, world.radii_m
    n = len(P)
    u_in = P - np.roll(P, 1, axis=0)
    u_out = np.roll(P, -1, axis=0) - P
    seg_len = np.linalg.norm(u_out, axis=1)
    u_in /= np.linalg.norm(u_in, axis=1, keepdims=True)
    u_out /= seg_len[:, None]
    turn = np.arctan2(u_in[:, 0] * u_out[:, 1] - u_in[:, 1] * u_out[:, 0], (u_in * u_out).sum(1))
    tangent = radii * np.tan(np.abs(turn) / 2)
    if np.any(tangent + np.roll(tangent, -1) > seg_len + 1e-9):
        raise ValueError(f"{world.name}: fillet radii too large for the route's segments")
    pieces_xy, pieces_k = [], []
    for i in range(n):  # per corner: the arc at corner i, then the straight to corner i + 1
        a, b = P[i] - u_in[i] * tangent[i], P[i] + u_out[i] * tangent[i]
        if tangent[i] > 0:
            sign = np.sign(turn[i])
            centre = a + sign * radii[i] * np.array([-u_in[i, 1], u_in[i, 0]])
            m = max(1, math.ceil(radii[i] * abs(turn[i]) / ROUTE_DS_M))
            phi0 = math.atan2(a[1] - centre[1], a[0] - centre[0])
            phi = phi0 + turn[i] * np.arange(m) / m
            pieces_xy.append(centre + radii[i] * np.stack([np.cos(phi), np.sin(phi)], 1))
            pieces_k.append(np.full(m, sign / radii[i]))
        nxt = P[(i + 1) % n] - u_out[i] * tangent[(i + 1) % n]
        length = float(np.linalg.norm(nxt - b))
        if length < 1e-9:  # arcs meet (a U-turn of two quarter circles)
            continue
        m = math.ceil(length / ROUTE_DS_M)
        pieces_xy.append(b + (nxt - b) * (np.arange(m) / m)[:, None])
        pieces_k.append(np.zeros(m))
    return np.concatenate(pieces_xy), np.concatenate(pieces_k)


def _route(world: World2D, laps: int) -> _Route:
    lap_xy, lap_k = _lap(world)
    clearance = float(segment_distance(lap_xy, world.segments).min())
    if clearance < ROUTE_CLEARANCE_M:
        raise ValueError(f"{world.name}: route passes {clearance:.3f} m from a wall (< {ROUTE_CLEARANCE_M} m)")
    tail = np.stack([np.arange(0, 80) * ROUTE_DS_M, np.zeros(80)], 1)  # past the end, for the lookahead
    xy = np.concatenate([np.tile(lap_xy, (laps, 1)), tail])
    kappa = np.concatenate([np.tile(lap_k, laps), np.zeros(len(tail))])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    lap_m = float(s[len(lap_xy)])
    return _Route(xy, s, kappa, lap_m, float(s[laps * len(lap_xy)]))


def _speed_profile(route: _Route) -> np.ndarray:
    """Cruise speed per route sample, slowed for the tightest curve from 0.1 m behind to 0.4 m ahead."""
    v = np.minimum(V_CRUISE_MPS, np.maximum(V_TURN_MIN_MPS, OMEGA_TURN_RPS / np.maximum(np.abs(route.kappa), 1e-9)))
    back, ahead = int(0.1 / ROUTE_DS_M), int(0.4 / ROUTE_DS_M)
    padded = np.concatenate([np.full(back, V_CRUISE_MPS), v, np.full(ahead, V_CRUISE_MPS)])
    return np.lib.stride_tricks.sliding_window_view(padded, back + ahead + 1).min(axis=1)


# --- motion ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Motion:
    xy: np.ndarray  # (n + 1, 2) base_footprint in the world at t = k * dt
    yaw: np.ndarray  # (n + 1,)
    v_mps: np.ndarray  # (n + 1,) forward speed
    w_rps: np.ndarray  # (n + 1,) yaw rate
    acc_mps2: np.ndarray  # (n,) dv/dt during step k
    finished: bool  # came to rest at the end of the last lap


def _actuator_noise(rng: np.random.Generator, n: int) -> tuple[list, list]:
    """(dv_rel, dw) actuator disturbance for n steps: Ornstein-Uhlenbeck processes at the sim rate."""
    dt = SIM_DT_NS * 1e-9
    out = []
    for sigma, tau_s, z in zip(
        (ACTUATOR_OU["v_rel_sigma"], ACTUATOR_OU["w_sigma_rps"]),
        (ACTUATOR_OU["v_tau_s"], ACTUATOR_OU["w_tau_s"]),
        rng.standard_normal((2, n)),
    ):
        f = math.exp(-dt / tau_s)  # x[k] = f x[k-1] + sigma sqrt(1 - f^2) z[k], stationary std sigma
        out.append(lfilter([sigma * math.sqrt(1.0 - f * f)], [1.0, -f], z).tolist())
    return out[0], out[1]


def _rate_step(target: float, current: float, tau_s: float, limit: float, dt: float) -> tuple[float, float]:
    """(rate 1/s, next value) towards target: first-order response, rate-limited; lands on target when close."""
    if abs(target - current) <= min(1e-4, limit * dt):
        return (target - current) / dt, target
    rate = min(limit, max(-limit, (target - current) / tau_s))
    return rate, current + rate * dt


def _drive(route: _Route, n_max: int, rng: np.random.Generator) -> _Motion:
    """Pure pursuit along the route at 200 Hz from rest; ends after END_REST_S stopped or at n_max steps."""
    dt = SIM_DT_NS * 1e-9
    X, Y, S = route.xy[:, 0].tolist(), route.xy[:, 1].tolist(), route.s_m.tolist()
    ahead = np.minimum(np.searchsorted(route.s_m, route.s_m + LOOKAHEAD_M), len(S) - 1).tolist()
    v_prof = _speed_profile(route).tolist()
    dv_rel_k, dw_k = _actuator_noise(rng, n_max)
    rest_steps, end_rest_steps = round(REST_S / dt), round(END_REST_S / dt)
    x = y = th = v = w = 0.0
    i, stopped_k = 0, None
    xs, ys, ths, vs, ws, accs = [x], [y], [th], [v], [w], []
    for k in range(n_max):
        if stopped_k is not None and k - stopped_k >= end_rest_steps:
            break
        d2 = (X[i] - x) ** 2 + (Y[i] - y) ** 2  # closest route sample, searched forward only
        while i + 1 < len(X) and (X[i + 1] - x) ** 2 + (Y[i + 1] - y) ** 2 <= d2:
            i += 1
            d2 = (X[i] - x) ** 2 + (Y[i] - y) ** 2
        j = ahead[i]
        c, s = math.cos(th), math.sin(th)
        lx = c * (X[j] - x) + s * (Y[j] - y)
        ly = -s * (X[j] - x) + c * (Y[j] - y)
        kappa = 2.0 * ly / max(lx * lx + ly * ly, 1e-6)
        dv_rel, dw = dv_rel_k[k], dw_k[k]
        remaining = route.end_m - S[i]
        v_des = 0.0
        if k >= rest_steps and remaining > 0.0:
            v_des = min(v_prof[i], math.sqrt(2.0 * STOP_DECEL_MPS2 * remaining)) * (1.0 + dv_rel)
        w_des = max(-OMEGA_MAX_RPS, min(OMEGA_MAX_RPS, v * kappa + (dw if v_des > 0 else 0.0)))
        a, v1 = _rate_step(v_des, v, TAU_V_S, ACC_MAX_MPS2, dt)
        _, w1 = _rate_step(w_des, w, TAU_W_S, ALPHA_MAX_RPS2, dt)
        v_mid, w_mid = 0.5 * (v + v1), 0.5 * (w + w1)
        x += v_mid * dt * math.cos(th + 0.5 * w_mid * dt)
        y += v_mid * dt * math.sin(th + 0.5 * w_mid * dt)
        th += w_mid * dt
        v, w = v1, w1
        xs.append(x), ys.append(y), ths.append(th), vs.append(v), ws.append(w), accs.append(a)
        if stopped_k is None and k >= rest_steps and v_des == 0.0 and v == 0.0 and w == 0.0:
            stopped_k = k
    xy = np.stack([xs, ys], 1)
    return _Motion(xy, np.array(ths), np.array(vs), np.array(ws), np.array(accs), stopped_k is not None)


# --- sensors --------------------------------------------------------------------------------


@dataclass(frozen=True)
class _OdomNoise:
    scale_v: float
    scale_w: float
    yaw_per_m_rad: float  # wheel diameter mismatch: a yaw rate error proportional to speed
    slips: list  # [(t0_s, wheel "left"/"right", over-report factor)]


def _odom_noise(rng: np.random.Generator, duration_s: float) -> _OdomNoise:
    sign = rng.choice([-1.0, 1.0], size=3)
    s_v, s_w, b_w = sign * rng.uniform([0.01, 0.02, 0.003], [0.02, 0.04, 0.008])
    slips, t = [], REST_S
    while True:
        t += rng.exponential(1.0 / SLIP_RATE_HZ)
        if t >= duration_s:
            break
        slips.append((round(t, 6), ("left", "right")[int(rng.integers(2))], round(float(rng.uniform(*SLIP_FACTOR)), 6)))
    return _OdomNoise(float(s_v), float(s_w), float(b_w), slips)


def _wheel_odometry(motion: _Motion, noise: _OdomNoise, rng: np.random.Generator):
    """Measured (v, w) per step and the pose integrated from them at every step (odom frame)."""
    dt = SIM_DT_NS * 1e-9
    v = 0.5 * (motion.v_mps[1:] + motion.v_mps[:-1])
    w = 0.5 * (motion.w_rps[1:] + motion.w_rps[:-1])
    v_left, v_right = v - 0.5 * WHEEL_SEPARATION_M * w, v + 0.5 * WHEEL_SEPARATION_M * w
    t_s = np.arange(len(v)) * dt
    for t0, wheel, factor in noise.slips:  # the slipping wheel spins faster than the robot moves
        during = (t_s >= t0) & (t_s < t0 + SLIP_S)
        if wheel == "left":
            v_left = np.where(during, v_left * (1 + factor), v_left)
        else:
            v_right = np.where(during, v_right * (1 + factor), v_right)
    v_wheels, w_wheels = 0.5 * (v_left + v_right), (v_right - v_left) / WHEEL_SEPARATION_M
    n = rng.standard_normal((len(v), 2))
    v_meas = v_wheels * (1 + noise.scale_v) + ODOM_V_SIGMA_MPS * n[:, 0]
    w_meas = w_wheels * (1 + noise.scale_w) + noise.yaw_per_m_rad * v_wheels + ODOM_W_SIGMA_RPS * n[:, 1]
    turning = (np.abs(v) > 1e-6) | (np.abs(w) > 1e-6)  # encoders read exactly zero at rest
    v_meas, w_meas = np.where(turning, v_meas, 0.0), np.where(turning, w_meas, 0.0)
    yaw = np.concatenate([[0.0], np.cumsum(w_meas * dt)])
    heading = yaw[:-1] + 0.5 * w_meas * dt
    x = np.concatenate([[0.0], np.cumsum(v_meas * dt * np.cos(heading))])
    y = np.concatenate([[0.0], np.cumsum(v_meas * dt * np.sin(heading))])
    return v_meas, w_meas, x, y, yaw


def _odom_at(stamps_ns: np.ndarray, v_meas, w_meas, x, y, yaw):
    """Odometry pose at stamps between simulation steps, integrated exactly within the step."""
    k = np.minimum(stamps_ns // SIM_DT_NS, len(v_meas) - 1)
    tau_s = (stamps_ns - k * SIM_DT_NS) * 1e-9
    yaw_t = yaw[k] + w_meas[k] * tau_s
    heading = yaw[k] + 0.5 * w_meas[k] * tau_s
    return x[k] + v_meas[k] * tau_s * np.cos(heading), y[k] + v_meas[k] * tau_s * np.sin(heading), yaw_t, k


def _laser_pose(xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    bx, by, _ = BASE_T_LASER
    return xy + np.stack([c * bx - s * by, s * bx + c * by], 1)


def _beam_angles() -> np.ndarray:
    return ANGLE_MIN_RAD + BASE_T_LASER[2] + np.arange(N_BEAMS) * ANGLE_INCREMENT_RAD


def _true_ranges(world: World2D, laser_xy: np.ndarray, yaw: np.ndarray, chunk: int = 8) -> np.ndarray:
    """Noise-free ranges (n, N_BEAMS), inf beyond RANGE_MAX_M.

    Walls are closed counter-clockwise outlines of solids and rays start in free space, so the
    first hit is a face turned towards the laser within RANGE_MAX_M: only those are cast against
    (per chunk of consecutive scans, which are at most 0.4 m apart).
    """
    seg = world.segments
    p0, e = seg[:, :2], seg[:, 2:] - seg[:, :2]
    normal = np.stack([e[:, 1], -e[:, 0]], 1)  # outward
    out = np.empty((len(yaw), N_BEAMS))
    beams = _beam_angles()
    for a in range(0, len(yaw), chunk):
        b = slice(a, a + chunk)
        o = laser_xy[b]
        facing = ((o[:, None, :] - p0[None]) * normal[None]).sum(-1) > 0.0
        near = segment_distance(o, seg, reduce=False) < RANGE_MAX_M
        keep = (facing & near).any(axis=0)
        out[b] = cast_rays(o, yaw[b, None] + beams[None], seg[keep])
    out[out >= RANGE_MAX_M] = np.inf
    return out


# --- maps -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Grid:
    origin_xy: tuple[float, float]  # world coordinates of the lower-left corner of cell (0, 0)
    nx: int
    ny: int

    def flat(self, xy: np.ndarray) -> np.ndarray:
        """Flat cell indices (iy * nx + ix) of the points inside the grid."""
        ix = np.floor((xy[:, 0] - self.origin_xy[0]) / MAP_RES_M).astype(np.int64)
        iy = np.floor((xy[:, 1] - self.origin_xy[1]) / MAP_RES_M).astype(np.int64)
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        return iy[inside] * self.nx + ix[inside]

    def image(self, cells: np.ndarray) -> np.ndarray:
        """Cell values (ny * nx, row iy = 0 at the bottom) as a map_server image (row 0 on top)."""
        return cells.reshape(self.ny, self.nx)[::-1].astype(np.uint8)


def _grid(world: World2D) -> _Grid:
    """The world's bounding box plus a margin; axis-aligned wall faces fall mid-cell, not on cell edges."""
    seg = world.segments
    lo = seg.reshape(-1, 2).min(0) - MAP_MARGIN_M
    hi = seg.reshape(-1, 2).max(0) + MAP_MARGIN_M
    origin = []
    for axis in (0, 1):
        faces = seg[np.isclose(seg[:, axis], seg[:, axis + 2]), axis]

        def edge_distance(offset, faces=faces):
            frac = np.mod((faces - offset) / MAP_RES_M, 1.0)
            return float(np.minimum(frac, 1.0 - frac).min()) if len(faces) else 0.0

        offset = max((0.0, 0.5 * MAP_RES_M), key=edge_distance)
        origin.append(round(math.floor((lo[axis] - offset) / MAP_RES_M) * MAP_RES_M + offset, 6))
    nx, ny = (int(math.ceil((hi[i] - origin[i]) / MAP_RES_M)) for i in (0, 1))
    return _Grid((origin[0], origin[1]), nx, ny)


def _world_cells(world: World2D, grid: _Grid) -> np.ndarray:
    """Every wall occupied (sampled at 1/4 cell), the rest of the bounding box free, outside unknown."""
    seg = world.segments
    n = np.ceil(np.linalg.norm(seg[:, 2:] - seg[:, :2], axis=1) / (0.25 * MAP_RES_M)).astype(int) + 1
    which = np.repeat(np.arange(len(seg)), n)
    u = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n - 1, n)
    pts = seg[which, :2] + u[:, None] * (seg[which, 2:] - seg[which, :2])
    cx = grid.origin_xy[0] + (np.arange(grid.nx) + 0.5) * MAP_RES_M
    cy = grid.origin_xy[1] + (np.arange(grid.ny) + 0.5) * MAP_RES_M
    lo, hi = seg.reshape(-1, 2).min(0), seg.reshape(-1, 2).max(0)
    in_box = ((cy >= lo[1]) & (cy <= hi[1]))[:, None] & ((cx >= lo[0]) & (cx <= hi[0]))[None, :]
    cells = np.where(in_box.ravel(), FREE, UNKNOWN)
    cells[grid.flat(pts)] = OCCUPIED
    return cells


def _observed_cells(grid: _Grid, laser_xy: np.ndarray, yaw: np.ndarray, ranges_m: np.ndarray, chunk: int = 32):
    """Occupied where a noise-free endpoint fell, else free where a ray passed, else unknown."""
    n_cells = grid.nx * grid.ny
    occupied = np.zeros(n_cells, bool)
    free = np.zeros(n_cells + 1, bool)  # the last cell collects the samples beyond each hit
    d_cells = (np.arange(0.0, RANGE_MAX_M, 0.5 * MAP_RES_M) / MAP_RES_M).astype(np.float32)
    beams = _beam_angles()
    for a in range(0, len(yaw), chunk):
        b = slice(a, a + chunk)
        ang = yaw[b, None] + beams[None]
        cx, cy, r = np.cos(ang), np.sin(ang), ranges_m[b]
        o = laser_xy[b]
        # Ray samples in cell units (float32 is ample for a few hundred cells). The grid is a
        # rectangle: with both ends of every ray inside it, all samples are, and truncation is floor.
        gx = ((o[:, 0] - grid.origin_xy[0]) / MAP_RES_M).astype(np.float32)[:, None, None]
        gy = ((o[:, 1] - grid.origin_xy[1]) / MAP_RES_M).astype(np.float32)[:, None, None]
        reach = np.minimum(r, RANGE_MAX_M) / MAP_RES_M
        for g, c, n in ((gx[..., 0], cx, grid.nx), (gy[..., 0], cy, grid.ny)):
            far = g + c * reach
            if g.min() < 0 or far.min() < 0 or g.max() >= n or far.max() >= n:
                raise ValueError("a laser ray leaves the map grid: the world must be closed by walls")
        cell = (gy + cy.astype(np.float32)[..., None] * d_cells).astype(np.int32) * grid.nx
        cell += (gx + cx.astype(np.float32)[..., None] * d_cells).astype(np.int32)
        cell[d_cells >= reach[..., None]] = n_cells
        free[cell.ravel()] = True
        hit = r < RANGE_MAX_M
        r_in = r[hit] + 1e-3  # just behind the surface, into the wall's cell
        ox, oy = np.broadcast_to(o[:, 0, None], r.shape)[hit], np.broadcast_to(o[:, 1, None], r.shape)[hit]
        ends = np.stack([ox + cx[hit] * r_in, oy + cy[hit] * r_in], 1)
        occupied[grid.flat(ends)] = True
    return np.where(occupied, OCCUPIED, np.where(free[:n_cells], FREE, UNKNOWN))


def _write_map(out_dir: Path, name: str, grid: _Grid, cells: np.ndarray) -> Path:
    """map_server pair name.pgm / name.yaml (trinary)."""
    Image.fromarray(grid.image(cells), mode="L").save(out_dir / f"{name}.pgm")
    x0, y0 = grid.origin_xy
    text = (
        f"image: {name}.pgm\nresolution: {MAP_RES_M}\norigin: [{x0:.4f}, {y0:.4f}, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    path = out_dir / f"{name}.yaml"
    path.write_text(text)
    return path


# --- bag ------------------------------------------------------------------------------------


class _TurtleBag:
    """ROS1 bag with /scan, /odom and /imu; messages handed in record-time order."""

    def __init__(self, path: Path):
        self.ts = get_typestore(Stores.ROS1_NOETIC)
        self.T = self.ts.types
        self.writer = Writer1(path)
        self.writer.open()
        self.conn = {
            SCAN_TOPIC: self.writer.add_connection(SCAN_TOPIC, "sensor_msgs/msg/LaserScan", typestore=self.ts),
            ODOM_TOPIC: self.writer.add_connection(ODOM_TOPIC, "nav_msgs/msg/Odometry", typestore=self.ts),
            IMU_TOPIC: self.writer.add_connection(IMU_TOPIC, "sensor_msgs/msg/Imu", typestore=self.ts),
        }
        self.seq = dict.fromkeys(self.conn, 0)
        var_v, var_w = ODOM_V_SIGMA_MPS**2, ODOM_W_SIGMA_RPS**2
        # Planar robot: z, roll and pitch are known to be zero; x, y, yaw grow uncertain.
        self.pose_cov = np.diag([1e-3, 1e-3, 1e-6, 1e-6, 1e-6, 1e-3]).ravel()
        self.twist_cov = np.diag([var_v, 1e-6, 1e-6, 1e-6, 1e-6, var_w]).ravel()
        self.ori_cov = np.zeros(9)
        self.ori_cov[0] = -1.0  # 6-axis IMU: no orientation
        self.gyr_cov = np.diag([IMU_GYR_SIGMA_RPS**2] * 3).ravel()
        self.acc_cov = np.diag([IMU_ACC_SIGMA_MPS2**2] * 3).ravel()
        self.no_intensity = np.zeros(0, np.float32)

    def _header(self, topic: str, stamp_ns: int, frame_id: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9), nanosec=int(stamp_ns % 10**9))
        self.seq[topic] += 1
        return self.T["std_msgs/msg/Header"](seq=self.seq[topic] - 1, stamp=stamp, frame_id=frame_id)

    def _write(self, topic: str, msg, record_ns: int) -> None:
        self.writer.write(self.conn[topic], int(record_ns), self.ts.serialize_ros1(msg, msg.__msgtype__))

    def scan(self, stamp_ns: int, record_ns: int, ranges_m: np.ndarray) -> None:
        msg = self.T["sensor_msgs/msg/LaserScan"](
            header=self._header(SCAN_TOPIC, stamp_ns, SCAN_FRAME),
            angle_min=ANGLE_MIN_RAD,
            angle_max=ANGLE_MIN_RAD + (N_BEAMS - 1) * ANGLE_INCREMENT_RAD,
            angle_increment=ANGLE_INCREMENT_RAD,
            time_increment=0.0,
            scan_time=SCAN_PERIOD_NS * 1e-9,
            range_min=RANGE_MIN_M,
            range_max=RANGE_MAX_M,
            ranges=np.asarray(ranges_m, dtype=np.float32),
            intensities=self.no_intensity,
        )
        self._write(SCAN_TOPIC, msg, record_ns)

    def odom(self, stamp_ns: int, record_ns: int, x: float, y: float, yaw: float, v: float, w: float) -> None:
        T = self.T
        V = T["geometry_msgs/msg/Vector3"]
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
        )
        twist = T["geometry_msgs/msg/Twist"](linear=V(x=float(v), y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=float(w)))
        msg = T["nav_msgs/msg/Odometry"](
            header=self._header(ODOM_TOPIC, stamp_ns, ODOM_FRAME),
            child_frame_id=BASE_FRAME,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=self.pose_cov),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=self.twist_cov),
        )
        self._write(ODOM_TOPIC, msg, record_ns)

    def imu(self, stamp_ns: int, record_ns: int, gyr_rps, acc_mps2) -> None:
        T = self.T
        V = T["geometry_msgs/msg/Vector3"]
        msg = T["sensor_msgs/msg/Imu"](
            header=self._header(IMU_TOPIC, stamp_ns, IMU_FRAME),
            orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=0.0),
            orientation_covariance=self.ori_cov,
            angular_velocity=V(x=float(gyr_rps[0]), y=float(gyr_rps[1]), z=float(gyr_rps[2])),
            angular_velocity_covariance=self.gyr_cov,
            linear_acceleration=V(x=float(acc_mps2[0]), y=float(acc_mps2[1]), z=float(acc_mps2[2])),
            linear_acceleration_covariance=self.acc_cov,
        )
        self._write(IMU_TOPIC, msg, record_ns)

    def close(self) -> None:
        self.writer.close()


# --- the run --------------------------------------------------------------------------------


def simulate_2d(
    out_dir: Path,
    profile: str = "turtlebot-house",
    seed: int = 0,
    duration_s: float | None = None,
    laps: int | None = None,
) -> Sim2DResult:
    """Simulate a TurtleBot3 Waffle run and write bag, ground truth, true maps, metadata and config into out_dir.

    ``laps`` closed loops of the route (default 3), cut at ``duration_s`` (including the 2 s at rest)
    when given. The same arguments give byte-identical files.
    """
    world = world_2d(profile)
    if laps is None:
        laps = DEFAULT_LAPS
    if int(laps) != laps or laps < 1:
        raise ValueError(f"laps must be a positive integer, got {laps!r}")
    if duration_s is not None and not duration_s >= SCAN_PERIOD_NS * 1e-9:
        raise ValueError(f"duration_s must be at least one scan period (0.2 s), got {duration_s!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng_motion, rng_odom, rng_imu, rng_scan = np.random.default_rng(seed).spawn(4)

    # 1. Drive the route (ground truth at 200 Hz).
    route = _route(world, int(laps))
    dt = SIM_DT_NS * 1e-9
    n_bound = round((REST_S + END_REST_S + 30.0 + route.end_m / V_TURN_MIN_MPS) / dt)
    n_max = n_bound if duration_s is None else min(n_bound, int(math.floor(duration_s / dt + 1e-9)))
    motion = _drive(route, n_max, rng_motion)
    n_steps = len(motion.acc_mps2)
    if n_steps == n_bound and not motion.finished:
        raise RuntimeError(f"{profile}: the robot did not finish the route within {n_bound * dt:.0f} s")
    duration = n_steps * dt
    clearance = float(segment_distance(motion.xy[::10], world.segments).min())
    if clearance < ROBOT_RADIUS_M:
        raise RuntimeError(
            f"{profile}: the robot came {clearance:.3f} m close to a wall (footprint {ROBOT_RADIUS_M} m)"
        )
    length_m = float(np.linalg.norm(np.diff(motion.xy, axis=0), axis=1).sum())

    # 2. Sensors: scans every 40 steps, IMU every 2, odometry at 30 Hz between steps.
    scan_k = np.arange(0, n_steps + 1, SCAN_PERIOD_NS // SIM_DT_NS)
    imu_k = np.arange(0, n_steps + 1, IMU_PERIOD_NS // SIM_DT_NS)
    n_odom = (n_steps * SIM_DT_NS * ODOM_RATE_HZ) // 10**9 + 1
    odom_ns = (np.arange(n_odom, dtype=np.int64) * 10**9 * 2 + ODOM_RATE_HZ) // (2 * ODOM_RATE_HZ)
    scan_ns, imu_ns = scan_k * SIM_DT_NS, imu_k * SIM_DT_NS

    laser_xy = _laser_pose(motion.xy[scan_k], motion.yaw[scan_k])
    ranges_true = _true_ranges(world, laser_xy, motion.yaw[scan_k])
    ranges = ranges_true + RANGE_SIGMA_M * rng_scan.standard_normal(ranges_true.shape)
    ranges[~(ranges_true < RANGE_MAX_M) | (ranges > RANGE_MAX_M)] = np.inf
    ranges[rng_scan.random(ranges.shape) < DROPOUT_P] = 0.0
    ranges = ranges.astype(np.float32)

    odom_noise = _odom_noise(rng_odom, duration)
    v_meas, w_meas, ox, oy, oyaw = _wheel_odometry(motion, odom_noise, rng_odom)
    odom_x, odom_y, odom_yaw, odom_k = _odom_at(odom_ns, v_meas, w_meas, ox, oy, oyaw)
    odom_yaw = np.angle(np.exp(1j * odom_yaw))

    gyr_bias_z = float(rng_imu.choice([-1.0, 1.0]) * rng_imu.uniform(0.0005, 0.002))
    acc_step = np.append(motion.acc_mps2, motion.acc_mps2[-1] if n_steps else 0.0)
    gyr = IMU_GYR_SIGMA_RPS * rng_imu.standard_normal((len(imu_k), 3))
    gyr[:, 2] += motion.w_rps[imu_k] + gyr_bias_z
    acc = IMU_ACC_SIGMA_MPS2 * rng_imu.standard_normal((len(imu_k), 3))
    acc += np.stack([acc_step[imu_k], motion.v_mps[imu_k] * motion.w_rps[imu_k], np.full(len(imu_k), GRAVITY_MPS2)], 1)

    # 3. The bag, streams merged in record-time order.
    bag_path = out / "sim.bag"
    if bag_path.exists():
        bag_path.unlink()
    record = np.concatenate([scan_ns + SCAN_LATENCY_NS, odom_ns + ODOM_LATENCY_NS, imu_ns + IMU_LATENCY_NS])
    kind = np.repeat([0, 1, 2], [len(scan_ns), len(odom_ns), len(imu_ns)])
    index = np.concatenate([np.arange(len(scan_ns)), np.arange(len(odom_ns)), np.arange(len(imu_ns))])
    bag = _TurtleBag(bag_path)
    try:
        for e in np.lexsort((index, kind, record)).tolist():
            i, r = int(index[e]), EPOCH_NS + int(record[e])
            if kind[e] == 0:
                bag.scan(EPOCH_NS + int(scan_ns[i]), r, ranges[i])
            elif kind[e] == 1:
                k = odom_k[i]
                bag.odom(EPOCH_NS + int(odom_ns[i]), r, odom_x[i], odom_y[i], odom_yaw[i], v_meas[k], w_meas[k])
            else:
                bag.imu(EPOCH_NS + int(imu_ns[i]), r, gyr[i], acc[i])
    finally:
        bag.close()

    # 4. Ground truth and maps.
    gt_path = out / "gt_base.tum"
    yaw = motion.yaw[scan_k]
    c, s, zero, one = np.cos(yaw), np.sin(yaw), np.zeros(len(yaw)), np.ones(len(yaw))
    R_world_base = np.stack([c, -s, zero, s, c, zero, zero, zero, one], 1).reshape(-1, 3, 3)
    p_world_base = np.concatenate([motion.xy[scan_k], zero[:, None]], 1)
    write_tum(gt_path, EPOCH_NS + scan_ns, R_world_base, p_world_base)
    grid = _grid(world)
    true_yaml = _write_map(out, "true_map", grid, _observed_cells(grid, laser_xy, yaw, ranges_true))
    _write_map(out, "world_map", grid, _world_cells(world, grid))

    # 5. Metadata and config.
    config_path, meta_path = out / "config.yaml", out / "metadata.json"
    config = {
        "topics": {"pointcloud": SCAN_TOPIC, "imu": IMU_TOPIC, "wheel_odom": ODOM_TOPIC},
        "slam2d": {"base_T_laser": list(BASE_T_LASER)},
    }
    config_path.write_text(yaml.safe_dump(config, sort_keys=False))
    meta = {
        "profile": profile,
        "seed": seed,
        "laps": int(laps),
        "requested_duration_s": duration_s,
        "duration_s": round(duration, 9),
        "length_m": round(length_m, 6),
        "lap_length_m": round(route.lap_m, 6),
        "route_finished": motion.finished,
        "n_scans": len(scan_ns),
        "n_odom": len(odom_ns),
        "n_imu": len(imu_ns),
        "epoch_ns": EPOCH_NS,
        "rest_at_start_s": REST_S,
        "frames": "world = map = odom at t = 0, origin at the start pose; z up",
        "rates_hz": {
            "simulation": 10**9 / SIM_DT_NS,
            "scan": 10**9 / SCAN_PERIOD_NS,
            "odom": ODOM_RATE_HZ,
            "imu": 10**9 / IMU_PERIOD_NS,
        },
        "record_latency_s": {
            "scan": SCAN_LATENCY_NS * 1e-9,
            "odom": ODOM_LATENCY_NS * 1e-9,
            "imu": IMU_LATENCY_NS * 1e-9,
        },
        "laser": {
            "topic": SCAN_TOPIC,
            "frame_id": SCAN_FRAME,
            "base_T_laser": list(BASE_T_LASER),
            "n_beams": N_BEAMS,
            "angle_min_rad": ANGLE_MIN_RAD,
            "angle_increment_rad": ANGLE_INCREMENT_RAD,
            "range_min_m": RANGE_MIN_M,
            "range_max_m": RANGE_MAX_M,
            "range_sigma_m": RANGE_SIGMA_M,
            "dropout_probability": DROPOUT_P,
            "no_return": "inf beyond range_max; 0.0 for a dropout",
        },
        "odometry": {
            "topic": ODOM_TOPIC,
            "frame_id": ODOM_FRAME,
            "child_frame_id": BASE_FRAME,
            "scale_v": round(odom_noise.scale_v, 9),
            "scale_w": round(odom_noise.scale_w, 9),
            "yaw_per_m_rad": round(odom_noise.yaw_per_m_rad, 9),
            "sigma_v_mps": ODOM_V_SIGMA_MPS,
            "sigma_w_rps": ODOM_W_SIGMA_RPS,
            "noise_while": "wheels turning (zero at rest)",
            "wheel_separation_m": WHEEL_SEPARATION_M,
            "slip_events": [{"t_s": t, "wheel": wheel, "over_report": f} for t, wheel, f in odom_noise.slips],
            "slip_duration_s": SLIP_S,
        },
        "imu": {
            "topic": IMU_TOPIC,
            "frame_id": IMU_FRAME,
            "six_axis": True,
            "gyr_bias_z_rps": round(gyr_bias_z, 9),
            "gyr_sigma_rps": IMU_GYR_SIGMA_RPS,
            "acc_sigma_mps2": IMU_ACC_SIGMA_MPS2,
            "gravity_mps2": GRAVITY_MPS2,
        },
        "motion": {
            "v_cruise_mps": V_CRUISE_MPS,
            "omega_max_rps": OMEGA_MAX_RPS,
            "acc_max_mps2": ACC_MAX_MPS2,
            "alpha_max_rps2": ALPHA_MAX_RPS2,
            "lookahead_m": LOOKAHEAD_M,
            "actuator_disturbance": ACTUATOR_OU,
        },
        "world": {
            "n_segments": len(world.segments),
            "bounds_xy_m": [
                round(float(v), 6)
                for v in (*world.segments.reshape(-1, 2).min(0), *world.segments.reshape(-1, 2).max(0))
            ],
            "route_clearance_min_m": ROUTE_CLEARANCE_M,
            "robot_wall_clearance_m": round(clearance, 6),
        },
        "map": {"resolution_m": MAP_RES_M, "origin_xy_m": list(grid.origin_xy), "size_px": [grid.nx, grid.ny]},
        "files": {
            "bag": bag_path.name,
            "gt": gt_path.name,
            "true_map": ["true_map.yaml", "true_map.pgm"],
            "world_map": ["world_map.yaml", "world_map.pgm"],
            "config": config_path.name,
        },
    }
    meta_path.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return Sim2DResult(bag_path, gt_path, true_yaml, meta_path, config_path, duration, length_m, len(scan_ns))
