"""``lio plot OUT_DIR``: redraw a finished run's plots from the files it wrote."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from lio import export, outputs
from lio.errors import LioError


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise LioError(
            f"{path} is not readable JSON ({type(exc).__name__}: {str(exc)[:80]}); rerun `lio run` to write it again"
        ) from None
    if not isinstance(data, dict):
        raise LioError(f"{path} does not hold a run report (a JSON object expected)")
    return data


def read_map_xyz(path: Path) -> np.ndarray:
    """x, y, z of a PCD written by `lio run` (pypcd4), (N,3) float64; a clear error otherwise."""
    from pypcd4 import PointCloud

    try:
        cloud = PointCloud.from_path(path)
        return np.column_stack([cloud.pc_data[k] for k in ("x", "y", "z")]).astype(np.float64)
    except Exception as exc:  # noqa: BLE001 - pypcd4 raises many types for a damaged file
        raise LioError(
            f"{path} is not a readable PCD with x y z fields ({type(exc).__name__}); rerun `lio run`"
        ) from None


REMEDY = "move them out of the folder, then run lio plot again"


def replot(out_dir: Path) -> list[str]:
    from lio import plots
    from lio.trajfile import read_tum

    out_dir = Path(out_dir)
    kf_path, report_path = out_dir / export.KEYFRAMES_TUM_FILE, out_dir / export.REPORT_FILE
    if report_path.is_file() and (out_dir / "map.yaml").is_file() and _read_json(report_path).get("mode") == "2d":
        from lio.slam2d.plots2d import replot as replot_2d

        if not os.access(out_dir, os.W_OK | os.X_OK):
            raise LioError(f"{out_dir} is not writable: the plots cannot be redrawn there")
        # A PNG of the user's at a plot's name is never replaced (the run's manifest says whose it is).
        outputs.check_folder(out_dir, export.PLOT_FILES_2D, overwrite=True, remedy=REMEDY)
        written = replot_2d(out_dir, _read_json(report_path))
        outputs.claim(out_dir, "run", {Path(p).name for p in written})
        return written
    if not kf_path.is_file() or not report_path.is_file():
        raise LioError(f"{out_dir} is not a folder written by `lio run` (no keyframes.tum / report.json)")
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise LioError(f"{out_dir} is not writable: the plots cannot be redrawn there")
    outputs.check_folder(out_dir, export.PLOT_FILES, overwrite=True, remedy=REMEDY)
    report = _read_json(report_path)
    timing = _read_json(out_dir / export.TIMING_FILE) if (out_dir / export.TIMING_FILE).is_file() else {}
    title = f"{Path(str(report.get('bag', ''))).name} — config {Path(str(report.get('config', 'defaults'))).name}"
    stamps_ns, poses = read_tum(kf_path)
    if len(poses) == 0:
        raise LioError(f"{kf_path} is empty: the run made no keyframe")
    t = (np.asarray(stamps_ns) - stamps_ns[0]) * 1e-9
    xyz = poses[:, :3, 3]
    odom = None
    if (out_dir / export.ODOMETRY_TUM_FILE).is_file():
        _, odom_poses = read_tum(out_dir / export.ODOMETRY_TUM_FILE)
        odom = odom_poses[:, :3, 3] if len(odom_poses) == len(poses) else None
    loops = report.get("loops") if isinstance(report.get("loops"), list) else []

    def index(v) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and 0 <= v < len(xyz)

    edges = [
        (r["query"], r["match"], str(r["method"]))
        for r in loops
        if isinstance(r, dict)
        and r.get("accepted") is True
        and all(k in r for k in ("query", "match", "method"))
        and index(r["query"])
        and index(r["match"])
    ]
    written = []
    plots.plot_trajectory(out_dir / "trajectory.png", xyz, t, loop_edges=edges, odom_positions=odom, title_suffix=title)
    written.append(str(out_dir / "trajectory.png"))
    plots.plot_elevation(out_dir / "elevation.png", t, xyz[:, 2], title_suffix=title)
    written.append(str(out_dir / "elevation.png"))
    per_scan = _per_scan_ms(timing.get("timing_per_scan_ms"))
    if per_scan:
        plots.plot_timing(out_dir / "timing.png", None, per_scan, title_suffix=title)
        written.append(str(out_dir / "timing.png"))
    problem = None
    map_path = out_dir / export.GLOBAL_MAP_FILE
    outputs.claim(out_dir, "run", {Path(p).name for p in written})  # redrawn: the manifest knows them again
    if os.path.lexists(map_path):
        if not map_path.is_file():
            problem = f"{map_path} is not a file"
        else:
            try:
                pts = read_map_xyz(map_path)
            except LioError as exc:
                problem = str(exc)
                pts = np.zeros((0, 3))
            pts = pts[np.isfinite(pts).all(axis=1)]
            if len(pts):
                plots.plot_map(out_dir / "map.png", pts, title_suffix=title)
                written.append(str(out_dir / "map.png"))
                outputs.claim(out_dir, "run", {"map.png"})
            elif problem is None:
                problem = f"{map_path} holds no points"
    if problem is not None:
        raise LioError(
            f"{problem}: map.png was not redrawn (the other plots were: {', '.join(Path(p).name for p in written)})"
        )
    return written


def _per_scan_ms(value) -> dict[str, list[float]] | None:
    """timing.json's per-scan milliseconds, when they are what `lio run` writes: lists of
    numbers, one per stage, of one length."""
    if not isinstance(value, dict) or not value:
        return None
    rows = list(value.values())
    if not all(
        isinstance(r, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r) for r in rows
    ):
        return None
    if len({len(r) for r in rows}) != 1:
        return None
    return {str(k): v for k, v in value.items()}
