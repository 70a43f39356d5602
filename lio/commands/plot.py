"""``lio plot OUT_DIR``: redraw a finished run's plots from the files it wrote."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from lio.errors import LioError
from lio.output import folder, writers
from lio.output.plot_data import corrected, elevation_args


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
    from lio.io.trajfile import read_tum
    from lio.output import plots

    out_dir = Path(out_dir)
    kf_path, report_path = out_dir / writers.KEYFRAMES_TUM_FILE, out_dir / writers.REPORT_FILE
    if report_path.is_file() and (out_dir / "map.yaml").is_file() and _read_json(report_path).get("mode") == "2d":
        from lio.slam2d.plots2d import replot as replot_2d

        if not os.access(out_dir, os.W_OK | os.X_OK):
            raise LioError(f"{out_dir} is not writable: the plots cannot be redrawn there")
        # A PNG of the user's at a plot's name is never replaced (the run's manifest says whose it is).
        folder.check_folder(out_dir, writers.PLOT_FILES_2D, overwrite=True, remedy=REMEDY)
        written = replot_2d(out_dir, _read_json(report_path))
        folder.claim(out_dir, "run", {Path(p).name for p in written})
        return written
    if not kf_path.is_file() or not report_path.is_file():
        raise LioError(f"{out_dir} is not a folder written by `lio run` (no keyframes.tum / report.json)")
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise LioError(f"{out_dir} is not writable: the plots cannot be redrawn there")
    folder.check_folder(out_dir, writers.PLOT_FILES, overwrite=True, remedy=REMEDY)
    report = _read_json(report_path)
    timing = _read_json(out_dir / writers.TIMING_FILE) if (out_dir / writers.TIMING_FILE).is_file() else {}
    title = f"{Path(str(report.get('bag', ''))).name} — config {Path(str(report.get('config', 'defaults'))).name}"
    stamps_ns, poses = read_tum(kf_path)
    if len(poses) == 0:
        raise LioError(f"{kf_path} is empty: the run made no keyframe")
    frame = str(report.get("output_frame", "map"))
    to_map = _to_map_frame(out_dir, frame)  # the run draws its plots in the map frame
    poses = to_map(poses)
    t = (np.asarray(stamps_ns) - stamps_ns[0]) * 1e-9
    xyz = poses[:, :3, 3]
    odom = None
    if (out_dir / writers.ODOMETRY_TUM_FILE).is_file():
        _, odom_poses = read_tum(out_dir / writers.ODOMETRY_TUM_FILE)
        odom = to_map(odom_poses)[:, :3, 3] if len(odom_poses) == len(poses) else None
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
    reference = _reference(out_dir, report, to_map)
    gps = _gps_fixes(out_dir)
    gps_xy = None
    if gps is not None and np.isfinite(gps[1][gps[2]]).all():
        gps_xy = gps[1][gps[2], :2]
    if not corrected(edges, report.get("gps")):
        odom = None  # nothing moved the keyframes off their odometry: one panel, as the run drew
    written = []
    plots.plot_trajectory(
        out_dir / "trajectory.png",
        xyz,
        t,
        loop_edges=edges,
        odom_positions=odom,
        title_suffix=title,
        gps_xy=gps_xy if gps_xy is not None and len(gps_xy) else None,
        gt_xy=reference[1][:, :2] if reference is not None else None,
    )
    written.append(str(out_dir / "trajectory.png"))
    up = _up_in_map(report)
    elevation, elevation_kw = elevation_args(stamps_ns * 1e-9, xyz, up, reference)
    plots.plot_elevation(out_dir / "elevation.png", *elevation, **elevation_kw, title_suffix=title)
    written.append(str(out_dir / "elevation.png"))
    gps_plot = _gps_plot(out_dir, report, to_map, gps)
    if gps_plot is not None:
        plots.plot_gps(out_dir / "gps.png", *gps_plot, title_suffix=title)
        written.append(str(out_dir / "gps.png"))
    per_scan = _per_scan_ms(timing.get("timing_per_scan_ms"))
    if per_scan:
        plots.plot_timing(out_dir / "timing.png", None, per_scan, title_suffix=title)
        written.append(str(out_dir / "timing.png"))
    problem = None
    map_path = out_dir / writers.GLOBAL_MAP_FILE
    folder.claim(out_dir, "run", {Path(p).name for p in written})  # redrawn: the manifest knows them again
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
                folder.claim(out_dir, "run", {"map.png"})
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


def _georef_json(out_dir: Path) -> dict | None:
    path = out_dir / writers.GEOREF_FILE
    if not path.is_file():
        return None
    try:
        data = _read_json(path)
        T = np.asarray(data["T_enu_map"], dtype=float)
    except (LioError, KeyError, TypeError, ValueError):
        return None
    return data if T.shape == (4, 4) and np.isfinite(T).all() else None


def _to_map_frame(out_dir: Path, frame: str):
    """A function taking the run's poses (N,4,4) in its output frame back to the map frame,
    where the run drew its plots (enu: georef.json's T_enu_map; utm: through WGS84)."""
    if frame == "map":
        return lambda poses: np.asarray(poses, dtype=float)
    geo = _georef_json(out_dir)
    if geo is None:
        raise LioError(
            f"{out_dir} holds a run in frame {frame} without a readable {writers.GEOREF_FILE}; rerun `lio run`"
        )
    T_enu_map = np.asarray(geo["T_enu_map"], dtype=float)
    T_map_enu = np.linalg.inv(T_enu_map)

    def convert(poses):
        poses = np.array(poses, dtype=float)
        if frame == "utm":
            import pymap3d
            from pyproj import Transformer

            origin = geo["enu_origin"]
            to_lla = Transformer.from_crs(f"EPSG:{int(geo['epsg'])}", "EPSG:4326", always_xy=True)
            lon, lat = to_lla.transform(poses[:, 0, 3], poses[:, 1, 3])
            e, n, u = pymap3d.geodetic2enu(
                lat,
                lon,
                poses[:, 2, 3],
                origin["latitude_deg"],
                origin["longitude_deg"],
                origin["ellipsoidal_height_m"],
            )
            poses[:, :3, 3] = np.column_stack([e, n, u])
        return T_map_enu @ poses

    return convert


def _up_in_map(report: dict) -> np.ndarray | None:
    imu = report.get("imu")
    up = imu.get("up_in_map") if isinstance(imu, dict) else None
    try:
        up = np.asarray(up, dtype=float)
    except (TypeError, ValueError):
        return None
    return up if up.shape == (3,) and np.isfinite(up).all() and abs(np.linalg.norm(up) - 1.0) < 1e-6 else None


def _reference(out_dir: Path, report: dict, to_map):
    """The run's ground truth, aligned to its poses as the run drew it; None when the run had
    none, or the file changed or is gone since."""
    from lio.io.trajfile import read_tum
    from lio.output.evaluation import reference_in_estimate_frame

    given = report.get("input") if isinstance(report.get("input"), dict) else {}
    gt, sha = given.get("gt"), given.get("gt_sha256")
    tum = out_dir / writers.TUM_FILE
    if not isinstance(gt, str) or not Path(gt).is_file() or not tum.is_file():
        return None
    try:
        if folder.file_sha256(Path(gt)) != sha:
            return None
        stamps_ns, poses = read_tum(tum)
    except (OSError, LioError):
        return None
    return reference_in_estimate_frame(gt, stamps_ns, to_map(poses)) if len(poses) >= 2 else None


def _gps_fixes(out_dir: Path):
    path = out_dir / writers.GPS_FIXES_FILE
    if not path.is_file():
        return None
    try:
        return writers.read_gps_fixes(path)
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def _gps_plot(out_dir: Path, report: dict, to_map, gps):
    """gps.png's arguments, from poses.tum, georef.json, gps_fixes.csv and the report's
    agreement; None when the run drew no gps.png (no fixes, or no georeference)."""
    from lio.config import load_config
    from lio.io.trajfile import read_tum
    from lio.output.georef import antenna_positions

    geo = _georef_json(out_dir)
    gps_report = report.get("gps") if isinstance(report.get("gps"), dict) else {}
    agreement = gps_report.get("agreement")
    if gps is None or geo is None or not isinstance(agreement, dict) or not (out_dir / writers.TUM_FILE).is_file():
        return None
    try:
        cfg, _ = load_config(out_dir / writers.CONFIG_FILE)
        _, poses = read_tum(out_dir / writers.TUM_FILE)
    except (OSError, LioError):
        return None
    if len(poses) == 0:
        return None
    lever_arm_m = np.add(cfg.imu.extrinsic_trans, cfg.gps.antenna_offset_m)
    antenna_map = antenna_positions(to_map(poses), lever_arm_m)
    T_enu_map = np.asarray(geo["T_enu_map"], dtype=float)
    antenna_enu = antenna_map @ T_enu_map[:3, :3].T + T_enu_map[:3, 3]
    enu, _, accepted = gps
    return antenna_enu[:, :2], enu[accepted, :2], enu[~accepted, :2], agreement
