"""Voxel grids, one convention for the whole program: the cells floor(p / leaf_m) of a grid
anchored at the map origin (PCL anchors at floor(min / leaf), which gives the same cells).

``voxel_downsample`` is PCL's VoxelGrid: one centroid per occupied cell, with the mean
intensity, ordered by cell (deterministic: the output depends on the input values only).
``cell_keys`` names the cells with one int64 that compares across calls, for maps that grow.
"""

from __future__ import annotations

import numpy as np

# Above this many distinct cells a single int64 key could overflow; fall back to row-unique.
_MAX_FLAT_KEY = 2**62
# Below this many cells (per point, plus a floor) labelling uses a dense table instead of a sort.
_DENSE_CELLS_PER_POINT = 2
_DENSE_MIN_CELLS = 1 << 16


CELL_KEY_BITS = 21  # per axis: +-2^20 cells, +-200 km at a 0.2 m leaf


def cell_keys(xyz: np.ndarray, leaf_m: float) -> np.ndarray:
    """One int64 per point naming its cell floor(p / leaf_m), the same in every call."""
    ijk = np.floor(np.asarray(xyz, dtype=np.float64) * (1.0 / leaf_m)).astype(np.int64) + (1 << (CELL_KEY_BITS - 1))
    return (ijk[:, 0] << (2 * CELL_KEY_BITS)) | (ijk[:, 1] << CELL_KEY_BITS) | ijk[:, 2]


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
    xyz: np.ndarray, intensity: np.ndarray, leaf_m: float, *, groups: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Centroid per voxel of edge ``leaf_m`` metres; intensity averaged per voxel.

    ``groups`` (N,) int, optional: points of different groups never share a voxel (LIO-SAM
    voxelises the surface cloud ring by ring; pass the ring to get exactly that).
    Returns (xyz (V,3) with the input dtype, intensity (V,) float32). ``leaf_m <= 0`` returns
    the input unchanged.
    """
    xyz = np.asarray(xyz)
    intensity = np.asarray(intensity)
    if leaf_m <= 0 or len(xyz) == 0:
        return xyz, intensity
    xyz64 = xyz.astype(np.float64, copy=False)
    keys = _voxel_keys(xyz64, leaf_m, groups)

    inverse, n_voxels = _voxel_labels(keys)
    counts = np.bincount(inverse, minlength=n_voxels).astype(np.float64)
    centroids = (
        np.column_stack([np.bincount(inverse, weights=xyz64[:, axis], minlength=n_voxels) for axis in range(3)])
        / counts[:, None]
    )
    mean_intensity = np.bincount(inverse, weights=intensity.astype(np.float64), minlength=n_voxels) / counts
    return centroids.astype(xyz.dtype, copy=False), mean_intensity.astype(np.float32)
