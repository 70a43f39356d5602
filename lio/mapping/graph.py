"""The keyframe pose graph: one iSAM2 smoother that odometry, GPS and loop factors all join.

Keys are ``X(i)`` for keyframe ``i``. Factors are collected between updates and handed to
iSAM2 together with the new keyframe's initial estimate. After a loop or GPS factor iSAM2
runs extra updates (LIO-SAM does five), and the caller refreshes every keyframe pose.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from lio import geometry

# LIO-SAM: relinearizeThreshold 0.1, relinearizeSkip 1.
ISAM2_RELINEARIZE_THRESHOLD = 0.1
ISAM2_RELINEARIZE_SKIP = 1
# LIO-SAM runs iSAM2 update five times after a loop closure.
EXTRA_UPDATES_AFTER_CORRECTION = 5


@dataclass
class GraphEdge:
    """An edge kept for the g2o export: ``kind`` is odometry, loop or gps."""

    kind: str
    i: int
    j: int
    T_i_j: np.ndarray | None
    information: np.ndarray


@dataclass
class PoseGraph:
    isam: gtsam.ISAM2 = field(init=False)
    _pending: gtsam.NonlinearFactorGraph = field(init=False)
    _values: gtsam.Values = field(init=False)
    _estimate: gtsam.Values | None = field(init=False)  # every key's estimate, made when asked for
    edges: list[GraphEdge] = field(default_factory=list)
    num_keys: int = 0
    corrected: bool = False  # a loop or GPS factor joined since the last update

    def __post_init__(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(ISAM2_RELINEARIZE_THRESHOLD)
        # LIO-SAM's 1e8 m² first-keyframe prior next to 1e-4 m² odometry is too ill-conditioned for
        # Cholesky (gtsam reports an indeterminate system); QR handles it.
        params.setFactorization("QR")
        params.relinearizeSkip = ISAM2_RELINEARIZE_SKIP
        self.isam = gtsam.ISAM2(params)
        self._pending = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._estimate = gtsam.Values()

    def add_keyframe(self, i: int, T_map_lidar: np.ndarray) -> None:
        """Initial estimate for a new keyframe; its factors are added separately."""
        assert i == self.num_keys, "keyframes are added in order"
        self._values.insert(X(i), geometry.to_pose3(T_map_lidar))
        self.num_keys += 1

    def add_factor(
        self,
        factor: gtsam.NonlinearFactor,
        kind: str = "odometry",
        i: int = -1,
        j: int = -1,
        T_i_j: np.ndarray | None = None,
        information: np.ndarray | None = None,
    ) -> None:
        self._pending.add(factor)
        if kind in ("loop", "gps"):
            self.corrected = True
        self.edges.append(GraphEdge(kind, i, j, T_i_j, information if information is not None else np.eye(6)))

    def update(self) -> bool:
        """Run iSAM2 on what was added; returns True when a loop or GPS factor joined."""
        self.isam.update(self._pending, self._values)
        corrected = self.corrected
        if corrected:
            for _ in range(EXTRA_UPDATES_AFTER_CORRECTION):
                self.isam.update()
        self._pending = gtsam.NonlinearFactorGraph()
        self._values = gtsam.Values()
        self._estimate = None
        self.corrected = False
        return corrected

    def export_edges(self) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
        """(i, j, T_i_j, information) of every relative-pose edge, for pose_graph.g2o."""
        return [(e.i, e.j, e.T_i_j, e.information) for e in self.edges if e.T_i_j is not None]

    def pose(self, i: int) -> np.ndarray:
        """Keyframe i's estimate: from the whole estimate when it was made, else for this key
        alone (the same retraction of iSAM2's delta, without the other keys')."""
        if self._estimate is not None:
            return geometry.from_pose3(self._estimate.atPose3(X(i)))
        return geometry.from_pose3(self.isam.calculateEstimatePose3(X(i)))

    def poses(self) -> np.ndarray:
        if self.num_keys == 0:
            return np.zeros((0, 4, 4))
        if self._estimate is None:
            self._estimate = self.isam.calculateEstimate()
        # Every Pose3 of the estimate in one call, in key order: the keyframes' when they are
        # all of them (the same doubles as one by one; 1000 keyframes 2.1 -> 0.4 ms, after
        # each loop and GPS correction).
        rows = gtsam.utilities.extractPose3(self._estimate)
        if len(rows) != self.num_keys:
            return np.stack([geometry.from_pose3(self._estimate.atPose3(X(i))) for i in range(self.num_keys)])
        poses = np.zeros((self.num_keys, 4, 4))
        poses[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
        poses[:, :3, 3] = rows[:, 9:]
        poses[:, 3, 3] = 1.0
        return poses

    def position_covariance(self, i: int) -> np.ndarray:
        """Marginal covariance of keyframe i's position in its own frame (Pose3 tangent order: rot, trans)."""
        cov = self.isam.marginalCovariance(X(i))
        return np.asarray(cov)[3:, 3:]
