"""2D scan matching: point-to-line ICP against a reference cloud with normals.

The reference gets a normal per point from its neighbours (PCA of the k nearest); points on
no line (corners, clutter) keep no normal and are not matched against. Gauss-Newton on the
point-to-line distances with Huber weights; correspondences are searched again every
iteration, within ``max_dist_m``. A direction the scan does not constrain (a corridor's axis)
keeps its guess: the update is projected onto the well-conditioned directions, as LIO-SAM
does with its degeneracy check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import small_gicp
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from lio.slam2d import pose2

NORMAL_NEIGHBOURS = 6
LINE_RATIO = 0.1  # smallest / largest eigenvalue of the neighbours' scatter: a line, not a blob
HUBER_M = 0.02
POINT_SIGMA_M = 0.02  # one scan point's residual, for weighing a prior against the scan (``match``)
DEGENERACY_EIGEN = 10.0  # eigenvalue of J^T J (points * m^2 units) below which a direction is unconstrained


@dataclass
class MatchResult:
    T_map_laser: np.ndarray  # (3,)
    rmse_m: float  # over the matched points
    overlap: float  # fraction of scan points with a correspondence
    matched: int
    iterations: int
    degenerate: bool


def line_normals(points_xy: np.ndarray, viewpoint_xy) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (N, 2) of one scan's points from their neighbours (PCA of the k nearest),
    turned towards ``viewpoint_xy`` (the laser), and a mask of the points that lie on a line.

    Computed per scan, so the two faces of a thin wall, seen from either side, never share a
    neighbourhood; the normal's side says which face a point is on."""
    n = len(points_xy)
    if n < 3:
        return np.zeros((n, 2)), np.zeros(n, dtype=bool)
    k = min(NORMAL_NEIGHBOURS, n)
    _, nbr = cKDTree(points_xy).query(points_xy, k=k)
    local = points_xy[nbr] - points_xy[nbr].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", local, local) / k
    eigval, eigvec = np.linalg.eigh(cov)  # ascending
    normals = eigvec[:, :, 0]
    flip = np.einsum("ij,ij->i", normals, np.asarray(viewpoint_xy) - points_xy) < 0
    normals[flip] *= -1.0
    good = (eigval[:, 0] <= LINE_RATIO * eigval[:, 1]) & (eigval[:, 1] > 0)
    return normals, good


class LineMap:
    """A reference cloud in the map frame: points on lines, their normals (towards the laser
    that saw them) and a KD-tree. The tree is small_gicp's, of the points at z = 0: its
    nearest-neighbour search is exact, as scipy's cKDTree, and answers a scan's ~180 queries
    in about a third of cKDTree's time, which was a third of a 2D run."""

    def __init__(self, points_xy: np.ndarray, normals: np.ndarray):
        self.points = np.asarray(points_xy, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        self.tree = small_gicp.KdTree(_xyz(self.points), num_threads=1) if len(self.points) else None

    def __len__(self) -> int:
        return len(self.points)


def match(
    scan_xy: np.ndarray,
    ref: LineMap,
    T_guess: np.ndarray,
    max_dist_m: float,
    max_iterations: int = 30,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> MatchResult:
    """The laser pose in the map that lays ``scan_xy`` (laser frame, (N, 2)) onto ``ref``.

    ``prior`` (T_prior (3,), information (3,)): the motion's own estimate of the pose (the
    wheels), weighed against the scan in the normal equations (information in units of one
    point's residual: (point sigma / prior sigma)^2 per axis) instead of keeping the guess
    along the directions the scan leaves free."""
    T = np.asarray(T_guess, dtype=np.float64).copy()
    n = len(scan_xy)
    if ref.tree is None or n == 0:
        return MatchResult(T, np.inf, 0.0, 0, 0, True)
    degenerate = False
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - the count is reported
        world = pose2.transform(T, scan_xy)
        ok, idx = _associate(ref, world, T, max_dist_m)
        if ok.sum() < 3:
            return MatchResult(T, np.inf, float(ok.mean()), int(ok.sum()), it, True)
        p, q, nrm = world[ok], ref.points[idx[ok]], ref.normals[idx[ok]]
        r = np.einsum("ij,ij->i", nrm, p - q)
        # d(R p + t)/d(yaw) = (-(p_y - t_y), p_x - t_x) for the point already rotated
        lever = p - T[:2]
        J = np.column_stack([nrm[:, 0], nrm[:, 1], nrm[:, 1] * lever[:, 0] - nrm[:, 0] * lever[:, 1]])
        w = np.where(np.abs(r) <= HUBER_M, 1.0, HUBER_M / np.maximum(np.abs(r), 1e-12))
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        eigval, eigvec = np.linalg.eigh(H)
        keep = eigval > DEGENERACY_EIGEN
        degenerate = not keep.all()
        if prior is not None:
            # The prior's rows join the normal equations; a direction neither constrains keeps
            # the current pose, as without one.
            T_prior, information = prior
            e = np.array([T[0] - T_prior[0], T[1] - T_prior[1], float(pose2.wrap(T[2] - T_prior[2]))])
            H, g = H + np.diag(information), g + information * e
            eigval, eigvec = np.linalg.eigh(H)
            keep = eigval > DEGENERACY_EIGEN
        step = -(eigvec[:, keep] @ ((eigvec[:, keep].T @ g) / eigval[keep]))
        T = np.array([T[0] + step[0], T[1] + step[1], float(pose2.wrap(T[2] + step[2]))])
        if np.hypot(step[0], step[1]) < 1e-4 and abs(step[2]) < 1e-5:
            break
    world = pose2.transform(T, scan_xy)
    ok, idx = _associate(ref, world, T, max_dist_m)
    if not ok.any():
        return MatchResult(T, np.inf, 0.0, 0, it, degenerate)
    r = np.einsum("ij,ij->i", ref.normals[idx[ok]], world[ok] - ref.points[idx[ok]])
    return MatchResult(T, float(np.sqrt(np.mean(r * r))), float(ok.mean()), int(ok.sum()), it, degenerate)


def _xyz(points_xy: np.ndarray) -> np.ndarray:
    return np.column_stack([points_xy, np.zeros(len(points_xy))])


def _associate(ref: LineMap, world: np.ndarray, T_map_laser: np.ndarray, max_dist_m: float):
    """Nearest reference point within ``max_dist_m`` whose face is turned towards the laser.
    The bound is cKDTree's distance_upper_bound to the bit: the squared distance, strictly below
    the squared bound."""
    idx, _ = ref.tree.batch_nearest_neighbor_search(_xyz(world), num_threads=1)
    idx = np.asarray(idx, dtype=np.int64)
    ok = ((world - ref.points[idx]) ** 2).sum(axis=1) < max_dist_m * max_dist_m
    idx = np.where(ok, idx, 0)
    facing = np.einsum("ij,ij->i", ref.normals[idx], T_map_laser[:2] - world) > 0.0
    return ok & facing, idx


def scan_points(ranges: np.ndarray, angles: np.ndarray, range_min: float, max_range: float):
    """Valid beams (range_min < r < max_range) as (N, 2) points in the laser frame."""
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    ok = (r > range_min) & (r < max_range)  # NaN and +-inf fail both
    return np.column_stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])])


