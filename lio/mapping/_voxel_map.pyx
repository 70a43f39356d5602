# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``lio.mapping.voxel_map`` (what they do is told there).

Every query is answered alone, so the threaded loops give the same answers on any number of
threads. Arithmetic is written in the order of the numpy expressions it replaced, in double
precision, with no fused multiply-add (see setup.py): the results are those bits.
"""

import numpy as np

from cython.parallel cimport prange
from libc.math cimport INFINITY, M_PI, acos, cos, fabs, floor, sqrt
from libc.stdint cimport int64_t, uint64_t

cdef enum:
    _KEY_BITS = 21  # per axis: cells -2^20 .. 2^20 - 1

KEY_BITS = _KEY_BITS
cdef int64_t _HALF = 1 << (_KEY_BITS - 1)
cdef int64_t _EMPTY = -1  # keys are >= 0
cdef double _MAX_LOAD = 0.5  # open addressing with linear probing: short probe chains
MAX_LOAD = _MAX_LOAD
cdef uint64_t _FIB = 0x9E3779B97F4A7C15ULL  # Fibonacci hashing: the top bits of key * 2^64 / phi
# A plane's neighbours must spread both ways: the middle eigenvalue of their covariance at least
# this share of the largest (see voxel_map.PLANE_MIN_MID_RATIO, which is this value).
PLANE_MIN_MID_RATIO = 0.1
cdef double _PLANE_MIN_MID_RATIO = PLANE_MIN_MID_RATIO


cdef struct Tables:
    double radius
    double cell_m
    const int64_t* cells
    const int64_t* heads
    int64_t mask  # slots - 1
    uint64_t shift
    const double* xyz
    const int64_t* nxt


cdef Tables _tables(tuple tables):
    """(radius, cell_m, cells, heads, shift, xyz, nxt), as VoxelHashMap.tables() gives them."""
    cdef const int64_t[::1] cells = tables[2]
    cdef const int64_t[::1] heads = tables[3]
    cdef const double[:, ::1] xyz = tables[5]
    cdef const int64_t[::1] nxt = tables[6]
    cdef Tables t
    t.radius = tables[0]
    t.cell_m = tables[1]
    t.cells = &cells[0]
    t.heads = &heads[0]
    t.mask = cells.shape[0] - 1
    t.shift = tables[4]
    t.xyz = &xyz[0, 0]
    t.nxt = &nxt[0]
    return t  # the arrays outlive the call: the map holds them


cdef inline int64_t _key(int64_t i, int64_t j, int64_t k) noexcept nogil:
    return ((i + _HALF) << (2 * _KEY_BITS)) | ((j + _HALF) << _KEY_BITS) | (k + _HALF)


cdef inline int64_t _slot(const int64_t* keys, int64_t mask, uint64_t shift, int64_t key) noexcept nogil:
    """The slot of ``key``: its own, or the empty one where it would go."""
    cdef int64_t h = <int64_t>((<uint64_t>key * _FIB) >> shift)
    while keys[h] != _EMPTY and keys[h] != key:
        h = (h + 1) & mask
    return h


def insert(
    const double[:, ::1] new_xyz, int64_t start, bint skip_known, double inv_cell, double inv_leaf,
    int64_t[::1] cells, int64_t[::1] heads, int64_t[::1] leaves, const uint64_t[::1] shifts,
    double[:, ::1] xyz, int64_t[::1] nxt, int64_t[::1] counts,
):
    """Append points of ``new_xyz`` from ``start`` to the pool (``xyz``; ``nxt`` links the
    points of a cell, -1 at the end). A point whose leaf voxel is known is dropped when
    ``skip_known``. Stops when a table reaches its load limit; returns the next point to add.
    ``counts`` = [points, cells, leaf voxels] is updated in place."""
    cdef int64_t n = counts[0], n_cells = counts[1], n_leaves = counts[2]
    cdef double cell_limit = _MAX_LOAD * cells.shape[0], leaf_limit = _MAX_LOAD * leaves.shape[0]
    cdef int64_t cell_mask = cells.shape[0] - 1, leaf_mask = leaves.shape[0] - 1
    cdef int64_t p = start, h, leaf, cell
    cdef double x, y, z
    with nogil:
        while p < new_xyz.shape[0] and n_cells < cell_limit and n_leaves < leaf_limit:
            x, y, z = new_xyz[p, 0], new_xyz[p, 1], new_xyz[p, 2]
            p += 1
            leaf = _key(<int64_t>floor(x * inv_leaf), <int64_t>floor(y * inv_leaf), <int64_t>floor(z * inv_leaf))
            h = _slot(&leaves[0], leaf_mask, shifts[1], leaf)
            if leaves[h] == leaf:
                if skip_known:
                    continue
            else:
                leaves[h] = leaf
                n_leaves += 1
            cell = _key(<int64_t>floor(x * inv_cell), <int64_t>floor(y * inv_cell), <int64_t>floor(z * inv_cell))
            h = _slot(&cells[0], cell_mask, shifts[0], cell)
            if cells[h] != cell:
                cells[h] = cell
                heads[h] = -1
                n_cells += 1
            xyz[n, 0], xyz[n, 1], xyz[n, 2] = x, y, z
            nxt[n] = heads[h]
            heads[h] = n
            n += 1
    counts[0], counts[1], counts[2] = n, n_cells, n_leaves
    return p


cdef struct Near:
    int64_t cx, cy, cz  # the query's cell
    int64_t sx, sy, sz  # the near side along each axis (-1 or 1)
    double gx, gy, gz  # squared distance to the face on that side


cdef inline Near _near_cells(double x, double y, double z, const Tables* t) noexcept nogil:
    """The query's cell and, along each axis, its neighbour on the near side: a ball of at most
    half a cell lies within these 8 cells."""
    cdef double cell_m = t.cell_m
    cdef double inv_cell = 1.0 / cell_m
    cdef Near n
    n.cx = <int64_t>floor(x * inv_cell)
    n.cy = <int64_t>floor(y * inv_cell)
    n.cz = <int64_t>floor(z * inv_cell)
    cdef double lx = x - n.cx * cell_m, ly = y - n.cy * cell_m, lz = z - n.cz * cell_m  # from the lower faces
    if lx < 0.5 * cell_m:
        n.sx, n.gx = -1, lx * lx
    else:
        n.sx, n.gx = 1, (cell_m - lx) * (cell_m - lx)
    if ly < 0.5 * cell_m:
        n.sy, n.gy = -1, ly * ly
    else:
        n.sy, n.gy = 1, (cell_m - ly) * (cell_m - ly)
    if lz < 0.5 * cell_m:
        n.sz, n.gz = -1, lz * lz
    else:
        n.sz, n.gz = 1, (cell_m - lz) * (cell_m - lz)
    return n


cdef inline int64_t _cell_head(const Near* n, int64_t o, double limit2, const Tables* t) noexcept nogil:
    """The first map point of near cell ``o`` (bit a set: the neighbour along axis a), or -1 when
    the cell is empty or wholly at least sqrt(``limit2``) away."""
    cdef int64_t bx = o & 1, by = (o >> 1) & 1, bz = (o >> 2) & 1
    if bx * n.gx + by * n.gy + bz * n.gz >= limit2:
        return -1
    cdef int64_t h = _slot(t.cells, t.mask, t.shift, _key(n.cx + n.sx * bx, n.cy + n.sy * by, n.cz + n.sz * bz))
    return -1 if t.cells[h] == _EMPTY else t.heads[h]


cdef inline void _nearest(
    double x, double y, double z, double* dist, int64_t* idx, int64_t k, double r2, const Tables* t
) noexcept nogil:
    """``dist`` (squared, inf-filled, k slots) and ``idx``: the nearest map points to (x, y, z)
    closer than sqrt(``r2``) (at most half a cell), nearest first. The 8 near cells, own first;
    cells wholly farther than the k-th neighbour found are skipped."""
    cdef Near n = _near_cells(x, y, z, t)
    cdef int64_t o, p, s
    cdef double worst = r2, dx, dy, dz, d2
    for o in range(8):
        p = _cell_head(&n, o, worst, t)
        while p >= 0:
            dx, dy, dz = t.xyz[3 * p] - x, t.xyz[3 * p + 1] - y, t.xyz[3 * p + 2] - z
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < worst:
                s = k - 1
                while s > 0 and dist[s - 1] > d2:
                    dist[s] = dist[s - 1]
                    idx[s] = idx[s - 1]
                    s -= 1
                dist[s] = d2
                idx[s] = p
                if dist[k - 1] < r2:
                    worst = dist[k - 1]
            p = t.nxt[p]


cdef inline bint _any_within(double x, double y, double z, double radius, const Tables* t) noexcept nogil:
    """Whether a map point lies closer than ``radius`` (at most half a cell) to (x, y, z), by
    the distance sqrt(dx*dx + dy*dy + dz*dz) that numpy's norm of the difference gives; the
    cells in ``_nearest``'s order, stopping at the first such point."""
    cdef Near n = _near_cells(x, y, z, t)
    cdef int64_t o, p
    cdef double dx, dy, dz
    for o in range(8):
        p = _cell_head(&n, o, radius * radius, t)
        while p >= 0:
            dx, dy, dz = t.xyz[3 * p] - x, t.xyz[3 * p + 1] - y, t.xyz[3 * p + 2] - z
            if sqrt(dx * dx + dy * dy + dz * dz) < radius:
                return True
            p = t.nxt[p]
    return False


