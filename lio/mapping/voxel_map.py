"""A voxel-hashed point map that grows in place, for the scan-to-map neighbour queries.

Between two scans LIO-SAM's local map changes by a keyframe or two. A KD-tree has to be built
again for every change (on the drive that was a third of the mapping time); this map takes
new points in time proportional to their number and answers the same k-nearest-neighbour
queries within a radius exactly: with cells of twice the radius, every neighbour closer than
the radius lies in the query's cell or in one of its 7 neighbours on the near side.

Points are kept one per leaf voxel (the grid of ``features.voxel``: cells floor(p / leaf)):
a point whose leaf voxel the map already holds is dropped, as the voxelised local map's merge
did. Everything is deterministic: the result depends on the points and their order only.

``match_in_place`` answers the registration's whole question in one compiled pass per scan
point: its k nearest map points, and the line or plane through them (closed-form 3x3 eigen
solution), written into that point's row of the registration's own arrays. Large batches run
on all threads (``lio.runtime.threads``), small ones on the calling thread; each point is
answered alone, so the answer is the same either way and on any number of threads.
"""

from __future__ import annotations

import numpy as np

from lio.runtime.jit import njit, prange

KEY_BITS = 21  # per axis: cells -2^20 .. 2^20 - 1 (+-1048 km at 1 m, +-209 km at a 0.2 m leaf)
_HALF = 1 << (KEY_BITS - 1)
_EMPTY = -1  # keys are >= 0
_MIN_BITS = 10
_MAX_LOAD = 0.5  # open addressing with linear probing: short probe chains
_FIB = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the top bits of key * 2^64 / phi
# A plane's neighbours must spread both ways: the middle eigenvalue of their covariance at least
# this share of the largest (a patch at least ~1/3 as wide as it is long). Through points along
# one line, such as one ring on the ground seen from one place, any tilt about the line fits, and
# PCA takes the tilt of the range noise: a ground "plane" that leans towards the sensor that saw
# it, and, queried from elsewhere, a pitch error (0.3-0.5 deg within the first 10 m of the simulated drive).
PLANE_MIN_MID_RATIO = 0.1


@njit(cache=True, nogil=True, inline="always")
def _key(i, j, k):  # pragma: no cover - compiled
    return ((i + _HALF) << (2 * KEY_BITS)) | ((j + _HALF) << KEY_BITS) | (k + _HALF)


@njit(cache=True, nogil=True, inline="always")
def _slot(keys, shift, key):  # pragma: no cover - compiled
    """The slot of ``key``: its own, or the empty one where it would go."""
    mask = keys.shape[0] - 1
    h = np.int64((np.uint64(key) * _FIB) >> np.uint64(shift))
    while keys[h] != _EMPTY and keys[h] != key:
        h = (h + 1) & mask
    return h


@njit(cache=True, nogil=True)
def _insert(
    new_xyz, start, skip_known, inv_cell, inv_leaf, cells, heads, leaves, shifts, xyz, nxt, counts
):  # pragma: no cover
    """Append points of ``new_xyz`` from ``start`` to the pool (``xyz``; ``nxt`` links the
    points of a cell, -1 at the end). A point whose leaf voxel is known is dropped when
    ``skip_known``. Stops when a table reaches its load limit; returns the next point to add.
    ``counts`` = [points, cells, leaf voxels] is updated in place."""
    n, n_cells, n_leaves = counts[0], counts[1], counts[2]
    cell_limit, leaf_limit = _MAX_LOAD * cells.shape[0], _MAX_LOAD * leaves.shape[0]
    p = start
    while p < new_xyz.shape[0] and n_cells < cell_limit and n_leaves < leaf_limit:
        x, y, z = new_xyz[p, 0], new_xyz[p, 1], new_xyz[p, 2]
        p += 1
        leaf = _key(
            np.int64(np.floor(x * inv_leaf)), np.int64(np.floor(y * inv_leaf)), np.int64(np.floor(z * inv_leaf))
        )
        h = _slot(leaves, shifts[1], leaf)
        if leaves[h] == leaf:
            if skip_known:
                continue
        else:
            leaves[h] = leaf
            n_leaves += 1
        cell = _key(
            np.int64(np.floor(x * inv_cell)), np.int64(np.floor(y * inv_cell)), np.int64(np.floor(z * inv_cell))
        )
        h = _slot(cells, shifts[0], cell)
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


