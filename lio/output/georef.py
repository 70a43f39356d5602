"""Georeferencing: the run's map frame placed on the Earth from the GPS fixes it read.

LIO-SAM writes everything in the frame of the first scan. A run whose bag has GPS also knows
where that frame sits in the world: at the end of the run the optimised trajectory (the
antenna's path, lever arm included) is fitted to every accepted fix at the fix's time: a yaw
and a translation, then the small tilt of the map frame (its roll and pitch came from the
IMU's gravity at the first scan, a fraction of a degree off, which is metres of height a few
hundred metres away) from the fixes' heights. That gives:

- ``T_enu_map``: map -> East-North-Up metres about the first valid fix (WGS84 ellipsoid),
  with the fit's uncertainty;
- the outputs in ``output.frame`` ``enu`` or ``utm`` (pyproj; the UTM zone of the first fix or
  ``output.utm_epsg``). Heights stay WGS84 ellipsoidal heights, as NavSatFix reports them;
- ``georef.json`` and ``trajectory.geojson`` (WGS84 lon/lat), and the GPS agreement figures
  of the report: horizontal RMS and maximum distance between trajectory and fixes.

GPS given as nav_msgs/Odometry has no geodetic reference: ``enu`` is then the odometry's own
frame, and ``utm`` or the GeoJSON are not available.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lio.errors import ConfigError, LioError
from lio.factors.gps import EnuConverter, GpsFactorizer, fit_yaw_translation
from lio.geometry import exp_so3, rot_z

MIN_PAIRS = 10  # fixes matched to the trajectory before a fit is trusted
MIN_SPREAD_M = 10.0  # horizontal extent of those fixes: a heading needs a baseline
# A fix is compared with the trajectory only between two mapped scans at most this far apart.
MAX_TRAJECTORY_GAP_S = 0.5
# The map's tilt is estimated only when the track determines it this well, and only up to
# this size (the IMU's gravity gives roll and pitch to a fraction of a degree).
MAX_TILT_SIGMA_RAD = np.deg2rad(0.2)
MAX_TILT_RAD = np.deg2rad(5.0)
LAS_SCALE_M = 0.001  # LAS coordinates are integers of this many metres
MAX_REJECTED_LISTED = 500  # rejected fixes listed one by one in the report (all are counted)


class GeorefError(LioError):
    """The run's GPS could not place the map on the Earth (too few fixes matched the trajectory)."""


