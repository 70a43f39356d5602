"""2D GraphSLAM: scans matched to a local map of keyframes, keyframes in a gtsam Pose2 graph
(iSAM2), loops found by radius search and verified by matching, the map from the
optimised poses.

1. Each scan is matched (point-to-line ICP) against the latest keyframes, starting from the
   odometry (wheels and gyro) or, without odometry, the last motion; the wheels' position is
   weighed against the scan (``match_odom_sigma_m``), so along a bare corridor they decide.
2. A keyframe is added after ``keyframe_dist_m`` or ``keyframe_angle_rad``; its scan-matched
   motion from the previous keyframe is a BetweenFactor.
3. The nearest older keyframe within ``loop_search_radius_m`` (and ``loop_time_diff_s``) that
   faced the same way (the nearest of any heading when none did) is a loop candidate; the new
   scan is matched against that keyframe's neighbourhood, and a match with enough overlap and
   a small RMSE becomes a robust BetweenFactor.
4. Every scan's pose is kept relative to its keyframe, so the final poses follow the
   optimised graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from lio.config import Slam2d
from lio.errors import LioError
from lio.factors.loop import loop_noise_model
from lio.slam2d import matching, pose2
from lio.slam2d.bag2d import Inputs2D
from lio.slam2d.motion import scan_increments

PRIOR_SIGMAS = np.array([1e-3, 1e-3, 1e-4])
LOOP_NEIGHBOURS = 3  # keyframes either side of a loop candidate in its reference map
LOOP_EXTRA_UPDATES = 3  # iSAM2 relinearisation after a loop, as LIO-SAM does
LOOP_MAX_HEADING_RAD = np.pi / 2  # a loop candidate preferably faced within this of the new keyframe
COARSE_FACTOR = 4.0  # a retried match first searches this many times match_max_dist_m
RETRY_OVERLAP = 0.9  # a scan match that fits fewer of the scan's points is tried again coarse to fine
SCALE_MIN_TRAVEL_M = 2.0  # wheel travel, in scans the matcher fully constrained, before its scale is used
SCALE_LIMITS = (0.8, 1.2)  # the wheel odometry's scale factor is trusted within these
MIN_SCAN_POINTS = 20
WIDE_WINDOW_M = 1.5  # a loop whose ICP match fails is searched again this far around its guess
WIDE_WINDOW_RAD = np.deg2rad(6.0)
WIDE_STEP_M = 0.1  # its grid; ICP then refines from the best cell
WIDE_STEP_RAD = np.deg2rad(2.0)


@dataclass
class Estimate2D:
    """What a 2D method returns: base poses at every scan and its graph or particle summary."""

    T_map_base: np.ndarray  # (S, 3)
    keyframe_scans: np.ndarray  # scan index of each keyframe (graphslam) or update (gmapping)
    T_map_keyframe: np.ndarray  # (K, 3)
    loops: list = field(default_factory=list)  # (keyframe i, keyframe j) of each loop factor
    counts: dict = field(default_factory=dict)
    map_scans: np.ndarray | None = None  # the scans the map is made of (gmapping: its updates); None: every scan


def loop_candidate(T_older: np.ndarray, T_new: np.ndarray, radius_m: float) -> int | None:
    """Row of ``T_older`` (M, 3) to close a loop with the keyframe at ``T_new``: the nearest
    within ``radius_m`` that faced within LOOP_MAX_HEADING_RAD of it, else the nearest within
    the radius (None: none is). A laser of 180 degrees or less sees little of what it saw going
    the other way: on ACES, 254 of the 290 candidates the nearest-only choice rejected had faced
    away by 90 degrees or more."""
    d = np.hypot(*(T_older[:, :2] - T_new[:2]).T)
    near = d <= radius_m
    if not near.any():
        return None
    facing = near & (np.abs(pose2.wrap(T_older[:, 2] - T_new[2])) < LOOP_MAX_HEADING_RAD)
    return int(np.argmin(np.where(facing if facing.any() else near, d, np.inf)))


class GraphSlam2D:
    def __init__(self, cfg: Slam2d, max_range_m: float):
        self.cfg = cfg
        self.max_range_m = max_range_m
        self.T_base_laser = np.asarray(cfg.base_T_laser, dtype=np.float64)
        self.thin_m = cfg.delta / 2.0
        self.odom_noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(cfg.odom_sigmas))
        self.loop_noise = loop_noise_model(np.asarray(cfg.loop_sigmas), cfg.loop_robust_kernel)
        self.isam = gtsam.ISAM2(gtsam.ISAM2Params())
        self.kf_scan: list[int] = []
        self.kf_points: list[np.ndarray] = []  # laser frame, thinned
        self.kf_lines: list[tuple[np.ndarray, np.ndarray]] = []  # points on lines and their normals, laser frame
        self.kf_T: np.ndarray = np.zeros((0, 3))  # current estimates
        self.loops: list[tuple[int, int]] = []
        self.counts = {"match_failed": 0, "degenerate": 0, "loop_candidates": 0, "loops_rejected": 0}

    # --- keyframes and the graph ---------------------------------------------------------

    def _laser(self, T_map_base) -> np.ndarray:
        return pose2.compose(T_map_base, self.T_base_laser)

    def _line_map(self, keyframes) -> matching.LineMap:
        points, normals = [], []
        for i in keyframes:
            T = self._laser(self.kf_T[i])
            c, s = np.cos(T[2]), np.sin(T[2])
            p, n = self.kf_lines[i]
            points.append(pose2.transform(T, p))
            normals.append(n @ np.array([[c, s], [-s, c]]))
        points, normals = np.concatenate(points), np.concatenate(normals)
        keep = matching.thin_index(points, self.thin_m)
        return matching.LineMap(points[keep], normals[keep])

    def _add_keyframe(self, k: int, points: np.ndarray, T: np.ndarray, stamps_ns) -> None:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        j = len(self.kf_scan)
        values.insert(j, gtsam.Pose2(*T))
        if j == 0:
            graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*T), gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)))
        else:
            rel = pose2.between(self.kf_T[j - 1], T)
            graph.add(gtsam.BetweenFactorPose2(j - 1, j, gtsam.Pose2(*rel), self.odom_noise))
        self.kf_scan.append(k)
        thinned = points[matching.thin_index(points, self.thin_m)]
        normals, on_line = matching.line_normals(thinned, np.zeros(2))
        self.kf_points.append(thinned)
        self.kf_lines.append((thinned[on_line], normals[on_line]))
        self.kf_T = np.vstack([self.kf_T, T])
        searching = (
            self.cfg.loop_enable and j > 0 and (not self.loops or j - self.loops[-1][1] >= self.cfg.loop_gap_keyframes)
        )
        loop = self._loop_factor(j, stamps_ns) if searching else None
        if loop is not None:
            graph.add(loop)
        try:
            self.isam.update(graph, values)
        except RuntimeError as exc:  # gtsam: an indeterminate system, from motions or sigmas no pose can satisfy
            raise LioError(
                f"the pose graph became indeterminate at keyframe {j} ({' '.join(str(exc).split())[:100]}); "
                "check the wheel odometry for jumps and slam2d.odom_sigmas"
            ) from None
        if loop is not None:
            for _ in range(LOOP_EXTRA_UPDATES):
                self.isam.update()
        est = self.isam.calculateEstimate()
        self.kf_T = np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(i) for i in range(j + 1))])

    def _match(self, points, ref: matching.LineMap, T_guess, max_dist_m: float, prior=None) -> matching.MatchResult:
        """matching.match within ``max_dist_m``; one that fits less than RETRY_OVERLAP of the
        points is tried again coarse to fine (the guess may be off by more than the
        correspondence distance: a turn on worn wheels, drift before a loop), and the retry is
        kept when it fits more."""
        res = matching.match(points, ref, T_guess, max_dist_m, prior=prior)
        if res.overlap < RETRY_OVERLAP:
            coarse = matching.match(points, ref, T_guess, COARSE_FACTOR * self.cfg.match_max_dist_m)
            if np.isfinite(coarse.rmse_m):
                again = matching.match(points, ref, coarse.T_map_laser, max_dist_m, prior=prior)
                if again.overlap > res.overlap and np.isfinite(again.rmse_m):
                    res = again
        return res

    def _loop_factor(self, j: int, stamps_ns):
        cfg = self.cfg
        t_j = stamps_ns[self.kf_scan[j]]
        older = np.flatnonzero(stamps_ns[np.asarray(self.kf_scan[:j])] <= t_j - cfg.loop_time_diff_s * 1e9)
        if len(older) == 0:
            return None
        pick = loop_candidate(self.kf_T[older], self.kf_T[j], cfg.loop_search_radius_m)
        if pick is None:
            return None
        i = int(older[pick])
        self.counts["loop_candidates"] += 1
        nbrs = range(max(i - LOOP_NEIGHBOURS, 0), min(i + LOOP_NEIGHBOURS + 1, j))
        nbrs = [n for n in nbrs if stamps_ns[self.kf_scan[n]] <= t_j - cfg.loop_time_diff_s * 1e9]
        ref = self._line_map(nbrs)
        guess = self._laser(self.kf_T[j])
        res = self._match(self.kf_points[j], ref, guess, 2.0 * cfg.match_max_dist_m)
        res = matching.match(self.kf_points[j], ref, res.T_map_laser, cfg.match_max_dist_m)
        if res.overlap < cfg.loop_min_overlap or res.rmse_m > cfg.loop_max_rmse_m:
            # Drift before a loop can put the guess beyond ICP's basin: search the window.
            wide = matching.correlative_search(
                self.kf_points[j],
                ref.points,
                guess,
                WIDE_WINDOW_M,
                WIDE_WINDOW_RAD,
                WIDE_STEP_M,
                WIDE_STEP_RAD,
                WIDE_STEP_M,
            )
            again = matching.match(self.kf_points[j], ref, wide, cfg.match_max_dist_m)
            if again.overlap > res.overlap and np.isfinite(again.rmse_m):
                self.counts["loops_wide"] = self.counts.get("loops_wide", 0) + 1
                res = again
        if res.degenerate or res.overlap < cfg.loop_min_overlap or res.rmse_m > cfg.loop_max_rmse_m:
            self.counts["loops_rejected"] += 1
            return None
        T_j = pose2.compose(res.T_map_laser, pose2.inverse(self.T_base_laser))
        self.loops.append((i, j))
        rel = pose2.between(self.kf_T[i], T_j)
        return gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*rel), self.loop_noise)

    # --- the run ---------------------------------------------------------------------------

    def run(self, inputs: Inputs2D, progress=None) -> Estimate2D:
        cfg = self.cfg
        inc = scan_increments(inputs)
        n = len(inputs.stamps_ns)
        anchor = np.zeros(n, dtype=np.int64)
        rel = np.zeros((n, 3))
        T_prev, velocity = np.zeros(3), np.zeros(3)
        local = None
        # The wheels' scale (a worn tyre, a wrong radius) from the scans the matcher constrains in
        # every direction; along a bare corridor it does not, and the guess it keeps is scaled.
        wheel_m, matched_m, scale = 0.0, 0.0, 1.0
        # The wheels' position as a prior of each match, in units of one point's residual
        # (POINT_SIGMA_M); their heading is left to the scan, which is far better at it.
        wheels_information = None
        if inc is not None and cfg.match_odom_sigma_m > 0:
            w = (matching.POINT_SIGMA_M / cfg.match_odom_sigma_m) ** 2
            wheels_information = np.array([w, w, 0.0])
        for k in range(n):
            if progress is not None and progress(k, n):
                n = k
                break
            points = matching.scan_points(inputs.ranges[k], inputs.angles[k], inputs.range_min[k], self.max_range_m)
            step = velocity
            if inc is not None:
                step = inc[k].copy()
                step[:2] *= scale
            guess = pose2.compose(T_prev, step)
            if k == 0:
                T = np.zeros(3)
            elif len(points) < MIN_SCAN_POINTS or local is None:
                T = guess
                self.counts["match_failed"] += 1
            else:
                prior = (self._laser(guess), wheels_information) if wheels_information is not None else None
                res = self._match(points, local, self._laser(guess), cfg.match_max_dist_m, prior=prior)
                if res.overlap >= cfg.match_min_overlap and np.isfinite(res.rmse_m):
                    T = pose2.compose(res.T_map_laser, pose2.inverse(self.T_base_laser))
                    self.counts["degenerate"] += int(res.degenerate)
                    wheel = np.hypot(inc[k, 0], inc[k, 1]) if inc is not None else 0.0
                    if cfg.wheel_scale and not res.degenerate and wheel > 1e-4:
                        wheel_m += wheel
                        matched_m += float(pose2.between(T_prev, T)[:2] @ inc[k, :2]) / wheel
                        if wheel_m >= SCALE_MIN_TRAVEL_M:
                            scale = float(np.clip(matched_m / wheel_m, *SCALE_LIMITS))
                else:
                    T = guess
                    self.counts["match_failed"] += 1
            moved = pose2.between(self.kf_T[-1], T) if len(self.kf_scan) else None
            if moved is None or (
                len(points) >= MIN_SCAN_POINTS
                and (np.hypot(moved[0], moved[1]) >= cfg.keyframe_dist_m or abs(moved[2]) >= cfg.keyframe_angle_rad)
            ):
                self._add_keyframe(k, points, T, inputs.stamps_ns)
                T = self.kf_T[-1]
                recent = range(max(len(self.kf_scan) - cfg.local_map_keyframes, 0), len(self.kf_scan))
                local = self._line_map(recent)
            anchor[k] = len(self.kf_scan) - 1
            rel[k] = pose2.between(self.kf_T[anchor[k]], T)
            velocity = pose2.between(T_prev, T) if k > 0 else velocity
            T_prev = T
        T_map_base = pose2.compose(self.kf_T[anchor[:n]], rel[:n])
        counts = {**self.counts, "keyframes": len(self.kf_scan), "loops": len(self.loops)}
        counts["wheel_scale"] = round(scale, 4)
        return Estimate2D(T_map_base, np.asarray(self.kf_scan), self.kf_T.copy(), list(self.loops), counts)