@njit(cache=True, nogil=True, inline="always")
def _nearest(x, y, z, q, dist, idx, r2, cell_m, cells, heads, shift, xyz, nxt):  # pragma: no cover
    """Row ``q`` of ``dist`` (squared, inf-filled) and ``idx``: the nearest map points to
    (x, y, z) closer than sqrt(``r2``) (at most half a cell), nearest first. The ball lies in
    the query's cell and its neighbours on the near side along each axis: 8 cells, own first;
    cells wholly farther than the k-th neighbour found are skipped."""
    k = dist.shape[1]
    inv_cell = 1.0 / cell_m
    cx = np.int64(np.floor(x * inv_cell))
    cy = np.int64(np.floor(y * inv_cell))
    cz = np.int64(np.floor(z * inv_cell))
    lx, ly, lz = x - cx * cell_m, y - cy * cell_m, z - cz * cell_m  # from the cell's lower faces
    sx, gx = (-1, lx * lx) if lx < 0.5 * cell_m else (1, (cell_m - lx) * (cell_m - lx))
    sy, gy = (-1, ly * ly) if ly < 0.5 * cell_m else (1, (cell_m - ly) * (cell_m - ly))
    sz, gz = (-1, lz * lz) if lz < 0.5 * cell_m else (1, (cell_m - lz) * (cell_m - lz))
    worst = r2
    for o in range(8):  # bit a set: the neighbour along axis a
        bx, by, bz = o & 1, (o >> 1) & 1, (o >> 2) & 1
        g = bx * gx + by * gy + bz * gz
        if g >= worst:
            continue
        h = _slot(cells, shift, _key(cx + sx * bx, cy + sy * by, cz + sz * bz))
        if cells[h] == _EMPTY:
            continue
        p = heads[h]
        while p >= 0:
            dx, dy, dz = xyz[p, 0] - x, xyz[p, 1] - y, xyz[p, 2] - z
            d2 = dx * dx + dy * dy + dz * dz
            if d2 < worst:
                s = k - 1
                while s > 0 and dist[q, s - 1] > d2:
                    dist[q, s] = dist[q, s - 1]
                    idx[q, s] = idx[q, s - 1]
                    s -= 1
                dist[q, s] = d2
                idx[q, s] = p
                if dist[q, k - 1] < r2:
                    worst = dist[q, k - 1]
            p = nxt[p]


@njit(cache=True, nogil=True, parallel=True)
def _knn(queries, k, radius, cell_m, cells, heads, shift, xyz, nxt, missing):  # pragma: no cover
    """Per query, its ``k`` nearest map points closer than ``radius``, nearest first
    (distances, indices); slots without a neighbour hold inf and ``missing``. Queries are
    independent: they run on all threads, and the answer is the same on any number."""
    m = queries.shape[0]
    dist = np.full((m, k), np.inf)
    idx = np.full((m, k), missing, dtype=np.int64)
    r2 = radius * radius
    for q in prange(m):
        _nearest(queries[q, 0], queries[q, 1], queries[q, 2], q, dist, idx, r2, cell_m, cells, heads, shift, xyz, nxt)
        for s in range(k):
            dist[q, s] = np.sqrt(dist[q, s])
    return dist, idx


