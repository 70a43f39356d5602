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

from lio.runtime import threads as _threads  # before the kernels: how their OpenMP threads wait

from lio.mapping import _voxel_map as _kernels  # isort: skip

# Per axis: cells -2^20 .. 2^20 - 1 (+-1048 km at 1 m, +-209 km at a 0.2 m leaf).
KEY_BITS = _kernels.KEY_BITS
_HALF = 1 << (KEY_BITS - 1)
_EMPTY = -1  # keys are >= 0
_MIN_BITS = 10
_MAX_LOAD = _kernels.MAX_LOAD  # a table's load limit: open addressing with linear probing, short probe chains
# A plane's neighbours must spread both ways: the middle eigenvalue of their covariance at least
# this share of the largest (a patch at least ~1/3 as wide as it is long). Through points along
# one line, such as one ring on the ground seen from one place, any tilt about the line fits, and
# PCA takes the tilt of the range noise: a ground "plane" that leans towards the sensor that saw
# it, and, queried from elsewhere, a pitch error (0.3-0.5 deg within the first 10 m of the simulated drive).
PLANE_MIN_MID_RATIO = _kernels.PLANE_MIN_MID_RATIO


def fit_neighbourhoods(
    xyz: np.ndarray, idx: np.ndarray, line: bool, limit: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ok (M,), centre (M,3), axis (M,3)): the line (``line``: largest covariance eigenvalue >
    ``limit`` x the middle one; axis its direction) or plane (spread both ways,
    PLANE_MIN_MID_RATIO, and every point within ``limit`` m of it; axis its normal) through
    the points ``xyz[idx[m]]`` of each row of ``idx`` (M,k). Eigen solution in closed form:
    ~10x faster than np.linalg.eigh, without (M,k,3) temporaries."""
    return _kernels.fit_neighbourhoods(
        np.ascontiguousarray(xyz, dtype=np.float64), np.ascontiguousarray(idx, dtype=np.int64), bool(line),
        float(limit), _threads.threads(),
    )  # fmt: skip


# Below this many queries the in-place matching runs on the calling thread: waking a second
# thread costs more than it saves (measured on the drive's re-associations: 200-500 queries
# 0.11 ms alone against 0.17 ms on two threads; 4000 and more 3.0 against 1.6 ms).
SERIAL_BELOW = 500


def match_in_place(
    line_map: VoxelHashMap, line_which: np.ndarray, line_at: np.ndarray, line_out: tuple,
    plane_map: VoxelHashMap, plane_which: np.ndarray, plane_at: np.ndarray, plane_out: tuple,
    k: int, line_limit: float, plane_limit: float,
) -> None:  # fmt: skip
    """``fit_lines_and_planes`` of the points ``at[which]`` (rows of per-point arrays, map
    frame), answered into the same rows of ``*_out`` = (found (N,) bool, centres (N,3), axes
    (N,3)): a point without a line or plane gets found False. On all threads from
    SERIAL_BELOW queries, else on this one (the same answers)."""
    threads = _threads.threads() if len(line_which) + len(plane_which) >= SERIAL_BELOW else 1
    _kernels.match_rows(
        line_which, line_at, line_map.tables(), line_out, plane_which, plane_at, plane_map.tables(), plane_out,
        int(k), float(line_limit), float(plane_limit), threads,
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
        return _kernels.knn(pts, int(k), self.radius_m, self.tables(), len(self), _threads.threads())

    def count_within(self, points: np.ndarray) -> int:
        """How many of ``points`` have a map point closer than ``radius_m`` (as the distances
        of ``query`` would say, and sooner: a point's search ends at the first one)."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        return int(_kernels.count_within(pts, self.radius_m, self.tables()))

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
        return _kernels.insert(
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
