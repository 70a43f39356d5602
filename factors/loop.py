"""Loop closure factors: a between-factor on two keyframe poses behind a robust kernel.

A wrong loop that passed verification can bend the whole map; an M-estimator (Cauchy by
default, as SC-LIO-SAM) caps its pull once the residual exceeds a few sigmas.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from lio.geometry import to_pose3


def loop_noise_model(sigmas: np.ndarray, robust: str = "cauchy", kernel_param: float = 1.0) -> gtsam.noiseModel.Base:
    """Diagonal noise wrapped in the named M-estimator. Sigmas: Pose3 (rot rad x3, trans m x3),
    or Pose2 (x, y in m, yaw in rad) for the 2D graph."""
    sigmas = np.asarray(sigmas, dtype=np.float64).reshape(-1)
    if sigmas.shape not in ((6,), (3,)) or not np.all(np.isfinite(sigmas)) or np.any(sigmas <= 0.0):
        raise ValueError(
            f"loop sigmas must be 6 (Pose3: rot rad x3, trans m x3) or 3 (Pose2: x, y m, yaw rad) positive "
            f"finite numbers, got {sigmas}"
        )
    base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    if robust == "none":
        return base
    if robust == "cauchy":
        estimator = gtsam.noiseModel.mEstimator.Cauchy.Create(kernel_param)
    elif robust == "huber":
        estimator = gtsam.noiseModel.mEstimator.Huber.Create(kernel_param)
    else:
        raise ValueError(f"robust kernel must be 'cauchy', 'huber' or 'none', got {robust!r}")
    return gtsam.noiseModel.Robust.Create(estimator, base)


def loop_factor(
    i: int, j: int, T_i_j: np.ndarray, sigmas: np.ndarray, robust: str = "cauchy", kernel_param: float = 1.0
) -> gtsam.BetweenFactorPose3:
    """BetweenFactorPose3 on X(i), X(j) measuring T_i_j = inv(T_map_i) @ T_map_j."""
    return gtsam.BetweenFactorPose3(X(i), X(j), to_pose3(T_i_j), loop_noise_model(sigmas, robust, kernel_param))
