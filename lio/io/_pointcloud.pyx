# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``lio.io.pointcloud`` (what they do is told there).

Coordinates come as float32 or float64 fields, in place in the message (strided); fields of
other types are given as float64, which holds every value of them exactly.
"""

import numpy as np

from libc.math cimport M_PI, fabs, fmod, isfinite, sqrt
from libc.stdint cimport int64_t

ctypedef fused real_t:
    float
    double


def usable(const real_t[:] x, const real_t[:] y, const real_t[:] z, double max_range_m):
    """Keep mask (finite, not all-zero, range <= max_range_m) and the counts of non-finite,
    all-zero and too-far points, in one pass over the raw fields."""
    cdef int64_t n = x.shape[0], i, nonfinite = 0, zero = 0, far = 0
    keep_a = np.zeros(n, dtype=np.bool_)
    cdef unsigned char[::1] keep = keep_a.view(np.uint8)
    cdef double px, py, pz
    with nogil:
        for i in range(n):
            px, py, pz = x[i], y[i], z[i]
            if not (isfinite(px) and isfinite(py) and isfinite(pz)):
                nonfinite += 1
            elif px == 0.0 and py == 0.0 and pz == 0.0:
                zero += 1
            elif not (sqrt(px * px + py * py + pz * pz) <= max_range_m):
                far += 1
            else:
                keep[i] = True
    return keep_a, nonfinite, zero, far


def gather_xyz(const real_t[:] x, const real_t[:] y, const real_t[:] z, keep, int64_t count):
    """The kept points as (count, 3) float32."""
    cdef const unsigned char[::1] kept = keep.view(np.uint8)
    out_a = np.empty((count, 3), dtype=np.float32)
    cdef float[:, ::1] out = out_a
    cdef int64_t i, k = 0
    with nogil:
        for i in range(x.shape[0]):
            if kept[i]:
                out[k, 0], out[k, 1], out[k, 2] = <float>x[i], <float>y[i], <float>z[i]
                k += 1
    return out_a


def count_below(const real_t[:, ::1] xyz, const double[::1] tan_bounds, double margin):
    """Per point, how many of the ascending ``tan_bounds`` lie below z / hypot(x, y), and
    whether it lies within ``margin`` (scaled by 1 + t^2) of one (or on the axis)."""
    cdef int64_t n = xyz.shape[0], m = tan_bounds.shape[0], i, lo, hi, mid
    count_a = np.zeros(n, dtype=np.int64)
    unsure_a = np.zeros(n, dtype=np.bool_)
    cdef int64_t[::1] count = count_a
    cdef unsigned char[::1] unsure = unsure_a.view(np.uint8)
    cdef double x, y, z, h, t, tol, g
    # Bounds about evenly spaced in tangent (a LiDAR's rings) put a point's count within a step
    # or two of where a straight line through the first and last bound says: start there and
    # walk, instead of a binary search's branches that no predictor guesses. The walk ends at
    # the same count, which every bound below t and none at or above it decides.
    cdef bint line = m >= 2 and isfinite(tan_bounds[0]) and isfinite(tan_bounds[m - 1]) and tan_bounds[m - 1] > tan_bounds[0]
    cdef double first = tan_bounds[0] if m > 0 else 0.0
    cdef double per_tan = (m - 1) / (tan_bounds[m - 1] - tan_bounds[0]) if line else 0.0
    with nogil:
        for i in range(n):
            x, y, z = xyz[i, 0], xyz[i, 1], xyz[i, 2]
            h = sqrt(x * x + y * y)
            if h == 0.0:
                unsure[i] = True
                continue
            t = z / h
            tol = margin * (1.0 + t * t)
            if line:
                g = (t - first) * per_tan + 1.0  # bounds below t, if they were on the line
                lo = 0 if not g > 0.0 else (m if g >= m else <int64_t>g)
                while lo < m and tan_bounds[lo] < t:
                    lo += 1
                while lo > 0 and not (tan_bounds[lo - 1] < t):
                    lo -= 1
            else:
                lo, hi = 0, m
                while lo < hi:
                    mid = (lo + hi) // 2
                    if tan_bounds[mid] < t:
                        lo = mid + 1
                    else:
                        hi = mid
            count[i] = lo
            if (lo > 0 and not (t - tan_bounds[lo - 1] > tol)) or (lo < m and not (tan_bounds[lo] - t > tol)):
                unsure[i] = True
    return count_a, unsure_a


cdef inline double _wrap_pi(double a) noexcept nogil:
    # (a + pi) % (2 pi) - pi, with Python's modulo (the sign of the divisor)
    cdef double two_pi = 2 * M_PI
    cdef double mod = fmod(a + M_PI, two_pi)
    if mod != 0.0 and mod < 0.0:
        mod += two_pi
    return mod - M_PI


def swept_azimuth(const double[::1] az_all, const int64_t[::1] ring, int64_t n_rings):
    """Per point, the azimuth swept since the scan's first point, unwrapped ring by ring; and
    the counts of moving and of negative azimuth steps along the rings."""
    cdef int64_t n = az_all.shape[0], i, r, moving = 0, negative = 0
    swept_a = np.empty(n)
    prev_a = np.zeros(n_rings)
    cum_a = np.zeros(n_rings)
    offset_a = np.zeros(n_rings)
    seen_a = np.zeros(n_rings, dtype=np.uint8)
    cdef double[::1] swept = swept_a
    cdef double[::1] prev = prev_a
    cdef double[::1] cum = cum_a
    cdef double[::1] offset = offset_a
    cdef unsigned char[::1] seen = seen_a
    cdef double az0, az, step
    if n == 0:
        return swept_a, moving, negative
    az0 = az_all[0]
    with nogil:
        for i in range(n):
            r = ring[i]
            az = az_all[i]
            if not seen[r]:  # a ring starts at its own azimuth offset from the scan's first point
                seen[r] = True
                offset[r] = _wrap_pi(az - az0)
                swept[i] = offset[r]
            else:
                step = _wrap_pi(az - prev[r])
                cum[r] += step
                swept[i] = cum[r] + offset[r]
                if fabs(step) > 1e-6:
                    moving += 1
                    if step < 0.0:
                        negative += 1
            prev[r] = az
    return swept_a, moving, negative
