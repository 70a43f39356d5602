"""Moving cars and pedestrians for ``simulate(traffic=N)``.

Each agent follows a closed lane of the world (world.LaneSpec: round a block, on the road or
the sidewalk; or both ways along a street) with a speed profile of its own (cruise speed,
slower in corners, bounded acceleration), started at its own time offset. Lanes never cross
the centre lines the ego drives, agents of one lane keep their distance, and an agent whose
footprint would come within a margin of the ego's at any time of the run is placed again, so
nothing drives through the sensor (start times that bring an agent within SEEN_WITHIN_M of
the ego at some time are preferred: traffic the sensor sees, even in a short run).

Rendering: Open3D's RaycastingScene is static, so instead of moving the meshes each agent's
mesh stays put in a scene of its own frame and the rays are moved: a ray fired at time t is
transformed into the frame of the agent at t (every LiDAR column has its own time, so agents
are rendered exactly at each column's time). Only rays that pass the agent's bounding sphere
are cast; one cast per scan covers all agents (each agent sits in its own cell of a grid of
frames GRID_M apart, so a ray can only hit its own agent within the sensor's range).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from lio.errors import LioError
from lio.sim.world import ALL_CLASSES, LaneSpec, World, _box

GRID_M = 500.0  # spacing of the agents' frames in the agent scene (>> max range + agent size)
GRID_N = 16
LANE_STEP_M = 0.25
CAR_SPEED_MPS = (6.0, 12.0)
TUNNEL_CAR_SPEED_MPS = (10.0, 16.0)
PERSON_SPEED_MPS = (0.9, 1.6)
CAR_LAT_ACC_MPS2 = 2.5
CAR_LONG_ACC_MPS2 = 1.5
CAR_SHARE = 0.55  # of the agents in the town, the rest pedestrians
EGO_MARGIN_M = {"car": 0.8, "person": 0.8}  # footprints never come closer than this to the ego's
LANE_GAP_M = {"car": 3.0, "person": 0.6}  # bumper to bumper within a lane
PLACEMENT_TRIES = 40
SEEN_WITHIN_M = 30.0  # agents are placed to pass the ego this close at some time, if they can


@dataclass
class Lane:
    spec: LaneSpec
    xy: np.ndarray  # (M, 2) centre line of the closed loop, every LANE_STEP_M
    cos_sin: np.ndarray  # (M, 2) heading
    s: np.ndarray  # (M,) arc length
    length_m: float
    t_grid: np.ndarray  # (M + 1,) time to reach s (the lane's speed profile), t_grid[-1] = lap
    s_grid: np.ndarray  # (M + 1,)
    cruise_mps: float

    @property
    def lap_s(self) -> float:
        return float(self.t_grid[-1])

    def progress(self, t) -> np.ndarray:
        """Arc length (unbounded, laps add up) at time t since the agent's start."""
        t = np.asarray(t, float)
        laps = np.floor(t / self.lap_s)
        return laps * self.length_m + np.interp(t - laps * self.lap_s, self.t_grid, self.s_grid)

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """xy (..., 2) and heading (cos, sin) (..., 2) at arc length s (periodic)."""
        s = np.asarray(s, float)
        xy = np.stack([np.interp(s, self.s, self.xy[:, k], period=self.length_m) for k in range(2)], -1)
        cs = np.stack([np.interp(s, self.s, self.cos_sin[:, k], period=self.length_m) for k in range(2)], -1)
        return xy, cs / np.linalg.norm(cs, axis=-1, keepdims=True)