@njit(cache=True, nogil=True, inline="always")
def _fit(xyz, idx, m, line, limit):  # pragma: no cover - compiled
    """The mean and covariance of the points ``idx[m]``, fitted as a line (largest eigenvalue
    > ``limit`` x the middle one; axis = its eigenvector) or as a plane (spread both ways,
    PLANE_MIN_MID_RATIO, and every point within ``limit`` m of it; axis = smallest eigenvector,
    the normal): (good, centre, axis) as 7
    scalars. Eigen solution in closed form (trigonometric roots of the characteristic
    polynomial, eigenvector from the longest cross product of two rows of A - lambda I): ~10x
    faster than np.linalg.eigh, without (M,5,3) temporaries."""
    k_count = idx.shape[1]
    c0 = c1 = c2 = 0.0
    for k in range(k_count):
        c0 += xyz[idx[m, k], 0]
        c1 += xyz[idx[m, k], 1]
        c2 += xyz[idx[m, k], 2]
    c0 /= k_count
    c1 /= k_count
    c2 /= k_count
    a00 = a11 = a22 = a01 = a02 = a12 = 0.0
    for k in range(k_count):
        j = idx[m, k]
        x, y, z = xyz[j, 0] - c0, xyz[j, 1] - c1, xyz[j, 2] - c2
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
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    safe_p = p if p > 0.0 else 1.0
    det_b = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    r = det_b / (2.0 * safe_p**3)
    r = min(max(r, -1.0), 1.0)
    phi = np.arccos(r) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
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
    norm = np.sqrt(best) if best > 0.0 else 1e-300
    v0, v1, v2 = v0 / norm, v1 / norm, v2 / norm
    if line:
        good = lam_max > limit * lam_mid
    else:
        good = lam_mid > PLANE_MIN_MID_RATIO * lam_max
        for k in range(k_count):
            if not good:
                break
            j = idx[m, k]
            dev = (xyz[j, 0] - c0) * v0 + (xyz[j, 1] - c1) * v1 + (xyz[j, 2] - c2) * v2
            if abs(dev) > limit:
                good = False
                break
    return good, c0, c1, c2, v0, v1, v2


@njit(cache=True, nogil=True, parallel=True)
def fit_neighbourhoods(xyz, idx, line, limit):  # pragma: no cover - compiled
    """(ok (M,), centre (M,3), axis (M,3)): ``_fit`` of each row of ``idx`` (M,k) into ``xyz``."""
    m_count = idx.shape[0]
    ok = np.zeros(m_count, dtype=np.bool_)
    centre = np.zeros((m_count, 3))
    axis = np.zeros((m_count, 3))
    for m in prange(m_count):
        good, c0, c1, c2, v0, v1, v2 = _fit(xyz, idx, m, line, limit)
        ok[m] = good
        centre[m, 0], centre[m, 1], centre[m, 2] = c0, c1, c2
        axis[m, 0], axis[m, 1], axis[m, 2] = v0, v1, v2
    return ok, centre, axis


# Below this many queries the in-place matching runs on the calling thread: waking a second
# thread costs more than it saves (measured on the drive's re-associations: 200-500 queries
# 0.11 ms alone against 0.17 ms on two threads; 4000 and more 3.0 against 1.6 ms).
SERIAL_BELOW = 500


@njit(cache=True, nogil=True, inline="always")
def _match_row(
    q, row, which, at, tables, k, line, limit, found, centre, axis, dist, idx
):  # pragma: no cover - compiled
    """Query ``q`` of ``which``, with scratch row ``row`` of ``dist`` (inf-filled) and ``idx``:
    the line (``line``) or plane through the ``k`` nearest map points of ``at[which[q]]``,
    written to row ``which[q]`` of ``found``, ``centre``, ``axis``."""
    r, cell_m, cells, heads, shift, xyz, nxt = tables
    i = which[q]
    _nearest(at[i, 0], at[i, 1], at[i, 2], row, dist, idx, r * r, cell_m, cells, heads, shift, xyz, nxt)
    found[i] = False
    if np.sqrt(dist[row, k - 1]) < r:
        ok, c0, c1, c2, v0, v1, v2 = _fit(xyz, idx, row, line, limit)
        found[i] = ok
        centre[i, 0], centre[i, 1], centre[i, 2] = c0, c1, c2
        axis[i, 0], axis[i, 1], axis[i, 2] = v0, v1, v2


@njit(cache=True, nogil=True, parallel=True)
def _match_rows_threaded(
    line_which,
    line_at,
    line_tables,
    line_out,
    plane_which,
    plane_at,
    plane_tables,
    plane_out,
    k,
    line_limit,
    plane_limit,
):  # pragma: no cover - compiled
    """``match_in_place`` on all threads: one loop over both sides, each query alone."""
    m_line = line_which.shape[0]
    m = m_line + plane_which.shape[0]
    dist = np.full((m, k), np.inf)
    idx = np.zeros((m, k), dtype=np.int64)
    found_l, centre_l, axis_l = line_out
    found_p, centre_p, axis_p = plane_out
    for q in prange(m):
        if q < m_line:
            _match_row(
                q, q, line_which, line_at, line_tables, k, True, line_limit, found_l, centre_l, axis_l, dist, idx
            )
        else:
            _match_row(
                q - m_line,
                q,
                plane_which,
                plane_at,
                plane_tables,
                k,
                False,
                plane_limit,
                found_p,
                centre_p,
                axis_p,
                dist,
                idx,
            )


