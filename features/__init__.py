"""features: one scan in, deskewed and organised, LOAM corner and surface features out.

Pure functions on numpy arrays; nothing here imports ``lio`` except ``lio.errors``.
"""
from lio.features.deskew import constant_velocity_poses, deskew_points, interpolate_poses, relative_poses
from lio.features.extraction import Features, curvature, extract_features, unreliable_mask
from lio.features.projection import OrganizedCloud, azimuth_columns, project
from lio.features.voxel import voxel_downsample

__all__ = [
    "Features",
    "OrganizedCloud",
    "azimuth_columns",
    "constant_velocity_poses",
    "curvature",
    "deskew_points",
    "extract_features",
    "interpolate_poses",
    "project",
    "relative_poses",
    "unreliable_mask",
    "voxel_downsample",
]
