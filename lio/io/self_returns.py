"""Returns from the sensor's own vehicle (roof, bonnet, mirrors; a backpack frame, the
operator's head), found before the run.

They stay where they are in the sensor frame while the scene moves past, so at the start of a
LiDAR-only run they pull the registration toward standing still, and in the map they smear a
ghost of the vehicle along the route. LIO-SAM's answer is lidarMinRange (``sensor.min_range_m``)
set by hand. Here scans spread over the part of the bag to map are compared: near voxels
(within SELF_RANGE_M) hit in at least SELF_PERSIST of them, while the far field changed between
them (the sensor moved; at rest everything persists), are the vehicle. When they hold enough
of the points, the run's minimum range is raised past them, said in the log and the report,
and kept in the run's config.yaml, so a rerun from it does the same.
"""

from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger("lio")

SELF_RANGE_M = 4.0  # the vehicle's own returns lie within this of the sensor
SELF_VOXEL_M = 0.2
SELF_SAMPLES = 6
SELF_PERSIST = 0.75  # a near voxel hit in this share of the sampled scans is the vehicle
SELF_MIN_SHARE = 0.01  # the vehicle's points must be at least this share of a scan to matter
FAR_RANGE_M = (8.0, 60.0)
FAR_VOXEL_M = 1.0
FAR_MIN_Z_M = -0.5  # far points above this height (sensor frame) tell whether the sensor moved
MOVED_MAX_OVERLAP = 0.5  # far voxels shared by consecutive samples: below this the sensor moved
MARGIN_M = 0.1


def _keys(xyz: np.ndarray, leaf_m: float) -> np.ndarray:
    """Voxel keys of ``xyz``, packed into one int64 each (21 bits per axis)."""
    k = np.floor(xyz / leaf_m).astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def detect(clouds) -> dict | None:
    """{"radius_m", "share", "voxels", "samples"} of the vehicle's returns in ``clouds`` ((N,3)
    each, sensor frame), or None when there are none (or the sensor did not move between them)."""
    clouds = [np.asarray(c, dtype=np.float64) for c in clouds if len(c) >= 100]
    if len(clouds) < 3:
        return None
    near_keys, far_sets, near_pts = [], [], []
    for xyz in clouds:
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        r = np.sqrt(x * x + y * y + z * z)  # np.linalg.norm's sum, column by column (faster)
        near = xyz[r < SELF_RANGE_M]
        keys = _keys(near, SELF_VOXEL_M)
        near_pts.append((near, keys, len(xyz)))
        near_keys.append(np.unique(keys))
        # Above the sensor's feet: the ground looks the same wherever a level sensor stands.
        far = (r > FAR_RANGE_M[0]) & (r < FAR_RANGE_M[1]) & (xyz[:, 2] > FAR_MIN_Z_M)
        far_sets.append(np.unique(_keys(xyz[far], FAR_VOXEL_M)))
    overlaps = [
        len(np.intersect1d(a, b, assume_unique=True)) / max(min(len(a), len(b)), 1)
        for a, b in zip(far_sets, far_sets[1:])
    ]
    if not overlaps or float(np.median(overlaps)) > MOVED_MAX_OVERLAP:
        return None  # at rest, or too little far field to tell: every near return persists
    keys, counts = np.unique(np.concatenate(near_keys), return_counts=True)
    persistent = keys[counts >= SELF_PERSIST * len(clouds)]
    if not len(persistent):
        return None
    shares, radii = [], []
    for near, k, n_all in near_pts:
        hit = np.isin(k, persistent)
        shares.append(hit.sum() / n_all)
        if hit.any():
            radii.append(float(np.percentile(np.linalg.norm(near[hit], axis=1), 99.5)))
    share = float(np.median(shares)) if shares else 0.0
    if share < SELF_MIN_SHARE or not radii:
        return None
    return {"radius_m": float(np.max(radii)), "share": share, "voxels": int(len(persistent)), "samples": len(clouds)}


def adapt(reader, cfg, start_s: float | None, duration_s: float | None):
    """(config for the run, report entry or None): ``cfg``'s minimum range raised past the
    vehicle's returns when scans spread over the part of the bag to map show them."""
    lo = start_s or 0.0
    hi = reader.duration_s if duration_s is None else min(lo + duration_s, reader.duration_s)
    if hi - lo <= 0:
        return cfg, None
    found = detect(reader.xyz_at(np.linspace(lo, hi, SELF_SAMPLES + 2)[1:-1]))
    if found is None or found["radius_m"] + MARGIN_M <= cfg.sensor.min_range_m:
        return cfg, found and {**found, "min_range_m": cfg.sensor.min_range_m, "changed": False}
    min_range = float(np.ceil((found["radius_m"] + MARGIN_M) * 10.0) / 10.0)
    out = cfg.model_copy(deep=True)
    out.sensor.min_range_m = min(min_range, out.sensor.max_range_m * 0.5)
    message = (
        f"{100 * found['share']:.0f} % of the points are returns from the sensor's own vehicle (still in the "
        f"sensor frame while the scene moves, within {found['radius_m']:.1f} m): sensor.min_range_m "
        f"(lidarMinRange) raised from {cfg.sensor.min_range_m:g} to {out.sensor.min_range_m:g} m for this run; set it "
        "in your config to keep it"
    )
    log.warning(message)
    return out, {**found, "min_range_m": out.sensor.min_range_m, "changed": True, "warning": message}
