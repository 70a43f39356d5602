"""What a run returns (``RunResult``) and the files it leaves, written from that alone.

Maps (LIO-SAM's five PCDs), poses (TUM, KITTI), the pose graph (g2o), the effective config,
plots, report.json and timing.json. Called at the end of a run and also when a run is
interrupted, so what was computed is never lost; the caller stages the folder (lio.output.folder).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lio.config import Config
from lio.errors import LioError
from lio.factors.gps import GpsFactorizer
from lio.output import writers
from lio.output.georef import Georeference, antenna_positions, crs_for, geojson
from lio.output.plot_data import MAP_WIDTH_PX, corrected, elevation_args, top_view
from lio.output.writers import MapParts
from lio.runtime.plot_worker import PlotJob, PlotWorker

log = logging.getLogger("lio")

# As a scan meets them: bag_read (read and decode), projection (range image and feature
# choice, lio.frontend), then the motion-dependent stages.
STAGE_ORDER = (
    "bag_read", "projection", "deskew", "features", "local_map", "registration", "lidar_only", "graph", "imu", "loop",
)  # fmt: skip


@dataclass
class RunResult:
    """Everything a run computed: the Python API's answer and all that export needs."""

    stamps_ns: np.ndarray  # (N,) int64, header stamps of the mapped scans
    poses: np.ndarray  # (N,4,4) T_map_lidar
    keyframe_stamps_ns: np.ndarray  # (K,)
    keyframe_poses: np.ndarray  # (K,4,4)
    odometry_keyframe_poses: np.ndarray  # (K,4,4) before loop and GPS corrections
    corner_parts: MapParts  # CornerMap, keyframe by keyframe (xyz float32 map frame, intensity)
    surf_parts: MapParts  # SurfMap
    report: dict
    timing: dict = field(default_factory=dict)  # wall-clock measurements (timing.json)
    config: Config | None = None  # the effective config (what was measured filled in)
    graph_edges: list = field(default_factory=list)  # (i, j, T_i_j, information) for pose_graph.g2o
    saved_scans: Mapping[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # keyframe -> scan
    gps_fixes_map: np.ndarray | None = None  # (M,3) accepted GPS fixes in the map frame, for the plot
    loops: list = field(default_factory=list)  # LoopRecord of every verified candidate
    georef: Georeference | None = None  # map -> ENU from the GPS (lio.output.georef); None without
    gps: GpsFactorizer | None = None  # the run's GPS fixes, for trajectory.geojson and gps.png
    up_map: np.ndarray | None = None  # (3,) gravity's upward direction in the map frame; None without IMU
    out_dir: Path | None = None
    files: dict[str, str] = field(default_factory=dict)

    @property
    def frame(self) -> str:
        """The frame the files are written in: output.frame, or map when no georeference was found."""
        wanted = self.config.output.frame if self.config is not None else "map"
        return wanted if self.georef is not None else "map"

    @property
    def corner_map(self) -> tuple[np.ndarray, np.ndarray]:
        """CornerMap.pcd's points: (xyz (N,3) float32 map frame, intensity (N,) float32),
        built on each access."""
        return self.corner_parts.whole()

    @property
    def surf_map(self) -> tuple[np.ndarray, np.ndarray]:
        """SurfMap.pcd's points, as ``corner_map``."""
        return self.surf_parts.whole()

    @property
    def global_map(self) -> tuple[np.ndarray, np.ndarray]:
        """Corner and surface maps together, as GlobalMap.pcd."""
        return MapParts.chain(self.corner_parts, self.surf_parts).whole()


def _title(report: dict) -> str:
    bag = Path(str(report.get("bag", ""))).name
    cfg = Path(str(report.get("config", "defaults"))).name
    return f"{bag} — config {cfg}"


def save_run(
    out: Path,
    result: RunResult,
    *,
    gt_path=None,
    write_plots: bool = True,
    skip_optional=lambda: False,
    plot_worker: PlotWorker | None = None,
) -> dict[str, str]:
    """Write every result file into ``out`` (the staging folder). ``skip_optional()`` is asked
    before the evaluation and the plots: True (a second Ctrl-C) leaves them out.
    ``plot_worker`` draws the plots while the other files are written (lio.runtime.plot_worker)."""
    files: dict[str, str] = {}
    out.mkdir(parents=True, exist_ok=True)
    report = result.report
    worker = plot_worker if plot_worker is not None else PlotWorker.in_process()
    try:
        result.timing["timing_per_scan_ms"] = timing_per_scan(result.timing.pop("per_scan_ms", {}))
        if write_plots and len(result.keyframe_poses) and not skip_optional():
            worker.submit(_plot_jobs(out, result, gt_path))
        framed = _Framed.of(result)
        files.update(_save_poses(out, result, framed))
        files.update(_save_maps(out, result, framed))
        if result.georef is not None:
            files.update(_save_georef(out, result, framed))
        if result.gps is not None and (result.gps.accepted or result.gps.outliers):
            files[writers.GPS_FIXES_FILE] = str(_save_gps_fixes(out / writers.GPS_FIXES_FILE, result.gps))
        report["output_frame"] = result.frame
        (out / writers.CONFIG_FILE).write_text(result.config.to_yaml(), encoding="utf-8")
        files["config"] = str(out / writers.CONFIG_FILE)
        writers.write_report(out / writers.TIMING_FILE, result.timing)  # `lio plot` redraws timing.png from it
        files["timing"] = str(out / writers.TIMING_FILE)
        if gt_path is not None and len(result.stamps_ns) >= 2 and not skip_optional():
            from lio.output.evaluation import evaluate

            try:
                report["evaluation"] = evaluate(gt_path, out / writers.TUM_FILE)
            except LioError as exc:  # a ground truth that does not fit the run must not lose its results
                report["warnings"].append(f"evaluation against {gt_path} failed: {exc}")
                report["evaluation_error"] = str(exc)
        for name, error in worker.collect(skip_optional).items():
            if error is None:
                files[name] = str(out / name)
            else:
                report["warnings"].append(f"plot {name} failed: {error.splitlines()[0]}")
                log.warning("plot %s failed: %s", name, error)
        if skip_optional():
            report["warnings"].append(
                "interrupted again while saving: the evaluation and the plots not yet drawn were left out"
            )
    finally:
        names = {Path(p).name for p in files.values()} | {writers.REPORT_FILE}
        if (out / writers.RUN_LOG_FILE).exists():
            names.add(writers.RUN_LOG_FILE)
        report["files"] = sorted(names)
        report["manifest"] = ".lio-run.json"  # where the folder records what the run wrote (lio.output.folder)
        writers.write_report(out / writers.REPORT_FILE, report)
        files["report"] = str(out / writers.REPORT_FILE)
    return files


@dataclass
class _Framed:
    """The result's poses and clouds in the output frame, converted once for every file."""

    poses: np.ndarray
    keyframe_poses: np.ndarray
    odometry_keyframe_poses: np.ndarray
    corner_map: MapParts
    surf_map: MapParts
    xyz_type: type  # of the PCDs' x/y/z

    @classmethod
    def of(cls, result: RunResult) -> _Framed:
        frame, geo = result.frame, result.georef
        if frame == "map":
            return cls(
                result.poses,
                result.keyframe_poses,
                result.odometry_keyframe_poses,
                result.corner_parts,
                result.surf_parts,
                np.float32,
            )
        to_frame = lambda xyz: geo.points(xyz, frame)  # noqa: E731
        return cls(
            geo.poses(result.poses, frame),
            geo.poses(result.keyframe_poses, frame),
            geo.poses(result.odometry_keyframe_poses, frame),
            result.corner_parts.moved(to_frame),
            result.surf_parts.moved(to_frame),
            # UTM coordinates are about 10^6 m: float32 would keep only decimetres.
            np.float64 if frame == "utm" else np.float32,
        )


def _save_poses(out: Path, result: RunResult, framed: _Framed) -> dict[str, str]:
    """Poses in the output frame; the g2o pose graph stays in the map frame it was solved in."""
    writers.write_tum(out / writers.TUM_FILE, result.stamps_ns, framed.poses)
    writers.write_kitti(out / writers.KITTI_FILE, framed.poses)
    writers.write_tum(out / writers.KEYFRAMES_TUM_FILE, result.keyframe_stamps_ns, framed.keyframe_poses)
    writers.write_tum(out / writers.ODOMETRY_TUM_FILE, result.keyframe_stamps_ns, framed.odometry_keyframe_poses)
    writers.write_g2o(out / writers.G2O_FILE, result.keyframe_poses, result.graph_edges)
    names = (
        writers.TUM_FILE,
        writers.KITTI_FILE,
        writers.KEYFRAMES_TUM_FILE,
        writers.ODOMETRY_TUM_FILE,
        writers.G2O_FILE,
    )
    return {name: str(out / name) for name in names}


def _save_maps(out: Path, result: RunResult, framed: _Framed) -> dict[str, str]:
    stamps_s = result.keyframe_stamps_ns * 1e-9
    paths = writers.write_map_files(
        out, framed.keyframe_poses, stamps_s, framed.corner_map, framed.surf_map, framed.xyz_type
    )
    if result.saved_scans:
        idx = sorted(result.saved_scans)
        writers.write_scans(
            out / writers.SCANS_DIR,
            result.keyframe_poses[idx],
            (result.saved_scans[k] for k in idx),  # read from the run's archive one at a time
            transform=(lambda xyz: result.georef.points(xyz, result.frame)) if result.frame != "map" else None,
            xyz_type=framed.xyz_type,
        )
        paths[writers.SCANS_DIR] = out / writers.SCANS_DIR
    return {k: str(v) for k, v in paths.items()}


def _save_georef(out: Path, result: RunResult, framed: _Framed) -> dict[str, str]:
    """georef.json, trajectory.geojson (WGS84) and, in frames enu and utm, GlobalMap.las/.laz."""
    geo, frame = result.georef, result.frame
    files = {}
    writers.write_json(out / writers.GEOREF_FILE, geo.to_json(frame, np.dtype(framed.xyz_type).name))
    files[writers.GEOREF_FILE] = str(out / writers.GEOREF_FILE)
    if geo.origin_lla is not None and result.gps is not None and len(result.poses):
        content = geojson(
            geo, result.stamps_ns, result.poses, result.keyframe_stamps_ns, result.keyframe_poses, result.gps
        )
        writers.write_json(out / writers.GEOJSON_FILE, content)
        files[writers.GEOJSON_FILE] = str(out / writers.GEOJSON_FILE)
    las = result.config.output.las if result.config is not None else "none"
    if frame != "map" and las != "none":
        name = writers.LAZ_FILE if las == "laz" else writers.LAS_FILE
        xyz, intensity = MapParts.chain(framed.corner_map, framed.surf_map).whole()
        writers.write_las(out / name, xyz, intensity, crs_for(geo, frame), compress=las == "laz")
        files[name] = str(out / name)
    return files


def _save_gps_fixes(path: Path, gps: GpsFactorizer) -> Path:
    """gps_fixes.csv: what gps.png and the GPS marks of trajectory.png draw (`lio plot` reads it)."""
    fixes = gps.accepted + gps.outliers
    enu = np.array([m.position_enu for m in fixes], dtype=float).reshape(-1, 3)
    xyz_map = gps.alignment.enu_to_map(enu) if gps.alignment.ready else None
    status = ["accepted"] * len(gps.accepted) + ["outlier"] * len(gps.outliers)
    writers.write_gps_fixes(path, [m.stamp_s for m in fixes], enu, xyz_map, status)
    return path


def _plot_jobs(out: Path, result: RunResult, gt_path=None) -> list[PlotJob]:
    title = _title(result.report)
    kf_xyz = result.keyframe_poses[:, :3, 3]
    kf_t = result.keyframe_stamps_ns * 1e-9
    t_rel = kf_t - kf_t[0]
    reference = None
    if gt_path is not None and len(result.stamps_ns) >= 2:
        from lio.output.evaluation import reference_in_estimate_frame

        reference = reference_in_estimate_frame(gt_path, result.stamps_ns, result.poses)
    gt_xy = reference[1][:, :2] if reference is not None else None
    elevation, elevation_kw = elevation_args(
        kf_t, kf_xyz, result.up_map, None if reference is None else (reference[0], reference[1])
    )
    loop_edges = [(r.query, r.match, r.method) for r in result.loops if r.accepted]
    gps_xy = result.gps_fixes_map[:, :2] if result.gps_fixes_map is not None and len(result.gps_fixes_map) else None
    odom = None
    if corrected(loop_edges, result.report.get("gps")) and len(result.odometry_keyframe_poses):
        odom = result.odometry_keyframe_poses[:, :3, 3]
    jobs = [
        PlotJob(
            "trajectory.png",
            str(out / "trajectory.png"),
            "plot_trajectory",
            (kf_xyz, t_rel),
            {"loop_edges": loop_edges, "gps_xy": gps_xy, "odom_positions": odom, "title_suffix": title, "gt_xy": gt_xy},
        ),
        PlotJob(
            "elevation.png",
            str(out / "elevation.png"),
            "plot_elevation",
            elevation,
            elevation_kw | {"title_suffix": title},
        ),
    ]
    if len(result.corner_parts) + len(result.surf_parts):
        # The image, not the map's millions of points: pickled for the plot helper, those
        # doubled the run's memory while it saved.
        view = top_view(_Points(MapParts.chain(result.corner_parts, result.surf_parts)), MAP_WIDTH_PX)
        jobs.append(PlotJob("map.png", str(out / "map.png"), "plot_top_view", (view,), {"title_suffix": title}))
    if result.georef is not None and result.gps is not None and len(result.poses):
        antenna = antenna_positions(result.poses, result.gps.lever_arm_m)
        jobs.append(
            PlotJob(
                "gps.png",
                str(out / "gps.png"),
                "plot_gps",
                (
                    result.georef.enu(antenna)[:, :2],
                    result.gps.fixes_enu[:, :2],
                    result.gps.outliers_enu[:, :2],
                    result.georef.agreement(),
                ),
                {"title_suffix": title},
            )
        )
    per_scan = result.timing.get("timing_per_scan_ms") or {}
    if per_scan:
        jobs.append(
            PlotJob("timing.png", str(out / "timing.png"), "plot_timing", (None, per_scan), {"title_suffix": title})
        )
    return jobs


def timing_per_scan(per_scan_ms: dict[str, list[float]]) -> dict[str, list[float]]:
    """Milliseconds per stage for each scan that reached deskew (skipped ones are left out).

    A stage's list starts at the first scan that used it and then grows with every scan, so the
    lists end together: they are aligned from the end, with 0 before a stage's first use.
    """
    stages = {k: np.asarray(v, dtype=float) for k, v in per_scan_ms.items() if k != "read" and len(v)}
    if not stages:
        return {}
    n = max(len(v) for v in stages.values())
    table = {k: np.concatenate([np.zeros(n - len(v)), v]) for k, v in stages.items()}
    worked = table["deskew"] > 0 if "deskew" in table else np.ones(n, bool)
    ordered = sorted(table, key=lambda k: STAGE_ORDER.index(k) if k in STAGE_ORDER else len(STAGE_ORDER))
    return {k: np.round(table[k][worked], 3).tolist() for k in ordered}


class _Points:
    """The xyz of a map's parts, made again on each pass (``top_view`` passes twice)."""

    def __init__(self, parts: MapParts):
        self._parts = parts

    def __iter__(self):
        return (xyz for xyz, _ in self._parts)
