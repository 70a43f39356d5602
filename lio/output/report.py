"""report.json and timing.json, assembled from sections each stage owns.

report.json describes the result (what was read, mapped and skipped, and why; the IMU, GPS,
loops, degeneracy, warnings) and a rerun reproduces it byte for byte; timing.json holds the
wall-clock figures, which differ between reruns.
"""

from __future__ import annotations

import logging
import resource
import signal
from dataclasses import dataclass, field

import numpy as np

from lio.output import georef
from lio.output.results import RunResult


@dataclass
class ScanReport:
    """The "scans" section: owned by the scan chain, with the sync stage's own counts merged in."""

    mapped: int = 0
    skipped: dict[str, int] = field(default_factory=dict)  # by the chain (empty, few_features, ...)
    lidar_only: dict[str, int] = field(default_factory=dict)  # coarse_alignments, deskew_refinements

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def to_dict(self, sync) -> dict:
        skipped = dict(sync.skipped)
        for reason, n in self.skipped.items():
            skipped[reason] = skipped.get(reason, 0) + n
        return {
            "read": sync.read,
            "mapped": self.mapped,
            "skipped": skipped,
            "skipped_total": sum(skipped.values()),
            **self.lidar_only,
        }


log = logging.getLogger("lio")


def nothing_mapped_reason(scans: ScanReport, sync, bag_skipped: dict, pointcloud_topic: str) -> str:
    """Why a run mapped no scan, with what to change (the NothingMapped message)."""
    reasons = {**{k: v for k, v in bag_skipped.items() if k.startswith("scan")}, **sync.skipped, **scans.skipped}
    read = sync.read + bag_skipped.get("scan_empty", 0)
    if read == 0:
        return (
            "no scan was mapped: no PointCloud2 message in the part of the bag read (check --start and "
            f"--duration, and that topics.pointcloud '{pointcloud_topic}' has messages: `lio info BAG`)"
        )
    shown = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or "none"
    top = max(reasons, key=reasons.get) if reasons else ""
    hints = {
        "few_features": "too few LOAM features per scan: check sensor.n_scan / horizon_scan (N_SCAN, Horizon_SCAN), "
        "lidarMinRange / lidarMaxRange and the ring field (`lio info BAG`)",
        "before_imu": "the IMU never started: check topics.imu and its stamps against the LiDAR's",
        "scan_empty": "the clouds have no usable points (non-finite, zero or beyond lidarMaxRange)",
        "velocity_bootstrap": "the bag holds a single usable scan",
    }
    hint = next((h for k, h in hints.items() if top.startswith(k)), "see the reasons above")
    return f"no scan was mapped: {read} scans read, skipped: {shown}; {hint}"


def run_report(
    *,
    bag,
    config_path,
    scans: dict,
    imu: dict,
    keyframes: int,
    warnings: list[str],
    bag_stats: dict,
    gps: dict,
    loops: dict,
    measured: dict,
    degeneracy: dict | None,
    interrupted: int | None,
    error: Exception | None,
    deskew: dict | None = None,
) -> dict:
    """report.json: one section per stage, in the order a scan meets them."""
    report = {
        "bag": str(bag),
        "config": str(config_path) if config_path is not None else "defaults",
        "scans": scans,
        "imu": imu,
        "keyframes": keyframes,
        "warnings": list(warnings),
        "bag_stats": bag_stats,
        "gps": gps,
        **loops,
    }
    if measured:
        report["sensor_measured"] = measured
    if deskew is not None:
        report["deskew"] = deskew
    if degeneracy:
        report["degeneracy"] = degeneracy
    if interrupted is not None:
        report["interrupted"] = signal.Signals(interrupted).name
    if error is not None:
        report["error"] = f"{type(error).__name__}: {error}"
    return report


def timing_report(*, wall_s: float, processed_s: float, timers, loops) -> dict:
    """timing.json: the run's wall-clock figures (timing_per_scan_ms is added when saving)."""
    return {
        "wall_time_s": wall_s,
        "bag_time_processed_s": processed_s,
        "real_time_factor": processed_s / max(wall_s, 1e-9),
        # ru_maxrss is in KiB on Linux: the high-water mark of the whole process, this run included.
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "startup": dict(timers.first_mapped),
        "time_per_stage_s": dict(timers.total_s),
        "loop_query_times_s": list(loops.query_times_s),
        "loop_verify_times_s": [r.verify_time_s for r in loops.records],
        "per_scan_ms": timers.per_scan_ms,
    }


def _deskew_report(cfg, decode) -> dict | None:
    """How the run deskewed its scans, and why (said in the log once, also when the scans
    were decoded in the bag helper)."""
    if decode.deskew is None:
        return None
    used, why = decode.deskew
    log.info("deskew: %s (%s)", used, why)
    out = {"setting": cfg.sensor.deskew, "used": used, "why": why}
    if decode.counts.get("scans_not_deskewed"):
        out["scans_not_deskewed"] = decode.counts["scans_not_deskewed"]
    return out


