"""Scan Context place recognition (Kim & Kim, IROS 2018), with SC-LIO-SAM's constants.

A scan becomes a polar grid, rings (range) × sectors (azimuth), each bin holding the highest
point. A revisit from another heading is the same grid with its columns rolled, so the
column shift that best aligns two grids is their relative yaw.

Shift and yaw convention (tested): with ``distance, shift = scan_context_distance(query,
candidate)``, ``np.roll(query, shift, axis=1)`` is aligned with ``candidate``, and
``yaw = shift_to_yaw(shift, num_sectors)`` is the rotation about z that maps the query scan's
points into the candidate LiDAR frame: ``p_candidate ≈ Rz(yaw) @ p_query`` (same place).
A point at azimuth θ in the query frame sits at θ + yaw in the candidate frame, hence one
column further per sector of yaw.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from lio.config import ScanContext

# Columns whose norm is below this are empty (no point in any ring of that sector).
_EMPTY_COLUMN = 1e-9


def make_scan_context(
    xyz_lidar: np.ndarray,
    num_rings: int = 20,
    num_sectors: int = 60,
    max_range_m: float = 80.0,
    sensor_height_m: float = 2.0,
) -> np.ndarray:
    """(num_rings, num_sectors) grid of max point height (z + sensor_height_m); empty bins 0."""
    xyz = np.asarray(xyz_lidar, dtype=np.float64).reshape(-1, 3)
    range_xy_m = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = (range_xy_m > 0.0) & (range_xy_m < max_range_m)
    xyz, range_xy_m = xyz[keep], range_xy_m[keep]
    azimuth_rad = np.mod(np.arctan2(xyz[:, 1], xyz[:, 0]), 2.0 * np.pi)
    ring = np.minimum((range_xy_m / max_range_m * num_rings).astype(np.int64), num_rings - 1)
    sector = np.minimum((azimuth_rad / (2.0 * np.pi) * num_sectors).astype(np.int64), num_sectors - 1)
    # Heights below the ground reference (negative after the lift) count as empty, as in SC.
    height_m = np.maximum(xyz[:, 2] + sensor_height_m, 0.0)
    desc = np.zeros(num_rings * num_sectors)
    np.maximum.at(desc, ring * num_sectors + sector, height_m)
    return desc.reshape(num_rings, num_sectors)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """Per-ring mean, (num_rings,): unchanged by a yaw rotation, so it indexes the KD-tree."""
    return desc.mean(axis=1)


def sector_key(desc: np.ndarray) -> np.ndarray:
    """Per-sector mean, (num_sectors,): a 1-D profile whose circular alignment gives a coarse shift."""
    return desc.mean(axis=0)


def shift_to_yaw(shift: int, num_sectors: int) -> float:
    """Yaw (rad, wrapped to (-π, π]) with p_candidate ≈ Rz(yaw) @ p_query for a column shift."""
    yaw = 2.0 * np.pi * shift / num_sectors
    return float(np.pi - np.mod(np.pi - yaw, 2.0 * np.pi))


def _coarse_shift(key_query: np.ndarray, key_candidate: np.ndarray) -> int:
    """Shift s minimising |roll(key_query, s) - key_candidate| over all circular shifts."""
    n = key_query.size
    cols = (np.arange(n)[None, :] - np.arange(n)[:, None]) % n  # row s: roll by s
    errors = np.linalg.norm(key_query[cols] - key_candidate[None, :], axis=1)
    return int(np.argmin(errors))


def _distances_for_shifts(query: np.ndarray, candidate: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    """1 - mean cosine similarity of non-empty column pairs, for each shift of the query."""
    num_sectors = query.shape[1]
    cols = (np.arange(num_sectors)[None, :] - shifts[:, None]) % num_sectors  # (S, C)
    rolled = query[:, cols]  # (R, S, C)
    dots = np.einsum("rsc,rc->sc", rolled, candidate)
    norm_q = np.linalg.norm(query, axis=0)[cols]  # (S, C)
    norm_c = np.linalg.norm(candidate, axis=0)[None, :]
    valid = (norm_q > _EMPTY_COLUMN) & (norm_c > _EMPTY_COLUMN)
    cos = np.where(valid, dots / np.where(valid, norm_q * norm_c, 1.0), 0.0)
    count = valid.sum(axis=1)
    mean_cos = np.where(count > 0, cos.sum(axis=1) / np.maximum(count, 1), 0.0)
    return 1.0 - mean_cos


def scan_context_distance(query: np.ndarray, candidate: np.ndarray, search_ratio: float = 0.1) -> tuple[float, int]:
    """(distance in [0, 2], shift in [0, num_sectors)): the best roll of ``query`` onto ``candidate``.

    The sector keys give a coarse shift; only ±search_ratio·num_sectors columns around it are
    then compared in full, as SC-LIO-SAM does, instead of all num_sectors shifts.
    """
    num_sectors = query.shape[1]
    coarse = _coarse_shift(sector_key(query), sector_key(candidate))
    half_window = max(1, int(round(search_ratio * num_sectors)))
    shifts = (coarse + np.arange(-half_window, half_window + 1)) % num_sectors
    distances = _distances_for_shifts(query, candidate, shifts)
    best = int(np.argmin(distances))
    return float(distances[best]), int(shifts[best])


@dataclass(frozen=True)
class Candidate:
    index: int  # keyframe index of the candidate
    distance: float  # Scan Context distance, lower is more similar
    shift: int  # column shift of the query onto the candidate
    yaw_rad: float  # p_candidate ≈ Rz(yaw_rad) @ p_query


class ScanContextDatabase:
    """Scan Contexts of all keyframes and a ring-key KD-tree, rebuilt every few keyframes."""

    def __init__(self, cfg: ScanContext):
        self.cfg = cfg
        self._descs: list[np.ndarray] = []
        self._ring_keys: list[np.ndarray] = []
        self._keyframe_indices: list[int] = []
        self._row_of: dict[int, int] = {}
        self._tree = None  # scipy's cKDTree of the ring keys
        self._tree_rows = np.zeros(0, dtype=np.int64)
        self.query_times_s: list[float] = []

    def __len__(self) -> int:
        return len(self._descs)

    def __contains__(self, keyframe_index: int) -> bool:
        return keyframe_index in self._row_of

    def descriptor(self, keyframe_index: int) -> np.ndarray:
        return self._descs[self._row_of[keyframe_index]]

    def add(self, keyframe_index: int, xyz_lidar: np.ndarray) -> None:
        """Add a keyframe's scan (LiDAR frame); indices must increase."""
        if self._keyframe_indices and keyframe_index <= self._keyframe_indices[-1]:
            raise ValueError(
                f"keyframe {keyframe_index} added after {self._keyframe_indices[-1]}; indices must increase"
            )
        c = self.cfg
        desc = make_scan_context(xyz_lidar, c.num_rings, c.num_sectors, c.max_range_m, c.sensor_height_m)
        self._row_of[keyframe_index] = len(self._descs)
        self._descs.append(desc)
        self._ring_keys.append(ring_key(desc))
        self._keyframe_indices.append(keyframe_index)
        if len(self._descs) % c.tree_rebuild_every == 0:
            self._rebuild_tree()

    def _rebuild_tree(self) -> None:
        # Only keyframes old enough to ever be searched enter the tree (SC-LIO-SAM's exclusion).
        newest = self._keyframe_indices[-1]
        rows = np.flatnonzero(np.asarray(self._keyframe_indices) <= newest - self.cfg.exclude_recent)
        self._tree_rows = rows
        from scipy.spatial import cKDTree  # here: runs without loops never load scipy.spatial

        self._tree = cKDTree(np.asarray(self._ring_keys)[rows]) if rows.size else None

    def query(self, keyframe_index: int) -> list[Candidate]:
        """Candidates for an added keyframe with distance ≤ dist_threshold, best first."""
        t0 = time.perf_counter()
        candidates = self._query(keyframe_index)
        self.query_times_s.append(time.perf_counter() - t0)
        return candidates

    def _query(self, keyframe_index: int) -> list[Candidate]:
        c = self.cfg
        if self._tree is None:
            return []
        desc = self.descriptor(keyframe_index)
        k = min(c.num_candidates, self._tree_rows.size)
        _, nearest = self._tree.query(ring_key(desc), k=k)
        out = []
        for tree_pos in np.atleast_1d(nearest):  # num_candidates (≤ 10) full comparisons
            row = int(self._tree_rows[tree_pos])
            index = self._keyframe_indices[row]
            if index > keyframe_index - c.exclude_recent:
                continue
            distance, shift = scan_context_distance(desc, self._descs[row], c.search_ratio)
            if distance <= c.dist_threshold:
                out.append(Candidate(index, distance, shift, shift_to_yaw(shift, c.num_sectors)))
        return sorted(out, key=lambda cand: cand.distance)
