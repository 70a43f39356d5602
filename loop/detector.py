"""Loop candidates from LIO-SAM's radius search, Scan Context, or both.

Usage by the pipeline: ``add_keyframe`` for every new keyframe (Scan Context needs every
descriptor), ``find_candidates`` at loopClosureFrequency (bag time), then for each candidate
``initial_correction`` → ``loop.icp.verify_loop`` → ``mark_closed`` when accepted. As in
LIO-SAM, a keyframe closes at most one loop and a closed pair is never proposed again.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from lio.config import Loop
from lio.loop.icp import LoopVerification, scan_context_initial_correction
from lio.loop.radius import radius_candidates
from lio.loop.scan_context import ScanContextDatabase

Method = Literal["radius", "scancontext"]


@dataclass(frozen=True)
class LoopCandidate:
    query: int  # current keyframe index
    match: int  # earlier keyframe index
    method: Method
    score: float  # Scan Context distance, or metric distance (m) for radius
    yaw_guess_rad: float  # Scan Context yaw (p_match ≈ Rz(yaw) p_query); 0 for radius
    t_query_s: float  # bag time of the query keyframe


@dataclass
class LoopRecord:
    """One verified candidate, for the run report."""

    query: int
    match: int
    method: Method
    score: float
    fitness_score: float
    rmse: float
    overlap: float
    accepted: bool
    reason: str
    t_query_s: float
    query_time_s: float  # wall time of the candidate search
    verify_time_s: float = 0.0  # wall time of the ICP verification

    @classmethod
    def from_verification(cls, cand: LoopCandidate, ver: LoopVerification, query_time_s: float) -> LoopRecord:
        return cls(
            cand.query,
            cand.match,
            cand.method,
            cand.score,
            ver.fitness_score,
            ver.inlier_rmse_m,
            ver.overlap,
            ver.accepted,
            ver.reason,
            cand.t_query_s,
            query_time_s,
            ver.time_s,
        )


class LoopDetector:
    def __init__(self, loop_cfg: Loop):
        self.cfg = loop_cfg
        self.scan_context = ScanContextDatabase(loop_cfg.scan_context)
        self._closed_pairs: set[tuple[int, int]] = set()
        self._closed_queries: set[int] = set()
        self.last_query_time_s = 0.0

    @property
    def uses_scan_context(self) -> bool:
        return self.cfg.enable and self.cfg.method in ("scancontext", "both")

    def add_keyframe(self, keyframe_index: int, xyz_lidar: np.ndarray) -> None:
        """Store a keyframe's Scan Context (LiDAR-frame points); a no-op when SC is unused."""
        if self.uses_scan_context and keyframe_index not in self.scan_context:
            self.scan_context.add(keyframe_index, xyz_lidar)

    def mark_closed(self, query: int, match: int) -> None:
        self._closed_pairs.add((query, match))
        self._closed_queries.add(query)

    def find_candidates(self, keyframe_index: int, positions: np.ndarray, stamps_s: np.ndarray) -> list[LoopCandidate]:
        """Candidates for keyframe_index, radius first, then Scan Context best first.

        positions (N,3) are the keyframes' current map-frame estimates, stamps_s (N,) their bag
        times; the keyframe's scan went to add_keyframe first (for Scan Context).
        """
        t0 = time.perf_counter()
        out: list[LoopCandidate] = []
        if self.cfg.enable and keyframe_index not in self._closed_queries:
            t_query_s = float(stamps_s[keyframe_index])
            if self.cfg.method in ("radius", "both"):
                for match in radius_candidates(
                    positions, stamps_s, keyframe_index, self.cfg.search_radius_m, self.cfg.time_diff_s
                ):
                    dist_m = float(np.linalg.norm(np.asarray(positions[match]) - np.asarray(positions[keyframe_index])))
                    out.append(LoopCandidate(keyframe_index, match, "radius", dist_m, 0.0, t_query_s))
            if self.uses_scan_context and keyframe_index in self.scan_context:
                for c in self.scan_context.query(keyframe_index):
                    out.append(LoopCandidate(keyframe_index, c.index, "scancontext", c.distance, c.yaw_rad, t_query_s))
        seen: set[tuple[int, int]] = set()
        unique = []
        for cand in out:
            pair = (cand.query, cand.match)
            if pair not in seen and pair not in self._closed_pairs:
                seen.add(pair)
                unique.append(cand)
        self.last_query_time_s = time.perf_counter() - t0
        return unique

    @staticmethod
    def initial_correction(cand: LoopCandidate, T_map_curr: np.ndarray, T_map_match: np.ndarray) -> np.ndarray:
        """Map-frame initial correction for verify_loop: identity for radius, the SC yaw guess otherwise."""
        if cand.method == "radius":
            return np.eye(4)
        return scan_context_initial_correction(T_map_curr, T_map_match, cand.yaw_guess_rad)