def build_result(
    *,
    cfg,
    mapper,
    odometry,
    loops,
    scans: dict,
    mapped: int,
    warnings: list[str],
    timers,
    processed_s: float,
    vehicle_returns: dict | None,
    reader,
    bag_path,
    config_path,
    wall_s: float,
    interrupted,
    error,
) -> RunResult:
    """A finished run (lio.pipeline) as its RunResult: the report from each stage's section
    (``mapper``: lio.mapping.optimization's MapOptimizer, ``odometry``: lio.imu.odometry's,
    ``loops``: lio.loop's LoopClosure, ``scans``: the scan counts), the wall-clock figures
    apart, the effective config with what was measured filled in."""
    kf_poses = mapper.keyframe_poses()
    stamps, poses = mapper.scan_trajectory(kf_poses)
    degeneracy, degeneracy_warning = mapper.degeneracy_report(mapped, odometry.has_imu)
    measured = reader.decode.measured()
    report = run_report(
        bag=bag_path,
        config_path=config_path,
        scans=scans,
        imu=odometry.report(),
        keyframes=len(kf_poses),
        bag_stats=reader.report(),
        gps=mapper.gps_report(),
        loops=loops.report(),
        warnings=[
            *warnings,
            *getattr(odometry, "warnings", []),
            *reader.warnings,
            *mapper.warnings,
            *([degeneracy_warning] if degeneracy_warning else []),
        ],
        measured=measured,
        degeneracy=degeneracy,
        interrupted=interrupted,
        error=error,
        deskew=_deskew_report(cfg, reader.decode),
    )
    if vehicle_returns:
        report["vehicle_returns"] = {k: v for k, v in vehicle_returns.items() if k != "warning"}
    if reader.imu_clock_offset_ns:
        report["imu"]["clock_offset_s"] = reader.imu_clock_offset_ns * 1e-9
    timing = timing_report(wall_s=wall_s, processed_s=processed_s, timers=timers, loops=loops)
    config = cfg.model_copy(deep=True)  # with what was measured from the data, to reproduce the run
    if "vertical_fov_deg" in measured:
        config.sensor.vertical_fov_deg = tuple(measured["vertical_fov_deg"])
    report["path_length_m"] = float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())
    up_map = odometry.up_in_map(stamps * 1e-9, poses) if len(poses) else None
    if up_map is not None:  # heights in elevation.png are along it
        report["imu"]["up_in_map"] = up_map.tolist()
        report["imu"]["map_tilt_deg"] = float(np.degrees(np.arccos(np.clip(up_map[2], -1.0, 1.0))))
    gps = mapper.gps_used
    georef = _georeference(cfg, gps, stamps, poses, report) if gps is not None else None
    return RunResult(
        stamps_ns=stamps,
        poses=poses,
        keyframe_stamps_ns=mapper.keyframe_stamps_ns,
        keyframe_poses=kf_poses,
        odometry_keyframe_poses=mapper.odometry_keyframe_poses(),
        corner_parts=mapper.feature_map("corner", kf_poses),
        surf_parts=mapper.feature_map("surf", kf_poses),
        report=report,
        timing=timing,
        config=config,
        graph_edges=mapper.graph_edges(),
        saved_scans=mapper.saved_scans,
        gps_fixes_map=gps.fixes_map() if gps is not None else None,
        loops=list(loops.records),
        georef=georef,
        gps=gps,
        up_map=up_map,
    )


def _georeference(cfg, gps, stamps_ns: np.ndarray, poses: np.ndarray, report: dict):
    """Map -> ENU from the optimised trajectory and ``gps``'s accepted fixes (lio.output.georef),
    with the GPS agreement and the rejected fixes in the report; None without a usable fit."""
    report["gps"]["rejected_fixes"] = georef.rejected_fixes(gps)
    try:
        geo = georef.fit_georeference(gps, stamps_ns, poses)
    except georef.GeorefError as exc:
        report["gps"]["georeference_error"] = str(exc)
        report["warnings"].append(f"the map could not be georeferenced: {exc}")
        return None
    out = cfg.output
    if out.utm_epsg is not None:
        geo.epsg = int(out.utm_epsg)
    elif geo.origin_lla is not None:
        try:  # named in georef.json for every frame; only frame utm needs it (checked before the run)
            geo.epsg = georef.utm_epsg_for(geo.origin_lla[0], geo.origin_lla[1])
        except georef.GeorefError:
            geo.epsg = None
    report["gps"]["agreement"] = geo.agreement()
    return geo
