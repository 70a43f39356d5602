# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernel of ``features.deskew`` (what it does is told there)."""

from libc.math cimport cos, sin, sqrt
from libc.stdint cimport int64_t


cdef inline double _clamp(double v, double lo, double hi) noexcept nogil:
    # Python's min(max(v, lo), hi)
    if lo > v:
        v = lo
    return hi if hi < v else v


def deskew(
    const double[:, ::1] p, const double[::1] t_rel, const double[::1] pose_t, const double[:, :, ::1] R,
    const double[:, ::1] step_rotvec, const double[:, ::1] trans, double[:, ::1] out,
):
    """Per point: the segment s (pose s -> s+1) holding its time (clamped to the poses' span)
    and the fraction f along it; then Rodrigues rotation by f * the segment's rotation vector,
    the segment's start pose, and the linearly interpolated translation: slerp and lerp
    between the poses, in one pass."""
    cdef int64_t last = pose_t.shape[0] - 1, n, s, lo, hi, mid, i
    cdef double t, f, wx, wy, wz, vx, vy, vz, t2, a, b, c, theta, dot, rx, ry, rz
    with nogil:
        for n in range(p.shape[0]):
            t = _clamp(t_rel[n], pose_t[0], pose_t[last])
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
            wx, wy, wz = f * step_rotvec[s, 0], f * step_rotvec[s, 1], f * step_rotvec[s, 2]
            vx, vy, vz = p[n, 0], p[n, 1], p[n, 2]
            t2 = wx * wx + wy * wy + wz * wz
            if t2 < 1e-4:  # |w| < 0.01 rad: the series to the double's precision
                a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)))
                b = 0.5 * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0))))
                c = 1.0 - t2 * b
            else:
                theta = sqrt(t2)
                a = sin(theta) / theta
                b = (1.0 - cos(theta)) / (theta * theta)
                c = cos(theta)
            dot = wx * vx + wy * vy + wz * vz
            rx = vx * c + a * (wy * vz - wz * vy) + b * dot * wx
            ry = vy * c + a * (wz * vx - wx * vz) + b * dot * wy
            rz = vz * c + a * (wx * vy - wy * vx) + b * dot * wz
            for i in range(3):
                out[n, i] = (
                    R[s, i, 0] * rx + R[s, i, 1] * ry + R[s, i, 2] * rz + trans[s, i]
                    + f * (trans[s + 1, i] - trans[s, i])
                )