def _rounded_rect(rect, r: float, clockwise: bool, step: float = LANE_STEP_M):
    """Points, headings and curvature of a rounded rectangle's outline, counter-clockwise from
    the middle of its bottom edge unless ``clockwise``."""
    x0, x1, y0, y1 = rect
    r = min(r, 0.5 * (x1 - x0), 0.5 * (y1 - y0))
    # (start, heading angle, length, curvature) of the 8 pieces, counter-clockwise.
    corners = [(x1 - r, y0 + r), (x1 - r, y1 - r), (x0 + r, y1 - r), (x0 + r, y0 + r)]
    straights = [x1 - x0 - 2 * r, y1 - y0 - 2 * r] * 2
    pts, head, curv = [], [], []
    p = np.array([0.5 * (x0 + x1), y0])
    first = 0.5 * straights[0]
    for k in range(4):
        run = first if k == 0 else straights[k]
        ang = 0.5 * np.pi * k
        n = int(np.ceil(run / step))
        a = np.arange(n) * (run / max(n, 1))
        d = np.array([np.cos(ang), np.sin(ang)])
        pts.append(p + a[:, None] * d), head.append(np.full(n, ang)), curv.append(np.zeros(n))
        c = np.array(corners[k])
        n = max(int(np.ceil(0.5 * np.pi * r / step)), 1)
        phi = ang - 0.5 * np.pi + 0.5 * np.pi * np.arange(n) / n
        pts.append(c + r * np.column_stack([np.cos(phi), np.sin(phi)]))
        head.append(phi + 0.5 * np.pi), curv.append(np.full(n, 1.0 / r))
        p = c + r * np.array([np.cos(ang), np.sin(ang)])
    last = 0.5 * straights[0]
    n = int(np.ceil(last / step))
    pts.append(p + (np.arange(n) * (last / max(n, 1)))[:, None] * np.array([1.0, 0.0]))
    head.append(np.zeros(n)), curv.append(np.zeros(n))
    xy, h, kappa = np.vstack(pts), np.concatenate(head), np.concatenate(curv)
    if clockwise:
        xy, h, kappa = xy[::-1], h[::-1] + np.pi, kappa[::-1]
    return xy, np.column_stack([np.cos(h), np.sin(h)]), kappa


def _speed_profile(kappa, ds, cruise, lat_acc, long_acc) -> np.ndarray:
    """Cruise, slow in corners (v^2 kappa <= lat_acc), bounded acceleration and braking; periodic."""
    v2 = np.minimum(cruise, np.sqrt(lat_acc / np.maximum(kappa, 1e-9))) ** 2
    n = len(v2)
    for _ in range(2):
        for k in range(1, 2 * n):
            v2[k % n] = min(v2[k % n], v2[(k - 1) % n] + 2 * long_acc * ds[(k - 1) % n])
        for k in range(2 * n - 2, -1, -1):
            v2[k % n] = min(v2[k % n], v2[(k + 1) % n] + 2 * long_acc * ds[k % n])
    return np.sqrt(v2)


def make_lane(spec: LaneSpec, cruise_mps: float) -> Lane:
    xy, cs, kappa = _rounded_rect(spec.rect, spec.corner_r, spec.clockwise)
    ds = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(ds)])
    if spec.kind == "car":
        v = _speed_profile(kappa, ds, cruise_mps, CAR_LAT_ACC_MPS2, CAR_LONG_ACC_MPS2)
    else:
        v = np.full(len(xy), cruise_mps)
    v_next = np.roll(v, -1)
    t = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v + v_next)))])
    return Lane(spec, xy, cs, s[:-1], float(s[-1]), t, s, cruise_mps)


# -- agents' bodies, in their own frame: x forward, z up, origin on the ground at their centre --


def _car_body(rng) -> tuple[list, tuple[float, float, float], str]:
    if rng.uniform() < 0.2:  # a van
        length, width, height = rng.uniform(4.8, 5.6), rng.uniform(1.9, 2.05), rng.uniform(1.9, 2.4)
        return [_box(0.0, 0.0, length, width, 0.3, height)], (length, width, height), "van"
    length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
    body = _box(0.0, 0.0, length, width, 0.3, 0.3 + 0.55 * height)
    cab = _box(-0.05 * length, 0.0, 0.55 * length, 0.9 * width, 0.3 + 0.55 * height, 0.3 + height)
    return [body, cab], (length, width, 0.3 + height), "car"


def _person_body(rng) -> tuple[list, tuple[float, float, float], str]:
    k = rng.uniform(0.88, 1.1)  # body height scale
    legs = _box(0.0, 0.0, 0.22, 0.34, 0.0, 0.85 * k)
    torso = _box(0.0, 0.0, 0.28, 0.46, 0.85 * k, 1.45 * k)
    head = _box(0.02, 0.0, 0.21, 0.18, 1.49 * k, 1.74 * k)
    return [legs, torso, head], (0.3, 0.5, 1.74 * k), "person"


