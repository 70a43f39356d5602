"""GPS fixes (sensor_msgs/NavSatFix) from the true antenna position, with an outage.

The antenna is at the LiDAR unless an offset (LiDAR frame) is given. ENU positions are turned into latitude/longitude/altitude with
pymap3d from the world origin. Noise is white, horizontal sigma HORIZONTAL_SIGMA_M and vertical
twice that (GNSS geometry makes height worse); the covariance reported is exactly that noise
(DIAGONAL_KNOWN). During the outage no messages are sent at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d

from lio.sim.trajectory import Trajectory

ORIGIN_LAT_LON_ALT = (49.0, 8.4, 110.0)  # Karlsruhe-like; deg, deg, m (WGS84 ellipsoid)
HORIZONTAL_SIGMA_M = 0.7
VERTICAL_SIGMA_M = 1.4
OUTAGE_S = 8.0
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
STATUS_FIX = 0


@dataclass
class GpsData:
    t_s: np.ndarray  # (K,) seconds from the start of the run
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    enu_true_m: np.ndarray  # (K,3)
    covariance: np.ndarray  # (9,) row-major ENU, m^2
    outage_s: tuple[float, float]  # [start, end) with no fixes


def outage_window(duration_s: float) -> tuple[float, float]:
    """A few seconds in the middle of the run (shorter for very short runs)."""
    length = min(OUTAGE_S, 0.1 * duration_s)
    start = 0.5 * duration_s
    return start, start + length


def simulate_gps(
    traj: Trajectory,
    rate_hz: float,
    rng: np.random.Generator,
    horizontal_sigma_m: float = HORIZONTAL_SIGMA_M,
    antenna_lidar_m=(0.0, 0.0, 0.0),
    covered=None,
) -> GpsData:
    """Fixes at ``rate_hz`` of the antenna at ``antenna_lidar_m`` (LiDAR frame), horizontal noise
    ``horizontal_sigma_m`` (vertical twice that). ``covered(xy) -> bool array``: no fix where it
    is true (in a tunnel), besides the outage."""
    if not 1.0 <= rate_hz <= 10.0:
        raise ValueError(f"gps_rate_hz must be within 1-10 Hz, got {rate_hz}")
    if not 0.0 < horizontal_sigma_m <= 10.0:
        raise ValueError(f"gps_sigma_m must be within (0, 10] m, got {horizontal_sigma_m}")
    k = np.arange(int(np.floor(traj.duration_s * rate_hz + 1e-9)) + 1)
    t = k / rate_hz
    outage = outage_window(traj.duration_s)
    sigma = horizontal_sigma_m * np.array([1.0, 1.0, VERTICAL_SIGMA_M / HORIZONTAL_SIGMA_M])
    R, p = traj.pose(t)
    p = p + R @ np.asarray(antenna_lidar_m, dtype=float)
    noisy = p + rng.normal(0.0, 1.0, p.shape) * sigma  # drawn for all, then the outage is cut
    keep = (t < outage[0]) | (t >= outage[1])
    if covered is not None:
        keep &= ~covered(p[:, :2])
    lat0, lon0, alt0 = ORIGIN_LAT_LON_ALT
    lat, lon, alt = pymap3d.enu2geodetic(noisy[:, 0], noisy[:, 1], noisy[:, 2], lat0, lon0, alt0)
    cov = np.diag(sigma**2).ravel()
    return GpsData(t[keep], np.asarray(lat)[keep], np.asarray(lon)[keep], np.asarray(alt)[keep], p[keep], cov, outage)
