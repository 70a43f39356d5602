"""GMapping: a Rao-Blackwellised particle filter whose particles each carry a grid map
(Grisetti, Stachniss and Burgard, 2007), with GMapping's parameters and their meaning.

Every scan moves each particle by the odometry with sampled noise (``srr``, ``srt``, ``str``,
``stt``). After ``linearUpdate`` of travel or ``angularUpdate`` of rotation (or
``temporalUpdate``), each particle's pose is improved by scan matching against its own map
(the hill-climbing optimiser of GMapping's scan matcher: steps ``lstep``/``astep`` halved
``iterations`` times), its weight grows by the scan's likelihood (``lsigma``), the weights are
normalised with ``ogain``, and the particles are resampled when the effective sample size
falls below ``resampleThreshold``. Then every particle adds the scan to its map.

The particles' maps are patches shared until written (``lio.slam2d.particle_maps``), and the
scan matcher and the map update are compiled loops over particles and beams. The result is the
best particle's path (through its ancestors), as GMapping publishes, and the scans of its
updates as the map.
"""

from __future__ import annotations

import math

import numpy as np

from lio.config import Slam2d
from lio.errors import LioError
from lio.runtime.jit import njit, prange
from lio.slam2d import grid as grid_mod
from lio.slam2d import pose2
from lio.slam2d.bag2d import Inputs2D
from lio.slam2d.graphslam import Estimate2D
from lio.slam2d.motion import chain, scan_increments
from lio.slam2d.particle_maps import PATCH_SHIFT, ParticleMaps

NULL_LIKELIHOOD = -0.5  # GMapping's nullLikelihood: a beam with no map cell near its endpoint adds it / lsigma
FREE_CELL_RATIO = math.sqrt(2.0)  # GMapping's freeCellRatio: the free cell is this many cells back along the beam
SXY_OF_SRR = 0.3  # GMapping's motion model: sideways noise sxy = 0.3 * srr per metre of the other axis
MAX_MAP_BYTES = 3 << 30  # the particles' patches together
# ROS GMapping's maxRange when slam2d.maxRange is not set: a reading beyond it (the laser's "no
# return") is left out of the particles' maps.
MAX_RANGE_BELOW_RANGE_MAX_M = 0.01


@njit(cache=True, nogil=True)
def _score(tab, shift, hits, visits, sum_x, sum_y, rows, cols, ox, oy, res, occ, px, py, yaw, angles, ranges, r_min,
           max_urange, kernel, sigma, lsigma, step):  # fmt: skip
    """GMapping's score and log-likelihood of a scan from laser pose (px, py, yaw) on one
    particle's map: its patch table ``tab`` into the pool, with patches 2**shift cells a side
    (an argument, not a global, so that no cached kernel keeps an old size). For each endpoint
    the nearest cell mean within ``kernel`` cells counts, if its cell is occupied and the cell
    before it along the beam is free."""
    mask = (1 << shift) - 1
    score, lik = 0.0, 0.0
    for b in range(0, ranges.shape[0], step):
        r = ranges[b]
        if not (r > r_min) or not (r < max_urange):
            continue
        a = yaw + angles[b]
        ca, sa = math.cos(a), math.sin(a)
        ex, ey = px + r * ca, py + r * sa
        fx, fy = ex - FREE_CELL_RATIO * res * ca, ey - FREE_CELL_RATIO * res * sa  # towards the laser: must be free
        ec, er = int(math.floor((ex - ox) / res)), int(math.floor((ey - oy) / res))
        fc, fr = int(math.floor((fx - ox) / res)), int(math.floor((fy - oy) / res))
        best = 1e300
        for dr in range(-kernel, kernel + 1):
            for dc in range(-kernel, kernel + 1):
                c, rw = ec + dc, er + dr
                c2, rw2 = fc + dc, fr + dr
                if c < 0 or rw < 0 or c >= cols or rw >= rows or c2 < 0 or rw2 < 0 or c2 >= cols or rw2 >= rows:
                    continue
                t = tab[rw >> shift, c >> shift]
                if t < 0:
                    continue
                i, j = rw & mask, c & mask
                v, h = visits[t, i, j], hits[t, i, j]
                if v == 0 or h <= occ * v:
                    continue
                t2 = tab[rw2 >> shift, c2 >> shift]
                if t2 < 0:
                    continue
                i2, j2 = rw2 & mask, c2 & mask
                v2 = visits[t2, i2, j2]
                if v2 == 0 or hits[t2, i2, j2] > occ * v2:
                    continue
                mx, my = sum_x[t, i, j] / h, sum_y[t, i, j] / h
                d2 = (ex - mx) ** 2 + (ey - my) ** 2
                if d2 < best:
                    best = d2
        if best < 1e299:
            score += math.exp(-best / sigma)
            lik += -best / lsigma
        else:
            lik += NULL_LIKELIHOOD / lsigma
    return score, lik


