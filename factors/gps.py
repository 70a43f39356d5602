"""GPS into the keyframe graph: NavSatFix → ENU, an outlier gate, ENU → map, GPS factors.

LIO-SAM expects GPS as nav_msgs/Odometry already in its map frame (robot_localization's
navsat_transform with the 9-axis IMU's heading). We take sensor_msgs/NavSatFix directly:

1. ``validate_fix`` drops fixes that cannot be used (no fix, NaN, absurd covariance).
2. ``EnuConverter`` turns lat/lon/alt into East-North-Up metres about the first valid fix.
3. ``GpsOutlierFilter`` (constant-velocity Kalman filter) rejects multipath jumps.
4. ``EnuMapAlignment`` estimates map ← ENU (yaw + translation) from keyframe/GPS pairs, so
   no magnetometer heading is needed.
5. ``GpsFactorizer`` applies LIO-SAM's gating per keyframe and builds ``gtsam.GPSFactor``.

nav_msgs/Odometry GPS (``GpsOdom``) skips step 2: its position is used as ENU directly, as
LIO-SAM does; the alignment then only has to find a (usually near-identity) transform.
"""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from lio.config import Gps
from lio.geometry import rot_z
from lio.io.records import GpsFix, GpsOdom

# A variance above this (100 m sigma) is a receiver saying "I do not know": skip the fix.
MAX_VARIANCE_M2 = 1e4
# An all-zero covariance means "unknown" (NavSatFix COVARIANCE_TYPE_UNKNOWN, or a driver that
# never fills it). LIO-SAM floors GPS noise at 1 m², so 1 m² per axis is what LIO-SAM itself
# would have used for such a fix; it also passes LIO-SAM's default gpsCovThreshold (2 m²).
UNKNOWN_VARIANCE_M2 = 1.0
# Floor for the filter's measurement noise, so an RTK fix claiming 0 m² keeps S invertible.
MIN_FILTER_VARIANCE_M2 = 1e-4
# LIO-SAM's GPS factor noise floor and its "keyframes span" gate.
GPS_NOISE_FLOOR_M2 = 1.0
KEYFRAME_SPAN_MIN_M = 5.0

# The outlier gate's track: position and velocity, ENU. It observes the position, and has no
# control input (gtsam's KalmanFilter asks for one).
_STATE_DIM = 6
_OBSERVE_POSITION = np.hstack([np.eye(3), np.zeros((3, 3))])
_NO_CONTROL_B = np.zeros((_STATE_DIM, 1))
_NO_CONTROL_U = np.zeros(1)

SKIP_REASONS = ("no_fix", "nan", "zero_position", "out_of_range", "invalid_covariance", "huge_covariance")


@dataclass
class GpsMeasurement:
    """One usable GPS position, ENU metres about the converter's origin."""

    stamp_s: float
    position_enu: np.ndarray  # (3,)
    cov_enu: np.ndarray  # (3, 3) m²


def _covariance(msg: GpsFix | GpsOdom) -> np.ndarray:
    return np.asarray(msg.covariance_enu if isinstance(msg, GpsFix) else msg.covariance, dtype=float)


def validate_fix(msg: GpsFix | GpsOdom) -> str | None:
    """Why this GPS message cannot be used (one of ``SKIP_REASONS``), or None if it can."""
    cov = _covariance(msg)
    if isinstance(msg, GpsFix):
        if msg.status < 0:
            return "no_fix"
        lla = np.array([msg.latitude_deg, msg.longitude_deg, msg.altitude_m], dtype=float)
        xy = lla[:2]
    else:
        lla = np.asarray(msg.position_m, dtype=float).reshape(-1)
        xy = lla[:2]
    if not (np.all(np.isfinite(lla)) and np.all(np.isfinite(cov))):
        return "nan"
    # Drivers publish 0/0 before the first fix; LIO-SAM skips such points as well.
    if np.all(np.abs(xy) < 1e-9):
        return "zero_position"
    if isinstance(msg, GpsFix) and (abs(msg.latitude_deg) > 90.0 or abs(msg.longitude_deg) > 180.0):
        return "out_of_range"
    if cov.shape != (3, 3) or np.any(np.diag(cov) < 0.0):
        return "invalid_covariance"
    if np.any(np.diag(cov) > MAX_VARIANCE_M2):
        return "huge_covariance"
    return None


