"""Voxel grids, one convention for the whole program: the cells floor(p / leaf_m) of a grid
anchored at the map origin (PCL anchors at floor(min / leaf), which gives the same cells).

``voxel_downsample`` is PCL's VoxelGrid: one centroid per occupied cell, with the mean
intensity, ordered by cell (deterministic: the output depends on the input values only).
"""

from __future__ import annotations

import numpy as np

from lio.features import _voxel as _kernels
from lio.features._voxel import HASH_BELOW_CHANGES as _HASH_BELOW_CHANGES  # noqa: F401 - the tests' threshold

# Above this many distinct cells a single int64 key could overflow; fall back to row-unique.
_MAX_FLAT_KEY = 2**62
# Below this many cells (per point, plus a floor) labelling uses a dense table instead of a sort.
_DENSE_CELLS_PER_POINT = 2
_DENSE_MIN_CELLS = 1 << 16


def _voxel_keys(xyz: np.ndarray, leaf_m: float, groups: np.ndarray | None) -> np.ndarray:
    """One int64 per (group, i, j, k) cell, so that a 1-D sort finds the voxels."""
    coords = np.ascontiguousarray(xyz.T, dtype=np.float64)  # rows are contiguous: fast 1-D ops
    columns = [np.floor(coords[axis] * (1.0 / leaf_m)).astype(np.int64) for axis in range(3)]
    if groups is not None:
        columns.append(np.asarray(groups).astype(np.int64))
    for c in columns:
        c -= c.min()
    sizes = [int(c.max()) + 1 for c in columns]
    if np.prod(np.array(sizes, dtype=np.float64)) >= _MAX_FLAT_KEY:
        # Huge extent at a tiny leaf: label the rows instead (slower, same voxels).
        _, keys = np.unique(np.column_stack(columns), axis=0, return_inverse=True)
        return keys.reshape(-1).astype(np.int64)
    keys, stride = columns[0], sizes[0]
    for c, size in zip(columns[1:], sizes[1:]):
        c *= stride
        keys += c
        stride *= size
    return keys


def _voxel_labels(keys: np.ndarray) -> tuple[np.ndarray, int]:
    """Label each point with its voxel's rank among the occupied keys (ascending)."""
    n_cells = int(keys.max()) + 1
    if n_cells <= _DENSE_CELLS_PER_POINT * len(keys) + _DENSE_MIN_CELLS:
        # Few cells: a dense occupancy table labels in O(N + cells), no sort needed.
        occupied = np.bincount(keys, minlength=n_cells) > 0
        rank = np.cumsum(occupied) - 1
        return rank[keys], int(occupied.sum())
    order = np.argsort(keys)
    keys_sorted = keys[order]
    is_new = np.empty(len(keys), dtype=bool)
    is_new[0] = True
    np.not_equal(keys_sorted[1:], keys_sorted[:-1], out=is_new[1:])
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[order] = np.cumsum(is_new) - 1
    return inverse, int(is_new.sum())


