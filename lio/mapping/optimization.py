"""The map-optimisation stage (LIO-SAM's mapOptimization): local map, scan-to-map
registration, keyframes, and the iSAM2 pose graph that odometry, GPS and loop factors join.

Each mapped scan is stored relative to its keyframe (``ScanPose``), so loop and GPS
corrections of the keyframes carry over to every scan's pose at the end of the run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lio import geometry
from lio.config import Config
from lio.factors.gps import GpsFactorizer
from lio.factors.loop import loop_factor
from lio.factors.odometry import ODOMETRY_SIGMAS, PRIOR_SIGMAS, between_factor, prior_factor
from lio.features.voxel import voxel_downsample
from lio.io.records import CloudInfo, LoopConstraint
from lio.mapping.graph import PoseGraph
from lio.mapping.keyframes import Keyframe, KeyframeStore, SavedScans, assemble_map
from lio.mapping.registration import LocalMap, RegistrationResult, blend_with_imu, register_scan
from lio.output.writers import MapParts

SAVED_SCAN_LEAF_M = 0.1  # output.save_scans: each keyframe's deskewed scan at this voxel
DEGENERATE_WARN_SHARE = 0.2  # share of mapped scans that were degenerate worth a warning


@dataclass
class ScanPose:
    """A mapped scan, stored relative to its keyframe so loop corrections carry over."""

    stamp_ns: int
    keyframe: int
    T_kf_scan: np.ndarray


class Degeneracy:
    """Scans whose registration left a direction free (LIO-SAM's eigenvalue test), and the
    map-frame translation axis most often free: there the motion is the IMU's (or constant
    velocity's), and the map is only as long or short as that says."""

    def __init__(self) -> None:
        self.scans = 0
        self._weak_translation = np.zeros((3, 3))

    def add(self, weak_directions: np.ndarray | None) -> None:
        self.scans += 1
        if weak_directions is not None:
            v = weak_directions[3:]  # translation part of each free direction (w, v)
            self._weak_translation += v @ v.T

    def report(self, mapped: int, has_imu: bool) -> tuple[dict | None, str | None]:
        if not self.scans:
            return None, None
        mapped = max(mapped, 1)
        entry = {"scans": self.scans, "share": self.scans / mapped}
        values, vectors = np.linalg.eigh(self._weak_translation)
        if values[-1] > 0:
            axis = vectors[:, -1] * np.sign(vectors[np.argmax(np.abs(vectors[:, -1])), -1])
            entry["free_translation_axis_map"] = np.round(axis, 3).tolist()
        warning = None
        if self.scans / mapped > DEGENERATE_WARN_SHARE:
            free = (
                f" along the map axis {entry['free_translation_axis_map']}"
                if "free_translation_axis_map" in entry
                else ""
            )
            source = "the IMU alone" if has_imu else "constant velocity alone"
            warning = (
                f"{self.scans} of {mapped} mapped scans were degenerate (too few surfaces facing some "
                f"direction, as in a corridor or an open field): their motion{free} comes from {source}, so "
                "the map may be stretched or shortened there"
            )
        return entry, warning


class MapOptimizer:
    def __init__(self, cfg: Config, gps_enabled: bool, spill_dir=None) -> None:
        self.cfg = cfg
        self.store = KeyframeStore(cfg.mapping, spill_dir)  # features in a temporary file there
        self.graph = PoseGraph()
        self.gps = GpsFactorizer(cfg.gps, lever_arm_m=np.add(cfg.imu.extrinsic_trans, cfg.gps.antenna_offset_m))
        self.gps_enabled = gps_enabled
        self.degeneracy = Degeneracy()
        self.scan_poses: list[ScanPose] = []
        self.saved_scans = SavedScans(self.store.archive)  # output.save_scans, on disk beside the features
        self._odometry_steps: list[np.ndarray] = []  # first pose, then keyframe-to-keyframe motion

    # -- scan-to-map -------------------------------------------------------------------------
    def local_map(self, stamp_s: float) -> LocalMap:
        return self.store.local_map(stamp_s)

    def register(
        self, info: CloudInfo, local_map: LocalMap, T_guess: np.ndarray, robust: bool = True
    ) -> RegistrationResult:
        m, f = self.cfg.mapping, self.cfg.features
        return register_scan(
            info.corner_xyz,
            info.surf_xyz,
            local_map,
            T_guess,
            max_iterations=m.max_iterations,
            edge_min_valid=f.edge_min_valid,
            surf_min_valid=f.surf_min_valid,
            degeneracy_eigen_threshold=m.degeneracy_eigen_threshold,
            robust=robust,
        )

    def transform_update(self, res: RegistrationResult, imu_roll_pitch: tuple[float, float] | None) -> np.ndarray:
        """LIO-SAM's transformUpdate on a registered pose: roll and pitch pulled toward the IMU's
        (imuRPYWeight), z and tilt clamped (z_tollerance, rotation_tollerance); degeneracy counted."""
        if res.degenerate:
            self.degeneracy.add(res.weak_directions)
        m = self.cfg.mapping
        return blend_with_imu(
            res.T_map_lidar, imu_roll_pitch, self.cfg.imu.rpy_weight, m.z_tolerance_m, m.rotation_tolerance_rad
        )

    # -- keyframes and the graph -------------------------------------------------------------
    def add_scan(self, info: CloudInfo, T: np.ndarray) -> tuple[np.ndarray, bool, tuple | None]:
        """A mapped scan at ``T`` (map frame). Returns its pose (the graph's, when it became a
        keyframe), whether it did, and (T_before, T_after) of the newest keyframe when a GPS
        factor moved the graph."""
        is_kf = len(self.store) == 0 or self.store.is_keyframe(self.store[-1].T_map_lidar, T)
        correction = None
        if is_kf:
            T, correction = self._add_keyframe(info, T)
        k = len(self.store) - 1
        self.scan_poses.append(ScanPose(info.stamp_ns, k, geometry.inv(self.store[k].T_map_lidar) @ T))
        return T, is_kf, correction

    def _add_keyframe(self, info: CloudInfo, T: np.ndarray) -> tuple[np.ndarray, tuple | None]:
        i = len(self.store)
        self.graph.add_keyframe(i, T)
        if i == 0:
            self.graph.add_factor(prior_factor(0, T, PRIOR_SIGMAS), "prior", 0, 0)
            self._odometry_steps.append(T.copy())
        else:
            T_rel = geometry.inv(self.store[i - 1].T_map_lidar) @ T
            information = np.diag(1.0 / np.asarray(ODOMETRY_SIGMAS) ** 2)
            self.graph.add_factor(
                between_factor(i - 1, i, T_rel, ODOMETRY_SIGMAS), "odometry", i - 1, i, T_rel, information
            )
            self._odometry_steps.append(T_rel)
        self.store.add(
            Keyframe(
                index=i,
                stamp_ns=info.stamp_ns,
                T_map_lidar=T.copy(),
                corner_lidar=info.corner_xyz.astype(np.float32),
                corner_intensity=info.corner_intensity.astype(np.float32),
                surf_lidar=info.surf_xyz.astype(np.float32),
                surf_intensity=info.surf_intensity.astype(np.float32),
            )
        )
        if self.cfg.output.save_scans:
            cloud = info.cloud
            self.saved_scans.add(i, *voxel_downsample(cloud.xyz.astype(np.float64), cloud.intensity, SAVED_SCAN_LEAF_M))
        if self.gps_enabled and i > 0:
            cov = self.graph.position_covariance(i - 1) if self.graph.num_keys > 1 else np.eye(3) * 1e3
            factor = self.gps.factor_for_keyframe(i, info.stamp_s, T[:3, 3], cov, T[:3, :3])
            if factor is not None:
                self.graph.add_factor(factor, "gps", i, i)
        correction = None
        if self.graph.update():
            correction = self._refresh_poses()
        else:
            self.store.update_pose(i, self.graph.pose(i))
        return self.store[i].T_map_lidar.copy(), correction

    def add_loop(self, loop: LoopConstraint) -> tuple[np.ndarray, np.ndarray]:
        """Join a verified loop to the graph; returns (T_before, T_after) of the newest keyframe."""
        information = np.diag(1.0 / np.asarray(loop.sigmas) ** 2)
        self.graph.add_factor(
            loop_factor(loop.match, loop.query, loop.T_match_query, loop.sigmas, robust=loop.robust),
            "loop",
            loop.match,
            loop.query,
            loop.T_match_query,
            information,
        )
        self.graph.update()
        return self._refresh_poses()

    def _refresh_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """After a loop or GPS factor: every keyframe pose from the graph."""
        poses = self.graph.poses()
        T_before = self.store[len(poses) - 1].T_map_lidar.copy()
        self.store.update_poses(poses)
        return T_before, poses[-1]

    # -- results -----------------------------------------------------------------------------
    def keyframe_poses(self) -> np.ndarray:
        return self.store.poses() if len(self.store) else np.zeros((0, 4, 4))

    def odometry_keyframe_poses(self) -> np.ndarray:
        """Keyframe poses chained from the odometry factors alone: before loop and GPS corrections."""
        poses, T = [], np.eye(4)
        for k, step in enumerate(self._odometry_steps):
            T = step.copy() if k == 0 else T @ step
            poses.append(T)
        return np.array(poses).reshape(-1, 4, 4)

    def scan_trajectory(self, kf_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(stamps_ns (N,), poses (N,4,4)) of every mapped scan, with the keyframes' final poses."""
        stamps = np.array([p.stamp_ns for p in self.scan_poses], dtype=np.int64)
        poses = np.array([kf_poses[p.keyframe] @ p.T_kf_scan for p in self.scan_poses]).reshape(-1, 4, 4)
        return stamps, poses

    def feature_map(self, kind: str, kf_poses: np.ndarray) -> MapParts:
        """Every keyframe's ``kind`` ("corner" or "surf") features in its optimised pose:
        CornerMap/SurfMap. Made keyframe by keyframe as it is read; voxelised at once when
        output.map_resolution_m is set (the voxel grid needs the whole map)."""
        leaf_m = self.cfg.output.map_resolution_m
        if leaf_m <= 0:
            return self.store.map_parts(kind, kf_poses)
        return MapParts.of_arrays(
            *assemble_map(
                kf_poses,
                [getattr(kf, f"{kind}_lidar") for kf in self.store],
                [getattr(kf, f"{kind}_intensity") for kf in self.store],
                leaf_m,
            )
        )

    def add_gps(self, fix) -> None:
        """A GPS message (lio.io.records' GpsFix or GpsOdom), kept until its keyframe comes."""
        self.gps.add_measurement(fix)

    def seed_gps_heading(self, yaw_rad: float) -> None:
        """The map frame's heading is known (an IMU with an absolute heading): the GPS
        alignment starts from ``yaw_rad`` and refines it once the track has spread."""
        self.gps.alignment.seed_yaw(yaw_rad)

    def gps_report(self) -> dict:
        return dict(self.gps.counts) if self.gps_enabled else {"enabled": False}

    @property
    def gps_used(self) -> GpsFactorizer | None:
        """The GPS factors' state (fixes, alignment), or None when the run has no GPS."""
        return self.gps if self.gps_enabled else None

    @property
    def keyframe_stamps_ns(self) -> np.ndarray:
        return self.store.stamps_ns

    @property
    def warnings(self) -> list[str]:
        """What the map's keeping had to say (a feature archive that could not be written)."""
        return self.store.archive.warnings

    def degeneracy_report(self, mapped: int, has_imu: bool) -> tuple[dict | None, str | None]:
        return self.degeneracy.report(mapped, has_imu)

    def graph_edges(self) -> list:
        return self.graph.export_edges()
