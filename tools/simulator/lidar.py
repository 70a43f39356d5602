"""Spinning LiDAR rendered by ray casting, with real motion distortion, and driver point layouts.

Column c of a sweep fires at t_rel = c * period / horizon_scan and is measured from the true
pose at that instant; all columns of one sweep are cast in a single call. The sensor spins
clockwise seen from above like a Velodyne (azimuth starts behind, +pi, and decreases), or
counter-clockwise with ``spin="ccw"`` (from -pi, increasing).
Rays without a return (nothing within max_range) are dropped, for every layout: clouds are
unorganised (height 1), points in firing order (column by column, rings ascending).
Ring 0 is the lowest beam, in every layout.

Optional extras (see render_scan): moving agents (traffic.py) and the sensor's own carrier
(selfbody.py) occlude the static world; SensorEffects adds range artefacts of real sensors:
Gaussian range noise of a chosen sigma, dropouts (partly clustered, and more on dark or
specular patches that stay dark from scan to scan) and mixed pixels at depth edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.ndimage import gaussian_filter

from lio.sim.trajectory import Trajectory
from lio.sim.world import ALL_CLASSES, CLASS_INTENSITY, World

LAYOUTS = ("velodyne", "ouster", "hesai", "xyzi")
FRAME_IDS = {"velodyne": "velodyne", "ouster": "os_sensor", "hesai": "hesai_lidar", "xyzi": "velodyne"}
SENSOR_TYPES = {"velodyne": "velodyne", "ouster": "ouster", "hesai": "hesai", "xyzi": "generic"}

# sensor_msgs/PointField datatypes
_PF = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
# name -> (numpy type, byte offset); the offsets are those of each vendor's ROS driver.
_LAYOUT_FIELDS = {
    "velodyne": (
        {
            "x": ("f4", 0),
            "y": ("f4", 4),
            "z": ("f4", 8),
            "intensity": ("f4", 16),
            "ring": ("u2", 20),
            "time": ("f4", 24),
        },
        32,
    ),
    "ouster": (
        {
            "x": ("f4", 0),
            "y": ("f4", 4),
            "z": ("f4", 8),
            "intensity": ("f4", 16),
            "t": ("u4", 20),
            "reflectivity": ("u2", 24),
            "ring": ("u2", 26),
            "ambient": ("u2", 28),
            "range": ("u4", 32),
        },
        48,
    ),
    "hesai": (
        {
            "x": ("f4", 0),
            "y": ("f4", 4),
            "z": ("f4", 8),
            "intensity": ("f4", 12),
            "timestamp": ("f8", 16),
            "ring": ("u2", 24),
        },
        32,
    ),
    "xyzi": ({"x": ("f4", 0), "y": ("f4", 4), "z": ("f4", 8), "intensity": ("f4", 12)}, 16),
}


@dataclass(frozen=True)
class LidarModel:
    n_scan: int = 16
    horizon_scan: int = 1800
    vfov_deg: tuple[float, float] = (-15.0, 15.0)
    period_s: float = 0.1
    max_range_m: float = 100.0
    min_range_m: float = 0.3
    range_sigma_m: float = 0.02
    spin: str = "cw"

    @property
    def elevations_rad(self) -> np.ndarray:
        """Beam elevations, ring 0 lowest, evenly spread over the vertical field of view."""
        return np.deg2rad(np.linspace(self.vfov_deg[0], self.vfov_deg[1], self.n_scan))

    @property
    def column_t_rel_s(self) -> np.ndarray:
        return np.arange(self.horizon_scan) * (self.period_s / self.horizon_scan)

    @property
    def azimuths_rad(self) -> np.ndarray:
        sweep = 2 * np.pi * np.arange(self.horizon_scan) / self.horizon_scan
        return np.pi - sweep if self.spin == "cw" else sweep - np.pi

    def directions_lidar(self) -> np.ndarray:
        """(H, n_scan, 3) unit ray directions in the LiDAR frame."""
        el = self.elevations_rad[None, :]
        az = self.azimuths_rad[:, None]
        return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1)


@dataclass(frozen=True)
class SensorEffects:
    """Range artefacts beyond the default model. Each applies when given, even with noise off."""

    range_sigma_m: float | None = None  # Gaussian range noise sigma; None: the model's (noise on only)
    dropout: float = 0.0  # share of the returns lost
    mixed_pixels: bool = False  # some returns at depth edges placed between foreground and background

    @property
    def active(self) -> bool:
        return self.range_sigma_m is not None or self.dropout > 0.0 or self.mixed_pixels


# Dropouts: a return is lost when its score is among the highest share; the score mixes white
# noise (isolated losses), a field smooth over a few columns and rings (clusters) and the
# darkness of the surface patch hit (per triangle and seed: the same patches lose returns scan
# after scan, as dark paint, glass and wet asphalt do).
DROPOUT_WEIGHTS = (0.8, 0.6, 1.0)  # white, clustered, dark patch
DROPOUT_CLUSTER_SIGMA = (6.0, 1.0)  # columns, rings
DARK_PATCH_SHARE = 0.1
# Mixed pixels: horizontally adjacent returns of one ring whose ranges differ by more than
# this are an edge; the spot straddles it, and with MIXED_SHARE one of the two returns lies
# between the two surfaces instead.
MIXED_JUMP_M, MIXED_JUMP_REL = 0.5, 0.08
MIXED_SHARE = 0.5


def _hash_uniform(*keys: np.ndarray) -> np.ndarray:
    """A uniform [0, 1) number per element from integer keys (splitmix64), no generator state."""
    h = np.zeros(np.broadcast(*keys).shape, np.uint64)
    with np.errstate(over="ignore"):
        for k in keys:
            h = h ^ np.asarray(k).astype(np.uint64)
            h = (h + np.uint64(0x9E3779B97F4A7C15)) * np.uint64(0xBF58476D1CE4E5B9)
            h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) / float(2**53)


def mixed_pixels(t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """t (H, n) ranges (inf: none) -> ranges with mixed pixels at the edges between columns."""
    a, b = t[:-1], t[1:]
    near, far = np.fmin(a, b), np.fmax(a, b)
    draw, left, w = rng.uniform(size=a.shape), rng.uniform(size=a.shape) < 0.5, rng.uniform(0.1, 0.9, a.shape)
    with np.errstate(invalid="ignore"):  # inf - inf where neither ray has a return
        edge = np.isfinite(near) & np.isfinite(far) & (far - near > np.maximum(MIXED_JUMP_M, MIXED_JUMP_REL * near))
        mixed = near + w * (far - near)
    sel = edge & (draw < MIXED_SHARE)
    out = t.copy()
    out[:-1][sel & left] = mixed[sel & left]
    out[1:][sel & ~left] = mixed[sel & ~left]
    return out


def dropout_mask(keep: np.ndarray, share: float, gid, prim, agent, seed_key: int, rng) -> np.ndarray:
    """(H, n) True where a return in ``keep`` (H, n) is lost: round(share * returns) of them."""
    white = rng.normal(size=keep.shape)
    field = gaussian_filter(rng.normal(size=keep.shape), DROPOUT_CLUSTER_SIGMA, mode=("wrap", "nearest"))
    field /= max(float(field.std()), 1e-12)
    dark = _hash_uniform(
        np.int64(seed_key), gid.reshape(keep.shape), prim.reshape(keep.shape), agent.reshape(keep.shape) + 1
    )
    w = DROPOUT_WEIGHTS
    score = w[0] * white + w[1] * field + w[2] * (dark < DARK_PATCH_SHARE)
    idx = np.flatnonzero(keep)
    n_drop = int(round(share * len(idx)))
    lost = np.zeros(keep.size, bool)
    lost[idx[np.argsort(-score.ravel()[idx], kind="stable")[:n_drop]]] = True
    return lost.reshape(keep.shape)


@dataclass
class ScanPoints:
    xyz_lidar: np.ndarray  # (N,3) float32, LiDAR frame at each point's own time
    intensity: np.ndarray  # (N,) float32
    ring: np.ndarray  # (N,) uint16
    t_rel_s: np.ndarray  # (N,) float64, relative to the header stamp
    range_m: np.ndarray  # (N,) float64
    class_id: np.ndarray  # (N,) uint32, index into world.ALL_CLASSES (world.CLASSES are its first)
    agent_id: np.ndarray | None = None  # (N,) int32, the moving agent hit (-1: none), with traffic
    column: np.ndarray | None = None  # (N,) int32 firing column, with any extra


def render_scan(
    world: World,
    traj: Trajectory,
    t0_s: float,
    model: LidarModel,
    rng: np.random.Generator,
    noise: bool = True,
    effects: SensorEffects | None = None,
    self_body=None,
    seed_key: int = 0,
) -> ScanPoints:
    """One sweep starting at t0_s (seconds from the start of the run).

    Extras: world.traffic (moving agents at each column's time), ``self_body``
    (selfbody.SelfBody, fixed in the LiDAR frame) and ``effects``; ``seed_key`` keys the dark
    patches of the dropouts (the same every scan).
    """
    t_rel = model.column_t_rel_s
    R_wl, p_wl = traj.pose(t0_s + t_rel)
    d_lidar = model.directions_lidar()
    d_world = np.einsum("hij,hnj->hni", R_wl, d_lidar)
    origin = np.broadcast_to(p_wl[:, None, :], d_world.shape)
    rays = np.concatenate([origin, d_world], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = world.scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy()
    extras = world.traffic is not None or self_body is not None or (effects is not None and effects.active)
    if extras:
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        gid = gid.astype(np.int64)
        agent = np.full(t_hit.shape, -1, np.int32)
        if world.traffic is not None:
            t_hit, gid, prim, agent = world.traffic.occlude(
                t_hit, gid, prim, p_wl, d_world, t0_s + t_rel, model.max_range_m
            )
        if self_body is not None:
            t_self, prim_self = self_body.ranges(model)
            closer = t_self < t_hit
            t_hit = np.where(closer, t_self, t_hit)
            gid = np.where(closer, ALL_CLASSES.index("ego"), gid)
            prim = np.where(closer, prim_self, prim)
            agent = np.where(closer, -2, agent)
    # Draw noise for every ray, hit or not, so the random stream does not depend on the scene.
    if effects is not None and effects.range_sigma_m is not None:
        r_noise = rng.normal(0.0, effects.range_sigma_m, t_hit.shape)
    else:
        r_noise = rng.normal(0.0, model.range_sigma_m, t_hit.shape) if noise else np.zeros_like(t_hit)
    i_noise_rng = np.random.default_rng(rng.integers(2**63))
    keep = np.isfinite(t_hit) & (t_hit <= model.max_range_m) & (t_hit >= model.min_range_m)
    if effects is not None and (effects.dropout > 0.0 or effects.mixed_pixels):
        fx_rng = np.random.default_rng(rng.integers(2**63))
        shape = d_lidar.shape[:2]
        if effects.mixed_pixels:
            t_hit = mixed_pixels(np.where(keep, t_hit, np.inf).reshape(shape), fx_rng).reshape(-1)
        if effects.dropout > 0.0:
            lost = dropout_mask(keep.reshape(shape), effects.dropout, gid, prim, agent, seed_key, fx_rng)
            keep &= ~lost.reshape(-1)
    r = (t_hit + r_noise)[keep]
    dirs = d_lidar.reshape(-1, 3)[keep]
    ring = np.broadcast_to(np.arange(model.n_scan, dtype=np.uint16)[None, :], d_lidar.shape[:2]).reshape(-1)[keep]
    t_pt = np.broadcast_to(t_rel[:, None], d_lidar.shape[:2]).reshape(-1)[keep]
    cls = gid[keep].astype(np.uint32)
    intensity = world.intensity(cls, i_noise_rng) if noise else CLASS_INTENSITY[cls]
    pts = ScanPoints((dirs * r[:, None]).astype(np.float32), intensity, ring.copy(), t_pt.copy(), r, cls)
    if extras:
        pts.agent_id = agent[keep].astype(np.int32)
        pts.column = (np.flatnonzero(keep) // model.n_scan).astype(np.int32)
    return pts


def point_fields(layout: str) -> tuple[list[tuple[str, int, int]], int]:
    """[(name, offset, PointField datatype)], point_step for a layout."""
    fields, step = _LAYOUT_FIELDS[layout]
    return [(n, off, _PF[t]) for n, (t, off) in fields.items()], step


def pack_points(layout: str, pts: ScanPoints, stamp_ns: int) -> tuple[bytes, int]:
    """Little-endian point bytes in the driver's layout, and point_step."""
    if layout not in _LAYOUT_FIELDS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    fields, step = _LAYOUT_FIELDS[layout]
    dt = np.dtype(
        {
            "names": list(fields),
            "formats": ["<" + t for t, _ in fields.values()],
            "offsets": [o for _, o in fields.values()],
            "itemsize": step,
        }
    )
    arr = np.zeros(len(pts.ring), dtype=dt)
    arr["x"], arr["y"], arr["z"] = pts.xyz_lidar[:, 0], pts.xyz_lidar[:, 1], pts.xyz_lidar[:, 2]
    arr["intensity"] = pts.intensity
    if "ring" in fields:
        arr["ring"] = pts.ring
    if layout == "velodyne":
        arr["time"] = pts.t_rel_s
    elif layout == "ouster":
        arr["t"] = np.round(pts.t_rel_s * 1e9).astype(np.uint32)
        arr["reflectivity"] = np.clip(pts.intensity * 4.0, 0, 65535).astype(np.uint16)
        arr["ambient"] = 0
        arr["range"] = np.round(pts.range_m * 1000.0).astype(np.uint32)  # millimetres, as the driver
    elif layout == "hesai":
        # Absolute time: integer seconds and the nanosecond rest added separately keep f64 exact.
        arr["timestamp"] = (stamp_ns // 10**9) + ((stamp_ns % 10**9) * 1e-9 + pts.t_rel_s)
    return arr.tobytes(), step
