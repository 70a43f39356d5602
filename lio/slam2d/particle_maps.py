"""The particles' grid maps, in patches allocated on first touch and shared between particles
until one of them writes, as ROS GMapping's are.

Every particle has a table of patch numbers over the grid (``-1``: nothing seen there yet);
the patches (``PATCH`` x ``PATCH`` cells of hit and visit counts and hit sums) live in one
pool, with a count of the tables that hold each. Resampling copies tables, not maps. Before a
scan is added, every patch a particle is about to write and shares with another particle is
copied for it, and every patch it is about to write for the first time is created; then the
particles write their own patches in parallel, so that no two threads write one cell and the
result does not depend on the number of threads. Patches no table holds any more are reused.
Memory grows with the area seen and with how far the particles' maps have gone apart, not with
the grid's bounding box. The pool is reserved once as zeroed memory, which the system gives a
page at a time as patches are first used, so it never has to be grown by copying.
"""

from __future__ import annotations

import math

import numpy as np

from lio.runtime.jit import njit, prange
from lio.slam2d.grid import GridSpec, beam_cells, beam_room

PATCH_SHIFT = 4
PATCH = 1 << PATCH_SHIFT  # cells on a patch's side: 16 x 16 cells, 0.8 m at GMapping's 0.05 m
PATCH_MASK = PATCH - 1
PATCH_BYTES = PATCH * PATCH * (4 + 4 + 8 + 8)  # hits, visits (int32), hit sums x and y (float64)


@njit(cache=True, nogil=True, parallel=True)
def _mark(need, rows, cols, ox, oy, res, T_map_laser, angles, ranges, range_min, max_range, max_urange):
    """need[p, pr, pc] = True for every patch particle p's scan will write."""
    for p in prange(need.shape[0]):
        buf = np.empty((2, beam_room(max_urange, res)), dtype=np.int64)
        px, py, yaw = T_map_laser[p, 0], T_map_laser[p, 1], T_map_laser[p, 2]
        for b in range(ranges.shape[0]):
            if not (ranges[b] <= max_range):
                continue
            m, _ = beam_cells(px, py, yaw + angles[b], ranges[b], range_min, max_urange, ox, oy, res, rows, cols, buf)
            for i in range(m):
                need[p, buf[0, i] >> PATCH_SHIFT, buf[1, i] >> PATCH_SHIFT] = True


@njit(cache=True, nogil=True)
def _claim(table, need, refs, slots, hits, visits, sum_x, sum_y):
    """Gives every particle a patch of its own wherever it will write: a new empty one where
    it has none, a copy where it shares one. Slots are taken from ``slots`` in order (particle,
    row, column); returns how many were taken."""
    taken = 0
    P, PR, PC = need.shape
    for p in range(P):
        for pr in range(PR):
            for pc in range(PC):
                if not need[p, pr, pc]:
                    continue
                old = table[p, pr, pc]
                if old >= 0 and refs[old] == 1:
                    continue
                new = slots[taken]
                taken += 1
                if old < 0:
                    hits[new] = 0
                    visits[new] = 0
                    sum_x[new] = 0.0
                    sum_y[new] = 0.0
                else:
                    hits[new] = hits[old]
                    visits[new] = visits[old]
                    sum_x[new] = sum_x[old]
                    sum_y[new] = sum_y[old]
                    refs[old] -= 1
                refs[new] = 1
                table[p, pr, pc] = new
    return taken


@njit(cache=True, nogil=True, parallel=True)
def _integrate(table, hits, visits, sum_x, sum_y, rows, cols, ox, oy, res, T_map_laser, angles, ranges, range_min,
               max_range, max_urange):  # fmt: skip
    """One scan into each particle's own patches, from each particle's laser pose (P, 3)."""
    for p in prange(table.shape[0]):
        buf = np.empty((2, beam_room(max_urange, res)), dtype=np.int64)
        px, py, yaw = T_map_laser[p, 0], T_map_laser[p, 1], T_map_laser[p, 2]
        for b in range(ranges.shape[0]):
            if not (ranges[b] <= max_range):
                continue
            a = yaw + angles[b]
            m, hit = beam_cells(px, py, a, ranges[b], range_min, max_urange, ox, oy, res, rows, cols, buf)
            for i in range(m):
                rw, c = buf[0, i], buf[1, i]
                visits[table[p, rw >> PATCH_SHIFT, c >> PATCH_SHIFT], rw & PATCH_MASK, c & PATCH_MASK] += 1
            if hit:
                rw, c = buf[0, m - 1], buf[1, m - 1]
                t, i, j = table[p, rw >> PATCH_SHIFT, c >> PATCH_SHIFT], rw & PATCH_MASK, c & PATCH_MASK
                hits[t, i, j] += 1
                sum_x[t, i, j] += px + ranges[b] * math.cos(a)
                sum_y[t, i, j] += py + ranges[b] * math.sin(a)