def thin_index(points_xy: np.ndarray, cell_m: float) -> np.ndarray:
    """Indices of one point per ``cell_m`` square (the first in order), so a map's density stays bounded."""
    if len(points_xy) == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(points_xy / cell_m).astype(np.int64)
    flat = (keys[:, 0] - keys[:, 0].min()) * (int(keys[:, 1].max() - keys[:, 1].min()) + 1) + (
        keys[:, 1] - keys[:, 1].min()
    )
    _, first = np.unique(flat, return_index=True)
    return np.sort(first)


def correlative_search(
    scan_xy: np.ndarray,
    ref_xy: np.ndarray,
    T_guess: np.ndarray,
    window_m: float,
    window_rad: float,
    step_m: float = 0.05,
    step_rad: float = np.deg2rad(1.0),
    sigma_m: float = 0.05,
) -> np.ndarray:
    """The laser pose within ``window_m`` and ``window_rad`` of ``T_guess`` at which ``scan_xy``
    (laser frame) lies best on ``ref_xy`` (map frame), searched exhaustively on a grid (a
    correlative matcher: its basin is the whole window, where ICP's is the correspondence
    distance). Score: mean of exp(-d^2 / 2 sigma^2) over the points, d the distance to the
    nearest reference point, from a distance field of ``step_m`` cells."""
    margin = window_m + 1.0
    lo = ref_xy.min(axis=0) - margin
    shape = np.ceil((ref_xy.max(axis=0) + margin - lo) / step_m).astype(int) + 1
    occupied = np.ones(shape, dtype=bool)
    cells = np.floor((ref_xy - lo) / step_m).astype(int)
    occupied[cells[:, 0], cells[:, 1]] = False
    likelihood = np.exp(-0.5 * (distance_transform_edt(occupied) * step_m / sigma_m) ** 2)
    offsets = np.arange(-window_m, window_m + 0.5 * step_m, step_m)
    tx, ty = np.meshgrid(offsets, offsets, indexing="ij")
    best, best_score = np.asarray(T_guess, dtype=np.float64).copy(), -1.0
    for dyaw in np.arange(-window_rad, window_rad + 0.5 * step_rad, step_rad):
        yaw = T_guess[2] + dyaw
        c, s = np.cos(yaw), np.sin(yaw)
        world = scan_xy @ np.array([[c, s], [-s, c]]) + T_guess[:2]  # rotated, at the guess's position
        ix = np.floor((world[None, :, 0] + tx.reshape(-1, 1) - lo[0]) / step_m).astype(int)
        iy = np.floor((world[None, :, 1] + ty.reshape(-1, 1) - lo[1]) / step_m).astype(int)
        inside = (ix >= 0) & (ix < shape[0]) & (iy >= 0) & (iy < shape[1])
        score = np.where(inside, likelihood[np.clip(ix, 0, shape[0] - 1), np.clip(iy, 0, shape[1] - 1)], 0.0)
        score = score.mean(axis=1)
        k = int(np.argmax(score))
        if score[k] > best_score:
            best_score = float(score[k])
            best = np.array([T_guess[0] + tx.flat[k], T_guess[1] + ty.flat[k], float(pose2.wrap(yaw))])
    return best