def covariance_or_default(cov: np.ndarray) -> tuple[np.ndarray, bool]:
    """The covariance to use, and whether it was unknown (all zero) and replaced."""
    cov = np.asarray(cov, dtype=float)
    if not np.any(cov):
        return np.eye(3) * UNKNOWN_VARIANCE_M2, True
    return 0.5 * (cov + cov.T), False


class EnuConverter:
    """Geodetic (WGS84) ↔ ENU metres about an origin: the first valid fix unless one is given.

    NavSatFix's position_covariance is already ENU (ROS convention), so it is passed through.
    Over a few km, the tangent planes at the fix and at the origin differ by < 0.05°.
    """

    def __init__(self, origin_lla: tuple[float, float, float] | None = None):
        self.origin_lla = None if origin_lla is None else tuple(float(v) for v in origin_lla)

    def to_enu(self, fix: GpsFix) -> tuple[np.ndarray, np.ndarray]:
        """(position_enu (3,), cov_enu (3,3)); an unknown (all-zero) covariance becomes the default."""
        import pymap3d  # here: a run without GPS does not load it (12 ms)

        if self.origin_lla is None:
            self.origin_lla = (float(fix.latitude_deg), float(fix.longitude_deg), float(fix.altitude_m))
        e, n, u = pymap3d.geodetic2enu(fix.latitude_deg, fix.longitude_deg, fix.altitude_m, *self.origin_lla)
        cov, _ = covariance_or_default(fix.covariance_enu)
        return np.array([e, n, u], dtype=float), cov

    def to_geodetic(self, position_enu: np.ndarray) -> np.ndarray:
        """(N,3) or (3,) ENU metres → same shape of (lat_deg, lon_deg, alt_m)."""
        if self.origin_lla is None:
            raise ValueError("EnuConverter has no origin yet: convert a fix first or give origin_lla")
        import pymap3d

        p = np.asarray(position_enu, dtype=float)
        lat, lon, alt = pymap3d.enu2geodetic(p[..., 0], p[..., 1], p[..., 2], *self.origin_lla)
        return np.stack([lat, lon, alt], axis=-1)


class GpsOutlierFilter:
    """Constant-velocity Kalman filter on the ENU track with a chi-square innovation gate.
    The filter is gtsam's, which the run has loaded anyway (filterpy's import loaded
    scipy.stats: 0.35-0.7 s before the first scan).

    A fix whose Mahalanobis innovation exceeds ``gate_chi2`` (3 dof) is rejected and not fused,
    so a multipath jump of a few samples cannot drag the track. The filter re-initialises on
    the current fix (and accepts it) after a gap longer than ``max_gap_s`` (an outage: the
    prediction is stale) and after ``max_consecutive_rejections`` rejections in a row (the
    receiver really moved to a new solution; without this the gate would lock itself out).
    """

    def __init__(
        self,
        gate_chi2: float = 16.27,
        max_gap_s: float = 3.0,
        max_consecutive_rejections: int = 10,
        accel_psd: float = 2.0,
        init_velocity_sigma: float = 10.0,
    ):
        self.gate_chi2 = float(gate_chi2)
        self.max_gap_s = float(max_gap_s)
        self.max_consecutive_rejections = int(max_consecutive_rejections)
        self.accel_psd = float(accel_psd)  # white-acceleration spectral density, m²/s³
        self.init_velocity_sigma = float(init_velocity_sigma)  # m/s
        self._kf = gtsam.KalmanFilter(_STATE_DIM)
        self._state: gtsam.GaussianDensity | None = None  # mean and covariance, set at the first fix
        self._t_s: float | None = None
        self._rejections_in_row = 0
        self.last_chi2 = 0.0
        self.counts: Counter[str] = Counter()

    def _reinit(self, t_s: float, position: np.ndarray, cov: np.ndarray, why: str) -> None:
        P = np.zeros((_STATE_DIM, _STATE_DIM))
        P[:3, :3] = cov
        P[3:, 3:] = np.eye(3) * self.init_velocity_sigma**2
        self._state = self._kf.init(np.concatenate([position, np.zeros(3)]), P)
        self._t_s = t_s
        self._rejections_in_row = 0
        self.last_chi2 = 0.0
        self.counts[f"reinit_{why}"] += 1

    def _predict(self, dt: float) -> None:
        if dt <= 0.0:  # same or out-of-order stamp: test against the current state
            return
        eye = np.eye(3)
        F = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
        Q = self.accel_psd * np.block([[dt**3 / 3 * eye, dt**2 / 2 * eye], [dt**2 / 2 * eye, dt * eye]])
        self._state = self._kf.predictQ(self._state, F, _NO_CONTROL_B, _NO_CONTROL_U, Q)

    @property
    def mean(self) -> np.ndarray:
        """The track's state (6,) since the first fix: x y z vx vy vz, ENU metres and m/s."""
        return self._state.mean()

    @property
    def covariance(self) -> np.ndarray:
        """Its covariance (6,6)."""
        return self._state.covariance()

    def accept(self, t_s: float, position: np.ndarray, cov: np.ndarray) -> bool:
        """True if the fix at ``t_s`` (ENU metres, cov m²) is consistent with the track."""
        position = np.asarray(position, dtype=float).reshape(3)
        R = np.asarray(cov, dtype=float).reshape(3, 3) + np.eye(3) * MIN_FILTER_VARIANCE_M2
        if self._t_s is None:
            self._reinit(t_s, position, R, "first")
            return True
        if t_s - self._t_s > self.max_gap_s:
            self._reinit(t_s, position, R, "gap")
            return True
        self._predict(t_s - self._t_s)
        self._t_s = max(self._t_s, t_s)
        innovation = position - self.mean[:3]
        S = self.covariance[:3, :3] + R
        self.last_chi2 = float(innovation @ np.linalg.solve(S, innovation))
        if self.last_chi2 <= self.gate_chi2:
            self._state = self._kf.updateQ(self._state, _OBSERVE_POSITION, position, R)
            self._rejections_in_row = 0
            return True
        self._rejections_in_row += 1
        self.counts["rejected"] += 1
        if self._rejections_in_row >= self.max_consecutive_rejections:
            self._reinit(t_s, position, R, "lockout")
            return True
        return False