class ParticleMaps:
    """The count grids of ``particles`` particles over ``spec``, in shared patches."""

    def __init__(self, spec: GridSpec, particles: int, max_bytes: int):
        self.spec = spec
        rows, cols = spec.shape
        self.table = np.full((particles, -(-rows // PATCH), -(-cols // PATCH)), -1, dtype=np.int32)
        n = max(1, (int(max_bytes) - self.table.nbytes) // PATCH_BYTES)
        self.refs = np.zeros(n, dtype=np.int32)
        self.hits = np.zeros((n, PATCH, PATCH), dtype=np.int32)
        self.visits = np.zeros((n, PATCH, PATCH), dtype=np.int32)
        self.sum_x = np.zeros((n, PATCH, PATCH))
        self.sum_y = np.zeros((n, PATCH, PATCH))
        self.used = 0  # slots below this have been handed out at least once: the memory in use
        self.peak_patches = 0  # the most patches held at once

    @property
    def capacity(self) -> int:
        return len(self.refs)

    @property
    def used_bytes(self) -> int:
        return self.used * PATCH_BYTES + self.table.nbytes

    def resample(self, idx: np.ndarray) -> None:
        """Particle i continues particle idx[i]: its table is copied; the patches are shared."""
        self.table = self.table[idx]
        held = self.table[self.table >= 0]
        self.refs = np.bincount(held, minlength=self.capacity).astype(np.int32)

    def add_scan(self, T_map_laser, angles, ranges, range_min: float, max_range: float, max_urange: float) -> None:
        """One scan into every particle's map, from each particle's laser pose (P, 3). Beams
        longer than ``max_range`` are left out; those longer than ``max_urange`` are free rays
        cut there."""
        rows, cols = self.spec.shape
        (ox, oy), res = self.spec.origin_xy, self.spec.resolution_m
        T_map_laser = np.ascontiguousarray(T_map_laser, dtype=np.float64)
        angles = np.ascontiguousarray(angles, dtype=np.float64)
        ranges = np.ascontiguousarray(ranges, dtype=np.float32)
        need = np.zeros(self.table.shape, dtype=np.bool_)
        _mark(need, rows, cols, ox, oy, res, T_map_laser, angles, ranges, float(range_min), float(max_range),
              float(max_urange))  # fmt: skip
        wanted = self.table[need]
        at_most = int(np.count_nonzero(wanted < 0)) + int(np.count_nonzero(self.refs[wanted[wanted >= 0]] > 1))
        free = np.flatnonzero(self.refs[: self.used] == 0)
        if at_most > len(free) + self.capacity - self.used:
            raise MemoryError((self.used + at_most - len(free)) * PATCH_BYTES + self.table.nbytes)
        slots = np.concatenate([free, np.arange(self.used, self.capacity)])[:at_most].astype(np.int64)
        taken = _claim(self.table, need, self.refs, slots, self.hits, self.visits, self.sum_x, self.sum_y)
        if taken:
            self.used = max(self.used, int(slots[:taken].max()) + 1)
        self.peak_patches = max(self.peak_patches, int(np.count_nonzero(self.refs)))
        _integrate(self.table, self.hits, self.visits, self.sum_x, self.sum_y, rows, cols, ox, oy, res, T_map_laser,
                   angles, ranges, float(range_min), float(max_range), float(max_urange))  # fmt: skip

    def window(self, p: int, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, ...]:
        """Rows r0:r1 and columns c0:c1 of particle p's four count grids (hits, visits, sum_x,
        sum_y), gathered from its patches."""
        tab = self.table[p]
        pr0, pr1 = r0 // PATCH, (r1 - 1) // PATCH + 1
        pc0, pc1 = c0 // PATCH, (c1 - 1) // PATCH + 1
        sub = tab[pr0:pr1, pc0:pc1]
        ii, jj = np.nonzero(sub >= 0)
        out = []
        for pool in (self.hits, self.visits, self.sum_x, self.sum_y):
            tiles = np.zeros((pr1 - pr0, PATCH, pc1 - pc0, PATCH), dtype=pool.dtype)
            tiles[ii, :, jj, :] = pool[sub[ii, jj]]
            full = tiles.reshape((pr1 - pr0) * PATCH, (pc1 - pc0) * PATCH)
            out.append(
                np.ascontiguousarray(full[r0 - pr0 * PATCH : r1 - pr0 * PATCH, c0 - pc0 * PATCH : c1 - pc0 * PATCH])
            )
        return tuple(out)
