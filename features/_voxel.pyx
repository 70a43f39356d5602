# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``features.voxel`` (what they do is told there).

Sums run in input order, as np.bincount's: centroids are the numpy version's to the last bit.
"""

import numpy as np

from libc.math cimport floor
from libc.stdlib cimport calloc, free, malloc, realloc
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
    # One block: the table (slot -> voxel, in order of first point) and the cells' keys; their
    # sums (x, y, z, intensity, count) beside.
    cdef int64_t* table = <int64_t*>malloc(((1 << bits) + most) * sizeof(int64_t))
    cdef double* sums = <double*>calloc(5 * most, sizeof(double))
    if table == NULL or sums == NULL:
        free(table)
        free(sums)
        raise MemoryError()
    cdef int64_t* cell_keys = table + (1 << bits)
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
        return _means_by_key(cell_keys, n_voxels, max_key, sums)
    finally:
        free(table)
        free(sums)


cdef tuple _means_by_key(const int64_t* cell_keys, int64_t n_voxels, int64_t max_key, const double* sums):
    """(centroids (V,3), mean intensities (V,)) of the cells, from their sums (x, y, z,
    intensity, count; five per cell), in the order of their keys (all <= ``max_key``)."""
    cdef int64_t* order = <int64_t*>malloc(max(2 * n_voxels, 1) * sizeof(int64_t))
    if order == NULL:
        raise MemoryError()
    try:
        with nogil:
            _radix_argsort(cell_keys, n_voxels, max_key, order, order + n_voxels)
        centroids_a = np.empty((n_voxels, 3))
        mean_i_a = np.empty(n_voxels)
        _write_means(sums, order, n_voxels, centroids_a, mean_i_a)
        return centroids_a, mean_i_a
    finally:
        free(order)


cdef void _write_means(const double* sums, const int64_t* order, int64_t n_voxels, double[:, ::1] centroids, double[::1] mean_i):
    cdef int64_t r, v
    with nogil:
        for r in range(n_voxels):
            v = order[r]
            centroids[r, 0] = sums[5 * v] / sums[5 * v + 4]
            centroids[r, 1] = sums[5 * v + 1] / sums[5 * v + 4]
            centroids[r, 2] = sums[5 * v + 2] / sums[5 * v + 4]
            mean_i[r] = sums[5 * v + 3] / sums[5 * v + 4]


cdef enum:
    _PACK_BITS = 16  # per axis and for the group in a packed key
cdef int64_t _PACK_OFFSET = 1 << (_PACK_BITS - 1)  # cells -2^15 .. 2^15 - 1 per axis
cdef int64_t _PACK_MASK = (1 << _PACK_BITS) - 1


def gathered_centroids(
    const float[:, ::1] xyz, const float[::1] intensity, const group_t[::1] groups, const int64_t[::1] rows,
    double inv_leaf,
):
    """``voxel_centroids`` of the points ``rows`` of a scan's float32 arrays, never two groups in
    one voxel, in one pass over them: no float64 copies, no pass for the grid's extent. A
    point's cell (offset by 2^15 per axis) and group pack into one key of 16 bits each; None
    when one does not fit (the caller then takes the general path). The cells, found in a hash
    table, sum their points in input order, and the occupied cells are sorted by key: group,
    then z, y, x, the order of the general path's keys. The same centroids in the same order,
    to the bit."""
    cdef int64_t m = rows.shape[0], r, i, a, key, h, v = -1, last_key = -1, n_voxels = 0, max_key = 0
    cdef int64_t cap = 1024 if m < 4096 else m // 4, bits = 1
    cdef double c
    cdef double p[3]
    cdef int64_t g
    cdef bint fits = True
    if m == 0:
        return np.zeros((0, 3)), np.zeros(0)
    while (<int64_t>1 << bits) < 2 * cap:
        bits += 1
    cdef int64_t* table = <int64_t*>malloc((1 << bits) * sizeof(int64_t))
    cdef int64_t* cell_keys = <int64_t*>malloc(cap * sizeof(int64_t))
    cdef double* sums = <double*>malloc(5 * cap * sizeof(double))
    try:
        if table == NULL or cell_keys == NULL or sums == NULL:
            raise MemoryError()
        with nogil:
            for h in range(1 << bits):
                table[h] = -1
            for r in range(m):
                i = rows[r]
                p[0], p[1], p[2] = xyz[i, 0], xyz[i, 1], xyz[i, 2]
                g = <int64_t>groups[i]
                if g < 0 or g >= _PACK_OFFSET:
                    fits = False
                    break
                key = g
                for a in range(2, -1, -1):  # z, y, x below the group
                    c = floor(p[a] * inv_leaf)
                    if not (c >= -_PACK_OFFSET and c < _PACK_OFFSET):  # NaN fails too
                        fits = False
                        break
                    key = (key << _PACK_BITS) | ((<int64_t>c + _PACK_OFFSET) & _PACK_MASK)
                if not fits:
                    break
                if key != last_key:  # neighbouring points often share a cell: no lookup then
                    h = <int64_t>((<uint64_t>key * _FIB) >> (64 - bits))
                    while table[h] >= 0 and cell_keys[table[h]] != key:
                        h = (h + 1) & ((1 << bits) - 1)
                    v = table[h]
                    if v < 0:
                        if n_voxels == cap:  # full: twice the cells, the table rebuilt
                            if not _grow(&table, &cell_keys, &sums, &cap, &bits, n_voxels):
                                fits = False
                                break
                            h = <int64_t>((<uint64_t>key * _FIB) >> (64 - bits))
                            while table[h] >= 0:
                                h = (h + 1) & ((1 << bits) - 1)
                        v = n_voxels
                        table[h] = v
                        cell_keys[v] = key
                        sums[5 * v] = sums[5 * v + 1] = sums[5 * v + 2] = sums[5 * v + 3] = sums[5 * v + 4] = 0.0
                        n_voxels += 1
                        if key > max_key:
                            max_key = key
                    last_key = key
                sums[5 * v] += p[0]
                sums[5 * v + 1] += p[1]
                sums[5 * v + 2] += p[2]
                sums[5 * v + 3] += intensity[i]
                sums[5 * v + 4] += 1.0
        if not fits:
            return None
        return _means_by_key(cell_keys, n_voxels, max_key, sums)
    finally:
        free(table)
        free(cell_keys)
        free(sums)


cdef bint _grow(
    int64_t** table, int64_t** cell_keys, double** sums, int64_t* cap, int64_t* bits, int64_t n_voxels
) noexcept nogil:
    """Room for twice ``cap`` cells: the keys and sums moved, the table twice as large and
    filled again from the keys. False when memory ran out (the caller's buffers stay valid)."""
    cdef int64_t new_cap = 2 * cap[0], new_bits = bits[0] + 1, v, h
    cdef int64_t* new_table = <int64_t*>malloc((1 << new_bits) * sizeof(int64_t))
    cdef int64_t* new_keys = <int64_t*>realloc(cell_keys[0], new_cap * sizeof(int64_t))
    if new_keys != NULL:
        cell_keys[0] = new_keys
    cdef double* new_sums = <double*>realloc(sums[0], 5 * new_cap * sizeof(double))
    if new_sums != NULL:
        sums[0] = new_sums
    if new_table == NULL or new_keys == NULL or new_sums == NULL:
        free(new_table)
        return False
    for h in range(1 << new_bits):
        new_table[h] = -1
    for v in range(n_voxels):
        h = <int64_t>((<uint64_t>new_keys[v] * _FIB) >> (64 - new_bits))
        while new_table[h] >= 0:
            h = (h + 1) & ((1 << new_bits) - 1)
        new_table[h] = v
    free(table[0])
    table[0] = new_table
    cap[0] = new_cap
    bits[0] = new_bits
    return True