@njit(cache=True, nogil=True, parallel=True)
def _optimise(table, shift, hits, visits, sum_x, sum_y, rows, cols, ox, oy, res, occ, T_map_base, T_base_laser, angles,
              ranges, r_min, max_urange, kernel, sigma, lsigma, step, lstep, astep, iterations):  # fmt: skip
    """GMapping's ScanMatcher::optimize per particle: hill climbing over six moves, steps
    halved when no move improves, until ``iterations`` halvings. Returns poses, scores and
    the log-likelihood at the chosen pose."""
    P = T_map_base.shape[0]
    out = T_map_base.copy()
    scores = np.zeros(P)
    liks = np.zeros(P)
    for p in prange(P):  # particles are independent: the same result on any number of threads
        cur = T_map_base[p].copy()
        cy, sy = math.cos(cur[2]), math.sin(cur[2])
        lx = cur[0] + cy * T_base_laser[0] - sy * T_base_laser[1]
        ly = cur[1] + sy * T_base_laser[0] + cy * T_base_laser[1]
        current, _ = _score(table[p], shift, hits, visits, sum_x, sum_y, rows, cols, ox, oy, res, occ, lx, ly,
                            cur[2] + T_base_laser[2], angles, ranges, r_min, max_urange, kernel, sigma, lsigma, step)  # fmt: skip
        ld, ad = lstep, astep
        refinement = 0
        best_score = -1.0
        while True:
            if best_score >= current:
                refinement += 1
                ld *= 0.5
                ad *= 0.5
            best_score = current
            best_local = cur.copy()
            for move in range(6):
                cand = cur.copy()
                if move == 0:
                    cand[0] += ld
                elif move == 1:
                    cand[0] -= ld
                elif move == 2:
                    cand[1] -= ld
                elif move == 3:
                    cand[1] += ld
                elif move == 4:
                    cand[2] += ad
                else:
                    cand[2] -= ad
                cy, sy = math.cos(cand[2]), math.sin(cand[2])
                lx = cand[0] + cy * T_base_laser[0] - sy * T_base_laser[1]
                ly = cand[1] + sy * T_base_laser[0] + cy * T_base_laser[1]
                s, _ = _score(table[p], shift, hits, visits, sum_x, sum_y, rows, cols, ox, oy, res, occ, lx, ly,
                              cand[2] + T_base_laser[2], angles, ranges, r_min, max_urange, kernel, sigma, lsigma,
                              step)  # fmt: skip
                if s > current:
                    current = s
                    best_local = cand
            cur = best_local
            if not (current > best_score or refinement < iterations):
                break
        out[p] = cur
        cy, sy = math.cos(cur[2]), math.sin(cur[2])
        lx = cur[0] + cy * T_base_laser[0] - sy * T_base_laser[1]
        ly = cur[1] + sy * T_base_laser[0] + cy * T_base_laser[1]
        scores[p], liks[p] = _score(table[p], shift, hits, visits, sum_x, sum_y, rows, cols, ox, oy, res, occ, lx, ly,
                                    cur[2] + T_base_laser[2], angles, ranges, r_min, max_urange, kernel, sigma,
                                    lsigma, step)  # fmt: skip
    return out, scores, liks


