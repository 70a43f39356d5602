"""The image-projection stage (LIO-SAM's imageProjection): one scan into the range image, the
kept points deskewed with the sweep's motion into the LiDAR frame at the header stamp.

The range image is built from the raw points (as LIO-SAM: ranges before deskew), so it, and
the feature choice made on its ranges, do not depend on the motion: ``project_scan`` can run
ahead of the scan-to-map stage; ``deskew_cloud`` needs the sweep's motion.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lio.config import Sensor
from lio.features.projection import OrganizedCloud, project
from lio.io.records import Scan, SweepMotion


def project_scan(scan: Scan, sensor: Sensor) -> OrganizedCloud:
    """The scan's range image, raw (not deskewed) points."""
    return project(
        scan.xyz,
        scan.intensity,
        scan.ring,
        n_scan=sensor.n_scan,
        horizon_scan=sensor.horizon_scan,
        min_range_m=sensor.min_range_m,
        max_range_m=sensor.max_range_m,
        downsample_rate=sensor.downsample_rate,
    )


def deskew_cloud(raw: OrganizedCloud, scan: Scan, motion: SweepMotion) -> OrganizedCloud:
    """A copy of ``raw`` with its points deskewed by the sweep's motion (ranges stay raw)."""
    # Imported here: the bag helper projects scans and never deskews, and the deskew's module
    # loads gtsam (0.06 s of the helper's start-up, beside the run's own imports).
    from lio.features.deskew import deskew_organised

    if len(motion.T_ref_pose) == 1 and np.array_equal(motion.T_ref_pose[0], np.eye(4)):
        # One pose, the identity (deskew off: every point time 0): the points as they are,
        # the same bits as moving them by the identity.
        return dataclasses.replace(raw, xyz=raw.xyz.astype(np.float32, copy=True))
    xyz = deskew_organised(raw.xyz, scan.t_rel_s, raw.index, raw.column, motion.times_rel_s, motion.T_ref_pose)
    return dataclasses.replace(raw, xyz=xyz)
