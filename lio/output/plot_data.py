"""What the plots draw, computed in the run's process: the map from above as an image (the
highest point per pixel, for map.png) and the heights of elevation.png.

The image is computed in the run, in one compiled pass over the map's parts, so that the plot helper gets
an image of at most ``width_px`` squared pixels instead of millions of points (pickling those
doubled the run's memory while it saved its results).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lio.output._plot_data import bounds as _bounds
from lio.output._plot_data import fill as _fill

MAP_WIDTH_PX = 1000  # top-view grid across the map's longer side (the figure is ~1100 px wide)


def corrected(loop_edges, gps_report) -> bool:
    """Loops or GPS factors moved the keyframes off their odometry: trajectory.png then shows
    both, side by side ("odometry only" and "optimised"). Without either the two are the same
    trajectory, drawn once. ``gps_report`` is report.json's "gps" section (or None)."""
    gps_factors = gps_report.get("factors_added", 0) if isinstance(gps_report, dict) else 0
    return bool(loop_edges) or (isinstance(gps_factors, int) and gps_factors > 0)


@dataclass
class TopView:
    top: np.ndarray  # (rows = y, columns = x) highest z per pixel (m), NaN where empty
    extent: tuple[float, float, float, float]  # x0, x1, y0, y1 (m), for imshow
    n_points: int  # finite points drawn


def _contiguous(part) -> np.ndarray:
    xyz = np.asarray(part).reshape(-1, 3)
    return np.ascontiguousarray(xyz, dtype=xyz.dtype if xyz.dtype in (np.float32, np.float64) else np.float64)


def top_view(parts, width_px: int) -> TopView | None:
    """Highest elevation per pixel of a grid about ``width_px`` wide over the points of all
    ``parts`` (each (N,3)); non-finite points are left out. None when no point is finite.
    ``parts`` is passed over twice (the bounds, then the pixels): a list, or an object that
    makes the parts again on each pass, so that a map is never held whole."""
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    n_points = sum(_bounds(_contiguous(p), lo, hi) for p in parts)
    if n_points == 0:
        return None
    cell_m = max(float((hi - lo).max()) / width_px, 1e-3)
    columns = int(np.floor((hi[0] - lo[0]) / cell_m)) + 1
    rows = int(np.floor((hi[1] - lo[1]) / cell_m)) + 1
    top = np.full((rows, columns), -np.inf)
    for p in parts:
        _fill(_contiguous(p), lo, cell_m, top)
    top[np.isneginf(top)] = np.nan
    extent = (float(lo[0]), float(lo[0] + columns * cell_m), float(lo[1]), float(lo[1] + rows * cell_m))
    return TopView(top, extent, n_points)


def heights(xyz: np.ndarray, up: np.ndarray | None, origin: np.ndarray) -> np.ndarray:
    """Height of each position (N,3) above ``origin`` along ``up`` (the map's z when None)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=float)
    return (np.asarray(xyz, dtype=float) - np.asarray(origin, dtype=float)) @ up


def elevation_args(times_s, xyz, up, reference=None) -> tuple[tuple, dict]:
    """``plot_elevation``'s arguments for keyframe positions at ``times_s``, heights along
    ``up`` (None: the map's z), and ``reference`` = (times_s, xyz) of an aligned ground truth."""
    xyz = np.asarray(xyz, dtype=float)
    tilt = None if up is None else float(np.degrees(np.arccos(np.clip(float(up[2]), -1.0, 1.0))))
    gt = None if reference is None else (reference[0], heights(reference[1], up, xyz[0]))
    return (np.asarray(times_s, dtype=float), heights(xyz, up, xyz[0])), {"gt": gt, "tilt_deg": tilt}