def _draw_from_motion(rng, poses: np.ndarray, delta: np.ndarray, cfg: Slam2d) -> np.ndarray:
    """GMapping's MotionModel::drawFromMotion for every particle: the odometry increment
    ``delta`` (in the previous base frame) with Gaussian noise from srr, srt, str, stt."""
    n = len(poses)
    dx, dy, dth = abs(delta[0]), abs(delta[1]), abs(delta[2])
    sxy = SXY_OF_SRR * cfg.srr
    noisy = np.empty((n, 3))
    noisy[:, 0] = delta[0] + rng.normal(0.0, 1.0, n) * (cfg.srr * dx + cfg.str * dth + sxy * dy)
    noisy[:, 1] = delta[1] + rng.normal(0.0, 1.0, n) * (cfg.srr * dy + cfg.str * dth + sxy * dx)
    noisy[:, 2] = delta[2] + rng.normal(0.0, 1.0, n) * (cfg.stt * dth + cfg.srt * math.hypot(dx, dy))
    return pose2.compose(poses, noisy)


def _systematic_resample(rng, weights: np.ndarray) -> np.ndarray:
    n = len(weights)
    positions = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(np.cumsum(weights), positions), n - 1)


def needs_odometry(bag_path) -> LioError:
    return LioError(
        f"slam2d.method gmapping needs wheel odometry (nav_msgs/Odometry), and {bag_path} has none on "
        "topics.wheel_odom: record /odom, or use slam2d.method graphslam (scan matching alone)"
    )


def map_spec(inputs: Inputs2D, odom: np.ndarray, cfg: Slam2d, max_range_m: float) -> grid_mod.GridSpec:
    """A grid around the odometry path, with room for the range and for odometry drift. Only
    the patches a beam crosses take memory."""
    path_m = float(np.sum(np.hypot(*np.diff(odom[:, :2], axis=0).T))) if len(odom) > 1 else 0.0
    margin = max_range_m + max(1.0, 0.15 * path_m) + 2 * cfg.delta
    return grid_mod.GridSpec.around(odom[:, :2], margin, cfg.delta)


def too_large(used_bytes: int, k: int, n: int, cfg: Slam2d) -> LioError:
    return LioError(
        f"gmapping's {cfg.particles} particle maps at delta {cfg.delta} m outgrew {MAX_MAP_BYTES / 2**30:.0f} GB "
        f"(needed {used_bytes / 2**30:.1f} GB) at scan {k} of {n}: raise slam2d.delta, lower slam2d.particles or "
        "slam2d.maxUrange, or use slam2d.method graphslam"
    )


