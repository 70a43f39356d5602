"""Spinning LiDAR rendered by ray casting, with real motion distortion, and driver point layouts.

Column c of a sweep fires at t_rel = c * period / horizon_scan and is measured from the true
pose at that instant; all columns of one sweep are cast in a single call. The sensor spins
clockwise seen from above like a Velodyne (azimuth starts behind, +pi, and decreases), or
counter-clockwise with ``spin="ccw"`` (from -pi, increasing).
Rays without a return (nothing within max_range) are dropped, for every layout: clouds are
unorganised (height 1), points in firing order (column by column, rings ascending).
Ring 0 is the lowest beam, in every layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from lio.sim.trajectory import Trajectory
from lio.sim.world import CLASS_INTENSITY, World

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


@dataclass
class ScanPoints:
    xyz_lidar: np.ndarray  # (N,3) float32, LiDAR frame at each point's own time
    intensity: np.ndarray  # (N,) float32
    ring: np.ndarray  # (N,) uint16
    t_rel_s: np.ndarray  # (N,) float64, relative to the header stamp
    range_m: np.ndarray  # (N,) float64
    class_id: np.ndarray  # (N,) uint32, index into world.CLASSES


def render_scan(
    world: World, traj: Trajectory, t0_s: float, model: LidarModel, rng: np.random.Generator, noise: bool = True
) -> ScanPoints:
    """One sweep starting at t0_s (seconds from the start of the run)."""
    t_rel = model.column_t_rel_s
    R_wl, p_wl = traj.pose(t0_s + t_rel)
    d_lidar = model.directions_lidar()
    d_world = np.einsum("hij,hnj->hni", R_wl, d_lidar)
    origin = np.broadcast_to(p_wl[:, None, :], d_world.shape)
    rays = np.concatenate([origin, d_world], axis=-1).reshape(-1, 6).astype(np.float32)
    hit = world.scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
    t_hit = hit["t_hit"].numpy().astype(np.float64)
    gid = hit["geometry_ids"].numpy()
    # Draw noise for every ray, hit or not, so the random stream does not depend on the scene.
    r_noise = rng.normal(0.0, model.range_sigma_m, t_hit.shape) if noise else np.zeros_like(t_hit)
    i_noise_rng = np.random.default_rng(rng.integers(2**63))
    keep = np.isfinite(t_hit) & (t_hit <= model.max_range_m) & (t_hit >= model.min_range_m)
    r = (t_hit + r_noise)[keep]
    dirs = d_lidar.reshape(-1, 3)[keep]
    ring = np.broadcast_to(np.arange(model.n_scan, dtype=np.uint16)[None, :], d_lidar.shape[:2]).reshape(-1)[keep]
    t_pt = np.broadcast_to(t_rel[:, None], d_lidar.shape[:2]).reshape(-1)[keep]
    cls = gid[keep].astype(np.uint32)
    intensity = world.intensity(cls, i_noise_rng) if noise else CLASS_INTENSITY[cls]
    return ScanPoints((dirs * r[:, None]).astype(np.float32), intensity, ring.copy(), t_pt.copy(), r, cls)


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
