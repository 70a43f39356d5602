# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``features.extraction`` (what they do is told there)."""

import numpy as np

from libc.math cimport fabs
from libc.stdint cimport int8_t, int64_t
from libc.stdlib cimport llabs

cdef enum:
    _HALF_WINDOW = 5  # extraction.HALF_WINDOW: neighbours each side for curvature and suppression
    _OCCLUSION_MAX_COLUMN_GAP = 10  # neighbours further apart than this are not compared
    _SUPPRESS_MAX_COLUMN_GAP = 10

HALF_WINDOW = _HALF_WINDOW
OCCLUSION_MAX_COLUMN_GAP = _OCCLUSION_MAX_COLUMN_GAP
SUPPRESS_MAX_COLUMN_GAP = _SUPPRESS_MAX_COLUMN_GAP
cdef double _OCCLUSION_DEPTH_M = 0.3
cdef double _PARALLEL_BEAM_RATIO = 0.02
OCCLUSION_DEPTH_M = _OCCLUSION_DEPTH_M
PARALLEL_BEAM_RATIO = _PARALLEL_BEAM_RATIO


cdef inline void _suppress(int64_t ind, unsigned char* picked, const int64_t* column, int64_t n) noexcept nogil:
    cdef int64_t k
    for k in range(1, _HALF_WINDOW + 1):
        if ind + k >= n or llabs(column[ind + k] - column[ind + k - 1]) > _SUPPRESS_MAX_COLUMN_GAP:
            break
        picked[ind + k] = True
    for k in range(1, _HALF_WINDOW + 1):
        if ind - k < 0 or llabs(column[ind - k] - column[ind - k + 1]) > _SUPPRESS_MAX_COLUMN_GAP:
            break
        picked[ind - k] = True


cdef inline bint _precedes(int64_t q, int64_t p, const double* curv, int64_t ep) noexcept nogil:
    """q comes before p in a region's flat pass (ascending curvature, ties in cloud order; the
    region's last point ``ep`` last of all)."""
    if q == ep:
        return False
    if p == ep:
        return True
    return curv[q] < curv[p] or (curv[q] == curv[p] and q < p)


cdef bint _becomes_flat(
    int64_t p, int64_t sp, int64_t ep, const double* curv, const unsigned char* picked, const int64_t* column,
    double surf_threshold, int8_t* state, int64_t* stack,
) noexcept nogil:
    """Whether region [sp, ep]'s flat pass (LIO-SAM's) makes ``p`` a flat. A point becomes
    flat when it is below the threshold, not picked before the pass, and no flat before it in
    the pass covers it (+-HALF_WINDOW, no column gap): decided from the flatter neighbours
    only, depth first. ``state`` (-1 unknown, 0 no, 1 yes) is the memo; ``stack`` holds at
    least the region's points."""
    cdef int64_t top = 0, x, q, k, side, si
    cdef int result
    cdef bint pending
    stack[0] = p
    top = 1
    while top > 0:
        x = stack[top - 1]
        if state[x] >= 0:
            top -= 1
            continue
        if picked[x] or not curv[x] < surf_threshold:
            state[x] = 0
            top -= 1
            continue
        result, pending = 1, False
        for si in range(2):
            side = 1 if si == 0 else -1
            for k in range(1, _HALF_WINDOW + 1):
                q = x + side * k
                if q < sp or q > ep or llabs(column[q] - column[q - side]) > _SUPPRESS_MAX_COLUMN_GAP:
                    break
                if not _precedes(q, x, curv, ep):
                    continue
                if state[q] < 0:
                    stack[top] = q
                    top += 1
                    pending = True
                    break
                if state[q] == 1:
                    result = 0
                    break
            if pending or result == 0:
                break
        if not pending:
            state[x] = result
            top -= 1
    return state[p] == 1


cdef inline bint _before(int64_t a, int64_t b, const double* curv) noexcept nogil:
    # ascending curvature, ties in cloud order: a stable sort of points listed in cloud order
    return curv[a] < curv[b] or (curv[a] == curv[b] and a < b)


cdef void _sort_by_curvature(int64_t* items, int64_t* scratch, int64_t n, const double* curv) noexcept nogil:
    """Sort ``items`` (point indices) by ascending curvature, ties by index: a bottom-up merge."""
    cdef int64_t width = 1, lo, mid, hi, i, j, k
    cdef int64_t* src = items
    cdef int64_t* dst = scratch
    cdef int64_t* swap
    while width < n:
        lo = 0
        while lo < n:
            mid = lo + width if lo + width < n else n
            hi = lo + 2 * width if lo + 2 * width < n else n
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if _before(src[j], src[i], curv):
                    dst[k] = src[j]
                    j += 1
                else:
                    dst[k] = src[i]
                    i += 1
                k += 1
            while i < mid:
                dst[k] = src[i]
                i += 1
                k += 1
            while j < hi:
                dst[k] = src[j]
                j += 1
                k += 1
            lo += 2 * width
        swap = src
        src = dst
        dst = swap
        width *= 2
    if src != items:
        for i in range(n):
            items[i] = src[i]