def count_within(const double[:, ::1] queries, double radius, tuple tables):
    """How many queries have a map point closer than ``radius``: the count of ``knn``'s
    nearest distances below it, without finding the nearest."""
    cdef Tables t = _tables(tables)
    cdef int64_t m = queries.shape[0], q, count = 0
    with nogil:
        for q in range(m):
            count += _any_within(queries[q, 0], queries[q, 1], queries[q, 2], radius, &t)
    return count


def knn(const double[:, ::1] queries, int64_t k, double radius, tuple tables, int64_t missing, int threads):
    """Per query, its ``k`` nearest map points closer than ``radius``, nearest first
    (distances, indices); slots without a neighbour hold inf and ``missing``. Queries run on
    ``threads`` threads, each alone: the answer is the same on any number."""
    cdef Tables t = _tables(tables)
    cdef int64_t m = queries.shape[0], q, s
    dist_a = np.full((m, k), np.inf)
    idx_a = np.full((m, k), missing, dtype=np.int64)
    cdef double[:, ::1] dist = dist_a
    cdef int64_t[:, ::1] idx = idx_a
    cdef double r2 = radius * radius
    if m == 0 or k == 0:
        return dist_a, idx_a
    for q in prange(m, nogil=True, num_threads=threads, schedule="static"):
        _nearest(queries[q, 0], queries[q, 1], queries[q, 2], &dist[q, 0], &idx[q, 0], k, r2, &t)
        for s in range(k):
            dist[q, s] = sqrt(dist[q, s])
    return dist_a, idx_a


