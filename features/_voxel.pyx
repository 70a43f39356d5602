# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``features.voxel`` (what they do is told there).

Sums run in input order, as np.bincount's: centroids are the numpy version's to the last bit.
"""

import numpy as np

from libc.math cimport floor
from libc.stdlib cimport calloc, free, malloc
from libc.string cimport memcpy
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
    cdef int64_t n = keys.shape[0]
    order_a = np.empty(n, dtype=np.int64)
    cdef int64_t[::1] order = order_a
    cdef int64_t* scratch = <int64_t*>malloc(max(n, 1) * sizeof(int64_t))
    if scratch == NULL:
        raise MemoryError()
    with nogil:
        _radix_argsort(&keys[0] if n > 0 else NULL, n, max_key, &order[0] if n > 0 else NULL, scratch)
    free(scratch)
    return order_a


cdef void _radix_argsort(
    const int64_t* keys, int64_t n, int64_t max_key, int64_t* order, int64_t* scratch
) noexcept nogil:
    """``order`` gets the indices that sort the non-negative ``keys`` (all <= ``max_key``),
    stably; ``scratch`` holds n more."""
    cdef int64_t i, b, o, d
    cdef int64_t buckets = 1 << _RADIX_BITS
    cdef int64_t mask = buckets - 1
    cdef int64_t count[(1 << 11) + 1]
    cdef int64_t* src = order
    cdef int64_t* dst = scratch
    cdef int64_t* swap
    cdef int shift = 0
    for i in range(n):
        order[i] = i
    while shift == 0 or (max_key >> shift) > 0:
        for b in range(buckets + 1):
            count[b] = 0
        for i in range(n):
            count[((keys[i] >> shift) & mask) + 1] += 1
        for b in range(buckets):
            count[b + 1] += count[b]
        for i in range(n):
            o = src[i]
            d = (keys[o] >> shift) & mask
            dst[count[d]] = o
            count[d] += 1
        swap = src
        src = dst
        dst = swap
        shift += _RADIX_BITS
    if src != order:
        memcpy(order, src, n * sizeof(int64_t))


def voxel_centroids(
    const double[:, ::1] xyz, const double[::1] intensity, double inv_leaf, const int64_t[::1] groups, bint has_groups
):
    """Centroids and mean intensity per occupied cell, ordered by cell key; None when the
    keys would pass 2^62 (the caller labels rows instead). Temporaries are C buffers, only
    the results numpy arrays."""
    cdef int64_t n = xyz.shape[0], n_cells = 0, changes = 0, i, n_voxels
    if n == 0:
        return np.zeros((0, 3)), np.zeros(0)
    cdef int64_t* keys = <int64_t*>malloc(n * sizeof(int64_t))
    cdef int64_t* inverse = <int64_t*>malloc(n * sizeof(int64_t))
    if keys == NULL or inverse == NULL:
        free(keys)
        free(inverse)
        raise MemoryError()
    try:
        if not _cell_keys(xyz, inv_leaf, groups, has_groups, keys):
            return None
        for i in range(n):
            if keys[i] + 1 > n_cells:
                n_cells = keys[i] + 1
        if n_cells <= 2 * n + 65536:  # few cells: a dense occupancy table labels without a sort
            n_voxels = _dense_labels(keys, n, n_cells, inverse)
            return _labelled_centroids(xyz, intensity, inverse, n_voxels)
        for i in range(1, n):
            if keys[i] != keys[i - 1]:
                changes += 1
        if changes < _HASH_BELOW_CHANGES * n:
            return _hashed_centroids(xyz, intensity, keys, changes + 1)
        n_voxels = _sorted_labels(keys, n, n_cells, inverse)
        return _labelled_centroids(xyz, intensity, inverse, n_voxels)
    finally:
        free(keys)
        free(inverse)


cdef bint _cell_keys(
    const double[:, ::1] xyz, double inv_leaf, const int64_t[::1] groups, bint has_groups, int64_t* keys
) noexcept nogil:
    """``keys`` gets one int64 per (i, j, k[, group]) cell, from 0 (x fastest, the group
    slowest); False when they would pass 2^62. The cells' lower corner, then the keys, in two
    passes over the points: the integers of a pass that keeps every column."""
    cdef int64_t n = xyz.shape[0], n_axes = 4 if has_groups else 3, i, a, c, key, stride
    cdef int64_t lo[4]
    cdef int64_t hi[4]
    cdef int64_t sizes[4]
    cdef double span = 1.0
    for a in range(3):
        lo[a] = hi[a] = <int64_t>floor(xyz[0, a] * inv_leaf)
    if has_groups:
        lo[3] = hi[3] = groups[0]
    for i in range(n):
        for a in range(3):
            c = <int64_t>floor(xyz[i, a] * inv_leaf)
            if c < lo[a]:
                lo[a] = c
            if c > hi[a]:
                hi[a] = c
        if has_groups:
            c = groups[i]
            if c < lo[3]:
                lo[3] = c
            if c > hi[3]:
                hi[3] = c
    for a in range(n_axes):
        sizes[a] = hi[a] - lo[a] + 1
        span *= <double>sizes[a]
    if span >= 4.611686018427388e18:  # 2^62
        return False
    for i in range(n):
        key = <int64_t>floor(xyz[i, 0] * inv_leaf) - lo[0]
        stride = sizes[0]
        for a in range(1, 3):
            key += (<int64_t>floor(xyz[i, a] * inv_leaf) - lo[a]) * stride
            stride *= sizes[a]
        if has_groups:
            key += (groups[i] - lo[3]) * stride
        keys[i] = key
    return True


cdef int64_t _dense_labels(const int64_t* keys, int64_t n, int64_t n_cells, int64_t* inverse) except -1:
    """``inverse`` gets each point's voxel, ranked by key, from an occupancy table; returns the
    number of voxels."""
    cdef int64_t* rank = <int64_t*>calloc(n_cells, sizeof(int64_t))
    cdef int64_t i, c, n_voxels = 0
    if rank == NULL:
        raise MemoryError()
    with nogil:
        for i in range(n):
            rank[keys[i]] = 1
        for c in range(n_cells):
            if rank[c]:
                rank[c] = n_voxels
                n_voxels += 1
        for i in range(n):
            inverse[i] = rank[keys[i]]
    free(rank)
    return n_voxels


cdef int64_t _sorted_labels(const int64_t* keys, int64_t n, int64_t n_cells, int64_t* inverse) except -1:
    """``_dense_labels`` from a sort of the keys."""
    cdef int64_t* order = <int64_t*>malloc(2 * n * sizeof(int64_t))
    cdef int64_t k, n_voxels = 0
    if order == NULL:
        raise MemoryError()
    with nogil:
        _radix_argsort(keys, n, n_cells - 1, order, order + n)
        for k in range(n):
            if k > 0 and keys[order[k]] != keys[order[k - 1]]:
                n_voxels += 1
            inverse[order[k]] = n_voxels
    free(order)
    return n_voxels + 1


cdef tuple _labelled_centroids(
    const double[:, ::1] xyz, const double[::1] intensity, const int64_t* inverse, int64_t n_voxels
):
    """Mean position and intensity per voxel, summed in input order."""
    sums_a = np.zeros((n_voxels, 3))
    sum_i_a = np.zeros(n_voxels)
    cdef double[:, ::1] sums = sums_a
    cdef double[::1] sum_i = sum_i_a
    cdef double* counts = <double*>calloc(max(n_voxels, 1), sizeof(double))
    cdef int64_t i, v
    if counts == NULL:
        raise MemoryError()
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
    free(counts)
    return sums_a, sum_i_a


cdef tuple _hashed_centroids(
    const double[:, ::1] xyz, const double[::1] intensity, const int64_t* keys, int64_t most
):
    """``voxel_centroids`` for keys spread over many cells, at ``most`` cells (a new cell
    needs a new key in the sequence): each point's cell found in a hash table (open
    addressing) and summed there in input order, then only the occupied cells sorted by key.
    The same sums in the same order as labelling every point by a sort: the same bits, from a
    sort of the cells instead of the points."""
    cdef int64_t n = xyz.shape[0], bits = 1, i, key, h, v, r, n_voxels = 0, last_key = -1, max_key = 0
    while (1 << bits) < 2 * most:
        bits += 1
    cdef int64_t mask = (1 << bits) - 1
    cdef uint64_t shift = 64 - bits
    # One block: the table (slot -> voxel, in order of first point), the cells' keys, their
    # sums (x, y, z, intensity, count) and the sort's two index arrays.
    cdef int64_t* table = <int64_t*>malloc(((1 << bits) + 3 * most) * sizeof(int64_t))
    cdef double* sums = <double*>calloc(5 * most, sizeof(double))
    if table == NULL or sums == NULL:
        free(table)
        free(sums)
        raise MemoryError()
    cdef int64_t* cell_keys = table + (1 << bits)
    cdef int64_t* order = cell_keys + most
    centroids_a = None
    try:
        with nogil:
            for h in range(1 << bits):
                table[h] = -1
            v = -1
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
                sums[5 * v] += xyz[i, 0]
                sums[5 * v + 1] += xyz[i, 1]
                sums[5 * v + 2] += xyz[i, 2]
                sums[5 * v + 3] += intensity[i]
                sums[5 * v + 4] += 1.0
            for v in range(n_voxels):
                if cell_keys[v] > max_key:
                    max_key = cell_keys[v]
            _radix_argsort(cell_keys, n_voxels, max_key, order, order + most)
        centroids_a = np.empty((n_voxels, 3))
        mean_i_a = np.empty(n_voxels)
        _write_means(sums, order, n_voxels, centroids_a, mean_i_a)
        return centroids_a, mean_i_a
    finally:
        free(table)
        free(sums)


cdef void _write_means(const double* sums, const int64_t* order, int64_t n_voxels, double[:, ::1] centroids, double[::1] mean_i):
    cdef int64_t r, v
    with nogil:
        for r in range(n_voxels):
            v = order[r]
            centroids[r, 0] = sums[5 * v] / sums[5 * v + 4]
            centroids[r, 1] = sums[5 * v + 1] / sums[5 * v + 4]
            centroids[r, 2] = sums[5 * v + 2] / sums[5 * v + 4]
            mean_i[r] = sums[5 * v + 3] / sums[5 * v + 4]
