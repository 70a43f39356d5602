"""Trajectory accuracy against ground truth, computed by evo (no metric is re-implemented here).

Metrics, all translation errors in metres:
- ATE: evo's APE on the translation part after aligning the estimate to the GT
  (``align``: "se3" Umeyama without scale, "sim3" with scale, "origin" first poses, "none").
- RPE per segment length L (KITTI style): evo's RPE over all pose pairs whose distance along
  the GT path is L (± ``rel_delta_tol`` L). The translation figure is the mean over pairs of
  |translation error| / (GT path length of the pair) · 100, i.e. "% drift" over L-metre
  segments; the rotation figure is mean(angle / path length) · 100 in deg per 100 m.
  RPE compares relative motions, so it does not depend on the alignment.
- End-to-end, two different numbers:
  ``end_to_end_aligned_m`` = |p_est[-1] − p_gt[-1]| after alignment (the error at the end);
  ``end_to_end_gap_est_m`` = |p_est[-1] − p_est[0]| on the raw estimate, what LIO-SAM's paper
  reports as "end-to-end translation error" for runs that start and end at the same spot;
  ``end_to_end_gap_gt_m`` is the same gap in the GT (≈ 0 for a closed loop), and
  ``end_to_end_gap_error_m`` = |gap_est − gap_gt|.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from evo.core import metrics, sync
from evo.core.filters import FilterException
from evo.core.geometry import GeometryException
from evo.core.trajectory import PoseTrajectory3D

from lio.errors import LioError, TrajectoryError
from lio.io.trajfile import MAX_POSITION_M, read_kitti, read_tum, sniff_kitti, to_evo

ALIGN_MODES = ("se3", "sim3", "none", "origin")


MIN_POSES = 2


KITTI_PERIOD_NS = 100_000_000  # a KITTI pose file has no times: pose k is given time k * 0.1 s


def load_tum(path: str | os.PathLike, option: str = "") -> PoseTrajectory3D:
    """A trajectory file as an evo trajectory, checked by lio.io.trajfile: TUM ("t x y z qx qy qz
    qw"), or a KITTI pose file (12 numbers per line), whose poses get times by their index so
    two KITTI files of the same run compare pose by pose."""
    if sniff_kitti(path):
        poses = read_kitti(path, option, min_poses=MIN_POSES)
        return to_evo(np.arange(len(poses), dtype=np.int64) * KITTI_PERIOD_NS, poses)
    stamps_ns, poses = read_tum(path, option, min_poses=MIN_POSES)
    return to_evo(stamps_ns, poses)


def _as_trajectory(source: str | os.PathLike | PoseTrajectory3D, option: str = "") -> PoseTrajectory3D:
    if isinstance(source, PoseTrajectory3D):
        return copy.deepcopy(source)  # alignment transforms in place
    return load_tum(source, option)


def _align(est: PoseTrajectory3D, gt: PoseTrajectory3D, align: str) -> str:
    """Align ``est`` to ``gt`` in place; returns the alignment used. Where evo finds se3/sim3
    undetermined (a path along one straight line, or at rest), the first poses are aligned."""
    if align not in ALIGN_MODES:
        raise LioError(f"unknown alignment {align!r}; use one of {', '.join(ALIGN_MODES)}")
    try:
        if align in ("se3", "sim3"):
            try:  # evo fits before it transforms: a failed fit leaves est as it was
                est.align(gt, correct_scale=align == "sim3")
                return align
            except GeometryException:
                align = "origin"
        if align == "origin":
            est.align_origin(gt)
    except (GeometryException, np.linalg.LinAlgError, ValueError) as exc:
        raise TrajectoryError(
            f"aligning the estimate to the ground truth ({align}) failed: {exc}; use --align none"
        ) from None
    return align


def _rpe(gt: PoseTrajectory3D, est: PoseTrajectory3D, segment_m: float, rel_delta_tol: float) -> dict:
    out = {"segment_m": float(segment_m), "trans_pct": None, "rot_deg_per_100m": None, "pairs": 0}
    try:
        # The same pairs evo's RPE takes with pairs_from_reference (GT path distance ~ L); their
        # true GT path lengths normalise each error, so pairs up to rel_delta_tol short or long
        # do not bias the percentage.
        id_pairs = metrics.id_pairs_from_delta(
            gt.poses_se3, float(segment_m), metrics.Unit.meters, rel_delta_tol, all_pairs=True
        )
    except FilterException:
        # No pair of poses is L apart along the path (within the tolerance): the path is shorter
        # than L, or its poses are farther apart than a short L.
        short = gt.path_length < segment_m
        out["why"] = (
            "GT path shorter than the segment" if short else f"no two poses {segment_m:g} m apart along the path"
        )
        return out
    i, j = np.array(id_pairs).T
    path_m = gt.distances[j] - gt.distances[i]
    per_100m = {}
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        rpe = metrics.RPE(
            relation,
            delta=float(segment_m),
            delta_unit=metrics.Unit.meters,
            rel_delta_tol=rel_delta_tol,
            all_pairs=True,
            pairs_from_reference=True,
        )
        rpe.process_data((gt, est))
        assert len(rpe.error) == len(path_m)
        per_100m[relation] = float(np.mean(rpe.error / path_m) * 100.0)
    out["trans_pct"] = per_100m[metrics.PoseRelation.translation_part]
    out["rot_deg_per_100m"] = per_100m[metrics.PoseRelation.rotation_angle_deg]
    out["pairs"] = len(id_pairs)
    return out


def associate(
    gt_path_or_traj, est_path_or_traj, align: str = "se3", max_diff_s: float = 0.01, used: list | None = None
) -> tuple[PoseTrajectory3D, PoseTrajectory3D]:
    """Time-associate the two trajectories (evo) and align the estimate to the GT; the alignment
    actually used is appended to ``used`` when given."""
    gt = _as_trajectory(gt_path_or_traj, "ground truth")
    est = _as_trajectory(est_path_or_traj, "estimate")
    for traj, what in ((gt, "ground truth"), (est, "estimate")):
        xyz = traj.positions_xyz
        if not np.all(np.isfinite(xyz)) or (len(xyz) and np.abs(xyz).max() > MAX_POSITION_M):
            raise TrajectoryError(
                f"the {what} has positions that are not finite or beyond {MAX_POSITION_M:.0e} m: it diverged, "
                "or its units are not metres"
            )
    try:
        gt, est = sync.associate_trajectories(gt, est, max_diff=max_diff_s)
    except sync.SyncException:
        raise TrajectoryError(
            f"no estimated pose is within {max_diff_s} s of a ground-truth pose (ground truth "
            f"{gt.timestamps[0]:.3f}..{gt.timestamps[-1]:.3f} s, estimate {est.timestamps[0]:.3f}.."
            f"{est.timestamps[-1]:.3f} s): are both files in ROS time (seconds) of the same run?"
        ) from None
    if gt.num_poses < MIN_POSES:
        raise TrajectoryError(
            f"only {gt.num_poses} estimated pose matches a ground-truth pose within {max_diff_s} s; "
            f"at least {MIN_POSES} needed"
        )
    applied = _align(est, gt, align)
    if used is not None:
        used.append(applied)
    return gt, est


def reference_in_estimate_frame(
    gt_path_or_traj, stamps_ns: np.ndarray, poses: np.ndarray, max_diff_s: float = 0.01
) -> tuple[np.ndarray, np.ndarray] | None:
    """The ground truth moved onto the estimate (T_map_lidar ``poses`` at ``stamps_ns``) by the
    ATE's SE(3) alignment, the other way round, for drawing both in the map frame: (times_s
    (M,), xyz (M,3)) of every ground-truth pose within the estimate's time span. None when
    the two do not fit (no common time, too few poses)."""
    try:
        gt_full = _as_trajectory(gt_path_or_traj, "ground truth")
        est = to_evo(np.asarray(stamps_ns, dtype=np.int64), np.asarray(poses, dtype=float))
        est_synced, gt_synced = associate(est, gt_full, "none", max_diff_s)  # copies, the estimate as reference
        gt_before = gt_synced.poses_se3[0].copy()
        _align(gt_synced, est_synced, "se3")
        T_map_gt = gt_synced.poses_se3[0] @ np.linalg.inv(gt_before)
    except (LioError, ValueError, np.linalg.LinAlgError):
        return None
    t_s = gt_full.timestamps
    keep = (t_s >= stamps_ns[0] * 1e-9 - max_diff_s) & (t_s <= stamps_ns[-1] * 1e-9 + max_diff_s)
    xyz = gt_full.positions_xyz[keep] @ T_map_gt[:3, :3].T + T_map_gt[:3, 3]
    return t_s[keep], xyz


def evaluate(
    gt_path_or_traj,
    est_path_or_traj,
    align: str = "se3",
    max_diff_s: float = 0.01,
    segment_lengths_m: Sequence[float] = (100.0,),
    rel_delta_tol: float = 0.1,
) -> dict:
    """ATE, RPE per segment length and end-to-end errors; see the module docstring."""
    gt_raw = _as_trajectory(gt_path_or_traj, "ground truth")
    est_raw = _as_trajectory(est_path_or_traj, "estimate")
    used: list[str] = []
    gt, est = associate(gt_raw, est_raw, align, max_diff_s, used)

    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    stats = ape.get_all_statistics()

    p_est_raw = est_raw.positions_xyz
    p_gt_raw = gt_raw.positions_xyz
    gap_est = float(np.linalg.norm(p_est_raw[-1] - p_est_raw[0]))
    gap_gt = float(np.linalg.norm(p_gt_raw[-1] - p_gt_raw[0]))
    note = (
        {}
        if used[0] == align
        else {
            "align_requested": align,
            "align_note": (
                f"{align} alignment is undetermined for a path along a straight line (or at rest): first poses aligned"
            ),
        }
    )
    return {
        "align": used[0],
        **note,
        "matched_poses": int(gt.num_poses),
        "gt_poses": int(gt_raw.num_poses),
        "est_poses": int(est_raw.num_poses),
        "gt_path_length_m": float(gt.path_length),
        "ate_rmse_m": float(stats["rmse"]),
        "ate_mean_m": float(stats["mean"]),
        "ate_median_m": float(stats["median"]),
        "ate_max_m": float(stats["max"]),
        "ate_std_m": float(stats["std"]),
        "rpe": [_rpe(gt, est, L, rel_delta_tol) for L in segment_lengths_m],
        "end_to_end_aligned_m": float(np.linalg.norm(est.positions_xyz[-1] - gt.positions_xyz[-1])),
        "end_to_end_gap_est_m": gap_est,
        "end_to_end_gap_gt_m": gap_gt,
        "end_to_end_gap_error_m": abs(gap_est - gap_gt),
    }


def _fmt(value, unit: str = "", why: str = "GT path shorter than the segment") -> str:
    if value is None:
        return f"n/a ({why})"
    if isinstance(value, float):
        return f"{value:.4f}{unit}"
    return f"{value}{unit}"


def format_metrics(m: dict) -> str:
    """A plain-text table of the metrics from ``evaluate``."""
    rows = [
        ("alignment", _fmt(m["align"]) + (f" ({m['align_note']})" if m.get("align_note") else "")),
        ("matched poses", f"{m['matched_poses']} (GT {m['gt_poses']}, estimate {m['est_poses']})"),
        ("GT path length", _fmt(m["gt_path_length_m"], " m")),
        ("ATE RMSE", _fmt(m["ate_rmse_m"], " m")),
        ("ATE mean / median", f"{m['ate_mean_m']:.4f} / {m['ate_median_m']:.4f} m"),
        ("ATE max", _fmt(m["ate_max_m"], " m")),
    ]
    for r in m["rpe"]:
        L = f"{r['segment_m']:g} m"
        why = r.get("why", "GT path shorter than the segment")
        rows.append((f"RPE translation ({L} segments)", _fmt(r["trans_pct"], " %", why)))
        rows.append((f"RPE rotation ({L} segments)", _fmt(r["rot_deg_per_100m"], " deg/100 m", why)))
        rows.append((f"RPE pairs ({L} segments)", str(r["pairs"])))
    rows += [
        ("end error after alignment", _fmt(m["end_to_end_aligned_m"], " m")),
        ("end-to-end gap, estimate (LIO-SAM)", _fmt(m["end_to_end_gap_est_m"], " m")),
        ("end-to-end gap, GT", _fmt(m["end_to_end_gap_gt_m"], " m")),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def plot_errors(
    path: str | os.PathLike, gt_path_or_traj, est_path_or_traj, metrics_: dict, title_suffix: str = ""
) -> Path:
    """GT and aligned estimate from above, the estimate coloured by its ATE (m)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gt, est = associate(gt_path_or_traj, est_path_or_traj, metrics_.get("align", "se3"))
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((gt, est))
    fig, ax = plt.subplots(figsize=(8, 7), dpi=110)
    ax.plot(gt.positions_xyz[:, 0], gt.positions_xyz[:, 1], "k--", lw=1.0, label="ground truth")
    sc = ax.scatter(
        est.positions_xyz[:, 0],
        est.positions_xyz[:, 1],
        c=ape.error,
        s=6,
        cmap="viridis",
        label=f"estimate ({metrics_.get('align', 'se3')} aligned)",
    )
    fig.colorbar(sc, ax=ax, label="translation error (m)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    ax.set_title(f"ATE RMSE {metrics_['ate_rmse_m']:.3f} m" + (f" — {title_suffix}" if title_suffix else ""))
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