@dataclass
class Agent:
    id: int
    kind: str  # "car" or "person" (its class)
    body: str  # car, van, person
    size_m: tuple[float, float, float]  # length, width, height
    lane: Lane
    t_offset_s: float  # the agent is at lane.progress(t + t_offset_s) at run time t


class Traffic:
    """The agents, their scene, and their rendering into a scan."""

    def __init__(self, agents: list[Agent], meshes: list, terrain):
        self.agents = agents
        self.terrain = terrain
        self.scene = o3d.t.geometry.RaycastingScene()
        for k, parts in enumerate(meshes):
            merged = o3d.geometry.TriangleMesh()
            for m in parts:
                merged += m
            merged.translate(self._cell(k))
            assert self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(merged)) == k
        self.class_id = np.array([ALL_CLASSES.index(a.kind) for a in agents], np.uint32)
        size = np.array([a.size_m for a in agents], float).reshape(-1, 3)
        self.half_height = 0.5 * size[:, 2]
        self.radius = 0.5 * np.linalg.norm(size, axis=1)  # bounding sphere about the box centre

    @staticmethod
    def _cell(k: int) -> np.ndarray:
        return np.array([GRID_M * (k % GRID_N), GRID_M * (k // GRID_N), 0.0])

    def poses(self, t, which=None) -> tuple[np.ndarray, np.ndarray]:
        """Position (A, T, 3) (ground under the centre) and heading (cos, sin) (A, T, 2) at times t."""
        t = np.atleast_1d(np.asarray(t, float))
        idx = range(len(self.agents)) if which is None else which
        xy, cs = [], []
        for k in idx:
            a = self.agents[k]
            p, h = a.lane.at(a.lane.progress(t + a.t_offset_s))
            xy.append(p), cs.append(h)
        xy = np.array(xy).reshape(-1, len(t), 2)
        z = self.terrain.height(xy[..., 0], xy[..., 1])
        return np.concatenate([xy, z[..., None]], axis=-1), np.array(cs).reshape(-1, len(t), 2)

    def occlude(self, t_hit, gid, prim, origin, d_world, t_abs, max_range_m):
        """Where an agent is nearer than the static world: its range, class and primitive.

        origin (H, 3), d_world (H, n, 3) world rays of the H columns fired at times t_abs (H,).
        Returns t_hit, gid (class ids), prim, agent (-1: not an agent), all flat (H * n,).
        """
        H, n = d_world.shape[:2]
        agent = np.full(H * n, -1, np.int32)
        mid = np.array([t_abs[H // 2]])
        p_mid, _ = self.poses(mid)
        near = np.nonzero(np.linalg.norm(p_mid[:, 0] - origin[H // 2], axis=1) < max_range_m + 40.0)[0]
        if len(near) == 0:
            return t_hit, gid, prim, agent
        pos, cs = self.poses(t_abs, near)  # (A', H, 3), (A', H, 2)
        centre = pos.copy()
        centre[..., 2] += self.half_height[near, None]
        rel = centre - origin[None]  # (A', H, 3)
        along = np.einsum("ahk,hnk->ahn", rel, d_world)
        perp2 = np.einsum("ahk,ahk->ah", rel, rel)[..., None] - along**2
        R = self.radius[near, None, None]
        a, h, r = np.nonzero((along > -R) & (perp2 < R * R))
        if len(a) == 0:
            return t_hit, gid, prim, agent
        # Rays into each agent's frame at its column's time: rotate by -heading about its position.
        c, s = cs[a, h, 0], cs[a, h, 1]
        o = origin[h] - pos[a, h]
        d = d_world[h, r]
        cells = np.array([self._cell(k) for k in near])[a]
        o_a = np.column_stack([c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1], o[:, 2]]) + cells
        d_a = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
        rays = np.concatenate([o_a, d_a], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
        t_a = hit["t_hit"].numpy().astype(np.float64)
        ok = (hit["geometry_ids"].numpy() == near[a]) & (t_a <= max_range_m)
        ray = (h * n + r)[ok]
        t_a, who, pr = t_a[ok], near[a][ok], hit["primitive_ids"].numpy()[ok]
        # Nearest agent per ray: sort by ray then range, keep the first of each ray.
        order = np.lexsort((t_a, ray))
        ray, t_a, who, pr = ray[order], t_a[order], who[order], pr[order]
        first = np.ones(len(ray), bool)
        first[1:] = ray[1:] != ray[:-1]
        ray, t_a, who, pr = ray[first], t_a[first], who[first], pr[first]
        closer = t_a < t_hit[ray]
        ray, t_a, who, pr = ray[closer], t_a[closer], who[closer], pr[closer]
        t_hit, gid, prim = t_hit.copy(), gid.copy(), prim.copy()
        t_hit[ray], gid[ray], prim[ray], agent[ray] = t_a, self.class_id[who], pr, who
        return t_hit, gid, prim, agent

    def metadata(self, t_s: np.ndarray, stamps_ns: np.ndarray) -> dict:
        pos, cs = self.poses(t_s)
        yaw = np.arctan2(cs[..., 1], cs[..., 0])
        out = []
        for k, a in enumerate(self.agents):
            rows = [
                [
                    int(st),
                    round(float(x), 3),
                    round(float(y), 3),
                    round(float(z), 3),
                    round(float(w), 4) + 0.0,
                ]  # no -0.0
                for st, (x, y, z), w in zip(stamps_ns, pos[k], yaw[k])
            ]
            out.append(
                {
                    "id": a.id,
                    "kind": a.kind,
                    "body": a.body,
                    "size_m": [round(v, 3) for v in a.size_m],
                    "lane": a.lane.spec.name,
                    "lane_length_m": round(a.lane.length_m, 3),
                    "cruise_mps": round(a.lane.cruise_mps, 3),
                    "lap_s": round(a.lane.lap_s, 3),
                    "t_offset_s": round(a.t_offset_s, 3),
                    "trajectory": rows,
                }
            )
        return {
            "n_agents": len(self.agents),
            "trajectory_columns": ["stamp_ns", "x", "y", "z", "yaw"],
            "trajectory_note": "ground point under each agent's centre and heading (ENU), at every scan header stamp",
            "agents": out,
        }


# -- placement ------------------------------------------------------------------------------------


def _footprints_overlap(c1, cs1, half1, c2, cs2, half2) -> np.ndarray:
    """Separating-axis test of oriented rectangles over time: centres (T, 2), headings (T, 2),
    half extents (length/2, width/2)."""
    d = c2 - c1
    axes = [cs1, np.column_stack([-cs1[:, 1], cs1[:, 0]]), cs2, np.column_stack([-cs2[:, 1], cs2[:, 0]])]
    overlap = np.ones(len(d), bool)
    for u in axes:
        r1 = half1[0] * np.abs(np.sum(cs1 * u, 1)) + half1[1] * np.abs(cs1[:, 1] * u[:, 0] - cs1[:, 0] * u[:, 1])
        r2 = half2[0] * np.abs(np.sum(cs2 * u, 1)) + half2[1] * np.abs(cs2[:, 1] * u[:, 0] - cs2[:, 0] * u[:, 1])
        overlap &= np.abs(np.sum(d * u, 1)) <= r1 + r2
    return overlap


def build_traffic(world: World, traj, n_agents: int, seed: int, ego_half_m: tuple[float, float]) -> Traffic:
    """n_agents agents on the world's lanes, those near the ego's route first, none of them ever
    overlapping the ego (footprint ``ego_half_m``: half length, half width, plus a margin)."""
    if not world.lanes:
        raise ValueError("this world has no lanes for traffic (use the drive, walk or tunnel profile)")
    rng = np.random.default_rng([seed, 13])
    t_chk = np.arange(0.0, traj.duration_s + 1e-9, 0.1)
    R, p = traj.pose(t_chk)
    ego_xy, ego_cs = p[:, :2], R[:, :2, 0] / np.linalg.norm(R[:, :2, 0], axis=1, keepdims=True)
    tunnel = all(spec.kind == "car" for spec in world.lanes)
    speeds = TUNNEL_CAR_SPEED_MPS if tunnel else CAR_SPEED_MPS

    # Lanes seen from the route first (in a seeded order), then the others.
    def near_route(spec):
        xy, _, _ = _rounded_rect(spec.rect, spec.corner_r, spec.clockwise, step=4.0)
        d = np.min(np.linalg.norm(xy[:, None, :] - ego_xy[None, ::10, :], axis=2))
        return d < 40.0

    by_kind: dict[str, list[LaneSpec]] = {"car": [], "person": []}
    for kind in by_kind:
        specs = [s for s in world.lanes if s.kind == kind]
        order = rng.permutation(len(specs))
        near = [specs[i] for i in order if near_route(specs[i])]
        by_kind[kind] = near + [specs[i] for i in order if specs[i] not in near]
    lanes: dict[str, Lane] = {}
    placed: dict[str, list[tuple[float, float]]] = {}  # lane name -> (t_offset, half length)
    agents, meshes, used, failures = [], [], {"car": 0, "person": 0}, {"car": 0, "person": 0}
    full = {k: not by_kind[k] for k in by_kind}  # kinds whose lanes have no room left
    kind = None
    while len(agents) < n_agents:
        if kind is None:  # the next agent's kind, kept until it is placed
            kind = "car" if tunnel or rng.uniform() < CAR_SHARE else "person"
        if full[kind]:
            kind = "car" if kind == "person" else "person"
        if full[kind]:
            raise LioError(
                f"traffic: room for {len(agents)} agents on this world's lanes (clear of the route and of "
                f"each other), not {n_agents}"
            )
        spec = by_kind[kind][used[kind] % len(by_kind[kind])]
        used[kind] += 1
        if spec.name not in lanes:  # the first agent of a lane sets its cruise speed
            lo, hi = speeds if kind == "car" else PERSON_SPEED_MPS
            lanes[spec.name] = make_lane(spec, rng.uniform(lo, hi))
        lane = lanes[spec.name]
        parts, size, body = (_car_body if kind == "car" else _person_body)(rng)
        half = (0.5 * size[0] + EGO_MARGIN_M[kind], 0.5 * size[1] + EGO_MARGIN_M[kind])
        # A start time that never brings it onto the ego, preferably one that brings it into view.
        t_off, fallback = None, None
        for _ in range(PLACEMENT_TRIES):
            t_try = rng.uniform(0.0, lane.lap_s)
            if _lane_clear(lane, t_try, 0.5 * size[0], placed.get(spec.name, []), LANE_GAP_M[kind]):
                xy, cs = lane.at(lane.progress(t_chk + t_try))
                if not np.any(_footprints_overlap(ego_xy, ego_cs, ego_half_m, xy, cs, half)):
                    if np.min(np.linalg.norm(xy - ego_xy, axis=1)) < SEEN_WITHIN_M:
                        t_off = t_try
                        break
                    fallback = t_try if fallback is None else fallback
        t_off = fallback if t_off is None else t_off
        if t_off is None:  # this lane is full or always in the way: try the next one
            failures[kind] += 1
            full[kind] = failures[kind] > len(by_kind[kind])  # a whole round of lanes without room
            continue
        failures[kind] = 0
        placed.setdefault(spec.name, []).append((t_off, 0.5 * size[0]))
        agents.append(Agent(len(agents), kind, body, size, lane, float(t_off)))
        meshes.append(parts)
        kind = None
    return Traffic(agents, meshes, world.terrain)


def _lane_clear(lane: Lane, t_off: float, half_len: float, others, gap: float) -> bool:
    """Agents of one lane share its speed profile, so their spacing along it only depends on
    their time offsets: check it over one lap."""
    if not others:
        return True
    t = np.arange(0.0, lane.lap_s, 0.2)
    t_o, h_o = np.array(others).T
    ds = np.abs(lane.progress(t + t_off)[None, :] - lane.progress(t[None, :] + t_o[:, None])) % lane.length_m
    ds = np.minimum(ds, lane.length_m - ds)
    return bool(np.all(ds >= (half_len + h_o + gap)[:, None]))