def voxel_downsample(
    xyz: np.ndarray,
    intensity: np.ndarray,
    leaf_m: float,
    *,
    groups: np.ndarray | None = None,
    rows: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid per voxel of edge ``leaf_m`` metres; intensity averaged per voxel.

    ``groups`` (N,) int, optional: points of different groups never share a voxel (LIO-SAM
    voxelises the surface cloud ring by ring; pass the ring to get exactly that).
    ``rows`` (M,) int, optional: voxelise only these points, in this order, as if
    ``xyz[rows]``, ``intensity[rows]`` and ``groups[rows]`` were given (one compiled gather
    instead of a copy of each).
    Returns (xyz (V,3) with the input dtype, intensity (V,) float32). ``leaf_m <= 0`` returns
    the input unchanged.
    """
    xyz = np.asarray(xyz)
    intensity = np.asarray(intensity)
    if rows is not None and (leaf_m <= 0 or len(rows) == 0 or groups is None):
        xyz, intensity = xyz[rows], intensity[rows]
        groups, rows = (None if groups is None else np.asarray(groups)[rows]), None
    if leaf_m <= 0 or len(xyz) == 0:
        return xyz, intensity
    if rows is not None:
        out = _scan_centroids(xyz, intensity.reshape(-1), np.asarray(groups).reshape(-1), rows, leaf_m)
        if out is not None:
            centroids, mean_intensity = out
            return centroids.astype(xyz.dtype, copy=False), mean_intensity.astype(np.float32)
        xyz64, weights, group = _gathered(xyz, intensity.reshape(-1), np.asarray(groups).reshape(-1), rows)
    else:
        xyz64 = np.ascontiguousarray(xyz, dtype=np.float64)
        weights = np.ascontiguousarray(intensity, dtype=np.float64).reshape(-1)
        group = (
            np.zeros(0, dtype=np.int64) if groups is None else np.ascontiguousarray(groups, dtype=np.int64).reshape(-1)
        )
    out = _kernels.voxel_centroids(xyz64, weights, 1.0 / leaf_m, group, groups is not None)
    if out is not None:
        centroids, mean_intensity = out
        return centroids.astype(xyz.dtype, copy=False), mean_intensity.astype(np.float32)
    # Huge extent at a tiny leaf (keys past 2^62): label the rows instead (slower, same voxels).
    keys = _voxel_keys(xyz64, leaf_m, None if groups is None else group)
    inverse, n_voxels = _voxel_labels(keys)
    counts = np.bincount(inverse, minlength=n_voxels).astype(np.float64)
    centroids = (
        np.column_stack([np.bincount(inverse, weights=xyz64[:, axis], minlength=n_voxels) for axis in range(3)])
        / counts[:, None]
    )
    mean_intensity = np.bincount(inverse, weights=weights, minlength=n_voxels) / counts
    return centroids.astype(xyz.dtype, copy=False), mean_intensity.astype(np.float32)


def _scan_centroids(xyz: np.ndarray, intensity: np.ndarray, groups: np.ndarray, rows: np.ndarray, leaf_m: float):
    """The voxels of the points ``rows`` of a scan's float32 arrays in one compiled pass (the
    same answer as gathering them first); None for other types, or cells and groups past 16
    bits (the caller then gathers)."""
    scan = _scan_arrays(xyz, intensity, groups, rows)
    return None if scan is None else _kernels.gathered_centroids(*scan, 1.0 / leaf_m)


def _gathered(xyz: np.ndarray, intensity: np.ndarray, groups: np.ndarray, rows: np.ndarray) -> tuple:
    """The points ``rows`` as float64 coordinates, float64 intensities and int64 groups: one
    compiled gather for a scan's float32 arrays, numpy's for any other types (the same values)."""
    scan = _scan_arrays(xyz, intensity, groups, rows)
    if scan is not None:
        return _kernels.gathered(*scan)
    return xyz[rows].astype(np.float64), intensity[rows].astype(np.float64), groups[rows].astype(np.int64)


def _scan_arrays(xyz: np.ndarray, intensity: np.ndarray, groups: np.ndarray, rows: np.ndarray) -> tuple | None:
    """The arrays as the compiled gathers take them (float32 points and intensities, an integer
    ring or group, int64 rows), or None for other types."""
    if xyz.dtype == np.float32 and intensity.dtype == np.float32 and groups.dtype in _GATHER_GROUP_TYPES:
        return (
            np.ascontiguousarray(xyz),
            np.ascontiguousarray(intensity),
            np.ascontiguousarray(groups),
            np.ascontiguousarray(rows, dtype=np.int64),
        )
    return None


_GATHER_GROUP_TYPES = tuple(np.dtype(t) for t in (np.int16, np.uint16, np.int32, np.uint32, np.int64))


def _radix_argsort(keys: np.ndarray, max_key: int) -> np.ndarray:
    """Indices that sort the non-negative int64 ``keys`` (all <= ``max_key``), stably: the
    compiled radix sort the voxel grid sorts its cells with."""
    return _kernels.radix_argsort(np.ascontiguousarray(keys, dtype=np.int64), int(max_key))