@njit(cache=True, nogil=True)
def _match_rows_serial(
    line_which,
    line_at,
    line_tables,
    line_out,
    plane_which,
    plane_at,
    plane_tables,
    plane_out,
    k,
    line_limit,
    plane_limit,
):  # pragma: no cover - compiled
    """``match_in_place`` on the calling thread (the same answers)."""
    dist = np.full((1, k), np.inf)
    idx = np.zeros((1, k), dtype=np.int64)
    found_l, centre_l, axis_l = line_out
    found_p, centre_p, axis_p = plane_out
    for q in range(line_which.shape[0]):
        dist[0, :] = np.inf
        _match_row(q, 0, line_which, line_at, line_tables, k, True, line_limit, found_l, centre_l, axis_l, dist, idx)
    for q in range(plane_which.shape[0]):
        dist[0, :] = np.inf
        _match_row(
            q, 0, plane_which, plane_at, plane_tables, k, False, plane_limit, found_p, centre_p, axis_p, dist, idx
        )


def match_in_place(
    line_map: VoxelHashMap, line_which: np.ndarray, line_at: np.ndarray, line_out: tuple,
    plane_map: VoxelHashMap, plane_which: np.ndarray, plane_at: np.ndarray, plane_out: tuple,
    k: int, line_limit: float, plane_limit: float,
) -> None:  # fmt: skip
    """``fit_lines_and_planes`` of the points ``at[which]`` (rows of per-point arrays, map
    frame), answered into the same rows of ``*_out`` = (found (N,) bool, centres (N,3), axes
    (N,3)): a point without a line or plane gets found False. On all threads from
    SERIAL_BELOW queries, else on this one (the same answers)."""
    kernel = _match_rows_threaded if len(line_which) + len(plane_which) >= SERIAL_BELOW else _match_rows_serial
    kernel(
        line_which, line_at, line_map.tables(), line_out, plane_which, plane_at, plane_map.tables(), plane_out,
        int(k), float(line_limit), float(plane_limit),
    )  # fmt: skip


