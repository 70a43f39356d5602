"""Voxel grids, one convention for the whole program: the cells floor(p / leaf_m) of a grid
anchored at the map origin (PCL anchors at floor(min / leaf), which gives the same cells).

``voxel_downsample`` is PCL's VoxelGrid: one centroid per occupied cell, with the mean
intensity, ordered by cell (deterministic: the output depends on the input values only).
"""

from __future__ import annotations

import numpy as np

from lio.runtime.jit import njit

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
        xyz64, weights, group = _gathered(xyz, intensity.reshape(-1), np.asarray(groups).reshape(-1), rows)
    else:
        xyz64 = np.ascontiguousarray(xyz, dtype=np.float64)
        weights = np.ascontiguousarray(intensity, dtype=np.float64).reshape(-1)
        group = (
            np.zeros(0, dtype=np.int64) if groups is None else np.ascontiguousarray(groups, dtype=np.int64).reshape(-1)
        )
    out = _voxel_centroids(xyz64, weights, 1.0 / leaf_m, group, groups is not None)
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


@njit(cache=True, nogil=True)
def _gathered(xyz, intensity, groups, rows):  # pragma: no cover - compiled
    """The points ``rows`` as float64 coordinates, float64 intensities and int64 groups."""
    m = rows.shape[0]
    out_xyz = np.empty((m, 3))
    out_i = np.empty(m)
    out_g = np.empty(m, dtype=np.int64)
    for r in range(m):
        i = rows[r]
        out_xyz[r, 0], out_xyz[r, 1], out_xyz[r, 2] = xyz[i, 0], xyz[i, 1], xyz[i, 2]
        out_i[r] = intensity[i]
        out_g[r] = groups[i]
    return out_xyz, out_i, out_g


_RADIX_BITS = 11


@njit(cache=True, nogil=True)
def _radix_argsort(keys, max_key):  # pragma: no cover - compiled
    """Indices that sort the non-negative ``keys`` (all <= ``max_key``): least significant
    digit first, 11 bits per pass, stable. O(N) per pass, several times faster than the
    compiled quicksort of np.argsort on the 10^5 keys of a local map."""
    n = keys.shape[0]
    order = np.arange(n)
    scratch = np.empty(n, dtype=np.int64)
    buckets = 1 << _RADIX_BITS
    mask = buckets - 1
    count = np.empty(buckets + 1, dtype=np.int64)
    shift = 0
    while shift == 0 or (max_key >> shift) > 0:
        count[:] = 0
        for i in range(n):
            count[((keys[i] >> shift) & mask) + 1] += 1
        for b in range(buckets):
            count[b + 1] += count[b]
        for i in range(n):
            o = order[i]
            d = (keys[o] >> shift) & mask
            scratch[count[d]] = o
            count[d] += 1
        order, scratch = scratch, order
        shift += _RADIX_BITS
    return order


_FIB = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the top bits of key * 2^64 / phi
# Points in scan order fill a cell in runs (a scan's surface points, ring by ring: the cell
# changes at about one point in five); then a hash table, looked up once per run, beats the
# sort of every point (128 beams 3.9 -> 2.8 ms, 16 beams 0.36 -> 0.22 ms). Points from many
# voxelised clouds change cell at nearly every point (a local map: 95 %), and the sort is
# quicker (1.7 against 1.9 ms on 131k points).
_HASH_BELOW_CHANGES = 0.5


@njit(cache=True, nogil=True)
def _hashed_centroids(xyz, intensity, keys, most):  # pragma: no cover - compiled
    """``_voxel_centroids`` for keys spread over many cells, at ``most`` cells (a new cell
    needs a new key in the sequence): each point's cell found in a hash table (open
    addressing) and summed there in input order, then only the occupied cells sorted by key
    (``_radix_argsort``). The same sums in the same order as labelling every point by a sort:
    the same bits, from a sort of the cells instead of the points."""
    n = keys.shape[0]
    bits = 1
    while (1 << bits) < 2 * most:
        bits += 1
    mask = (1 << bits) - 1
    shift = np.uint64(64 - bits)
    table = np.full(1 << bits, -1, dtype=np.int64)  # slot -> voxel, in order of first point
    cell_keys = np.empty(most, dtype=np.int64)
    sums = np.zeros((most, 3))
    sum_i = np.zeros(most)
    counts = np.zeros(most)
    n_voxels = 0
    last_key, v = -1, -1
    for i in range(n):
        key = keys[i]
        if key != last_key:  # neighbouring points often share a cell: no lookup then
            h = np.int64((np.uint64(key) * _FIB) >> shift)
            while table[h] >= 0 and cell_keys[table[h]] != key:
                h = (h + 1) & mask
            v = table[h]
            if v < 0:
                v = n_voxels
                table[h] = v
                cell_keys[v] = key
                n_voxels += 1
            last_key = key
        sums[v, 0] += xyz[i, 0]
        sums[v, 1] += xyz[i, 1]
        sums[v, 2] += xyz[i, 2]
        sum_i[v] += intensity[i]
        counts[v] += 1.0
    max_key = 0
    for v in range(n_voxels):
        max_key = max(max_key, cell_keys[v])
    order = _radix_argsort(cell_keys[:n_voxels], max_key)
    centroids = np.empty((n_voxels, 3))
    mean_i = np.empty(n_voxels)
    for r in range(n_voxels):
        v = order[r]
        centroids[r, 0] = sums[v, 0] / counts[v]
        centroids[r, 1] = sums[v, 1] / counts[v]
        centroids[r, 2] = sums[v, 2] / counts[v]
        mean_i[r] = sum_i[v] / counts[v]
    return centroids, mean_i


