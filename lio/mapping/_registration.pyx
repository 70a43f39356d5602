# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""The compiled kernels of ``lio.mapping.registration`` (what they do is told there)."""

import numpy as np

from libc.math cimport fabs, sqrt
from libc.stdint cimport int64_t

cdef double _WEIGHT_SLOPE = 0.9  # registration.WEIGHT_SLOPE
cdef double _MIN_WEIGHT = 0.1  # registration.MIN_WEIGHT
WEIGHT_SLOPE = _WEIGHT_SLOPE
MIN_WEIGHT = _MIN_WEIGHT


def moved(
    const double[:, ::1] points_lidar, const double[:, :] R, const double[:] t, double[:, ::1] matched_at,
    double limit_m, bint every,
):
    """Indices (ascending) of the points that ``R``, ``t`` puts farther than ``limit_m`` from
    where they were when matched (``matched_at``, map frame), every point when ``every``;
    their rows of ``matched_at`` become where the pose puts them now."""
    cdef int64_t count = points_lidar.shape[0], n = 0, i
    out = np.empty(count, dtype=np.int64)
    cdef int64_t[::1] moved_ = out
    cdef double limit2 = limit_m * limit_m
    cdef double px, py, pz, x, y, z, dx, dy, dz
    cdef double r00 = R[0, 0], r01 = R[0, 1], r02 = R[0, 2], r10 = R[1, 0], r11 = R[1, 1], r12 = R[1, 2]
    cdef double r20 = R[2, 0], r21 = R[2, 1], r22 = R[2, 2], t0 = t[0], t1 = t[1], t2 = t[2]
    with nogil:
        for i in range(count):
            px, py, pz = points_lidar[i, 0], points_lidar[i, 1], points_lidar[i, 2]
            x = r00 * px + r01 * py + r02 * pz + t0
            y = r10 * px + r11 * py + r12 * pz + t1
            z = r20 * px + r21 * py + r22 * pz + t2
            dx, dy, dz = x - matched_at[i, 0], y - matched_at[i, 1], z - matched_at[i, 2]
            if every or dx * dx + dy * dy + dz * dz > limit2:
                matched_at[i, 0], matched_at[i, 1], matched_at[i, 2] = x, y, z
                moved_[n] = i
                n += 1
    return out[:n]


cdef int64_t _accumulate(
    const double[:, ::1] points, const unsigned char[::1] found, const double[:, ::1] centre,
    const double[:, ::1] axis, const double[:, :] R, const double[:] t, const double[::1] scale, bint line,
    double[:, ::1] H, double[::1] g, double max_d, double[::1] dist,
) noexcept nogil:
    """Add the weighted point-to-line (``line``) or point-to-plane rows of the points with
    ``found`` set to the normal equations H (6,6) and g (6,); returns how many rows were kept.
    ``dist[m]`` gets the m-th match's distance |d|. Row, weight and gates as
    ``registration._normal_equations`` tells."""
    cdef int64_t kept = 0, m = 0, i, a, b
    cdef double J[6]
    cdef double px, py, pz, rx, ry, rz, ox, oy, oz, ax, ay, az, along, nx, ny, nz, d, s, r
    cdef double r00 = R[0, 0], r01 = R[0, 1], r02 = R[0, 2], r10 = R[1, 0], r11 = R[1, 1], r12 = R[1, 2]
    cdef double r20 = R[2, 0], r21 = R[2, 1], r22 = R[2, 2], t0 = t[0], t1 = t[1], t2 = t[2]
    for i in range(found.shape[0]):
        if not found[i]:
            continue
        m += 1
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        rx = r00 * px + r01 * py + r02 * pz
        ry = r10 * px + r11 * py + r12 * pz
        rz = r20 * px + r21 * py + r22 * pz
        ox, oy, oz = rx + t0 - centre[i, 0], ry + t1 - centre[i, 1], rz + t2 - centre[i, 2]
        ax, ay, az = axis[i, 0], axis[i, 1], axis[i, 2]
        if line:
            along = ox * ax + oy * ay + oz * az
            nx, ny, nz = ox - along * ax, oy - along * ay, oz - along * az
            d = sqrt(nx * nx + ny * ny + nz * nz)
            dist[m - 1] = d
            s = 1.0 - _WEIGHT_SLOPE * d
            if not (s > _MIN_WEIGHT and d > 1e-12 and d <= max_d):
                continue
            nx, ny, nz = nx / d, ny / d, nz / d
        else:
            d = ox * ax + oy * ay + oz * az
            dist[m - 1] = fabs(d)
            s = 1.0 - _WEIGHT_SLOPE * fabs(d) / scale[i]
            if not (s > _MIN_WEIGHT and fabs(d) <= max_d):
                continue
            nx, ny, nz = ax, ay, az
        J[0] = s * (ry * nz - rz * ny)
        J[1] = s * (rz * nx - rx * nz)
        J[2] = s * (rx * ny - ry * nx)
        J[3], J[4], J[5] = s * nx, s * ny, s * nz
        r = s * d
        for a in range(6):
            g[a] += J[a] * r
            for b in range(a, 6):
                H[a, b] += J[a] * J[b]
        kept += 1
    return kept


def both_sides(
    const double[:, ::1] corner, found_l, const double[:, ::1] centre_l, const double[:, ::1] axis_l,
    const double[:, ::1] surf, found_p, const double[:, ::1] centre_p, const double[:, ::1] axis_p,
    const double[::1] sqrt_range, const double[:, :] R, const double[:] t, double gate_l, double gate_p,
):
    """``_normal_equations`` in one compiled call: corner rows, then surface rows."""
    cdef const unsigned char[::1] fl = found_l.view(np.uint8)
    cdef const unsigned char[::1] fp = found_p.view(np.uint8)
    H_a, g_a = np.zeros((6, 6)), np.zeros(6)
    d_corner_a = np.full(int(np.count_nonzero(found_l)), np.nan)
    d_surf_a = np.full(int(np.count_nonzero(found_p)), np.nan)
    cdef double[:, ::1] H = H_a
    cdef double[::1] g = g_a
    cdef double[::1] d_corner = d_corner_a
    cdef double[::1] d_surf = d_surf_a
    cdef int64_t n_corner, n_surf, a, b
    with nogil:
        n_corner = _accumulate(corner, fl, centre_l, axis_l, R, t, sqrt_range, True, H, g, gate_l, d_corner)
        n_surf = _accumulate(surf, fp, centre_p, axis_p, R, t, sqrt_range, False, H, g, gate_p, d_surf)
        for a in range(6):  # the lower triangle from the upper
            for b in range(a + 1, 6):
                H[b, a] = H[a, b]
    return H_a, g_a, n_corner, n_surf, d_corner_a, d_surf_a


def sqrt_ranges(const double[:, ::1] xyz):
    """sqrt of each point's range (at least 1e-3): the surface rows' weight scale."""
    out_a = np.empty(xyz.shape[0])
    cdef double[::1] out = out_a
    cdef int64_t i
    cdef double r
    with nogil:
        for i in range(xyz.shape[0]):
            r = sqrt(xyz[i, 0] * xyz[i, 0] + xyz[i, 1] * xyz[i, 1] + xyz[i, 2] * xyz[i, 2])
            out[i] = sqrt(r if r > 1e-6 else 1e-6)
    return out_a