class EnuMapAlignment:
    """Rigid transform map ← ENU as yaw + translation (roll/pitch are gravity-aligned in both).

    Pairs are (keyframe position in the map frame, GPS ENU position at the same time). The fit
    is a weighted 2D Kabsch on xy (closed form for one angle) plus a weighted mean z offset,
    with Huber-style reweighting so a few bad pairs cannot tilt it. It is ready once the GPS
    track has spread ``min_distance_m`` from its first pair (a heading needs a baseline), then
    refitted every ``refit_every`` pairs until, past twice that spread, two fits agree
    (``stable``); then it is frozen.

    Drift: the map positions come from LiDAR odometry, which drifts, so the first fit absorbs
    a little of that drift. This is harmless: the GPS factors built with it then pull the
    graph onto the GPS track, later pairs come from the corrected poses, and each refit uses
    all pairs so far (robustly), so the estimate converges instead of following the drift.
    Freezing once stable keeps the factors already in the graph consistent with later ones.

    ``seed_yaw`` (a 9-axis IMU heading, LIO-SAM's useImuHeadingInitialization: the map is
    already ENU-aligned, yaw ≈ 0) makes the alignment ready after ``min_pairs_seeded`` pairs
    with the yaw held; once the track has spread, the yaw is estimated freely, which also
    absorbs magnetic declination and magnetometer error.
    """

    def __init__(
        self,
        min_distance_m: float = 20.0,
        refit_every: int = 10,
        stable_yaw_rad: float = np.deg2rad(0.1),
        stable_trans_m: float = 0.1,
        min_pairs_seeded: int = 3,
    ):
        self.min_distance_m = float(min_distance_m)
        self.refit_every = int(refit_every)
        self.stable_yaw_rad = float(stable_yaw_rad)
        self.stable_trans_m = float(stable_trans_m)
        self.min_pairs_seeded = int(min_pairs_seeded)
        self._map: list[np.ndarray] = []
        self._enu: list[np.ndarray] = []
        self._var: list[np.ndarray] = []  # (var_xy, var_z) per pair
        self._seed_yaw: float | None = None
        self._last_fit_n = 0
        self.ready = False
        self.stable = False
        self.yaw_rad = 0.0
        self.translation_m = np.zeros(3)
        self.residual_rms_m = float("nan")
        self.fits = 0

    def seed_yaw(self, yaw_rad: float) -> None:
        """Yaw of ENU in the map frame known from a magnetometer heading (≈ 0 with heading init)."""
        self._seed_yaw = float(yaw_rad)
        self.yaw_rad = float(yaw_rad)

    def set_transform(self, yaw_rad: float, translation_m: np.ndarray) -> None:
        """Use a known map ← ENU transform (e.g. GPS odometry already in the map frame): frozen."""
        self.yaw_rad = float(yaw_rad)
        self.translation_m = np.asarray(translation_m, dtype=float).reshape(3).copy()
        self.ready = self.stable = True

    @property
    def num_pairs(self) -> int:
        return len(self._map)

    @property
    def spread_m(self) -> float:
        """Largest horizontal distance of a GPS pair from the first one."""
        if not self._enu:
            return 0.0
        enu = np.asarray(self._enu)
        return float(np.max(np.linalg.norm(enu[:, :2] - enu[0, :2], axis=1)))

    @property
    def T_map_enu(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = rot_z(self.yaw_rad)
        T[:3, 3] = self.translation_m
        return T

    def enu_to_map(self, position_enu: np.ndarray) -> np.ndarray:
        """(N,3) or (3,) ENU → map frame."""
        p = np.asarray(position_enu, dtype=float)
        return p @ rot_z(self.yaw_rad).T + self.translation_m

    def add_pair(self, position_map: np.ndarray, position_enu: np.ndarray, cov_enu: np.ndarray) -> None:
        """Record one (map, ENU) pair and refit when due. Ignored once the fit is stable."""
        if self.stable:
            return
        cov = np.asarray(cov_enu, dtype=float).reshape(3, 3)
        self._map.append(np.asarray(position_map, dtype=float).reshape(3).copy())
        self._enu.append(np.asarray(position_enu, dtype=float).reshape(3).copy())
        self._var.append(np.array([max(0.5 * (cov[0, 0] + cov[1, 1]), 1e-4), max(cov[2, 2], 1e-4)]))
        spread_ok = self.spread_m >= self.min_distance_m
        if not self.ready:
            seeded_ok = self._seed_yaw is not None and self.num_pairs >= self.min_pairs_seeded
            if spread_ok or seeded_ok:
                self.fit()
        elif self.num_pairs - self._last_fit_n >= self.refit_every:
            yaw0, t0 = self.yaw_rad, self.translation_m.copy()
            self.fit()
            d_yaw = abs(np.angle(np.exp(1j * (self.yaw_rad - yaw0))))
            if (
                self.spread_m >= 2.0 * self.min_distance_m
                and d_yaw < self.stable_yaw_rad
                and np.linalg.norm(self.translation_m - t0) < self.stable_trans_m
            ):
                self.stable = True

    def fit(self, iterations: int = 5) -> None:
        """Weighted, robust fit from all pairs so far; the yaw is held at the seed until spread."""
        if not self._map:
            return
        m, e, var = np.asarray(self._map), np.asarray(self._enu), np.asarray(self._var)
        free_yaw = self._seed_yaw is None or self.spread_m >= self.min_distance_m
        fit = fit_yaw_translation(m, e, var, None if free_yaw else self._seed_yaw, iterations)
        self.yaw_rad, self.translation_m = fit.yaw_rad, fit.translation_m
        self.residual_rms_m = fit.residual_rms_m
        self.ready = True
        self._last_fit_n = len(m)
        self.fits += 1


@dataclass
class YawTranslationFit:
    """p_map = Rz(yaw) p_enu + t, fitted by ``fit_yaw_translation``."""

    yaw_rad: float
    translation_m: np.ndarray  # (3,)
    weight: np.ndarray  # (N,) final robust weights, 0..1
    residual_rms_m: float


def fit_yaw_translation(
    p_map: np.ndarray, p_enu: np.ndarray, var: np.ndarray, fixed_yaw_rad: float | None = None, iterations: int = 5
) -> YawTranslationFit:
    """Robust weighted fit of map <- ENU as a yaw and a translation (both frames gravity-aligned).

    ``var`` (N,2) holds each pair's horizontal and vertical variance. Closed form per iteration:
    a weighted 2D Kabsch for the yaw (unless ``fixed_yaw_rad``), the weighted mean z offset,
    then Huber weights with a scale from the median residual, so drift, which inflates every
    residual alike, keeps its weight and a few pairs far beyond the rest lose theirs.
    """
    m, e, var = np.asarray(p_map, float), np.asarray(p_enu, float), np.asarray(var, float)
    robust = np.ones(len(m))
    for _ in range(iterations):
        w = robust / var[:, 0]
        mc = (w[:, None] * m[:, :2]).sum(0) / w.sum()
        ec = (w[:, None] * e[:, :2]).sum(0) / w.sum()
        if fixed_yaw_rad is None:
            dm, de = m[:, :2] - mc, e[:, :2] - ec
            # argmin_yaw Σ w |dm − R(yaw) de|²: the angle of Σ w (de · dm, de × dm).
            cos_sum = np.sum(w * (de[:, 0] * dm[:, 0] + de[:, 1] * dm[:, 1]))
            sin_sum = np.sum(w * (de[:, 0] * dm[:, 1] - de[:, 1] * dm[:, 0]))
            yaw = float(np.arctan2(sin_sum, cos_sum))
        else:
            yaw = float(fixed_yaw_rad)
        R2 = rot_z(yaw)[:2, :2]
        t_xy = mc - R2 @ ec
        wz = robust / var[:, 1]
        t_z = float(np.sum(wz * (m[:, 2] - e[:, 2])) / wz.sum())
        residual = m - (e @ rot_z(yaw).T + np.array([*t_xy, t_z]))
        r = np.linalg.norm(residual, axis=1)
        k = max(1.0, 3.0 * 1.4826 * float(np.median(r)))
        robust = np.minimum(1.0, k / np.maximum(r, 1e-12))
    return YawTranslationFit(yaw, np.array([*t_xy, t_z]), robust, float(np.sqrt(np.mean(r**2))))


def _pose_cov_xy(pose_cov: np.ndarray | None) -> np.ndarray | None:
    """x/y position variances from (2,), (3,) variances, a (3,3) position or a (6,6) Pose3 marginal."""
    if pose_cov is None:
        return None
    c = np.asarray(pose_cov, dtype=float)
    if c.shape in ((2,), (3,)):
        return c[:2]
    if c.shape == (3, 3):
        return np.diag(c)[:2]
    if c.shape == (6, 6):  # gtsam Pose3 tangent order: rotation first, then translation
        return np.diag(c)[3:5]
    raise ValueError(f"pose covariance must be (2,), (3,), (3,3) or (6,6) (gtsam Pose3 order), got {c.shape}")


class GpsFactorizer:
    """Buffers GPS and decides, per keyframe, whether a GPS factor joins (LIO-SAM's gating).

    Feed every GPS message with ``add_measurement`` in bag order, and call
    ``factor_for_keyframe`` for each new keyframe once GPS up to ``stamp + max_time_diff_s``
    has been fed. ``counts`` says what happened to every message and keyframe.
    """

    def __init__(
        self,
        gps_cfg: Gps,
        origin_lla: tuple[float, float, float] | None = None,
        outlier_filter: GpsOutlierFilter | None = None,
        alignment: EnuMapAlignment | None = None,
        lever_arm_m=(0.0, 0.0, 0.0),
    ):
        self.cfg = gps_cfg
        self.converter = EnuConverter(origin_lla)
        self.outlier_filter = outlier_filter or GpsOutlierFilter(gate_chi2=gps_cfg.outlier_gate_chi2)
        self.alignment = alignment or EnuMapAlignment(min_distance_m=gps_cfg.alignment_min_distance_m)
        # The antenna in the keyframe's (LiDAR's) frame: the factors constrain the antenna, not
        # the LiDAR, when it is not at the LiDAR.
        self.lever_arm_m = np.asarray(lever_arm_m, dtype=float).reshape(3).copy()
        self.counts: Counter[str] = Counter()
        self._buffer: list[GpsMeasurement] = []  # sorted by stamp
        self._accepted: list[GpsMeasurement] = []
        self._outliers: list[GpsMeasurement] = []
        self.rejected: list[tuple[float, str, np.ndarray | None]] = []  # (stamp_s, reason, ENU or None)
        self._first_kf_map: np.ndarray | None = None
        self._last_factor_map: np.ndarray | None = None

    # --- measurements ---------------------------------------------------------------
    def add_measurement(self, msg: GpsFix | GpsOdom) -> bool:
        """Validate, convert to ENU, gate outliers and buffer; True if the message was kept."""
        self.counts["received"] += 1
        reason = validate_fix(msg)
        if reason is not None:
            self.counts[f"skipped_{reason}"] += 1
            self.rejected.append((float(msg.stamp_s), reason, None))
            return False
        cov_enu, unknown = covariance_or_default(_covariance(msg))
        if isinstance(msg, GpsFix):
            position_enu, _ = self.converter.to_enu(msg)
        else:  # already in a local metric frame (robot_localization): use it as ENU
            position_enu = np.asarray(msg.position_m, dtype=float).reshape(3).copy()
        if unknown:
            self.counts["unknown_covariance"] += 1
        m = GpsMeasurement(msg.stamp_s, position_enu, cov_enu)
        if not self.outlier_filter.accept(m.stamp_s, position_enu, cov_enu):
            self.counts["outliers"] += 1
            self._outliers.append(m)
            self.rejected.append((m.stamp_s, "outlier", position_enu))
            return False
        self.counts["accepted"] += 1
        self._accepted.append(m)
        bisect.insort(self._buffer, m, key=lambda g: g.stamp_s)
        return True

    def _usable(self, g: GpsMeasurement) -> bool:
        return max(g.cov_enu[0, 0], g.cov_enu[1, 1]) <= self.cfg.cov_threshold

    def _window(self, stamp_s: float) -> list[GpsMeasurement]:
        """Messages within ±max_time_diff_s of the stamp, nearest first. Messages too old to
        bracket a later keyframe are dropped."""
        dt = self.cfg.max_time_diff_s
        keep_s = max(dt, self.cfg.max_interpolation_gap_s)
        start = bisect.bisect_left(self._buffer, stamp_s - keep_s, key=lambda g: g.stamp_s)
        del self._buffer[:start]
        lo = bisect.bisect_left(self._buffer, stamp_s - dt, key=lambda g: g.stamp_s)
        stop = bisect.bisect_right(self._buffer, stamp_s + dt, key=lambda g: g.stamp_s)
        return sorted(self._buffer[lo:stop], key=lambda g: abs(g.stamp_s - stamp_s))

    def _interpolated(self, stamp_s: float) -> GpsMeasurement | None:
        """The antenna position at ``stamp_s``, linear between the usable fixes just before and
        just after it when they are at most max_interpolation_gap_s apart (a keyframe between
        two 5 Hz fixes is up to 0.1 s from the nearest: 1 m at 10 m/s). Its covariance is the
        larger of the two."""
        i = bisect.bisect_right(self._buffer, stamp_s, key=lambda g: g.stamp_s)
        if i == 0 or i == len(self._buffer):
            return None
        before, after = self._buffer[i - 1], self._buffer[i]
        if before.stamp_s == stamp_s:
            return before if self._usable(before) else None
        gap = after.stamp_s - before.stamp_s
        if gap > self.cfg.max_interpolation_gap_s or not (self._usable(before) and self._usable(after)):
            return None
        w = (stamp_s - before.stamp_s) / gap
        position = (1.0 - w) * before.position_enu + w * after.position_enu
        cov = before.cov_enu if np.trace(before.cov_enu) >= np.trace(after.cov_enu) else after.cov_enu
        return GpsMeasurement(stamp_s, position, cov)

    def antenna_map(self, position_map: np.ndarray, R_map_lidar: np.ndarray | None) -> np.ndarray:
        """The antenna's map position for a LiDAR at ``position_map`` with attitude ``R_map_lidar``."""
        if R_map_lidar is None or not self.lever_arm_m.any():
            return np.asarray(position_map, dtype=float).reshape(3).copy()
        return np.asarray(position_map, dtype=float).reshape(3) + np.asarray(R_map_lidar) @ self.lever_arm_m

    # --- keyframes ------------------------------------------------------------------
    def factor_for_keyframe(
        self,
        i: int,
        stamp_s: float,
        position_map: np.ndarray,
        pose_cov: np.ndarray | None,
        R_map_lidar: np.ndarray | None = None,
    ) -> gtsam.NonlinearFactor | None:
        """A GPS factor on X(i), or None with the reason counted.

        ``position_map`` is keyframe i's current position estimate (map frame, m) and
        ``R_map_lidar`` its attitude (needed for an antenna lever arm; None: no lever arm);
        ``pose_cov`` its marginal covariance: x/y variances (2,), a (3,3) position block or the
        (6,6) Pose3 marginal; None when the graph has none (the gate then passes).

        The GPS position is interpolated to the keyframe's time between the fixes either side
        (``_interpolated``); without such a pair, the nearest usable fix within
        ±max_time_diff_s is taken, as LIO-SAM does.
        """
        position_map = np.asarray(position_map, dtype=float).reshape(3)
        antenna = self.antenna_map(position_map, R_map_lidar)
        self.counts["keyframes"] += 1
        if self._first_kf_map is None:
            self._first_kf_map = position_map.copy()
        window = self._window(stamp_s)
        interpolated = self._interpolated(stamp_s)
        if interpolated is not None:
            self.counts["interpolated"] += 1
        paired = interpolated if interpolated is not None else (window[0] if window else None)
        if paired is not None and not self.alignment.stable:
            self.alignment.add_pair(antenna, paired.position_enu, paired.cov_enu)
            self.counts["alignment_pairs"] += 1

        # LIO-SAM's gates, in its order.
        if np.linalg.norm(position_map - self._first_kf_map) < KEYFRAME_SPAN_MIN_M:
            return self._skip("gate_keyframe_span")
        cov_xy = _pose_cov_xy(pose_cov)
        if cov_xy is not None and np.all(cov_xy < self.cfg.pose_cov_threshold):
            return self._skip("gate_pose_cov_small")
        if not window and interpolated is None:
            return self._skip("gate_no_gps_in_window")
        usable = [interpolated] if interpolated is not None else [g for g in window if self._usable(g)]
        if not usable:
            return self._skip("gate_gps_cov_too_large")
        if not self.alignment.ready:
            return self._skip("waiting_for_alignment")
        gps = usable[0]
        R = self.alignment.T_map_enu[:3, :3]
        point_map = self.alignment.enu_to_map(gps.position_enu)
        var_map = np.diag(R @ gps.cov_enu @ R.T).copy()
        if not self.cfg.use_elevation:
            # GPS altitude is poor; LIO-SAM keeps the keyframe's own z with a loose noise.
            point_map[2] = antenna[2]
            var_map[2] = 0.01
        if (
            self._last_factor_map is not None
            and np.linalg.norm(point_map - self._last_factor_map) < self.cfg.min_spacing_m
        ):
            return self._skip("gate_min_spacing")
        self._last_factor_map = point_map.copy()
        self.counts["factors_added"] += 1
        noise = gtsam.noiseModel.Diagonal.Variances(np.maximum(var_map, GPS_NOISE_FLOOR_M2))
        if R_map_lidar is not None and self.lever_arm_m.any():
            return gtsam.GPSFactorArm(X(i), point_map, self.lever_arm_m, noise)
        return gtsam.GPSFactor(X(i), point_map, noise)

    def _skip(self, reason: str) -> None:
        self.counts[reason] += 1
        return None

    # --- for plots and the report ---------------------------------------------------
    @property
    def fixes_enu(self) -> np.ndarray:
        """(N,3) accepted GPS positions, ENU metres."""
        return np.array([m.position_enu for m in self._accepted]).reshape(-1, 3)

    @property
    def accepted(self) -> list[GpsMeasurement]:
        """Every fix the filters accepted, in bag order (ENU about ``converter.origin_lla``)."""
        return list(self._accepted)

    @property
    def fix_times_s(self) -> np.ndarray:
        return np.array([m.stamp_s for m in self._accepted], dtype=float)

    @property
    def outliers(self) -> list[GpsMeasurement]:
        """The fixes the outlier filter rejected, in bag order."""
        return list(self._outliers)

    @property
    def outliers_enu(self) -> np.ndarray:
        """(N,3) fixes the outlier filter rejected, ENU metres."""
        return np.array([m.position_enu for m in self._outliers]).reshape(-1, 3)

    def fixes_map(self) -> np.ndarray:
        """(N,3) accepted fixes in the map frame; (0,3) until the alignment is ready."""
        if not self.alignment.ready:
            return np.zeros((0, 3))
        return self.alignment.enu_to_map(self.fixes_enu)
