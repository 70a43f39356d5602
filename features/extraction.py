"""LOAM edge and planar features, as LIO-SAM's featureExtraction.

The ordered cloud (ring by ring, columns ascending) is walked as one sequence, like LIO-SAM:
  1. curvature c_i = (Σ_{k=±1..±5} r_{i+k} − 10 r_i)², ranges in metres;
  2. points that are unreliable are marked picked beforehand: the far side of a depth jump
     (occluded — it changes as the sensor moves) and points whose both neighbours differ by
     more than 2 % of the range (beam nearly parallel to the surface);
  3. each ring (minus its 5 first and last points) is cut into 6 regions so features spread
     around the sweep; in each, up to 20 unpicked points of highest curvature above
     edge_threshold become edges, then unpicked points below surf_threshold are marked flat;
     each pick suppresses its ±5 neighbours unless a >10-column gap separates them;
  4. every point of a region that is not an edge goes to the surface cloud (not only the flat
     ones), voxelised ring by ring at surf_leaf_m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lio.features.projection import OrganizedCloud
from lio.features.voxel import voxel_downsample
from lio.io.records import CloudInfo
from lio.runtime.jit import njit

if TYPE_CHECKING:
    from lio.config import Features as FeaturesConfig
    from lio.config import Mapping as MappingConfig

HALF_WINDOW = 5  # neighbours each side for curvature and suppression
OCCLUSION_DEPTH_M = 0.3
OCCLUSION_MAX_COLUMN_GAP = 10  # neighbours further apart than this are not compared
SUPPRESS_MAX_COLUMN_GAP = 10
PARALLEL_BEAM_RATIO = 0.02


@dataclass
class Features:
    corner_xyz: np.ndarray  # (Nc,3) float32, deskewed LiDAR frame
    corner_intensity: np.ndarray  # (Nc,) float32
    surf_xyz: np.ndarray  # (Ns,3) float32, voxelised
    surf_intensity: np.ndarray  # (Ns,) float32


def curvature(range_m: np.ndarray) -> np.ndarray:
    """LOAM range curvature along the ordered cloud; 0 where the ±5 window does not fit."""
    r = range_m.astype(np.float64)
    n = len(r)
    out = np.zeros(n)
    if n <= 2 * HALF_WINDOW:
        return out
    c = np.concatenate([[0.0], np.cumsum(r)])
    i = np.arange(HALF_WINDOW, n - HALF_WINDOW)
    window = c[i + HALF_WINDOW + 1] - c[i - HALF_WINDOW]  # includes r_i itself
    out[i] = (window - (2 * HALF_WINDOW + 1) * r[i]) ** 2
    return out


def unreliable_mask(range_m: np.ndarray, column: np.ndarray) -> np.ndarray:
    """Occluded and parallel-beam points (LIO-SAM's markOccludedPoints), as a bool mask."""
    r = range_m.astype(np.float64)
    n = len(r)
    picked = np.zeros(n, dtype=bool)
    i = np.arange(HALF_WINDOW, n - HALF_WINDOW - 1)
    if len(i) == 0:
        return picked
    d1, d2 = r[i], r[i + 1]
    close = np.abs(column[i + 1].astype(np.int64) - column[i]) < OCCLUSION_MAX_COLUMN_GAP
    # The far side of a jump is hidden behind the near object from nearby viewpoints.
    far_before = i[close & (d1 - d2 > OCCLUSION_DEPTH_M)]
    far_after = i[close & ~(d1 - d2 > OCCLUSION_DEPTH_M) & (d2 - d1 > OCCLUSION_DEPTH_M)]
    for k in range(HALF_WINDOW + 1):
        picked[far_before - k] = True
        picked[far_after + 1 + k] = True
    diff_prev = np.abs(r[i - 1] - d1)
    diff_next = np.abs(d2 - d1)
    picked[i[(diff_prev > PARALLEL_BEAM_RATIO * d1) & (diff_next > PARALLEL_BEAM_RATIO * d1)]] = True
    return picked


def _trunc_div(a: np.ndarray, b: int) -> np.ndarray:
    """C integer division (toward zero), as LIO-SAM's region bounds use it."""
    return np.sign(a) * (np.abs(a) // b)


def _regions(cloud: OrganizedCloud, regions: int) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive [sp, ep] bounds of each ring's sub-regions, in cloud order."""
    # Skip 5 points at each ring end, whose curvature window reaches into the next ring.
    # LIO-SAM's startRingIndex is one lower (count - 1 + 5): its first point's window holds
    # the previous ring's last point, which makes false edges on flat ground; not copied.
    s = cloud.ring_start.astype(np.int64) + HALF_WINDOW
    e = cloud.ring_end.astype(np.int64) - 1 - HALF_WINDOW
    j = np.arange(regions)
    sp = _trunc_div(s[:, None] * (regions - j) + e[:, None] * j, regions).ravel()
    ep = (_trunc_div(s[:, None] * (regions - 1 - j) + e[:, None] * (j + 1), regions) - 1).ravel()
    valid = sp < ep
    return sp[valid], ep[valid]


@njit(cache=True, nogil=True)
def _suppress(ind, picked, column):
    n = len(picked)
    for k in range(1, HALF_WINDOW + 1):
        if ind + k >= n or abs(column[ind + k] - column[ind + k - 1]) > SUPPRESS_MAX_COLUMN_GAP:
            break
        picked[ind + k] = True
    for k in range(1, HALF_WINDOW + 1):
        if ind - k < 0 or abs(column[ind - k] - column[ind - k + 1]) > SUPPRESS_MAX_COLUMN_GAP:
            break
        picked[ind - k] = True


@njit(cache=True, nogil=True, inline="always")
def _precedes(q, p, curv, ep):  # pragma: no cover - compiled
    """q comes before p in a region's flat pass (ascending curvature, ties in cloud order; the
    region's last point ``ep`` last of all)."""
    if q == ep:
        return False
    if p == ep:
        return True
    return curv[q] < curv[p] or (curv[q] == curv[p] and q < p)


@njit(cache=True, nogil=True)
def _becomes_flat(p, sp, ep, curv, picked, column, surf_threshold, state):  # pragma: no cover
    """Whether region [sp, ep]'s flat pass (LIO-SAM's, ``_select``'s second loop) makes ``p``
    a flat. A point becomes flat when it is below the threshold, not picked before the pass,
    and no flat before it in the pass covers it (±HALF_WINDOW, no column gap): decided from the
    flatter neighbours only, depth first. ``state`` (-1 unknown, 0 no, 1 yes) is the memo."""
    stack = [p]
    while len(stack) > 0:
        x = stack[-1]
        if state[x] >= 0:
            stack.pop()
            continue
        if picked[x] or not curv[x] < surf_threshold:
            state[x] = 0
            stack.pop()
            continue
        result, pending = 1, False
        for side in (1, -1):
            for k in range(1, HALF_WINDOW + 1):
                q = x + side * k
                if q < sp or q > ep or abs(column[q] - column[q - side]) > SUPPRESS_MAX_COLUMN_GAP:
                    break
                if not _precedes(q, x, curv, ep):
                    continue
                if state[q] < 0:
                    stack.append(q)
                    pending = True
                    break
                if state[q] == 1:
                    result = 0
                    break
            if pending or result == 0:
                break
        if not pending:
            state[x] = result
            stack.pop()
    return state[p] == 1


@njit(cache=True, nogil=True)
def _select(sp, ep, curv, picked, column, edge_threshold, surf_threshold, max_edges):  # pragma: no cover
    """LIO-SAM's pick, region after region; label 1 = edge, 0 = other.

    Per region [sp, ep], in the order of LIO-SAM's sort (curvature ascending on [sp, ep), ties
    in cloud order, ``ep`` last): up to ``max_edges`` unpicked points above
    ``edge_threshold``, highest first, become edges and suppress their ±HALF_WINDOW
    neighbours; then the flattest unpicked points below ``surf_threshold`` are picked and
    suppress theirs. Every region point that is not an edge is a surface point, so the flat
    pass matters only through what it suppresses in the next region (its edges): only the
    flats within HALF_WINDOW of ``ep`` are worked out (``_becomes_flat``), and only the edge
    candidates are sorted. The labels are those of the whole sort, point for point."""
    label = np.zeros(len(curv), dtype=np.int8)
    state = np.full(len(curv), -1, dtype=np.int8)
    candidates = np.empty(len(curv), dtype=np.int64)
    for s in range(len(sp)):
        lo, hi = sp[s], ep[s]
        n_edges = 0
        n_cand = 0
        for i in range(lo, hi):
            if curv[i] > edge_threshold:
                candidates[n_cand] = i
                n_cand += 1
        by_curv = np.argsort(curv[candidates[:n_cand]], kind="mergesort")
        for k in range(n_cand, -1, -1):  # highest curvature first; ep leads (last in the sort)
            ind = hi if k == n_cand else candidates[by_curv[k]]
            if not picked[ind] and curv[ind] > edge_threshold:
                n_edges += 1
                if n_edges > max_edges:
                    break
                label[ind] = 1
                picked[ind] = True
                _suppress(ind, picked, column)
        first = max(lo, hi - HALF_WINDOW + 1)
        flat = np.zeros(hi - first + 1, dtype=np.bool_)
        for p in range(first, hi + 1):
            flat[p - first] = _becomes_flat(p, lo, hi, curv, picked, column, surf_threshold, state)
        for p in range(first, hi + 1):
            if flat[p - first]:
                picked[p] = True
                _suppress(p, picked, column)
    return label


@dataclass
class Selection:
    """Which points of an organised cloud are features: LOAM's choice depends on the ranges and
    columns only, so it is made before deskew (and can be made while another scan is matched)."""

    corner: np.ndarray  # (Nc,) int64 indices into the cloud: edges
    surf: np.ndarray  # (Ns,) int64: every other region point, in region order


def select_features(
    cloud: OrganizedCloud,
    *,
    edge_threshold: float = 1.0,
    surf_threshold: float = 0.1,
    max_edges_per_region: int = 20,
    regions: int = 6,
) -> Selection:
    """LIO-SAM's edge and surface choice on one organised scan (its raw ranges)."""
    sp, ep = _regions(cloud, regions)
    label, members = _label_points(
        cloud.range_m,
        cloud.column.astype(np.int64),
        sp,
        ep,
        float(edge_threshold),
        float(surf_threshold),
        int(max_edges_per_region),
    )
    return Selection(np.flatnonzero(label == 1), members[label[members] <= 0])


def extract_features(
    cloud: OrganizedCloud,
    *,
    edge_threshold: float = 1.0,
    surf_threshold: float = 0.1,
    surf_leaf_m: float = 0.4,
    max_edges_per_region: int = 20,
    regions: int = 6,
    selection: Selection | None = None,
) -> Features:
    """Corner (edge) and surface features of one organised, deskewed scan.

    Thresholds are on the LOAM range curvature (m²); surf_leaf_m is LIO-SAM's
    odometrySurfLeafSize. The surface cloud is voxelised per ring, like LIO-SAM. ``selection``:
    the cloud's ``select_features``, when it was made already.
    """
    if selection is None:
        selection = select_features(
            cloud,
            edge_threshold=edge_threshold,
            surf_threshold=surf_threshold,
            max_edges_per_region=max_edges_per_region,
            regions=regions,
        )
    corner, surf = selection.corner, selection.surf
    surf_xyz, surf_intensity = voxel_downsample(cloud.xyz, cloud.intensity, surf_leaf_m, groups=cloud.ring, rows=surf)
    return Features(
        corner_xyz=cloud.xyz[corner].astype(np.float32, copy=False),
        corner_intensity=cloud.intensity[corner].astype(np.float32, copy=False),
        surf_xyz=surf_xyz.astype(np.float32, copy=False),
        surf_intensity=surf_intensity.astype(np.float32, copy=False),
    )


@njit(cache=True, nogil=True)
def _label_points(range_m, column, sp, ep, edge_threshold, surf_threshold, max_edges):  # pragma: no cover
    """curvature, unreliable_mask and the per-region pick (``_select``) in one compiled pass;
    returns the labels (1 edge, 0 other) and the region members, region after region."""
    n = range_m.shape[0]
    r = range_m.astype(np.float64)
    curv = np.zeros(n)
    if n > 2 * HALF_WINDOW:
        c = np.zeros(n + 1)
        for i in range(n):
            c[i + 1] = c[i] + r[i]
        for i in range(HALF_WINDOW, n - HALF_WINDOW):
            window = c[i + HALF_WINDOW + 1] - c[i - HALF_WINDOW]  # includes r_i itself
            curv[i] = (window - (2 * HALF_WINDOW + 1) * r[i]) ** 2
    picked = np.zeros(n, dtype=np.bool_)
    for i in range(HALF_WINDOW, n - HALF_WINDOW - 1):
        d1, d2 = r[i], r[i + 1]
        if abs(column[i + 1] - column[i]) < OCCLUSION_MAX_COLUMN_GAP:
            # The far side of a jump is hidden behind the near object from nearby viewpoints.
            if d1 - d2 > OCCLUSION_DEPTH_M:
                for k in range(HALF_WINDOW + 1):
                    picked[i - k] = True
            elif d2 - d1 > OCCLUSION_DEPTH_M:
                for k in range(HALF_WINDOW + 1):
                    picked[i + 1 + k] = True
    for i in range(HALF_WINDOW, n - HALF_WINDOW - 1):
        d1 = r[i]
        if abs(r[i - 1] - d1) > PARALLEL_BEAM_RATIO * d1 and abs(r[i + 1] - d1) > PARALLEL_BEAM_RATIO * d1:
            picked[i] = True
    n_regions = sp.shape[0]
    seg_offsets = np.zeros(n_regions + 1, dtype=np.int64)
    for s in range(n_regions):
        seg_offsets[s + 1] = seg_offsets[s] + ep[s] - sp[s] + 1
    members = np.empty(seg_offsets[n_regions], dtype=np.int64)
    for s in range(n_regions):
        for k in range(ep[s] - sp[s] + 1):
            members[seg_offsets[s] + k] = sp[s] + k
    label = _select(sp, ep, curv, picked, column, edge_threshold, surf_threshold, max_edges)
    return label, members


def selection(cloud: OrganizedCloud, features_cfg: FeaturesConfig) -> Selection:
    """The stage's feature choice with the config's thresholds."""
    return select_features(
        cloud, edge_threshold=features_cfg.edge_threshold, surf_threshold=features_cfg.surf_threshold
    )


def cloud_info(
    stamp_ns: int,
    cloud: OrganizedCloud,
    features_cfg: FeaturesConfig,
    mapping_cfg: MappingConfig,
    chosen: Selection | None = None,
) -> CloudInfo:
    """The feature-extraction stage: LOAM features of a deskewed cloud, voxelised at LIO-SAM's
    mapping leaf sizes (mappingCornerLeafSize, mappingSurfLeafSize), as scan-to-map uses them.
    ``chosen``: the cloud's ``selection``, when it was made already (before deskew)."""
    feats = extract_features(
        cloud,
        surf_leaf_m=features_cfg.odometry_surf_leaf_m,
        selection=chosen if chosen is not None else selection(cloud, features_cfg),
    )
    corner, corner_i = voxel_downsample(feats.corner_xyz, feats.corner_intensity, mapping_cfg.corner_leaf_m)
    surf, surf_i = voxel_downsample(feats.surf_xyz, feats.surf_intensity, mapping_cfg.surf_leaf_m)
    return CloudInfo(int(stamp_ns), cloud, corner, corner_i, surf, surf_i)
