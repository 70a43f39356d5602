"""Range-image projection: LIO-SAM's image projection and its ``cloud_info``.

Points go into an n_scan × horizon_scan image (row = ring, column from azimuth); the first
point to reach a cell keeps it. The kept points are then listed ring by ring, columns
ascending — the ordered cloud the LOAM curvature walks along.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lio.errors import SensorError
from lio.runtime.jit import njit


@dataclass
class OrganizedCloud:
    """Kept points ordered by (ring, column), with LIO-SAM's per-point cloud_info.

    ``ring_start[r]:ring_end[r]`` is ring r's slice of the arrays (empty when the ring has no
    points or was dropped by the downsample rate). ``index`` maps each kept point to its row
    in the input of :func:`project` (to fetch per-point time, or to deskew only kept points).
    ``range_m`` is the range of the point given to ``project``: LIO-SAM takes it before
    deskew, so project raw points and deskew ``xyz`` afterwards to match it exactly.
    """

    xyz: np.ndarray  # (M,3) float32, LiDAR frame
    intensity: np.ndarray  # (M,) float32
    ring: np.ndarray  # (M,) int32
    column: np.ndarray  # (M,) int32
    range_m: np.ndarray  # (M,) float32
    ring_start: np.ndarray  # (n_scan,) int64, first index of each ring
    ring_end: np.ndarray  # (n_scan,) int64, one past the last index
    index: np.ndarray  # (M,) int64 into the input arrays

    def __len__(self) -> int:
        return len(self.xyz)


def azimuth_columns(xyz: np.ndarray, horizon_scan: int) -> np.ndarray:
    """LIO-SAM's Velodyne/Ouster column: -round((atan2(x, y)° − 90) / res) + H/2, wrapped.

    Forward (+x) maps to column H/2; columns grow counter-clockwise seen from above.
    """
    angle_deg = np.degrees(np.arctan2(xyz[:, 0], xyz[:, 1]))
    v = (angle_deg - 90.0) / (360.0 / horizon_scan)
    rounded = np.trunc(v + np.copysign(0.5, v))  # C's round(): halves away from zero
    return np.mod(-rounded.astype(np.int64) + horizon_scan // 2, horizon_scan)


def project(
    xyz: np.ndarray,
    intensity: np.ndarray,
    ring: np.ndarray,
    *,
    n_scan: int,
    horizon_scan: int,
    min_range_m: float,
    max_range_m: float,
    downsample_rate: int = 1,
) -> OrganizedCloud:
    """Range image of one scan as LIO-SAM's imageProjection (Velodyne/Ouster columns).

    Keeps points with min_range_m ≤ range ≤ max_range_m, 0 ≤ ring < n_scan and
    ring % downsample_rate == 0; of several points in one (ring, column) cell the first in
    input order wins. Returns the kept points ordered by ring, then column.
    """
    xyz = np.asarray(xyz)
    ring = np.asarray(ring).astype(np.int64, copy=False)
    intensity = np.asarray(intensity)
    if not (len(xyz) == len(ring) == len(intensity)):
        raise SensorError(
            f"point cloud fields disagree in length: xyz {len(xyz)}, intensity {len(intensity)}, ring {len(ring)}"
        )
    if downsample_rate < 1:
        raise SensorError(f"downsample_rate must be >= 1, got {downsample_rate}")

    xyz32 = np.ascontiguousarray(xyz, dtype=np.float32)
    xyz64 = xyz32.astype(np.float64)
    angle_rad = np.arctan2(xyz64[:, 0], xyz64[:, 1])  # numpy's vectorised loop: twice numba's scalar calls
    parts = _range_image(
        xyz32,
        np.ascontiguousarray(intensity, dtype=np.float32),
        angle_rad,
        ring,
        int(n_scan),
        int(horizon_scan),
        float(min_range_m),
        float(max_range_m),
        int(downsample_rate),
    )
    return OrganizedCloud(*parts)


@njit(cache=True, nogil=True)
def _range_image(
    xyz, intensity, angle_rad, ring, n_scan, horizon_scan, min_range_m, max_range_m, downsample_rate
):  # pragma: no cover
    """The OrganizedCloud's arrays: one pass fills the image with the first point reaching each
    cell, a second reads it out row by row, gathering the kept points' fields."""
    n = xyz.shape[0]
    range_all = np.empty(n, dtype=np.float32)
    column_all = np.empty(n, dtype=np.int32)
    image = np.full(n_scan * horizon_scan, -1, dtype=np.int64)
    res_deg = 360.0 / horizon_scan
    half = horizon_scan // 2
    count = 0
    for i in range(n):
        x, y, z = xyz[i, 0], xyz[i, 1], xyz[i, 2]
        r = np.float32(np.sqrt(np.float32(x * x + y * y + z * z)))
        rg = ring[i]
        if not (r >= min_range_m and r <= max_range_m and rg >= 0 and rg < n_scan and rg % downsample_rate == 0):
            continue
        v = (np.degrees(angle_rad[i]) - 90.0) / res_deg
        rounded = np.trunc(v + np.copysign(0.5, v))  # C's round(): halves away from zero
        c = (-np.int64(rounded) + half) % horizon_scan
        cell = rg * horizon_scan + c
        if image[cell] < 0:
            image[cell] = i
            range_all[i] = r
            column_all[i] = c
            count += 1
    out_xyz = np.empty((count, 3), dtype=np.float32)
    out_intensity = np.empty(count, dtype=np.float32)
    out_ring = np.empty(count, dtype=np.int32)
    out_column = np.empty(count, dtype=np.int32)
    out_range = np.empty(count, dtype=np.float32)
    index = np.empty(count, dtype=np.int64)
    ring_start = np.zeros(n_scan, dtype=np.int64)
    ring_end = np.zeros(n_scan, dtype=np.int64)
    k = 0
    for rg in range(n_scan):
        ring_start[rg] = k
        for cell in range(rg * horizon_scan, (rg + 1) * horizon_scan):
            i = image[cell]
            if i >= 0:
                out_xyz[k, 0], out_xyz[k, 1], out_xyz[k, 2] = xyz[i, 0], xyz[i, 1], xyz[i, 2]
                out_intensity[k] = intensity[i]
                out_ring[k] = rg
                out_column[k] = column_all[i]
                out_range[k] = range_all[i]
                index[k] = i
                k += 1
        ring_end[rg] = k
    return out_xyz, out_intensity, out_ring, out_column, out_range, ring_start, ring_end, index