cdef void _select(
    const int64_t[::1] sp, const int64_t[::1] ep, const double* curv, unsigned char* picked, const int64_t* column,
    int64_t n, double edge_threshold, double surf_threshold, int64_t max_edges, int8_t* label, int8_t* state,
    int64_t* candidates, int64_t* scratch,
) noexcept nogil:
    """LIO-SAM's pick, region after region; label 1 = edge, 0 = other.

    Per region [sp, ep], in the order of LIO-SAM's sort (curvature ascending on [sp, ep), ties
    in cloud order, ``ep`` last): up to ``max_edges`` unpicked points above
    ``edge_threshold``, highest first, become edges and suppress their +-HALF_WINDOW
    neighbours; then the flattest unpicked points below ``surf_threshold`` are picked and
    suppress theirs. Every region point that is not an edge is a surface point, so the flat
    pass matters only through what it suppresses in the next region (its edges): only the
    flats within HALF_WINDOW of ``ep`` are worked out (``_becomes_flat``), and only the edge
    candidates are sorted. The labels are those of the whole sort, point for point."""
    cdef int64_t s, lo, hi, n_edges, n_cand, i, k, ind, first, p
    cdef bint flat[_HALF_WINDOW + 1]
    for s in range(sp.shape[0]):
        lo, hi = sp[s], ep[s]
        n_edges = 0
        n_cand = 0
        for i in range(lo, hi):
            if curv[i] > edge_threshold:
                candidates[n_cand] = i
                n_cand += 1
        _sort_by_curvature(candidates, scratch, n_cand, curv)
        k = n_cand
        while k >= 0:  # highest curvature first; ep leads (last in the sort)
            ind = hi if k == n_cand else candidates[k]
            k -= 1
            if not picked[ind] and curv[ind] > edge_threshold:
                n_edges += 1
                if n_edges > max_edges:
                    break
                label[ind] = 1
                picked[ind] = True
                _suppress(ind, picked, column, n)
        first = lo if lo > hi - _HALF_WINDOW + 1 else hi - _HALF_WINDOW + 1
        for p in range(first, hi + 1):
            flat[p - first] = _becomes_flat(p, lo, hi, curv, picked, column, surf_threshold, state, scratch)
        for p in range(first, hi + 1):
            if flat[p - first]:
                picked[p] = True
                _suppress(p, picked, column, n)


def label_points(
    const float[::1] range_m, const int64_t[::1] column, const int64_t[::1] sp, const int64_t[::1] ep,
    double edge_threshold, double surf_threshold, int64_t max_edges,
):
    """curvature, unreliable_mask and the per-region pick in one compiled pass; returns the
    labels (1 edge, 0 other) and the region members, region after region."""
    cdef int64_t n = range_m.shape[0], i, k, s, n_regions = sp.shape[0]
    r_a = np.asarray(range_m, dtype=np.float64)
    curv_a = np.zeros(n)
    c_a = np.zeros(n + 1)
    picked_a = np.zeros(n, dtype=np.uint8)
    label_a = np.zeros(n, dtype=np.int8)
    state_a = np.full(n, -1, dtype=np.int8)
    candidates_a = np.empty(n + 1, dtype=np.int64)
    scratch_a = np.empty(n + 1, dtype=np.int64)
    seg_offsets_a = np.zeros(n_regions + 1, dtype=np.int64)
    cdef const double[::1] r = r_a
    cdef double[::1] curv = curv_a
    cdef double[::1] c = c_a
    cdef unsigned char[::1] picked = picked_a
    cdef int64_t[::1] seg_offsets = seg_offsets_a
    cdef double window, d1, d2
    with nogil:
        if n > 2 * _HALF_WINDOW:
            for i in range(n):
                c[i + 1] = c[i] + r[i]
            for i in range(_HALF_WINDOW, n - _HALF_WINDOW):
                window = c[i + _HALF_WINDOW + 1] - c[i - _HALF_WINDOW]  # includes r_i itself
                window = window - (2 * _HALF_WINDOW + 1) * r[i]
                curv[i] = window * window
        for i in range(_HALF_WINDOW, n - _HALF_WINDOW - 1):
            d1, d2 = r[i], r[i + 1]
            if llabs(column[i + 1] - column[i]) < _OCCLUSION_MAX_COLUMN_GAP:
                # The far side of a jump is hidden behind the near object from nearby viewpoints.
                if d1 - d2 > _OCCLUSION_DEPTH_M:
                    for k in range(_HALF_WINDOW + 1):
                        picked[i - k] = True
                elif d2 - d1 > _OCCLUSION_DEPTH_M:
                    for k in range(_HALF_WINDOW + 1):
                        picked[i + 1 + k] = True
        for i in range(_HALF_WINDOW, n - _HALF_WINDOW - 1):
            d1 = r[i]
            if fabs(r[i - 1] - d1) > _PARALLEL_BEAM_RATIO * d1 and fabs(r[i + 1] - d1) > _PARALLEL_BEAM_RATIO * d1:
                picked[i] = True
        for s in range(n_regions):
            seg_offsets[s + 1] = seg_offsets[s] + ep[s] - sp[s] + 1
    members_a = np.empty(seg_offsets[n_regions], dtype=np.int64)
    cdef int64_t[::1] members = members_a
    cdef int8_t[::1] label = label_a
    cdef int8_t[::1] state = state_a
    cdef int64_t[::1] candidates = candidates_a
    cdef int64_t[::1] scratch = scratch_a
    with nogil:
        for s in range(n_regions):
            for k in range(ep[s] - sp[s] + 1):
                members[seg_offsets[s] + k] = sp[s] + k
        if n > 0:
            _select(
                sp, ep, &curv[0], &picked[0], &column[0], n, edge_threshold, surf_threshold, max_edges,
                &label[0], &state[0], &candidates[0], &scratch[0],
            )
    return label_a, members_a