@njit(cache=True, nogil=True)
def _voxel_centroids(xyz, intensity, inv_leaf, groups, has_groups):  # pragma: no cover - compiled
    """Centroids and mean intensity per occupied cell, ordered by cell key; None when the
    keys would pass 2^62 (the caller labels rows instead). Sums run in input order, as
    np.bincount's: the result is the numpy version's to the last bit."""
    keys = _cell_keys(xyz, inv_leaf, groups, has_groups)
    if keys is None:
        return None
    n = keys.shape[0]
    n_cells = 0
    for i in range(n):
        n_cells = max(n_cells, keys[i] + 1)
    if n_cells <= 2 * n + 65536:  # few cells: a dense occupancy table labels without a sort
        return _labelled_centroids(xyz, intensity, _dense_labels(keys, n_cells))
    changes = 0
    for i in range(1, n):
        if keys[i] != keys[i - 1]:
            changes += 1
    if changes < _HASH_BELOW_CHANGES * n:
        return _hashed_centroids(xyz, intensity, keys, changes + 1)
    return _labelled_centroids(xyz, intensity, _sorted_labels(keys, n_cells))


@njit(cache=True, nogil=True)
def _cell_keys(xyz, inv_leaf, groups, has_groups):  # pragma: no cover - compiled
    """One int64 per (i, j, k[, group]) cell, from 0 (x fastest, the group slowest); None
    when they would pass 2^62."""
    n = xyz.shape[0]
    n_axes = 4 if has_groups else 3
    cols = np.empty((n_axes, n), dtype=np.int64)
    for i in range(n):
        for a in range(3):
            cols[a, i] = np.int64(np.floor(xyz[i, a] * inv_leaf))
        if has_groups:
            cols[3, i] = groups[i]
    sizes = np.empty(n_axes, dtype=np.int64)
    span = 1.0
    for a in range(n_axes):
        lo = cols[a, 0]
        hi = cols[a, 0]
        for i in range(n):
            lo = min(lo, cols[a, i])
            hi = max(hi, cols[a, i])
        for i in range(n):
            cols[a, i] -= lo
        sizes[a] = hi - lo + 1
        span *= float(sizes[a])
    if span >= 4.611686018427388e18:  # 2^62
        return None
    keys = cols[0].copy()
    stride = sizes[0]
    for a in range(1, n_axes):
        for i in range(n):
            keys[i] += cols[a, i] * stride
        stride *= sizes[a]
    return keys


@njit(cache=True, nogil=True)
def _dense_labels(keys, n_cells):  # pragma: no cover - compiled
    """(each point's voxel, ranked by key; the number of voxels) from an occupancy table."""
    rank = np.zeros(n_cells, dtype=np.int64)
    for i in range(keys.shape[0]):
        rank[keys[i]] = 1
    n_voxels = 0
    for c in range(n_cells):
        if rank[c]:
            rank[c] = n_voxels
            n_voxels += 1
    inverse = np.empty(keys.shape[0], dtype=np.int64)
    for i in range(keys.shape[0]):
        inverse[i] = rank[keys[i]]
    return inverse, n_voxels


@njit(cache=True, nogil=True)
def _sorted_labels(keys, n_cells):  # pragma: no cover - compiled
    """``_dense_labels`` from a sort of the keys."""
    n = keys.shape[0]
    order = _radix_argsort(keys, n_cells - 1)
    inverse = np.empty(n, dtype=np.int64)
    n_voxels = 0
    for k in range(n):
        if k > 0 and keys[order[k]] != keys[order[k - 1]]:
            n_voxels += 1
        inverse[order[k]] = n_voxels
    return inverse, n_voxels + 1


@njit(cache=True, nogil=True)
def _labelled_centroids(xyz, intensity, labels):  # pragma: no cover - compiled
    """Mean position and intensity per voxel, summed in input order."""
    inverse, n_voxels = labels
    sums = np.zeros((n_voxels, 3))
    sum_i = np.zeros(n_voxels)
    counts = np.zeros(n_voxels)
    for i in range(xyz.shape[0]):
        v = inverse[i]
        sums[v, 0] += xyz[i, 0]
        sums[v, 1] += xyz[i, 1]
        sums[v, 2] += xyz[i, 2]
        sum_i[v] += intensity[i]
        counts[v] += 1.0
    for v in range(n_voxels):
        sums[v, 0] /= counts[v]
        sums[v, 1] /= counts[v]
        sums[v, 2] /= counts[v]
        sum_i[v] /= counts[v]
    return sums, sum_i
