# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernel of ``features.deskew`` (what it does is told there)."""

from libc.math cimport NAN, cos, sin, sqrt
from libc.stdint cimport int32_t, int64_t
from libc.stdlib cimport free, malloc


cdef struct _Motion:
    # The sweep's motion at one point time: segment s (pose s -> s+1), the fraction f along it,
    # the rotation vector w = f * the segment's, and the Rodrigues coefficients of w.
    int64_t s
    double t, f, wx, wy, wz, a, b, c


cdef inline double _clamp(double v, double lo, double hi) noexcept nogil:
    # Python's min(max(v, lo), hi)
    if lo > v:
        v = lo
    return hi if hi < v else v


cdef inline void _motion_at(
    double t_point, const double[::1] pose_t, const double[:, ::1] step_rotvec, _Motion* m
) noexcept nogil:
    cdef int64_t last = pose_t.shape[0] - 1, lo, hi, mid, s
    cdef double t, f, t2, theta
    t = _clamp(t_point, pose_t[0], pose_t[last])
    lo, hi = 0, last + 1  # the first pose time after t (searchsorted, side="right")
    while lo < hi:
        mid = (lo + hi) >> 1
        if pose_t[mid] <= t:
            lo = mid + 1
        else:
            hi = mid
    s = lo - 1
    if s < 0:
        s = 0
    if s > last - 1:
        s = last - 1
    f = (t - pose_t[s]) / (pose_t[s + 1] - pose_t[s])
    m.s, m.t, m.f = s, t_point, f
    m.wx, m.wy, m.wz = f * step_rotvec[s, 0], f * step_rotvec[s, 1], f * step_rotvec[s, 2]
    t2 = m.wx * m.wx + m.wy * m.wy + m.wz * m.wz
    if t2 < 1e-4:  # |w| < 0.01 rad: the series to the double's precision
        m.a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)))
        m.b = 0.5 * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0))))
        m.c = 1.0 - t2 * m.b
    else:
        theta = sqrt(t2)
        m.a = sin(theta) / theta
        m.b = (1.0 - cos(theta)) / (theta * theta)
        m.c = cos(theta)


cdef inline void _move(
    double vx, double vy, double vz, _Motion* m, const double[:, :, ::1] R, const double[:, ::1] trans, double* out
) noexcept nogil:
    # Rodrigues rotation of the point by w, the segment's start pose, and the lerped translation.
    cdef double wx = m.wx, wy = m.wy, wz = m.wz, a = m.a, b = m.b, c = m.c, f = m.f, dot, rx, ry, rz
    cdef int64_t s = m.s, i
    dot = wx * vx + wy * vy + wz * vz
    rx = vx * c + a * (wy * vz - wz * vy) + b * dot * wx
    ry = vy * c + a * (wz * vx - wx * vz) + b * dot * wy
    rz = vz * c + a * (wx * vy - wy * vx) + b * dot * wz
    for i in range(3):
        out[i] = R[s, i, 0] * rx + R[s, i, 1] * ry + R[s, i, 2] * rz + trans[s, i] + f * (trans[s + 1, i] - trans[s, i])


def deskew(
    const double[:, ::1] p, const double[::1] t_rel, const double[::1] pose_t, const double[:, :, ::1] R,
    const double[:, ::1] step_rotvec, const double[:, ::1] trans, double[:, ::1] out,
):
    """Per point: the segment s (pose s -> s+1) holding its time (clamped to the poses' span)
    and the fraction f along it; then Rodrigues rotation by f * the segment's rotation vector,
    the segment's start pose, and the linearly interpolated translation: slerp and lerp
    between the poses, in one pass. A point with the previous point's time (a column stored
    point after point, as Ouster's) takes its motion as it is."""
    cdef _Motion m
    cdef int64_t n
    cdef double moved[3]
    m.t = NAN
    with nogil:
        for n in range(p.shape[0]):
            if not (m.t == t_rel[n]):
                _motion_at(t_rel[n], pose_t, step_rotvec, &m)
            _move(p[n, 0], p[n, 1], p[n, 2], &m, R, trans, moved)
            out[n, 0], out[n, 1], out[n, 2] = moved[0], moved[1], moved[2]


def deskew_columns(
    const float[:, ::1] xyz, const double[::1] t_all, const int64_t[::1] index, const int32_t[::1] column,
    int64_t n_columns, const double[::1] pose_t, const double[:, :, ::1] R, const double[:, ::1] step_rotvec,
    const double[:, ::1] trans, float[:, ::1] out,
):
    """``deskew`` of an organised cloud's float32 points, in one pass: point n's time is
    ``t_all[index[n]]``, and the answer is rounded to float32 as it is written. The motion at a
    time is kept per range-image column (``column[n]``): a column's points fired at one time
    (Ouster; the simulator) share it, and it is computed once for them. The motion is a
    function of the time alone, so every point moves as in ``deskew``, to the bit, whatever
    the times are."""
    cdef int64_t n, k, bad = -1, n_times = t_all.shape[0]
    cdef int32_t col
    cdef double t
    cdef double moved[3]
    cdef _Motion* cache = <_Motion*> malloc(max(n_columns, 1) * sizeof(_Motion))
    if cache == NULL:
        raise MemoryError()
    try:
        for k in range(n_columns):
            cache[k].t = NAN  # equal to no time: every column's first point computes its motion
        with nogil:
            for n in range(xyz.shape[0]):
                col = column[n]
                if col < 0 or col >= n_columns or index[n] < 0 or index[n] >= n_times:
                    bad = n
                    break
                t = t_all[index[n]]
                if not (cache[col].t == t):
                    _motion_at(t, pose_t, step_rotvec, &cache[col])
                _move(xyz[n, 0], xyz[n, 1], xyz[n, 2], &cache[col], R, trans, moved)
                out[n, 0], out[n, 1], out[n, 2] = <float> moved[0], <float> moved[1], <float> moved[2]
    finally:
        free(cache)
    if bad >= 0:
        raise IndexError(
            f"point {bad}: column {column[bad]} (of {n_columns}) or time index {index[bad]} (of {n_times}) out of range"
        )
