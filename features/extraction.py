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

from lio.features import _extraction
from lio.features.projection import OrganizedCloud
from lio.features.voxel import voxel_downsample
from lio.io.records import CloudInfo

if TYPE_CHECKING:
    from lio.config import Features as FeaturesConfig
    from lio.config import Mapping as MappingConfig

# LOAM's constants, compiled into the pick (features/_extraction.pyx) and shared from there:
# HALF_WINDOW = 5 neighbours each side for curvature and suppression; neighbours more than
# OCCLUSION_MAX_COLUMN_GAP = 10 columns apart are not compared for occlusion (depth jump
# OCCLUSION_DEPTH_M = 0.3), nor suppressed across SUPPRESS_MAX_COLUMN_GAP = 10; a beam nearly
# parallel to the surface differs from both neighbours by PARALLEL_BEAM_RATIO = 2 % of its range.
HALF_WINDOW = _extraction.HALF_WINDOW
OCCLUSION_DEPTH_M = _extraction.OCCLUSION_DEPTH_M
OCCLUSION_MAX_COLUMN_GAP = _extraction.OCCLUSION_MAX_COLUMN_GAP
SUPPRESS_MAX_COLUMN_GAP = _extraction.SUPPRESS_MAX_COLUMN_GAP
PARALLEL_BEAM_RATIO = _extraction.PARALLEL_BEAM_RATIO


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
    label, members = _extraction.label_points(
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
