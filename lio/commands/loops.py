"""``lio loops``: the thesis comparison of loop-closure methods on one bag.

Each method (radius search, Scan Context, both) maps the same bag with the same config. With
ground truth, every accepted loop is judged: a true loop joins keyframes whose true positions
are within ``TRUE_LOOP_DISTANCE_M`` and whose recovered relative pose is within 0.5 m and 2°
of the true one. Precision = true accepted loops / accepted loops. Recall = queried keyframes
that closed a true loop / queried keyframes that had a true revisit to close.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lio.config import Config
from lio.errors import LioError

# "A few metres": LIO-SAM searches 15 m around a keyframe, and two passes along one street are
# often 5-8 m apart from keyframe to keyframe; a pair that far apart whose relative pose is
# recovered within 0.5 m and 2 degrees is a true loop for the map. Override with --true-distance.
TRUE_LOOP_DISTANCE_M = 10.0
MAX_LOOP_TRANS_ERR_M = 0.5
MAX_LOOP_ROT_ERR_DEG = 2.0
GT_MATCH_S = 0.02


def _gt_at(gt_stamps_ns: np.ndarray, gt_poses: np.ndarray, stamps_ns: np.ndarray) -> np.ndarray:
    """Ground-truth pose at each stamp (nearest in time; NaN where none within GT_MATCH_S)."""
    idx = np.clip(np.searchsorted(gt_stamps_ns, stamps_ns), 1, len(gt_stamps_ns) - 1)
    left, right = idx - 1, idx
    pick = np.where(np.abs(gt_stamps_ns[left] - stamps_ns) <= np.abs(gt_stamps_ns[right] - stamps_ns), left, right)
    out = gt_poses[pick].copy()
    far = np.abs(gt_stamps_ns[pick] - stamps_ns) > GT_MATCH_S * 1e9
    out[far] = np.nan
    return out


def score_loops(
    report: dict,
    kf_stamps_ns: np.ndarray,
    gt_stamps_ns: np.ndarray,
    gt_poses: np.ndarray,
    time_diff_s: float,
    true_distance_m: float = TRUE_LOOP_DISTANCE_M,
) -> dict:
    gt_kf = _gt_at(gt_stamps_ns, gt_poses, kf_stamps_ns)
    pos = gt_kf[:, :3, 3]
    kf_t = kf_stamps_ns * 1e-9
    loops = report.get("loops", [])
    accepted = [r for r in loops if r["accepted"]]
    true_accepted = 0
    closed_true_queries = set()
    for r in accepted:
        q, m = r["query"], r["match"]
        dist = float(np.linalg.norm(pos[q] - pos[m]))
        T_rel_gt = np.linalg.inv(gt_kf[m]) @ gt_kf[q]
        T_rel = np.asarray(r.get("T_match_query", np.full((4, 4), np.nan)))
        dT = np.linalg.inv(T_rel_gt) @ T_rel
        terr = float(np.linalg.norm(dT[:3, 3]))
        rerr = (
            float(np.degrees(np.linalg.norm(Rotation.from_matrix(dT[:3, :3]).as_rotvec())))
            if np.isfinite(dT).all()
            else np.inf
        )
        r["gt_distance_m"], r["rel_trans_err_m"], r["rel_rot_err_deg"] = dist, terr, rerr
        r["true_loop"] = bool(dist < true_distance_m and terr <= MAX_LOOP_TRANS_ERR_M and rerr <= MAX_LOOP_ROT_ERR_DEG)
        if r["true_loop"]:
            true_accepted += 1
            closed_true_queries.add(q)
    queried = sorted(set(report.get("loop_queries", [])))
    revisits = []
    for q in queried:
        older = kf_t < kf_t[q] - time_diff_s
        if older.any() and np.nanmin(np.linalg.norm(pos[older] - pos[q], axis=1)) < true_distance_m:
            revisits.append(q)
    return {
        "accepted": len(accepted),
        "rejected": len(loops) - len(accepted),
        "true_accepted": true_accepted,
        "precision": true_accepted / len(accepted) if accepted else float("nan"),
        "revisit_queries": len(revisits),
        "recall": len(closed_true_queries & set(revisits)) / len(revisits) if revisits else float("nan"),
    }


SUMMARY_NAMES = ("loops.png", "loops_summary.json", "timing.json")


def compare_loop_methods(
    bag,
    cfg: Config,
    out: Path,
    *,
    gt_path=None,
    methods=("radius", "scancontext", "both"),
    overwrite: bool = False,
    quiet: bool = False,
    true_distance_m: float = TRUE_LOOP_DISTANCE_M,
    config_path=None,
) -> str:
    from lio.commands import validate
    from lio.io.trajfile import read_tum
    from lio.output import folder, plots, writers
    from lio.output.evaluation import evaluate
    from lio.output.writers import write_report
    from lio.pipeline import Pipeline

    for m in methods:
        if m not in ("radius", "scancontext", "both", "none"):
            raise LioError(f"unknown loop method {validate.shown(m)}: use radius, scancontext, both or none")
    if len(set(methods)) != len(methods):
        raise LioError(f"--methods names a method twice: {', '.join(methods)}")
    out = Path(out)
    # Everything checked before the first run: a folder that would be refused after an hour of
    # mapping is refused now.
    gt = read_tum(gt_path, "--gt", min_poses=2) if gt_path is not None else None
    validate.out_not_in_bag(out, Path(bag))
    folder.check_folder(out, SUMMARY_NAMES, overwrite, kind="loops")
    for method in methods:
        folder.check_folder(out / method, writers.RESULT_FILES, overwrite)
        validate.not_an_output(
            {"--gt": gt_path, "--config": config_path, "the bag": bag}, out / method, writers.RESULT_FILES
        )
    validate.not_an_output({"--gt": gt_path, "--config": config_path}, out, SUMMARY_NAMES)
    rows, edges = [], []
    positions = None
    created_out = not out.exists()
    try:
        for method in methods:
            c = cfg.model_copy(deep=True)
            c.loop.enable = method != "none"
            if method != "none":
                c.loop.method = method
            res = Pipeline(c).run(
                bag,
                out / method,
                overwrite=overwrite,
                gt_path=gt_path,
                write_plots=False,
                config_path=f"config with loop.method={method}",
            )
            rep = res.report
            rec_times = res.timing.get("loop_verify_times_s", [])
            query_times = res.timing.get("loop_query_times_s", [])
            row = {
                "method": method,
                "keyframes": rep["keyframes"],
                "queries": len(set(rep.get("loop_queries", []))),
                "accepted": sum(1 for r in rep.get("loops", []) if r["accepted"]),
                "candidates_verified": len(rep.get("loops", [])),
                "query_ms": 1e3 * float(np.mean(query_times)) if query_times else float("nan"),
                "verify_ms": 1e3 * float(np.mean(rec_times)) if rec_times else float("nan"),
            }
            if gt is not None:
                row.update(score_loops(rep, res.keyframe_stamps_ns, gt[0], gt[1], c.loop.time_diff_s, true_distance_m))
                ev = evaluate(gt_path, out / method / "poses.tum")
                row["ate_rmse_m"] = ev["ate_rmse_m"]
            write_report(out / method / "report.json", rep)
            folder.claim(out / method, "run", {"report.json"})  # rewritten with the loop scores: still the run's
            rows.append(row)
            if positions is None or len(res.keyframe_poses) > len(positions):
                positions = res.keyframe_poses[:, :3, 3]
            edges.extend(
                {"query": r["query"], "match": r["match"], "method": r["method"], "accepted": r["accepted"]}
                for r in rep.get("loops", [])
                if method != "both"
            )
    except BaseException:
        if created_out and out.is_dir() and not any(out.iterdir()):  # nothing mapped: no empty folder left
            out.rmdir()
        raise
    stage = folder.ResultStage(out, SUMMARY_NAMES, overwrite, kind="loops")
    path = stage.open()
    try:
        if positions is not None and len(positions):
            plots.plot_loops(path / "loops.png", positions, edges, title_suffix=f"{Path(str(bag)).name}")
        # Wall-clock times go to timing.json, so that a rerun writes the same summary.
        timed = ("query_ms", "verify_ms")
        write_report(
            path / "loops_summary.json",
            {"bag": str(bag), "rows": [{k: v for k, v in r.items() if k not in timed} for r in rows]},
        )
        write_report(path / "timing.json", {r["method"]: {k: r[k] for k in timed} for r in rows})
        stage.commit()
    except BaseException:
        stage.discard()
        raise
    return format_table(rows) + f"\nplot: {out / 'loops.png'}\nsummary: {out / 'loops_summary.json'}"


def format_table(rows: list[dict]) -> str:
    cols = [
        ("method", "{}"),
        ("queries", "{}"),
        ("candidates_verified", "{}"),
        ("accepted", "{}"),
        ("precision", "{:.2f}"),
        ("recall", "{:.2f}"),
        ("query_ms", "{:.1f}"),
        ("verify_ms", "{:.1f}"),
        ("ate_rmse_m", "{:.3f}"),
    ]
    cols = [(k, f) for k, f in cols if any(k in r for r in rows)]
    header = " | ".join(k for k, _ in cols)
    lines = [header, "-" * len(header)]
    for r in rows:
        cells = []
        for k, f in cols:
            v = r.get(k, "")
            try:
                cells.append(f.format(v) if v != "" else "")
            except (ValueError, TypeError):
                cells.append(str(v))
        lines.append(" | ".join(cells))
    return "\n".join(lines)
