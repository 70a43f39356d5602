"""The image-projection stage (LIO-SAM's imageProjection): one scan into the range image, the
kept points deskewed with the sweep's motion into the LiDAR frame at the header stamp."""

from __future__ import annotations

import numpy as np

from lio.config import Sensor
from lio.features.deskew import deskew_points
from lio.features.projection import OrganizedCloud, project
from lio.records import Scan, SweepMotion


def image_projection(scan: Scan, motion: SweepMotion, sensor: Sensor) -> OrganizedCloud:
    """As LIO-SAM: the range image is built from the raw ranges, then the kept points are deskewed."""
    cloud = project(
        scan.xyz,
        scan.intensity,
        scan.ring,
        n_scan=sensor.n_scan,
        horizon_scan=sensor.horizon_scan,
        min_range_m=sensor.min_range_m,
        max_range_m=sensor.max_range_m,
        downsample_rate=sensor.downsample_rate,
    )
    cloud.xyz = deskew_points(
        cloud.xyz.astype(np.float64), scan.t_rel_s[cloud.index], motion.times_rel_s, motion.T_ref_pose
    ).astype(np.float32)
    return cloud
