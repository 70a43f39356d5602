"""Map sharpness without a reference: how crisp the optimised point cloud is.

A map built from well-registered scans puts each surface in one thin layer; drift and bad
registration smear it. Two scores from the map-quality literature (Razlaw et al., 2015,
"Evaluation of registration methods for sparse 3D laser scans"), both lower = sharper:

- mean map entropy: over the scored points q, ½ ln det(2πe Σ(q)), with Σ(q) the covariance
  of the map points within ``radius_m`` of q;
- mean plane variance: over the same points, the smallest eigenvalue of Σ(q), the spread
  across the local plane (m²).

Neighbourhoods come from a scipy KD-tree, capped at ``MAX_NEIGHBOURS`` nearest points within
the radius; points with fewer than ``MIN_NEIGHBOURS`` are not scored. Every ``step``-th point
is scored (at most ``max_points``), so the score is deterministic for a given map.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

RADIUS_M = 0.3  # Razlaw et al.'s neighbourhood radius
MIN_NEIGHBOURS = 6
MAX_NEIGHBOURS = 24
MAX_POINTS = 20000
MIN_EIGENVALUE_M2 = 1e-8  # a perfect plane's zero variance would give an entropy of -inf
SCAN_MAP_LEAF_M = 0.1  # the whole-scan map is voxelised at this leaf, whatever the config's


def scan_map(result, leaf_m: float = SCAN_MAP_LEAF_M) -> np.ndarray:
    """The keyframes' whole deskewed scans (a run's ``saved_scans``) at their optimised poses,
    voxelised at ``leaf_m``: a map whose density the feature and leaf settings do not change."""
    from lio.mapping.keyframes import assemble_map

    idx = sorted(result.saved_scans)
    scans = [result.saved_scans[k] for k in idx]
    xyz, _ = assemble_map(result.keyframe_poses[idx], [s[0] for s in scans], [s[1] for s in scans], leaf_m)
    return xyz


def map_sharpness(xyz: np.ndarray, radius_m: float = RADIUS_M, max_points: int = MAX_POINTS) -> dict:
    """{"mean_map_entropy", "mean_plane_variance_m2", "points_scored"} of a map (N, 3).
    Both scores are None when no point has enough neighbours."""
    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    empty = {"mean_map_entropy": None, "mean_plane_variance_m2": None, "points_scored": 0}
    if len(pts) < MIN_NEIGHBOURS:
        return empty
    step = max(1, -(-len(pts) // max_points))
    query = pts[::step]
    k = min(MAX_NEIGHBOURS, len(pts))
    dist, idx = cKDTree(pts).query(query, k=k, distance_upper_bound=radius_m)
    found = np.isfinite(dist)
    counts = found.sum(axis=1)
    keep = counts >= MIN_NEIGHBOURS
    if not keep.any():
        return empty
    found, counts = found[keep], counts[keep, None]
    nb = pts[np.where(found, idx[keep], 0)]  # (M, k, 3); rows past a point's neighbours are masked
    weight = found[..., None]
    mean = (nb * weight).sum(axis=1) / counts
    centred = (nb - mean[:, None]) * weight
    cov = np.einsum("mki,mkj->mij", centred, centred) / counts[..., None]
    eig = np.maximum(np.linalg.eigvalsh(cov), MIN_EIGENVALUE_M2)
    entropy = 0.5 * np.sum(np.log(2.0 * np.pi * np.e * eig), axis=1)
    return {
        "mean_map_entropy": float(entropy.mean()),
        "mean_plane_variance_m2": float(eig[:, 0].mean()),
        "points_scored": int(keep.sum()),
    }