cdef inline bint _fit(
    const double* xyz, const int64_t* idx, int64_t k_count, bint line, double limit, double* out
) noexcept nogil:
    """The mean and covariance of the points ``idx[:k_count]``, fitted as a line (largest
    eigenvalue > ``limit`` x the middle one; axis = its eigenvector) or as a plane (spread both
    ways, PLANE_MIN_MID_RATIO, and every point within ``limit`` m of it; axis = smallest
    eigenvector, the normal). ``out`` gets centre and axis; returns whether the fit is good.
    Eigen solution in closed form: trigonometric roots of the characteristic polynomial, and
    the eigenvector from the longest cross product of two rows of A - lambda I."""
    cdef int64_t kk, j, pair
    cdef double c0 = 0.0, c1 = 0.0, c2 = 0.0
    cdef double a00 = 0.0, a11 = 0.0, a22 = 0.0, a01 = 0.0, a02 = 0.0, a12 = 0.0
    cdef double x, y, z, q, b00, b11, b22, p, safe_p, det_b, r, phi
    cdef double lam_max, lam_min, lam_mid, lam, r00, r11, r22, best, v0, v1, v2
    cdef double ux, uy, uz, wx, wy, wz, cx, cy, cz, n2, norm, dev
    cdef bint good
    for kk in range(k_count):
        j = idx[kk]
        c0 += xyz[3 * j]
        c1 += xyz[3 * j + 1]
        c2 += xyz[3 * j + 2]
    c0 /= k_count
    c1 /= k_count
    c2 /= k_count
    for kk in range(k_count):
        j = idx[kk]
        x, y, z = xyz[3 * j] - c0, xyz[3 * j + 1] - c1, xyz[3 * j + 2] - c2
        a00 += x * x
        a11 += y * y
        a22 += z * z
        a01 += x * y
        a02 += x * z
        a12 += y * z
    a00 /= k_count
    a11 /= k_count
    a22 /= k_count
    a01 /= k_count
    a02 /= k_count
    a12 /= k_count
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    safe_p = p if p > 0.0 else 1.0
    det_b = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    r = det_b / (2.0 * (safe_p * (safe_p * safe_p)))
    r = _min(_max(r, -1.0), 1.0)
    phi = acos(r) / 3.0
    lam_max = q + 2.0 * p * cos(phi)
    lam_min = q + 2.0 * p * cos(phi + 2.0 * M_PI / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min
    lam = lam_max if line else lam_min
    # Eigenvector: the longest cross product of two rows of A - lam I.
    r00, r11, r22 = a00 - lam, a11 - lam, a22 - lam
    best = -1.0
    v0 = v1 = v2 = 0.0
    for pair in range(3):
        if pair == 0:
            ux, uy, uz, wx, wy, wz = r00, a01, a02, a01, r11, a12
        elif pair == 1:
            ux, uy, uz, wx, wy, wz = r00, a01, a02, a02, a12, r22
        else:
            ux, uy, uz, wx, wy, wz = a01, r11, a12, a02, a12, r22
        cx, cy, cz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        n2 = cx * cx + cy * cy + cz * cz
        if n2 > best:
            best, v0, v1, v2 = n2, cx, cy, cz
    norm = sqrt(best) if best > 0.0 else 1e-300
    v0, v1, v2 = v0 / norm, v1 / norm, v2 / norm
    if line:
        good = lam_max > limit * lam_mid
    else:
        good = lam_mid > _PLANE_MIN_MID_RATIO * lam_max
        for kk in range(k_count):
            if not good:
                break
            j = idx[kk]
            dev = (xyz[3 * j] - c0) * v0 + (xyz[3 * j + 1] - c1) * v1 + (xyz[3 * j + 2] - c2) * v2
            if fabs(dev) > limit:
                good = False
                break
    out[0], out[1], out[2], out[3], out[4], out[5] = c0, c1, c2, v0, v1, v2
    return good


cdef inline double _min(double a, double b) noexcept nogil:
    return b if b < a else a  # Python's min(a, b)


cdef inline double _max(double a, double b) noexcept nogil:
    return b if b > a else a  # Python's max(a, b)


def fit_neighbourhoods(const double[:, ::1] xyz, const int64_t[:, ::1] idx, bint line, double limit, int threads):
    """(ok (M,), centre (M,3), axis (M,3)): ``_fit`` of each row of ``idx`` (M,k) into ``xyz``."""
    cdef int64_t m_count = idx.shape[0], k = idx.shape[1], m
    ok_a = np.zeros(m_count, dtype=np.bool_)
    centre_a = np.zeros((m_count, 3))
    axis_a = np.zeros((m_count, 3))
    cdef unsigned char[::1] ok = ok_a.view(np.uint8)
    cdef double[:, ::1] centre = centre_a
    cdef double[:, ::1] axis = axis_a
    if m_count == 0 or k == 0:
        return ok_a, centre_a, axis_a
    for m in prange(m_count, nogil=True, num_threads=threads, schedule="static"):
        ok[m] = _fit_row(&xyz[0, 0], &idx[m, 0], k, line, limit, &centre[m, 0], &axis[m, 0])
    return ok_a, centre_a, axis_a


cdef inline bint _fit_row(
    const double* xyz, const int64_t* idx, int64_t k, bint line, double limit, double* centre, double* axis
) noexcept nogil:
    cdef double out[6]
    cdef bint good = _fit(xyz, idx, k, line, limit, out)
    centre[0], centre[1], centre[2] = out[0], out[1], out[2]
    axis[0], axis[1], axis[2] = out[3], out[4], out[5]
    return good


cdef struct Side:
    const int64_t* which
    const double* at
    Tables t
    unsigned char* found
    double* centre
    double* axis
    bint line
    double limit


cdef Side _side(which_a, at_a, tuple tables, tuple out, bint line, double limit):
    cdef const int64_t[::1] which = which_a
    cdef const double[:, ::1] at = at_a
    cdef unsigned char[::1] found = out[0].view(np.uint8)
    cdef double[:, ::1] centre = out[1]
    cdef double[:, ::1] axis = out[2]
    cdef Side s
    s.which = &which[0] if which.shape[0] > 0 else NULL
    s.at = &at[0, 0] if at.shape[0] > 0 else NULL
    s.t = _tables(tables)
    s.found = &found[0] if found.shape[0] > 0 else NULL
    s.centre = &centre[0, 0] if centre.shape[0] > 0 else NULL
    s.axis = &axis[0, 0] if axis.shape[0] > 0 else NULL
    s.line = line
    s.limit = limit
    return s  # the arrays outlive the call: the caller holds them


cdef inline void _match_row(int64_t q, const Side* side, int64_t k, double* dist, int64_t* idx) noexcept nogil:
    """Query ``q`` of a side, with scratch rows ``dist`` (inf-filled) and ``idx``: the line or
    plane through the ``k`` nearest map points of ``at[which[q]]``, written to row
    ``which[q]`` of found, centre and axis."""
    cdef int64_t i = side.which[q]
    cdef double r = side.t.radius
    _nearest(side.at[3 * i], side.at[3 * i + 1], side.at[3 * i + 2], dist, idx, k, r * r, &side.t)
    side.found[i] = False
    if sqrt(dist[k - 1]) < r:
        side.found[i] = _fit_row(side.t.xyz, idx, k, side.line, side.limit, side.centre + 3 * i, side.axis + 3 * i)


def match_rows(
    line_which, line_at, tuple line_tables, tuple line_out,
    plane_which, plane_at, tuple plane_tables, tuple plane_out,
    int64_t k, double line_limit, double plane_limit, int threads,
):
    """``match_in_place``: one loop over both sides, each query alone, on ``threads`` threads
    (the calling thread alone when 1)."""
    cdef Side line = _side(line_which, line_at, line_tables, line_out, True, line_limit)
    cdef Side plane = _side(plane_which, plane_at, plane_tables, plane_out, False, plane_limit)
    cdef int64_t m_line = len(line_which), m = m_line + len(plane_which), q, s
    if m == 0 or k == 0:
        return
    dist_a = np.full((m if threads > 1 else 1, k), np.inf)
    idx_a = np.zeros((m if threads > 1 else 1, k), dtype=np.int64)
    cdef double[:, ::1] dist = dist_a
    cdef int64_t[:, ::1] idx = idx_a
    if threads > 1:
        for q in prange(m, nogil=True, num_threads=threads, schedule="static"):
            if q < m_line:
                _match_row(q, &line, k, &dist[q, 0], &idx[q, 0])
            else:
                _match_row(q - m_line, &plane, k, &dist[q, 0], &idx[q, 0])
        return
    with nogil:
        for q in range(m):
            for s in range(k):
                dist[0, s] = INFINITY
            if q < m_line:
                _match_row(q, &line, k, &dist[0, 0], &idx[0, 0])
            else:
                _match_row(q - m_line, &plane, k, &dist[0, 0], &idx[0, 0])