@dataclass
class Georeference:
    """Where the map frame sits on the Earth, fitted from one run's trajectory and fixes."""

    origin_lla: tuple[float, float, float] | None  # ENU origin (deg, deg, m); None: GPS odometry frame
    yaw_rad: float  # of the map's x axis from ENU east, counter-clockwise
    translation_m: np.ndarray  # the map origin in ENU, m
    sigma_yaw_rad: float
    sigma_xy_m: float  # per horizontal axis, at the fixes' centroid
    sigma_z_m: float
    residual: np.ndarray  # (N,3) fix - trajectory, ENU m (after the fit)
    fix_times_s: np.ndarray  # (N,) of the fixes compared
    fixes_rejected: dict[str, int] = field(default_factory=dict)
    epsg: int | None = None  # projected CRS of frame utm (also named for the other frames)
    tilt_rad: np.ndarray = field(default_factory=lambda: np.zeros(2))  # rotation about ENU east, north
    sigma_tilt_rad: float = 0.0
    _transformer: object = None

    # --- frames -----------------------------------------------------------------------
    @property
    def R_enu_map(self) -> np.ndarray:
        return exp_so3(np.array([self.tilt_rad[0], self.tilt_rad[1], 0.0])) @ rot_z(self.yaw_rad)

    @property
    def T_enu_map(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_enu_map
        T[:3, 3] = self.translation_m
        return T

    def enu(self, xyz_map: np.ndarray) -> np.ndarray:
        """(N,3) map frame -> ENU metres about ``origin_lla``."""
        return np.asarray(xyz_map, dtype=np.float64).reshape(-1, 3) @ self.R_enu_map.T + self.translation_m

    def geodetic(self, xyz_map: np.ndarray) -> np.ndarray:
        """(N,3) map frame -> (lat_deg, lon_deg, ellipsoidal height m)."""
        if self.origin_lla is None:
            raise GeorefError("GPS was nav_msgs/Odometry (a local frame): there is no latitude/longitude")
        return EnuConverter(self.origin_lla).to_geodetic(self.enu(xyz_map)).reshape(-1, 3)

    def _utm(self):
        if self._transformer is None:
            from pyproj import Transformer

            self._transformer = Transformer.from_crs("EPSG:4326", f"EPSG:{self.epsg}", always_xy=True)
        return self._transformer

    def utm(self, xyz_map: np.ndarray) -> np.ndarray:
        """(N,3) map frame -> (easting, northing, ellipsoidal height) in EPSG ``epsg``."""
        lla = self.geodetic(xyz_map)
        e, n = self._utm().transform(lla[:, 1], lla[:, 0])
        return np.column_stack([e, n, lla[:, 2]])

    def points(self, xyz_map: np.ndarray, frame: str) -> np.ndarray:
        """(N,3) map-frame points in ``frame`` (map, enu, utm), float64."""
        xyz = np.asarray(xyz_map, dtype=np.float64).reshape(-1, 3)
        if frame == "map":
            return xyz
        return self.enu(xyz) if frame == "enu" else self.utm(xyz)

    def poses(self, poses_map: np.ndarray, frame: str) -> np.ndarray:
        """(N,4,4) T_map_lidar -> T_frame_lidar. For utm the attitude is turned by the grid
        convergence at each position, so yaw is measured from grid north's perpendicular
        (grid east), as the coordinates are."""
        poses = np.array(poses_map, dtype=np.float64).reshape(-1, 4, 4)
        if frame == "map" or len(poses) == 0:
            return poses
        out = poses.copy()
        out[:, :3, :3] = self.R_enu_map @ poses[:, :3, :3]
        out[:, :3, 3] = self.points(poses[:, :3, 3], frame)
        if frame == "utm":
            north_m = poses[:, :3, 3] + self.R_enu_map[1]  # 1 m true north, in the map frame
            d = self.utm(north_m) - out[:, :3, 3]
            convergence = np.arctan2(d[:, 1], d[:, 0]) - np.pi / 2  # true north seen in the grid
            out[:, :3, :3] = np.einsum("nij,njk->nik", _rot_z_many(convergence), out[:, :3, :3])
        return out

    # --- figures ----------------------------------------------------------------------
    @property
    def horizontal_rms_m(self) -> float:
        return float(np.sqrt(np.mean(np.sum(self.residual[:, :2] ** 2, axis=1)))) if len(self.residual) else 0.0

    @property
    def horizontal_max_m(self) -> float:
        return float(np.max(np.linalg.norm(self.residual[:, :2], axis=1))) if len(self.residual) else 0.0

    def agreement(self) -> dict:
        """The report's GPS agreement: trajectory against the accepted fixes, ENU."""
        return {
            "fixes_compared": int(len(self.residual)),
            "horizontal_rms_m": self.horizontal_rms_m,
            "horizontal_max_m": self.horizontal_max_m,
            "vertical_rms_m": float(np.sqrt(np.mean(self.residual[:, 2] ** 2))) if len(self.residual) else 0.0,
            "rejected": dict(self.fixes_rejected),
        }

    def to_json(self, frame: str, pcd_xyz_type: str) -> dict:
        lat, lon, alt = self.origin_lla if self.origin_lla is not None else (None, None, None)
        return {
            "frame": frame,
            "enu_origin": {"latitude_deg": lat, "longitude_deg": lon, "ellipsoidal_height_m": alt, "datum": "WGS84"}
            if self.origin_lla is not None
            else None,
            "T_enu_map": self.T_enu_map.tolist(),
            "yaw_deg": float(np.rad2deg(self.yaw_rad)),
            "tilt_deg": {
                "about_east": float(np.rad2deg(self.tilt_rad[0])),
                "about_north": float(np.rad2deg(self.tilt_rad[1])),
            },
            "translation_m": self.translation_m.tolist(),
            "uncertainty": {
                "sigma_yaw_deg": float(np.rad2deg(self.sigma_yaw_rad)),
                "sigma_tilt_deg": float(np.rad2deg(self.sigma_tilt_rad)),
                "sigma_xy_m": self.sigma_xy_m,
                "sigma_z_m": self.sigma_z_m,
                "residual_horizontal_rms_m": self.horizontal_rms_m,
                "residual_horizontal_max_m": self.horizontal_max_m,
            },
            "epsg": self.epsg,
            "heights": "WGS84 ellipsoidal (NavSatFix altitude), not above sea level",
            "fixes_used": int(len(self.residual)),
            "fixes_rejected": dict(self.fixes_rejected),
            "pcd_xyz_type": pcd_xyz_type,
            "pose_graph_g2o_frame": "map",
        }


def _rot_z_many(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    R = np.zeros((len(angles), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


# --- the fit -------------------------------------------------------------------------------


def antenna_positions(poses: np.ndarray, lever_arm_m: np.ndarray) -> np.ndarray:
    """(N,3) antenna positions of LiDAR poses (N,4,4), the antenna at ``lever_arm_m`` in the LiDAR frame."""
    return poses[:, :3, 3] + poses[:, :3, :3] @ np.asarray(lever_arm_m, dtype=float)


def _trajectory_at(stamps_s: np.ndarray, poses: np.ndarray, t_s: np.ndarray, lever_arm_m: np.ndarray):
    """The antenna's map position at each time in ``t_s``, linear between the two mapped scans
    either side (at most MAX_TRAJECTORY_GAP_S apart); (positions (M,3), which of t_s (M,))."""
    i = np.searchsorted(stamps_s, t_s)
    ok = (i > 0) & (i < len(stamps_s))
    i = np.clip(i, 1, max(len(stamps_s) - 1, 1))
    t0, t1 = stamps_s[i - 1], stamps_s[i]
    ok &= (t1 - t0) <= MAX_TRAJECTORY_GAP_S
    w = np.where(t1 > t0, (t_s - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)[:, None]
    antenna = antenna_positions(poses, lever_arm_m)
    position = (1.0 - w) * antenna[i - 1] + w * antenna[i]
    return position[ok], np.flatnonzero(ok)


def fit_georeference(gps: GpsFactorizer, stamps_ns: np.ndarray, poses: np.ndarray) -> Georeference:
    """Fit map -> ENU from the run's mapped-scan trajectory (``stamps_ns`` (N,), ``poses``
    (N,4,4) T_map_lidar, optimised) and every fix ``gps`` accepted. Raises GeorefError when
    too few fixes fall on the trajectory or they span too little ground."""
    fixes = gps.accepted
    rejected = _rejected_counts(gps)
    if len(fixes) < MIN_PAIRS or len(stamps_ns) < 2:
        raise GeorefError(
            f"only {len(fixes)} GPS fixes were accepted (need {MIN_PAIRS}) and {len(stamps_ns)} scans mapped; "
            f"fixes rejected: {rejected or 'none'}"
        )
    stamps_s = (np.asarray(stamps_ns, dtype=np.int64) - int(stamps_ns[0])) * 1e-9
    t_fix = np.array([f.stamp_s for f in fixes]) - int(stamps_ns[0]) * 1e-9
    traj, which = _trajectory_at(stamps_s, np.asarray(poses, dtype=np.float64), t_fix, gps.lever_arm_m)
    enu = np.array([fixes[k].position_enu for k in which]).reshape(-1, 3)
    spread = float(np.max(np.linalg.norm(enu[:, :2] - enu[:, :2].mean(0), axis=1))) * 2.0 if len(enu) else 0.0
    if len(which) < MIN_PAIRS or spread < MIN_SPREAD_M:
        raise GeorefError(
            f"{len(which)} GPS fixes fall within the mapped trajectory, spanning {spread:.1f} m "
            f"(need {MIN_PAIRS} fixes over {MIN_SPREAD_M:.0f} m) to fix the map's heading"
        )
    cov = np.array([fixes[k].cov_enu for k in which])
    var = np.column_stack([np.maximum(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]), 1e-4), np.maximum(cov[:, 2, 2], 1e-4)])
    # The fit is of ENU <- map (the fixes are the target): p_enu = Rz(yaw) p_map + t.
    fit = fit_yaw_translation(enu, traj, var)
    tilt, sigma_tilt, translation = _fit_tilt(enu, traj, var, fit)
    R = exp_so3(np.array([tilt[0], tilt[1], 0.0])) @ rot_z(fit.yaw_rad)
    residual = enu - (traj @ R.T + translation)
    # Uncertainty from the scatter of the residuals (GPS noise and what the map did not absorb).
    n = len(residual)
    sigma_h = float(np.sqrt(np.sum(residual[:, :2] ** 2) / max(2 * n - 3, 1)))
    sigma_z = float(np.sqrt(np.sum((residual[:, 2] - residual[:, 2].mean()) ** 2) / max(n - 3, 1)))
    centred = traj[:, :2] - traj[:, :2].mean(0)
    spread_m2 = float(np.sum(centred**2))
    sigma_yaw = sigma_h / np.sqrt(spread_m2) if spread_m2 > 0 else float("inf")
    return Georeference(
        origin_lla=gps.converter.origin_lla,
        yaw_rad=fit.yaw_rad,
        translation_m=translation,
        tilt_rad=tilt,
        sigma_tilt_rad=sigma_tilt,
        sigma_yaw_rad=float(sigma_yaw),
        sigma_xy_m=sigma_h / np.sqrt(n),
        sigma_z_m=sigma_z / np.sqrt(n),
        residual=residual,
        fix_times_s=t_fix[which] + int(stamps_ns[0]) * 1e-9,
        fixes_rejected=rejected,
    )


def _fit_tilt(enu: np.ndarray, traj: np.ndarray, var: np.ndarray, fit) -> tuple[np.ndarray, float, np.ndarray]:
    """The map frame's small tilt from the fixes' heights, after the yaw fit: with q the
    yawed trajectory, a rotation (wx, wy) about ENU east and north lifts q by wx qy - wy qx,
    fitted with the height offset by weighted least squares (the yaw fit's robust weights).
    A tilt the track cannot determine (too short, or a straight line: nothing across it)
    to MAX_TILT_SIGMA_RAD is left at zero. Returns (tilt (2,) rad, the larger of its two
    sigmas, the translation refitted with it)."""
    q = traj @ rot_z(fit.yaw_rad).T
    w = fit.weight / var[:, 1]
    centre = np.average(q[:, :2], axis=0, weights=w)
    qx, qy = q[:, 0] - centre[0], q[:, 1] - centre[1]
    A = np.column_stack([qy, -qx, np.ones(len(q))])
    b = enu[:, 2] - q[:, 2]
    normal = (A.T * w) @ A
    solution, *_ = np.linalg.lstsq(normal, (A.T * w) @ b, rcond=None)
    # Covariance of weighted least squares: the variance of unit weight times (Aᵀ W A)⁻¹.
    unit_variance = float(np.sum(w * (b - A @ solution) ** 2)) / max(len(b) - 3, 1)
    # A straight track leaves the tilt about its own line free: (Aᵀ W A) is then singular.
    cov = unit_variance * np.linalg.inv(normal) if np.linalg.cond(normal) < 1e10 else np.full((3, 3), np.inf)
    sigma = float(np.sqrt(max(cov[0, 0], cov[1, 1])))
    tilt = solution[:2]
    if not (sigma < MAX_TILT_SIGMA_RAD and np.all(np.abs(tilt) < MAX_TILT_RAD)):
        tilt = np.zeros(2)
    R = exp_so3(np.array([tilt[0], tilt[1], 0.0])) @ rot_z(fit.yaw_rad)
    gap = enu - traj @ R.T
    translation = np.array(
        [
            np.average(gap[:, 0], weights=fit.weight / var[:, 0]),
            np.average(gap[:, 1], weights=fit.weight / var[:, 0]),
            np.average(gap[:, 2], weights=w),
        ]
    )
    return np.asarray(tilt, dtype=float), sigma, translation


def _rejected_counts(gps: GpsFactorizer) -> dict[str, int]:
    counts: dict[str, int] = {}
    for _, reason, _ in gps.rejected:
        counts[reason] = counts.get(reason, 0) + 1
    return counts


def rejected_fixes(gps: GpsFactorizer) -> list[dict]:
    """The fixes the validation or the outlier gate turned away, with why (the first few hundred)."""
    return [
        {"stamp_s": t, "reason": reason, **({"enu_m": np.round(p, 3).tolist()} if p is not None else {})}
        for t, reason, p in gps.rejected[:MAX_REJECTED_LISTED]
    ]


# --- before the run ------------------------------------------------------------------------


def utm_epsg_for(lat_deg: float, lon_deg: float) -> int:
    """The WGS84 UTM zone's EPSG code at a position, from pyproj's database: the regular
    6-degree zones (the first of two on a zone border). The grid's Norway and Svalbard
    exceptions are not applied; output.utm_epsg sets any zone."""
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    found = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon_deg, lat_deg, lon_deg, lat_deg))
    if not found:
        raise GeorefError(f"no UTM zone contains latitude {lat_deg:.6f}, longitude {lon_deg:.6f} (polar?)")
    return int(sorted(found, key=lambda c: c.code)[0].code)


def check_frame(cfg, has_gps: bool, gps_type: str | None, gps_topic: str) -> None:
    """Before the run: ``output.frame`` enu/utm needs GPS in the bag (utm a NavSatFix), and
    ``output.utm_epsg`` must name a projected CRS in metres."""
    frame = cfg.output.frame
    if frame == "map":
        return
    if not has_gps:
        raise ConfigError(
            f"output.frame is '{frame}', which places the map with GPS, but the GPS topic '{gps_topic}' "
            "is not in the bag: set topics.gps (LIO-SAM gpsTopic) to its NavSatFix topic, or output.frame: map"
        )
    if frame == "utm" and gps_type is not None and not gps_type.endswith("NavSatFix"):
        raise ConfigError(
            f"output.frame 'utm' needs latitude/longitude, but the GPS topic '{gps_topic}' is {gps_type} in a "
            "local frame: use a sensor_msgs/NavSatFix topic, or output.frame: enu (that frame) or map"
        )
    if cfg.output.utm_epsg is not None:
        from pyproj import CRS
        from pyproj.exceptions import CRSError

        try:
            crs = CRS.from_epsg(cfg.output.utm_epsg)
        except CRSError as exc:
            raise ConfigError(
                f"output.utm_epsg {cfg.output.utm_epsg} is not an EPSG code pyproj knows ({exc})"
            ) from None
        unit = crs.axis_info[0].unit_name if crs.axis_info else ""
        if not crs.is_projected or unit not in ("metre", "meter"):
            raise ConfigError(
                f"output.utm_epsg {cfg.output.utm_epsg} is {crs.name}, not a projected CRS in metres: "
                "give a UTM zone such as 32632 (WGS 84 / UTM zone 32N)"
            )


def check_fixes(reader, cfg, start_s: float | None = None, duration_s: float | None = None) -> None:
    """Before the run, for ``output.frame`` enu or utm: the mapped part of the bag holds GPS
    that can place the map (MIN_PAIRS usable fixes spread over MIN_SPREAD_M), and in utm the
    first fix lies in a UTM zone unless ``output.utm_epsg`` names the CRS. Reads the GPS
    topic until that is shown; the fit at the end can still fail (the fixes must also fall on
    the mapped trajectory), and then the map-frame results are kept."""
    from lio.factors.gps import validate_fix

    frame = cfg.output.frame
    if frame == "map":
        return
    reasons: dict[str, int] = {}
    first = None
    usable = 0
    far_m = 0.0
    for msg in reader.gps_records(start_s, duration_s):
        why = validate_fix(msg)
        if why is not None:
            reasons[why] = reasons.get(why, 0) + 1
            continue
        usable += 1
        if first is None:
            first = msg
            if frame == "utm" and cfg.output.utm_epsg is None:
                try:
                    utm_epsg_for(msg.latitude_deg, msg.longitude_deg)
                except GeorefError:
                    raise ConfigError(
                        f"output.frame utm: the first GPS fix is at latitude {msg.latitude_deg:.4f}, outside the UTM "
                        "zones (80°S to 84°N); near the poles set output.utm_epsg to a polar projection such as "
                        "5041 or 5042 (UPS north or south), or use output.frame: enu"
                    ) from None
        far_m = max(far_m, _distance_m(first, msg))
        if usable >= MIN_PAIRS and far_m >= MIN_SPREAD_M:
            return
    rejected = ", ".join(f"{n} {why}" for why, n in sorted(reasons.items())) or "none"
    raise ConfigError(
        f"output.frame is '{frame}', but the GPS in the part of the bag to map cannot place the map: {usable} usable "
        f"fixes spread over {far_m:.1f} m (need {MIN_PAIRS} over {MIN_SPREAD_M:.0f} m; rejected: {rejected}); "
        "use output.frame: map, or a bag part with GPS"
    )


def _distance_m(a, b) -> float:
    if hasattr(a, "latitude_deg"):
        import pymap3d  # here: a run without GPS fixes does not load it

        e, n, _ = pymap3d.geodetic2enu(b.latitude_deg, b.longitude_deg, 0.0, a.latitude_deg, a.longitude_deg, 0.0)
        return float(np.hypot(e, n))
    return float(np.linalg.norm(np.asarray(b.position_m)[:2] - np.asarray(a.position_m)[:2]))


# --- GeoJSON -------------------------------------------------------------------------------


def _lon_lat_h(lla: np.ndarray) -> list[list[float]]:
    """RFC 7946 positions: [longitude, latitude, height], to about a millimetre."""
    return [[round(float(lon), 9), round(float(lat), 9), round(float(h), 3)] for lat, lon, h in lla]


def geojson(
    geo: Georeference,
    stamps_ns: np.ndarray,
    poses: np.ndarray,
    keyframe_stamps_ns: np.ndarray,
    keyframe_poses: np.ndarray,
    gps: GpsFactorizer,
) -> dict:
    """trajectory.geojson (RFC 7946, WGS84 lon/lat): the optimised LiDAR trajectory as a
    LineString, each keyframe as a Point with its time, and the GPS fixes as Points with their
    status (accepted, or outlier when the innovation gate rejected them)."""
    features = [
        {
            "type": "Feature",
            "geometry": {"type": "LineString", "coordinates": _lon_lat_h(geo.geodetic(poses[:, :3, 3]))},
            "properties": {
                "kind": "trajectory",
                "frame": "LiDAR",
                "poses": int(len(poses)),
                "start_time_s": int(stamps_ns[0]) * 1e-9,
                "end_time_s": int(stamps_ns[-1]) * 1e-9,
            },
        }
    ]
    for k, (stamp, lla) in enumerate(zip(keyframe_stamps_ns, geo.geodetic(keyframe_poses[:, :3, 3]))):
        features.append(_point(lla, {"kind": "keyframe", "keyframe": k, "time_s": int(stamp) * 1e-9}))
    converter = EnuConverter(geo.origin_lla)
    for fix in gps.accepted:
        lla = converter.to_geodetic(fix.position_enu)
        features.append(_point(lla, {"kind": "gps_fix", "status": "accepted", "time_s": fix.stamp_s}))
    for stamp, reason, enu in gps.rejected:
        if enu is not None:
            lla = converter.to_geodetic(enu)
            features.append(_point(lla, {"kind": "gps_fix", "status": reason, "time_s": stamp}))
    return {"type": "FeatureCollection", "features": features}


def _point(lla: np.ndarray, properties: dict) -> dict:
    return {
        "type": "Feature",
        "geometry": {"type": "Point", "coordinates": _lon_lat_h([lla])[0]},
        "properties": properties,
    }


def crs_for(geo: Georeference, frame: str):
    """The pyproj CRS of ``frame``'s coordinates: the EPSG projection for utm, a local
    engineering CRS (named after the ENU origin) for enu."""
    from pyproj import CRS

    if frame == "utm":
        return CRS.from_epsg(geo.epsg)
    if geo.origin_lla is not None:
        lat, lon, h = geo.origin_lla
        name = f"ENU about {lat:.9f} {lon:.9f} {h:.3f} m (WGS 84 ellipsoidal)"
    else:
        name = "ENU: the GPS odometry frame"
    return CRS.from_wkt(
        f'ENGCRS["{name}",EDATUM["{name}"],CS[Cartesian,3],AXIS["easting (E)",east,ORDER[1]],'
        'AXIS["northing (N)",north,ORDER[2]],AXIS["ellipsoidal height (h)",up,ORDER[3]],LENGTHUNIT["metre",1]]'
    )
