# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``lio.output.plot_data`` (what they do is told there)."""

from libc.math cimport floor, isfinite
from libc.stdint cimport int64_t

ctypedef fused real_t:
    float
    double


def bounds(const real_t[:, ::1] xyz, double[::1] lo, double[::1] hi):
    """Widen ``lo`` and ``hi`` (x, y) to the finite points; returns how many there are."""
    cdef int64_t n = 0, p
    cdef double x, y, z
    with nogil:
        for p in range(xyz.shape[0]):
            x, y, z = xyz[p, 0], xyz[p, 1], xyz[p, 2]
            if isfinite(x) and isfinite(y) and isfinite(z):
                if x < lo[0]:
                    lo[0] = x
                if y < lo[1]:
                    lo[1] = y
                if x > hi[0]:
                    hi[0] = x
                if y > hi[1]:
                    hi[1] = y
                n += 1
    return n


def fill(const real_t[:, ::1] xyz, const double[::1] lo, double cell_m, double[:, ::1] top):
    """The highest z of the finite points in each cell of ``top`` (rows y, columns x from ``lo``)."""
    cdef int64_t p, i, j, last_i = top.shape[1] - 1, last_j = top.shape[0] - 1
    cdef double x, y, z
    with nogil:
        for p in range(xyz.shape[0]):
            x, y, z = xyz[p, 0], xyz[p, 1], xyz[p, 2]
            if isfinite(x) and isfinite(y) and isfinite(z):
                i = <int64_t>floor((x - lo[0]) / cell_m)
                j = <int64_t>floor((y - lo[1]) / cell_m)
                if i > last_i:
                    i = last_i
                if j > last_j:
                    j = last_j
                if z > top[j, i]:
                    top[j, i] = z
