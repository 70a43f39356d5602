"""Range-image projection: LIO-SAM's image projection and its ``cloud_info``.

Points go into an n_scan × horizon_scan image (row = ring, column from azimuth); the first
point to reach a cell keeps it. The kept points are then listed ring by ring, columns
ascending — the ordered cloud the LOAM curvature walks along.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lio.errors import SensorError
from lio.features._projection import range_image as _range_image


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
    # numpy's vectorised loop: twice as fast as a scalar call per point, and a third faster again
    # on contiguous columns than on the strided columns of an (N,3) array.
    angle_rad = np.arctan2(xyz32[:, 0].astype(np.float64), xyz32[:, 1].astype(np.float64))
    parts = _range_image(
        xyz32,
        np.ascontiguousarray(intensity, dtype=np.float32),
        angle_rad,
        np.ascontiguousarray(ring),
        int(n_scan),
        int(horizon_scan),
        float(min_range_m),
        float(max_range_m),
        int(downsample_rate),
    )
    return OrganizedCloud(*parts)
