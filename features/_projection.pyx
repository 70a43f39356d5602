# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernel of ``features.projection`` (what it does is told there)."""

import numpy as np

from libc.math cimport copysign, sqrtf, trunc
from libc.stdint cimport int32_t, int64_t

cdef double _DEG_PER_RAD = 57.29577951308232  # 180 / pi, as numpy's degrees multiplies


def range_image(
    const float[:, ::1] xyz, const float[::1] intensity, const double[::1] angle_rad, const int64_t[::1] ring,
    int64_t n_scan, int64_t horizon_scan, double min_range_m, double max_range_m, int64_t downsample_rate,
):
    """The OrganizedCloud's arrays: one pass fills the image with the first point reaching each
    cell, a second reads it out row by row, gathering the kept points' fields."""
    cdef int64_t n = xyz.shape[0], i, rg, c, cell, count = 0, k = 0
    range_all_a = np.empty(n, dtype=np.float32)
    column_all_a = np.empty(n, dtype=np.int32)
    image_a = np.full(n_scan * horizon_scan, -1, dtype=np.int64)
    cdef float[::1] range_all = range_all_a
    cdef int32_t[::1] column_all = column_all_a
    cdef int64_t[::1] image = image_a
    cdef double res_deg = 360.0 / horizon_scan, v, rounded
    cdef int64_t half = horizon_scan // 2
    cdef float x, y, z, r
    with nogil:
        for i in range(n):
            x, y, z = xyz[i, 0], xyz[i, 1], xyz[i, 2]
            r = sqrtf(x * x + y * y + z * z)
            rg = ring[i]
            if not (r >= min_range_m and r <= max_range_m and rg >= 0 and rg < n_scan):
                continue
            if downsample_rate != 1 and rg % downsample_rate != 0:
                continue
            v = (angle_rad[i] * _DEG_PER_RAD - 90.0) / res_deg
            rounded = trunc(v + copysign(0.5, v))  # C's round(): halves away from zero
            # Python's modulo (the sign of the divisor) without a division: an azimuth puts the
            # column within a turn or so of the range, the loops are for any other value.
            c = -<int64_t>rounded + half
            while c >= horizon_scan:
                c -= horizon_scan
            while c < 0:
                c += horizon_scan
            cell = rg * horizon_scan + c
            if image[cell] < 0:
                image[cell] = i
                range_all[i] = r
                column_all[i] = <int32_t>c
                count += 1
    out_xyz_a = np.empty((count, 3), dtype=np.float32)
    out_intensity_a = np.empty(count, dtype=np.float32)
    out_ring_a = np.empty(count, dtype=np.int32)
    out_column_a = np.empty(count, dtype=np.int32)
    out_range_a = np.empty(count, dtype=np.float32)
    index_a = np.empty(count, dtype=np.int64)
    ring_start_a = np.zeros(n_scan, dtype=np.int64)
    ring_end_a = np.zeros(n_scan, dtype=np.int64)
    cdef float[:, ::1] out_xyz = out_xyz_a
    cdef float[::1] out_intensity = out_intensity_a
    cdef int32_t[::1] out_ring = out_ring_a
    cdef int32_t[::1] out_column = out_column_a
    cdef float[::1] out_range = out_range_a
    cdef int64_t[::1] index = index_a
    cdef int64_t[::1] ring_start = ring_start_a
    cdef int64_t[::1] ring_end = ring_end_a
    with nogil:
        for rg in range(n_scan):
            ring_start[rg] = k
            for cell in range(rg * horizon_scan, (rg + 1) * horizon_scan):
                i = image[cell]
                if i >= 0:
                    out_xyz[k, 0], out_xyz[k, 1], out_xyz[k, 2] = xyz[i, 0], xyz[i, 1], xyz[i, 2]
                    out_intensity[k] = intensity[i]
                    out_ring[k] = <int32_t>rg
                    out_column[k] = column_all[i]
                    out_range[k] = range_all[i]
                    index[k] = i
                    k += 1
            ring_end[rg] = k
    return out_xyz_a, out_intensity_a, out_ring_a, out_column_a, out_range_a, ring_start_a, ring_end_a, index_a
