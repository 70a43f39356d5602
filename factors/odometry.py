"""Noise models and factors of the keyframe pose graph (LIO-SAM's mapOptimization).

Keys are ``X(i)`` for keyframe ``i``. Sigmas are in gtsam's Pose3 tangent order: rotation
(rad, x y z) then translation (m, x y z), both in the body frame of the pose.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from lio.geometry import to_pose3

# LIO-SAM's first-keyframe prior: variances 1e-2 rad² (rotation) and 1e8 m² (translation).
# The translation is left free on purpose: the map origin is arbitrary, and a GPS factor may
# move the whole graph without fighting the prior.
PRIOR_SIGMAS = np.sqrt(np.array([1e-2, 1e-2, 1e-2, 1e8, 1e8, 1e8]))
# LIO-SAM's keyframe-to-keyframe odometry: variances 1e-6 rad² and 1e-4 m².
ODOMETRY_SIGMAS = np.sqrt(np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4]))

PRIOR_NOISE = gtsam.noiseModel.Diagonal.Sigmas(PRIOR_SIGMAS)
ODOMETRY_NOISE = gtsam.noiseModel.Diagonal.Sigmas(ODOMETRY_SIGMAS)


def _noise(sigmas: np.ndarray) -> gtsam.noiseModel.Diagonal:
    if sigmas is PRIOR_SIGMAS:
        return PRIOR_NOISE
    if sigmas is ODOMETRY_SIGMAS:
        return ODOMETRY_NOISE
    sigmas = np.asarray(sigmas, dtype=float)
    if sigmas.shape != (6,) or not np.all(sigmas > 0):
        raise ValueError(f"pose sigmas must be 6 positive numbers (rot x3, trans x3), got {sigmas}")
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)


def prior_factor(i: int, T_map_kf: np.ndarray, sigmas: np.ndarray = PRIOR_SIGMAS) -> gtsam.PriorFactorPose3:
    """Prior on keyframe ``i`` at ``T_map_kf``."""
    return gtsam.PriorFactorPose3(X(i), to_pose3(T_map_kf, nearest_rotation=True), _noise(sigmas))


def between_factor(i: int, j: int, T_i_j: np.ndarray, sigmas: np.ndarray = ODOMETRY_SIGMAS) -> gtsam.BetweenFactorPose3:
    """Relative pose of keyframe ``j`` in keyframe ``i``'s frame (``T_i_j = T_map_i⁻¹ T_map_j``)."""
    return gtsam.BetweenFactorPose3(X(i), X(j), to_pose3(T_i_j, nearest_rotation=True), _noise(sigmas))
