# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``features.voxel`` (what they do is told there).

Sums run in input order, as np.bincount's: centroids are the numpy version's to the last bit.
"""

import numpy as np

from libc.math cimport floor
from libc.stdint cimport int16_t, int32_t, int64_t, uint16_t, uint32_t, uint64_t

ctypedef fused group_t:
    int16_t
    uint16_t
    int32_t
    uint32_t
    int64_t

cdef int _RADIX_BITS = 11
cdef uint64_t _FIB = 0x9E3779B97F4A7C15ULL  # Fibonacci hashing: the top bits of key * 2^64 / phi
# Points in scan order fill a cell in runs (a scan's surface points, ring by ring: the cell
# changes at about one point in five); then a hash table, looked up once per run, beats the
# sort of every point (128 beams 3.9 -> 2.8 ms, 16 beams 0.36 -> 0.22 ms). Points from many
# voxelised clouds change cell at nearly every point (a local map: 95 %), and the sort is
# quicker (1.7 against 1.9 ms on 131k points).
cdef double _HASH_BELOW_CHANGES = 0.5
HASH_BELOW_CHANGES = _HASH_BELOW_CHANGES


def gathered(const float[:, ::1] xyz, const float[::1] intensity, const group_t[::1] groups, const int64_t[::1] rows):
    """The points ``rows`` as float64 coordinates, float64 intensities and int64 groups."""
    cdef int64_t m = rows.shape[0], r, i
    out_xyz_a = np.empty((m, 3))
    out_i_a = np.empty(m)
    out_g_a = np.empty(m, dtype=np.int64)
    cdef double[:, ::1] out_xyz = out_xyz_a
    cdef double[::1] out_i = out_i_a
    cdef int64_t[::1] out_g = out_g_a
    with nogil:
        for r in range(m):
            i = rows[r]
            out_xyz[r, 0], out_xyz[r, 1], out_xyz[r, 2] = xyz[i, 0], xyz[i, 1], xyz[i, 2]
            out_i[r] = intensity[i]
            out_g[r] = groups[i]
    return out_xyz_a, out_i_a, out_g_a


def radix_argsort(const int64_t[::1] keys, int64_t max_key):
    """Indices that sort the non-negative ``keys`` (all <= ``max_key``): least significant
    digit first, 11 bits per pass, stable. O(N) per pass, several times faster than a
    quicksort on the 10^5 keys of a local map."""
    return _radix_argsort(keys, max_key)


cdef _radix_argsort(const int64_t[::1] keys, int64_t max_key):
    cdef int64_t n = keys.shape[0], i, b, o, d
    order_a = np.arange(n, dtype=np.int64)
    scratch_a = np.empty(n, dtype=np.int64)
    cdef int64_t buckets = 1 << _RADIX_BITS
    cdef int64_t mask = buckets - 1
    count_a = np.empty(buckets + 1, dtype=np.int64)
    cdef int64_t[::1] order = order_a
    cdef int64_t[::1] scratch = scratch_a
    cdef int64_t[::1] swap
    cdef int64_t[::1] count = count_a
    cdef int shift = 0
    while shift == 0 or (max_key >> shift) > 0:
        with nogil:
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
        swap = order
        order = scratch
        scratch = swap
        order_a, scratch_a = scratch_a, order_a
        shift += _RADIX_BITS
    return order_a


cdef _hashed_centroids(const double[:, ::1] xyz, const double[::1] intensity, const int64_t[::1] keys, int64_t most):
    """``voxel_centroids`` for keys spread over many cells, at ``most`` cells: each point's
    cell found in a hash table (open addressing) and summed there in input order, then only
    the occupied cells sorted by key. The same sums in the same order as labelling every
    point by a sort: the same bits, from a sort of the cells instead of the points."""
    cdef int64_t n = keys.shape[0], bits = 1, i, key, h, v, r, n_voxels = 0, last_key = -1, max_key = 0
    while (1 << bits) < 2 * most:
        bits += 1
    cdef int64_t mask = (1 << bits) - 1
    cdef uint64_t shift = 64 - bits
    table_a = np.full(1 << bits, -1, dtype=np.int64)  # slot -> voxel, in order of first point
    cell_keys_a = np.empty(most, dtype=np.int64)
    sums_a = np.zeros((most, 3))
    sum_i_a = np.zeros(most)
    counts_a = np.zeros(most)
    cdef int64_t[::1] table = table_a
    cdef int64_t[::1] cell_keys = cell_keys_a
    cdef double[:, ::1] sums = sums_a
    cdef double[::1] sum_i = sum_i_a
    cdef double[::1] counts = counts_a
    v = -1
    with nogil:
        for i in range(n):
            key = keys[i]
            if key != last_key:  # neighbouring points often share a cell: no lookup then
                h = <int64_t>((<uint64_t>key * _FIB) >> shift)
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
        for v in range(n_voxels):
            if cell_keys[v] > max_key:
                max_key = cell_keys[v]
    cdef int64_t[::1] order = _radix_argsort(cell_keys[:n_voxels], max_key)
    centroids_a = np.empty((n_voxels, 3))
    mean_i_a = np.empty(n_voxels)
    cdef double[:, ::1] centroids = centroids_a
    cdef double[::1] mean_i = mean_i_a
    with nogil:
        for r in range(n_voxels):
            v = order[r]
            centroids[r, 0] = sums[v, 0] / counts[v]
            centroids[r, 1] = sums[v, 1] / counts[v]
            centroids[r, 2] = sums[v, 2] / counts[v]
            mean_i[r] = sum_i[v] / counts[v]
    return centroids_a, mean_i_a


def voxel_centroids(
    const double[:, ::1] xyz, const double[::1] intensity, double inv_leaf, const int64_t[::1] groups, bint has_groups
):
    """Centroids and mean intensity per occupied cell, ordered by cell key; None when the
    keys would pass 2^62 (the caller labels rows instead)."""
    keys_a = _cell_keys(xyz, inv_leaf, groups, has_groups)
    if keys_a is None:
        return None
    cdef const int64_t[::1] keys = keys_a
    cdef int64_t n = keys.shape[0], n_cells = 0, changes = 0, i
    with nogil:
        for i in range(n):
            if keys[i] + 1 > n_cells:
                n_cells = keys[i] + 1
    if n_cells <= 2 * n + 65536:  # few cells: a dense occupancy table labels without a sort
        inverse, n_voxels = _dense_labels(keys, n_cells)
        return _labelled_centroids(xyz, intensity, inverse, n_voxels)
    with nogil:
        for i in range(1, n):
            if keys[i] != keys[i - 1]:
                changes += 1
    if changes < _HASH_BELOW_CHANGES * n:
        return _hashed_centroids(xyz, intensity, keys, changes + 1)
    inverse, n_voxels = _sorted_labels(keys, n_cells)
    return _labelled_centroids(xyz, intensity, inverse, n_voxels)


cdef _cell_keys(const double[:, ::1] xyz, double inv_leaf, const int64_t[::1] groups, bint has_groups):
    """One int64 per (i, j, k[, group]) cell, from 0 (x fastest, the group slowest); None
    when they would pass 2^62."""
    cdef int64_t n = xyz.shape[0], n_axes = 4 if has_groups else 3, i, a, lo, hi, stride
    cols_a = np.empty((n_axes, n), dtype=np.int64)
    sizes_a = np.empty(n_axes, dtype=np.int64)
    cdef int64_t[:, ::1] cols = cols_a
    cdef int64_t[::1] sizes = sizes_a
    cdef double span = 1.0
    with nogil:
        for i in range(n):
            for a in range(3):
                cols[a, i] = <int64_t>floor(xyz[i, a] * inv_leaf)
            if has_groups:
                cols[3, i] = groups[i]
        for a in range(n_axes):
            lo = cols[a, 0]
            hi = cols[a, 0]
            for i in range(n):
                if cols[a, i] < lo:
                    lo = cols[a, i]
                if cols[a, i] > hi:
                    hi = cols[a, i]
            for i in range(n):
                cols[a, i] -= lo
            sizes[a] = hi - lo + 1
            span *= <double>sizes[a]
    if span >= 4.611686018427388e18:  # 2^62
        return None
    keys_a = cols_a[0].copy()
    cdef int64_t[::1] keys = keys_a
    with nogil:
        stride = sizes[0]
        for a in range(1, n_axes):
            for i in range(n):
                keys[i] += cols[a, i] * stride
            stride *= sizes[a]
    return keys_a


cdef tuple _dense_labels(const int64_t[::1] keys, int64_t n_cells):
    """(each point's voxel, ranked by key; the number of voxels) from an occupancy table."""
    rank_a = np.zeros(n_cells, dtype=np.int64)
    inverse_a = np.empty(keys.shape[0], dtype=np.int64)
    cdef int64_t[::1] rank = rank_a
    cdef int64_t[::1] inverse = inverse_a
    cdef int64_t i, c, n_voxels = 0
    with nogil:
        for i in range(keys.shape[0]):
            rank[keys[i]] = 1
        for c in range(n_cells):
            if rank[c]:
                rank[c] = n_voxels
                n_voxels += 1
        for i in range(keys.shape[0]):
            inverse[i] = rank[keys[i]]
    return inverse_a, n_voxels


cdef tuple _sorted_labels(const int64_t[::1] keys, int64_t n_cells):
    """``_dense_labels`` from a sort of the keys."""
    cdef int64_t n = keys.shape[0], k, n_voxels = 0
    cdef const int64_t[::1] order = _radix_argsort(keys, n_cells - 1)
    inverse_a = np.empty(n, dtype=np.int64)
    cdef int64_t[::1] inverse = inverse_a
    with nogil:
        for k in range(n):
            if k > 0 and keys[order[k]] != keys[order[k - 1]]:
                n_voxels += 1
            inverse[order[k]] = n_voxels
    return inverse_a, n_voxels + 1


cdef tuple _labelled_centroids(const double[:, ::1] xyz, const double[::1] intensity, inverse_a, int64_t n_voxels):
    """Mean position and intensity per voxel, summed in input order."""
    cdef const int64_t[::1] inverse = inverse_a
    sums_a = np.zeros((n_voxels, 3))
    sum_i_a = np.zeros(n_voxels)
    counts_a = np.zeros(n_voxels)
    cdef double[:, ::1] sums = sums_a
    cdef double[::1] sum_i = sum_i_a
    cdef double[::1] counts = counts_a
    cdef int64_t i, v
    with nogil:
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
    return sums_a, sum_i_a
