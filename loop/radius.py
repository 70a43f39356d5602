"""LIO-SAM's loop candidate by distance (detectLoopClosureDistance).

The candidate is the keyframe nearest to the query's estimated position, within
historyKeyframeSearchRadius, that is older than historyKeyframeSearchTimeDiff. It relies on
the current estimate: once drift exceeds the radius the revisit is missed (Scan Context
does not have that limit).
"""

from __future__ import annotations

import numpy as np


def radius_candidates(
    positions: np.ndarray,
    stamps_s: np.ndarray,
    query_index: int,
    search_radius_m: float = 15.0,
    time_diff_s: float = 30.0,
) -> list[int]:
    """[index] of the closest keyframe within search_radius_m older than time_diff_s, or []."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    stamps_s = np.asarray(stamps_s, dtype=np.float64)
    if positions.shape[0] != stamps_s.shape[0]:
        raise ValueError(f"positions has {positions.shape[0]} rows but stamps_s has {stamps_s.shape[0]}")
    # Only keyframes before the query exist when LIO-SAM searches, so later ones are ignored.
    older = np.flatnonzero(stamps_s[:query_index] < stamps_s[query_index] - time_diff_s)
    if older.size == 0:
        return []
    from scipy.spatial import cKDTree  # here: runs without loops never load scipy.spatial

    tree = cKDTree(positions[older])
    distance_m, nearest = tree.query(positions[query_index], k=1, distance_upper_bound=search_radius_m)
    if not np.isfinite(distance_m):
        return []
    return [int(older[nearest])]