def fit_lines_and_planes(
    line_map: VoxelHashMap, line_points: np.ndarray, plane_map: VoxelHashMap, plane_points: np.ndarray,
    k: int, line_limit: float, plane_limit: float,
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:  # fmt: skip
    """Lines through ``line_map`` for ``line_points`` and planes through ``plane_map`` for
    ``plane_points`` (``match_in_place`` of every point): per side, (indices of the points
    with a line or plane, their centres, their axes)."""
    sides = []
    for points in (line_points, plane_points):
        xyz = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        n = len(xyz)
        sides.append((xyz, np.arange(n), (np.zeros(n, dtype=np.bool_), np.zeros((n, 3)), np.zeros((n, 3)))))
    (lines, every_l, out_l), (planes, every_p, out_p) = sides
    match_in_place(line_map, every_l, lines, out_l, plane_map, every_p, planes, out_p, k, line_limit, plane_limit)
    return tuple((np.flatnonzero(found), centre[found], axis[found]) for found, centre, axis in (out_l, out_p))


class VoxelHashMap:
    """Points in the map frame, kept one per ``leaf_m`` voxel, for neighbour queries within
    ``radius_m`` (hashed by cells of twice the radius)."""

    def __init__(self, radius_m: float, leaf_m: float) -> None:
        if not (radius_m > 0 and leaf_m > 0):
            raise ValueError(f"radius_m and leaf_m must be > 0, got {radius_m} and {leaf_m}")
        self.radius_m, self.leaf_m = float(radius_m), float(leaf_m)
        self.cell_m = 2.0 * self.radius_m
        # Coordinates whose cells fit KEY_BITS per axis.
        self.max_abs_m = (_HALF - 2) * min(self.cell_m, self.leaf_m)
        self._xyz = np.zeros((1024, 3))
        self._next = np.full(1024, -1, dtype=np.int64)
        self._counts = np.zeros(3, dtype=np.int64)  # points, cells, leaf voxels
        self._set_tables(_MIN_BITS, _MIN_BITS)

    def clear(self) -> None:
        """Empty the map, keeping its buffers and table sizes for the points to come (a local
        map is rebuilt at about the size it had)."""
        self._counts[:] = 0
        self._cells.fill(_EMPTY)
        self._leaves.fill(_EMPTY)

    def __len__(self) -> int:
        return int(self._counts[0])

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) float64 view of the points, in insertion order (the indices ``query`` returns)."""
        return self._xyz[: len(self)]

    def add(self, xyz: np.ndarray, *, skip_known: bool = True) -> None:
        """Add points (N, 3). With ``skip_known`` a point in a leaf voxel the map holds is
        dropped; without, every point is kept (for points voxelised already)."""
        new = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64).reshape(-1, 3))
        if len(new) == 0:
            return
        if not np.isfinite(new).all() or np.abs(new).max() > self.max_abs_m:
            raise ValueError(f"VoxelHashMap.add: points must be finite and within {self.max_abs_m:.0f} m of the origin")
        if len(self) + len(new) > len(self._xyz):
            size = max(2 * len(self._xyz), len(self) + len(new))
            self._xyz = np.concatenate([self._xyz, np.zeros((size - len(self._xyz), 3))])
            self._next = np.concatenate([self._next, np.full(size - len(self._next), -1, dtype=np.int64)])
        start = 0
        while start < len(new):
            start = self._insert(new, start, skip_known)
            if start < len(new):  # a table is at its load limit: double it
                self._grow()

    def query(self, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest map points of each point closer than ``radius_m``, nearest first:
        (distances (M, k), indices (M, k)); missing neighbours are inf and ``len(self)``, as a
        KD-tree query with ``distance_upper_bound`` answers."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return _knn(
            pts,
            int(k),
            self.radius_m,
            self.cell_m,
            self._cells,
            self._heads,
            self._shifts[0],
            self._xyz,
            self._next,
            len(self),
        )

    def fit_neighbourhoods(
        self, points: np.ndarray, k: int, line: bool, limit: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points whose ``k`` nearest map points all lie within ``radius_m`` and fit a line
        (``line``: largest covariance eigenvalue > ``limit`` x the middle one) or a plane (each
        within ``limit`` m of it): (indices into ``points`` (M,), centres (M,3), unit axes (M,3):
        line directions or plane normals). What ``query`` and ``fit_neighbourhoods`` of the
        neighbours give, in one pass without the (N, k) answers."""
        none = np.zeros((0, 3))
        if line:
            return fit_lines_and_planes(self, points, self, none, k, limit, 0.0)[0]
        return fit_lines_and_planes(self, none, self, points, k, 0.0, limit)[1]

    def tables(self) -> tuple:
        """(radius, cell_m, cells, heads, shift, xyz, nxt): what the compiled queries read."""
        return (self.radius_m, self.cell_m, self._cells, self._heads, self._shifts[0], self._xyz, self._next)

    def _insert(self, new: np.ndarray, start: int, skip_known: bool) -> int:
        return _insert(
            new, start, skip_known, 1.0 / self.cell_m, 1.0 / self.leaf_m, self._cells, self._heads,
            self._leaves, self._shifts, self._xyz, self._next, self._counts,
        )  # fmt: skip

    def _set_tables(self, cell_bits: int, leaf_bits: int) -> None:
        self._cells = np.full(1 << cell_bits, _EMPTY, dtype=np.int64)
        self._heads = np.full(1 << cell_bits, -1, dtype=np.int64)
        self._leaves = np.full(1 << leaf_bits, _EMPTY, dtype=np.int64)
        self._shifts = np.array([64 - cell_bits, 64 - leaf_bits], dtype=np.uint64)

    def _grow(self) -> None:
        """Double the full table(s); the same points go in again in the same order, so every
        cell lists the same points."""
        n, n_cells, n_leaves = (int(c) for c in self._counts)
        cell_bits, leaf_bits = (64 - int(s) for s in self._shifts)
        cell_bits += n_cells >= _MAX_LOAD * (1 << cell_bits)
        leaf_bits += n_leaves >= _MAX_LOAD * (1 << leaf_bits)
        points = self._xyz[:n].copy()
        self._set_tables(cell_bits, leaf_bits)
        self._counts[:] = 0
        self._insert(points, 0, False)