class GMapping2D:
    def __init__(self, cfg: Slam2d, max_range_m: float):
        self.cfg = cfg
        self.max_range_m = max_range_m
        self.T_base_laser = np.asarray(cfg.base_T_laser, dtype=np.float64)

    def run(self, inputs: Inputs2D, progress=None) -> Estimate2D:
        cfg = self.cfg
        inc = scan_increments(inputs)
        if inc is None or not inputs.has_odometry:
            raise needs_odometry(inputs.bag_path)
        odom = chain(inc)
        spec = map_spec(inputs, odom, cfg, self.max_range_m)
        P, (rows, cols) = cfg.particles, spec.shape
        maps = ParticleMaps(spec, P, MAX_MAP_BYTES)
        ox, oy = spec.origin_xy
        rng = np.random.default_rng(cfg.seed)
        poses = np.zeros((P, 3))
        log_w = np.zeros(P)  # since the last resampling, as GMapping's weight
        weight_sum = np.zeros(P)  # over the whole run, carried through resampling: picks the best particle
        n = len(inputs.stamps_ns)
        history = np.zeros((n, P, 3))
        parent = np.tile(np.arange(P), (n, 1))  # particle at scan k-1 each particle at k descends from
        step = cfg.lskip + 1
        linear, angular, last_update_ns = 0.0, 0.0, None
        updates, resamples = [], 0
        for k in range(n):
            if progress is not None and progress(k, n):
                n = k
                break
            ranges = inputs.ranges[k]
            angles = inputs.angles[k]
            if k > 0:
                poses = _draw_from_motion(rng, poses, inc[k], cfg)
                linear += math.hypot(inc[k, 0], inc[k, 1])
                angular += abs(inc[k, 2])
            due = (
                k == 0
                or linear >= cfg.linearUpdate
                or angular >= cfg.angularUpdate
                or (cfg.temporalUpdate >= 0 and (inputs.stamps_ns[k] - last_update_ns) * 1e-9 > cfg.temporalUpdate)
            )
            if due:
                if k > 0:
                    matched, scores, liks = _optimise(maps.table, PATCH_SHIFT, maps.hits, maps.visits, maps.sum_x, maps.sum_y,
                                                      rows, cols, ox, oy, spec.resolution_m, cfg.occ_thresh, poses,
                                                      self.T_base_laser, angles, ranges, float(inputs.range_min[k]),
                                                      self.max_range_m, cfg.kernelSize, cfg.sigma, cfg.lsigma, step,
                                                      cfg.lstep, cfg.astep, cfg.iterations)  # fmt: skip
                    good = scores > cfg.minimumScore
                    poses[good] = matched[good]
                    log_w += liks
                    weight_sum += liks
                    w = np.exp((log_w - log_w.max()) / (cfg.ogain * P))
                    w /= w.sum()
                    if 1.0 / np.sum(w * w) < cfg.resampleThreshold * P:
                        idx = _systematic_resample(rng, w)
                        poses, log_w, weight_sum = poses[idx], np.zeros(P), weight_sum[idx]
                        maps.resample(idx)
                        parent[k] = idx
                        resamples += 1
                T_map_laser = pose2.compose(poses, self.T_base_laser)
                try:
                    r_max = float(inputs.range_max[k])
                    as_read = np.where(np.isposinf(ranges) | (ranges >= r_max), np.float32(r_max), ranges)
                    max_range = cfg.maxRange if cfg.maxRange > 0 else r_max - MAX_RANGE_BELOW_RANGE_MAX_M
                    maps.add_scan(T_map_laser, angles, as_read, float(inputs.range_min[k]), max_range, self.max_range_m)
                except MemoryError as e:
                    raise too_large(e.args[0] if e.args else maps.used_bytes, k, n, cfg) from None
                updates.append(k)
                linear, angular, last_update_ns = 0.0, 0.0, inputs.stamps_ns[k]
            history[k] = poses
        best = int(np.argmax(weight_sum))
        path = np.zeros((n, 3))
        p = best
        for k in range(n - 1, -1, -1):
            path[k] = history[k, p]
            p = parent[k, p]
        upd = np.asarray(updates, dtype=np.int64)
        # GMapping's path has a node per update; between updates the base moves by the odometry
        # from the last node (map -> odom is corrected only at updates), not by sampled noise.
        last = upd[np.searchsorted(upd, np.arange(n), side="right") - 1]
        path = pose2.compose(path[last], pose2.between(odom[last], odom[:n]))
        counts = {
            "updates": len(updates),
            "resamples": resamples,
            "particles": P,
            "best_particle": best,
            "map_patches_peak": maps.peak_patches,
            "map_mb": round(maps.used_bytes / 2**20, 1),
        }
        del maps  # the output map is the best particle's scans laid again with their free rays (run2d)
        return Estimate2D(path, upd, path[upd], [], counts, map_scans=upd)
