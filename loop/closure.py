"""The loop-closure stage (LIO-SAM's loop thread): at loopClosureFrequency, find candidates
for the newest keyframe, verify the best of each method by ICP against the candidate's submap
(in a helper process beside the odometry, lio.runtime.loop_worker), and hand the first accepted one
back as a ``LoopConstraint`` ANSWER_AFTER_CHECKS checks later (that many loop periods of bag
time), while the queries of the checks between are verified.

The detector and the verifier are passed in, so a test (or a user) substitutes either
without reaching into the pipeline. The keyframes come from an object with LIO-SAM's
keyframe store interface: ``len``, ``[k]`` (``T_map_lidar``, ``corner_lidar``,
``surf_lidar``), ``positions()`` and ``stamps_s``.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lio import geometry
from lio.config import Loop
from lio.features.voxel import voxel_downsample
from lio.io.records import LoopConstraint
from lio.loop.detector import LoopCandidate, LoopDetector, LoopRecord
from lio.loop.icp import LOOP_ICP_COARSE_GATE_M, loop_noise_sigmas, relative_loop_pose, verify_in_order, verify_loop

if TYPE_CHECKING:  # the helper is handed in (lio.runtime.processes); the stage never starts one
    from lio.runtime.loop_worker import LoopWorker

log = logging.getLogger("lio")

SCAN_CONTEXT_LEAF_M = 0.5  # voxel of the deskewed scan a Scan Context is made from
LOOP_ICP_ITERATIONS = 30  # per stage of the coarse-to-fine schedule
# A query's answer is taken this many checks after it (1/loopClosureFrequency of bag time each):
# the helper has that long for its ICPs (two candidates ~0.15 s) before the run waits. At one
# check, a run 12x faster than real time gave the helper 0.08 s and waited for most answers.
ANSWER_AFTER_CHECKS = 2


@dataclass
class _Pending:
    """A query whose candidates are being verified."""

    candidates: list[LoopCandidate]
    jobs: list[dict]  # the verifier's arguments, one per candidate
    poses: list[tuple[np.ndarray, np.ndarray]]  # (T_query, T_match) as the query saw them
    query_time_s: float
    handed: bool  # the worker has the jobs
    archive_fd: int | None  # the keyframe archive the jobs' ArchiveRefs point into, in this process


class LoopClosure:
    def __init__(
        self,
        cfg: Loop,
        surf_leaf_m: float,
        bag_start_s: float = 0.0,
        detector: LoopDetector | None = None,
        verifier: Callable = verify_loop,
        worker: LoopWorker | None = None,
        icp_threads: int = 1,
    ) -> None:
        self.cfg = cfg
        self.icp_threads = int(icp_threads)  # for the submap's normals; the answer is the same on any number
        self.surf_leaf_m = surf_leaf_m
        self.bag_start_s = bag_start_s
        self.detector = detector if detector is not None else LoopDetector(cfg)
        self.verifier = verifier
        self.worker = worker  # runs verify_loop beside the odometry; None: the run verifies
        self._pending: deque[_Pending] = deque()  # oldest first
        self.records: list[LoopRecord] = []
        self.queries: list[int] = []
        self.query_times_s: list[float] = []
        self.relative_poses: dict[int, np.ndarray] = {}  # record index -> T_match_query of accepted loops
        self._pending_sc: tuple[int, np.ndarray] | None = None
        self._last_check_s = -np.inf

    def add_keyframe(
        self, index: int, cloud_xyz: np.ndarray, cloud_intensity: np.ndarray, T_map_lidar: np.ndarray
    ) -> None:
        """A new keyframe's deskewed scan, for its Scan Context (levelled by its roll and pitch)."""
        if not (self.cfg.enable and self.detector.uses_scan_context):
            return
        xyz, _ = voxel_downsample(np.asarray(cloud_xyz, dtype=np.float64), cloud_intensity, SCAN_CONTEXT_LEAF_M)
        self._pending_sc = (index, (xyz @ geometry.level(T_map_lidar[:3, :3]).T).astype(np.float32))

    @property
    def pending(self) -> int:
        """How many queries are being verified; their answers join at later checks."""
        return len(self._pending)

    def check(self, keyframes, now_s: float, force: bool = False) -> LoopConstraint | None:
        """Look for a loop of the newest keyframe, at most once per 1 / loopClosureFrequency of
        bag time (always when ``force``); as LIO-SAM, one loop per query.

        A query's ICP runs beside the odometry (``worker``, lio.runtime.loop_worker) and its answer is
        taken ANSWER_AFTER_CHECKS checks later, a fixed point in bag time, with or without the
        worker: the same bag gives the same graph. An accepted loop is returned there; the
        check's own query then waits for the next keyframe, so that it sees the corrected poses.
        ``force`` (the end of the bag) takes the oldest pending answer, else, when nothing is
        pending, queries and verifies now: called ``pending`` times and once more, it
        takes every answer and then the last keyframe's own query.
        """
        cfg = self.cfg
        if not cfg.enable or len(keyframes) < 2:
            return None
        i = len(keyframes) - 1
        if self._pending_sc is not None and self._pending_sc[0] == i:
            self.detector.add_keyframe(i, self._pending_sc[1])
            self._pending_sc = None
        if not force and now_s - self._last_check_s < 1.0 / cfg.frequency_hz:
            return None
        if self._pending and (force or len(self._pending) >= ANSWER_AFTER_CHECKS):
            constraint = self._join()
            if constraint is not None or force:
                return constraint
        if force and self.queries and self.queries[-1] == i:
            return None  # this keyframe was queried already
        self._last_check_s = now_s
        stamps = keyframes.stamps_s
        candidates = self.detector.find_candidates(i, keyframes.positions(), stamps)
        self.queries.append(i)
        self.query_times_s.append(self.detector.last_query_time_s)
        # As SC-LIO-SAM, only the best candidate of each method is verified (ICP is the cost), and
        # Scan Context candidates obey historyKeyframeSearchTimeDiff like radius ones.
        best: dict[str, LoopCandidate] = {}
        for cand in candidates:
            if stamps[cand.query] - stamps[cand.match] < cfg.time_diff_s:
                continue
            best.setdefault(cand.method, cand)
        if not best:
            return None
        cands = list(best.values())
        jobs = [self._icp_inputs(cand, keyframes) for cand in cands]
        poses = [(keyframes[c.query].T_map_lidar.copy(), keyframes[c.match].T_map_lidar.copy()) for c in cands]
        archive = getattr(keyframes, "archive", None)
        archive_fd = archive.fileno() if archive is not None else None
        handed = (
            not force
            and self.worker is not None
            and self.verifier is verify_loop
            and self.worker.submit(jobs, archive_fd)
        )
        self._pending.append(_Pending(cands, jobs, poses, self.detector.last_query_time_s, handed, archive_fd))
        return self._join() if force else None

    def _icp_inputs(self, cand: LoopCandidate, keyframes) -> dict:
        """The verifier's arguments for one candidate: the query keyframe and the candidate's
        neighbours as features and poses (``lio.loop.icp.loop_clouds`` makes the clouds where
        the ICP runs), and the initial correction."""
        cfg = self.cfg
        q, m = cand.query, cand.match
        T_q, T_m = keyframes[q].T_map_lidar.copy(), keyframes[m].T_map_lidar.copy()
        lo, hi = max(0, m - cfg.search_num), min(len(keyframes) - 1, m + cfg.search_num)
        # The submap never includes the query's own recent keyframes, or the loop would close on itself.
        targets = [_features(keyframes[k]) for k in range(lo, hi + 1) if q - k > cfg.search_num]
        return {
            "clouds": {
                "source": _features(keyframes[q]),
                "targets": targets,
                "leaf_m": self.surf_leaf_m,
                "source_centre": T_q[:3, 3],
                "target_centre": T_m[:3, 3],
            },
            "T_init_correction": self.detector.initial_correction(cand, T_q, T_m),
            "max_correspondence_m": LOOP_ICP_COARSE_GATE_M,
            "fitness_threshold": cfg.fitness_score,
            "max_rmse_m": cfg.max_inlier_rmse_m,
            "leaf_m": self.surf_leaf_m,
            "T_map_source_est": T_q,
            "iterations": LOOP_ICP_ITERATIONS,
            "threads": self.icp_threads,
        }

    def _join(self) -> LoopConstraint | None:
        """The oldest pending query's answer: its records, and the constraint of the first
        accepted candidate (made from the poses the query saw)."""
        pending = self._pending.popleft()
        done = self.worker.result() if pending.handed else None
        if done is None:  # no helper, or it failed: the same verifications, here
            done = verify_in_order(pending.jobs, self.verifier, pending.archive_fd)
        cfg = self.cfg
        for cand, (T_q, T_m), v in zip(pending.candidates, pending.poses, done):
            record = LoopRecord.from_verification(cand, v, pending.query_time_s)
            record.t_query_s = float(cand.t_query_s - self.bag_start_s)
            self.records.append(record)
            if not v.accepted:
                continue
            q, m = cand.query, cand.match
            T_m_q = relative_loop_pose(T_m, T_q, v.T_correction)
            self.detector.mark_closed(q, m)
            self.relative_poses[len(self.records) - 1] = T_m_q
            log.info("loop closed: keyframe %d -> %d (%s, fitness %.3f)", q, m, cand.method, v.fitness_score)
            return LoopConstraint(m, q, T_m_q, loop_noise_sigmas(v), cfg.robust_kernel)
        return None

    def report(self) -> dict:
        """The loops section of report.json (wall-clock times go to timing.json)."""
        loops = []
        for k, r in enumerate(self.records):
            entry = {key: v for key, v in vars(r).items() if key not in ("query_time_s", "verify_time_s")}
            if k in self.relative_poses:
                entry["T_match_query"] = self.relative_poses[k].tolist()
            loops.append(entry)
        return {
            "loops": loops,
            "loop_queries": list(self.queries),
            "loops_accepted": sum(r.accepted for r in self.records),
        }


def _features(kf) -> tuple:
    """A keyframe's pose and features (LiDAR frame), as ``lio.loop.icp.loop_clouds`` takes them.
    From a keyframe store with a feature archive, the features are where they are in its file
    (``lio.mapping.keyframes.ArchiveRef``): the loop helper reads them itself, so the run neither
    reads the candidate's ~50 keyframes nor sends them through the pipe."""
    refs = getattr(kf, "feature_refs", None)
    corner, surf = refs() if refs is not None else (kf.corner_lidar, kf.surf_lidar)
    return kf.T_map_lidar.copy(), corner, surf
