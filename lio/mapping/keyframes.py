"""Keyframes and the local map scans are registered against (LIO-SAM extractSurroundingKeyFrames).

The local map gathers the keyframes near the newest one (their positions thinned to one per
``keyframe_density_m`` cell, so a robot that stood still does not stack up copies) plus every
keyframe of the last ``recent_keyframe_s`` seconds (so turning on the spot still has a map).
Their features, moved into the map frame, are cached per keyframe until its pose changes. The
LocalMap's two voxel-hashed clouds (``lio.mapping.voxel_map``) grow in place as keyframes join, and
are built again from every selected keyframe only when poses moved or many keyframes left.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections import abc
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import small_gicp

from lio import geometry
from lio.config import Mapping
from lio.features.voxel import voxel_downsample
from lio.mapping.registration import LocalMap, new_map
from lio.output.writers import MapParts

log = logging.getLogger("lio")


@dataclass
class Keyframe:
    index: int
    stamp_ns: int
    T_map_lidar: np.ndarray  # (4, 4) optimised pose, refreshed after graph updates
    corner_lidar: np.ndarray  # (n, 3) float32, LiDAR frame, downsampled
    corner_intensity: np.ndarray  # (n,) float32
    surf_lidar: np.ndarray  # (m, 3) float32, LiDAR frame, downsampled
    surf_intensity: np.ndarray  # (m,) float32

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9


_FEATURES = ("corner_lidar", "corner_intensity", "surf_lidar", "surf_intensity")


@dataclass(frozen=True)
class ArchiveRef:
    """An array in a ``FeatureArchive`` file: its byte offset, dtype (``np.dtype.str``) and shape."""

    offset: int
    dtype: str
    shape: tuple[int, ...]

    def read(self, fd: int) -> np.ndarray:
        """The array, read from the archive file open as ``fd`` (in this process)."""
        out = np.empty(self.shape, dtype=np.dtype(self.dtype))
        if out.nbytes == 0:
            return out
        if hasattr(os, "preadv"):  # straight into the array
            done = os.preadv(fd, [out.reshape(-1).view(np.uint8)], self.offset)
        else:  # macOS has pread only
            data = os.pread(fd, out.nbytes, self.offset)
            out.reshape(-1).view(np.uint8)[: len(data)] = np.frombuffer(data, dtype=np.uint8)
            done = len(data)
        if done != out.nbytes:
            raise OSError(f"keyframe archive: short read at offset {self.offset}")
        return out


class FeatureArchive:
    """Keyframe features in a temporary file instead of in memory.

    Each keyframe's four arrays are written once, when it is made, and read back (a fresh
    copy, from the page cache) whenever the local map, a loop candidate or the saved map
    needs them. The run's memory then grows with its local map rather than with every
    keyframe it made: LIO-SAM keeps them all, about 65 MB per km on a VLP-16 drive. The file
    has no name (the system removes it when the run ends, however it ends). Should writing
    fail (a full disk), the features stay in memory instead.
    """

    def __init__(self, directory: str | os.PathLike | None = None):
        # Open as long as the store (and a RunResult's map parts) use it; closed when collected.
        self._file = tempfile.TemporaryFile(dir=directory)  # noqa: SIM115
        self._directory = Path(directory) if directory is not None else Path(tempfile.gettempdir())
        self._writing = True  # until a write fails
        self.warnings: list[str] = []  # for report.json
        self._end = 0
        self._in_memory: dict[int, tuple[np.ndarray, ...]] = {}  # slot -> arrays, when writing failed
        self._slots: list[tuple[tuple[int, np.dtype, tuple[int, ...]], ...]] = []

    def append(self, arrays: tuple[np.ndarray, ...], what: str) -> int:
        """Keep ``arrays`` (``what`` they are, for a warning); returns their slot for ``read``."""
        slot = len(self._slots)
        if self._writing:
            try:
                self._slots.append(tuple(self._write(a) for a in arrays))
                return slot
            except OSError as exc:
                message = (
                    f"keyframe features kept in memory from {what} on: writing them to a temporary "
                    f"file in {self._directory} failed ({exc}); free disk space there for long bags"
                )
                log.warning(message)
                self.warnings.append(message)
                self._writing = False
        self._slots.append(())
        self._in_memory[slot] = tuple(np.array(a) for a in arrays)
        return slot

    def read(self, slot: int, part: int) -> np.ndarray:
        """Array ``part`` of ``slot``, a copy the caller may keep or change."""
        found = self.ref(slot, part)
        return found.read(self._file.fileno()) if isinstance(found, ArchiveRef) else found

    def ref(self, slot: int, part: int) -> ArchiveRef | np.ndarray:
        """Where array ``part`` of ``slot`` is in the file, for a process that has the file
        (``fileno``): the loop helper reads a candidate's submap itself instead of being sent
        it. The array itself (a copy) when it is kept in memory."""
        if slot in self._in_memory:
            return self._in_memory[slot][part].copy()
        offset, dtype, shape = self._slots[slot][part]
        return ArchiveRef(offset, dtype.str, shape)

    def fileno(self) -> int:
        return self._file.fileno()

    def _write(self, a: np.ndarray) -> tuple[int, np.dtype, tuple[int, ...]]:
        a = np.ascontiguousarray(a)
        offset, view = self._end, memoryview(a.reshape(-1).view(np.uint8))
        done = 0
        while done < len(view):
            done += os.pwrite(self._file.fileno(), view[done:], offset + done)
        self._end += len(view)
        return offset, a.dtype, a.shape


class SavedScans(abc.Mapping):
    """output.save_scans: keyframe -> (xyz (n,3) LiDAR frame, intensity (n,)), its voxelised
    deskewed scan, kept in a ``FeatureArchive`` and read back on each access."""

    def __init__(self, archive: FeatureArchive):
        self._archive = archive
        self._slots: dict[int, int] = {}

    def add(self, keyframe: int, xyz: np.ndarray, intensity: np.ndarray) -> None:
        self._slots[keyframe] = self._archive.append((xyz, intensity), f"the saved scan of keyframe {keyframe}")

    def __getitem__(self, keyframe: int) -> tuple[np.ndarray, np.ndarray]:
        slot = self._slots[keyframe]
        return self._archive.read(slot, 0), self._archive.read(slot, 1)

    def __iter__(self):
        return iter(self._slots)

    def __len__(self) -> int:
        return len(self._slots)


class StoredKeyframe:
    """A keyframe in the store: index, stamp and pose in memory; its features (the fields of
    ``Keyframe``) read from the store's archive on each access."""

    __slots__ = ("index", "stamp_ns", "T_map_lidar", "sizes", "_archive", "_slot")

    def __init__(self, kf: Keyframe, archive: FeatureArchive):
        self.index, self.stamp_ns, self.T_map_lidar = kf.index, kf.stamp_ns, kf.T_map_lidar
        arrays = tuple(np.asarray(getattr(kf, name)) for name in _FEATURES)
        self.sizes = {"corner": len(arrays[0]), "surf": len(arrays[2])}
        self._archive, self._slot = archive, archive.append(arrays, f"keyframe {kf.index}")

    @property
    def stamp_s(self) -> float:
        return self.stamp_ns * 1e-9

    corner_lidar = property(lambda self: self._archive.read(self._slot, 0))
    corner_intensity = property(lambda self: self._archive.read(self._slot, 1))
    surf_lidar = property(lambda self: self._archive.read(self._slot, 2))
    surf_intensity = property(lambda self: self._archive.read(self._slot, 3))

    def feature_refs(self) -> tuple[ArchiveRef | np.ndarray, ArchiveRef | np.ndarray]:
        """(corner_lidar, surf_lidar) as ``FeatureArchive.ref`` gives them."""
        return self._archive.ref(self._slot, 0), self._archive.ref(self._slot, 2)


# Keyframes that left the selection but stay in the incrementally grown local map, at most.
MAX_STALE_KEYFRAMES = 40
# New keyframes gathered before the local map is grown (LIO-SAM rebuilds it every scan).
KEYFRAMES_PER_INCREMENT = 2
# A keyframe whose pose changed less than this since it joined the local map is not re-added
# (a tenth of the corner leaf, and an angle that moves a point at 50 m by about 2 cm).
MOVED_TRANSLATION_M = 0.02
MOVED_ROTATION_RAD = 4e-4


def assemble_map(poses: np.ndarray, clouds_lidar, intensities, leaf_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe clouds (LiDAR frame) moved into the map by their poses (K,4,4), concatenated and
    voxelised at ``leaf_m`` (0 keeps every point): LIO-SAM's save_map content, built once per run.
    Returns (xyz (N,3) float32 map frame, intensity (N,) float32)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(clouds_lidar) != len(poses) or len(intensities) != len(poses):
        raise ValueError(f"{len(poses)} poses but {len(clouds_lidar)} clouds and {len(intensities)} intensity arrays")
    if len(poses) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    # Into one array, keyframe by keyframe: the whole map in float64 pieces and their
    # concatenation was the peak memory of the whole run. The points are moved in float64
    # either way; voxelising needs them in float64.
    sizes = [len(c) for c in clouds_lidar]
    ends = np.cumsum(sizes)
    xyz = np.empty((int(ends[-1]), 3), dtype=np.float64 if leaf_m > 0 else np.float32)
    for T, c, end, size in zip(poses, clouds_lidar, ends, sizes):
        xyz[end - size : end] = geometry.transform(T, c)
    inten = np.concatenate([np.asarray(i, dtype=np.float32).reshape(-1) for i in intensities])
    if leaf_m > 0 and len(xyz):
        xyz, inten = voxel_downsample(xyz, inten, leaf_m)
    return xyz.astype(np.float32, copy=False), np.asarray(inten, dtype=np.float32)


def _voxelise(xyz: np.ndarray, leaf_m: float) -> np.ndarray:
    return voxel_downsample(xyz, np.zeros(len(xyz), dtype=np.float32), leaf_m)[0]


class KeyframeStore:
    """The run's keyframes: poses in memory, features in a ``FeatureArchive`` (a temporary
    file in ``spill_dir``, the system's temporary folder when None)."""

    def __init__(self, mapping_cfg: Mapping, spill_dir: str | os.PathLike | None = None):
        self._cfg = mapping_cfg
        self._archive = FeatureArchive(Path(spill_dir) if spill_dir is not None else None)
        self._keyframes: list[StoredKeyframe] = []
        self._poses_buf, self._stamps_buf = np.empty((0, 4, 4)), np.empty(0)
        self._pose_rev_buf = np.empty(0, dtype=np.int64)
        self._poses = self._poses_buf  # the first len(self) rows of the buffers
        self._stamps_s = self._stamps_buf
        self._pose_rev = self._pose_rev_buf  # bumped when a keyframe's pose moves
        self._position_tree: small_gicp.KdTree | None = None  # keyframe positions
        self._map_frame_features: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._local_map: LocalMap | None = None
        self._local_map_key: tuple[bytes, bytes] | None = None
        self.local_map_builds = 0  # how often the LocalMap was rebuilt (for profiling and tests)
        self.local_map_full_builds = 0  # of those, rebuilt from every selected keyframe
        self._built_revs: dict[int, int] = {}  # keyframes in the current LocalMap -> pose revision
        self._built_poses: dict[int, np.ndarray] = {}  # their poses when they joined it
        # The LocalMap's clouds, grown in place as keyframes join.
        self._corner_map = new_map(mapping_cfg.corner_leaf_m)
        self._surf_map = new_map(mapping_cfg.surf_leaf_m)
        self.last_selection = np.empty(0, dtype=np.int64)  # keyframes of the last local map

    # --- container ----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._keyframes)

    def __getitem__(self, i: int) -> StoredKeyframe:
        return self._keyframes[i]

    @property
    def archive(self) -> FeatureArchive:
        """Where the keyframes' features are kept (output.save_scans keeps the scans there too)."""
        return self._archive

    def poses(self) -> np.ndarray:
        return self._poses.copy()

    def positions(self) -> np.ndarray:
        return self._poses[:, :3, 3].copy()

    @property
    def stamps_ns(self) -> np.ndarray:
        return np.array([kf.stamp_ns for kf in self._keyframes], dtype=np.int64)

    @property
    def stamps_s(self) -> np.ndarray:
        return self._stamps_s.copy()

    def add(self, kf: Keyframe) -> None:
        if kf.index != len(self._keyframes):
            raise ValueError(
                f"keyframe index {kf.index} given, expected {len(self._keyframes)} (indices are consecutive)"
            )
        T = np.asarray(kf.T_map_lidar, dtype=np.float64)
        kf.T_map_lidar = T
        self._keyframes.append(StoredKeyframe(kf, self._archive))
        n = len(self._keyframes)
        if n > len(self._pose_rev_buf):  # twice the room: adding stays O(1) on long bags
            grow = max(n, 64)
            self._poses_buf = np.concatenate([self._poses_buf, np.empty((grow, 4, 4))])
            self._stamps_buf = np.concatenate([self._stamps_buf, np.empty(grow)])
            self._pose_rev_buf = np.concatenate([self._pose_rev_buf, np.empty(grow, dtype=np.int64)])
        self._poses_buf[n - 1], self._stamps_buf[n - 1], self._pose_rev_buf[n - 1] = T, kf.stamp_s, 0
        # Views of the first n rows: writes through them land in the buffers.
        self._poses, self._stamps_s, self._pose_rev = self._poses_buf[:n], self._stamps_buf[:n], self._pose_rev_buf[:n]
        self._position_tree = None

    def update_poses(self, poses: np.ndarray) -> None:
        """Take the graph's optimised poses (N,4,4); moved keyframes lose their cached clouds."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != self._poses.shape:
            raise ValueError(f"update_poses got shape {poses.shape}, the store holds {self._poses.shape}")
        moved = np.flatnonzero(np.any(poses != self._poses, axis=(1, 2)))
        self._move(moved, poses[moved])

    def update_pose(self, i: int, T_map_lidar: np.ndarray) -> None:
        """``update_poses`` with only keyframe i's pose changed (the usual step: the newest
        keyframe's estimate after its odometry factor), without copying the others."""
        T = np.asarray(T_map_lidar, dtype=np.float64)
        if T.shape != (4, 4) or not 0 <= i < len(self._keyframes):
            raise ValueError(f"update_pose got keyframe {i} of {len(self._keyframes)}, pose shape {T.shape}")
        if np.any(self._poses[i] != T):
            self._move(np.array([i]), T[None])

    def _move(self, moved: np.ndarray, poses: np.ndarray) -> None:
        """Keyframes ``moved`` take ``poses`` (len(moved),4,4)."""
        if len(moved) == 0:
            return
        self._poses[moved] = poses
        self._pose_rev[moved] += 1
        for i in moved:
            self._keyframes[i].T_map_lidar = self._poses[i].copy()
            self._map_frame_features.pop(int(i), None)
        self._position_tree = None

    # --- keyframe decision ----------------------------------------------------------------
    def is_keyframe(self, T_last_kf: np.ndarray | None, T_current: np.ndarray) -> bool:
        """LIO-SAM saveFrame: a new keyframe once any of roll, pitch, yaw of the motion since
        the last keyframe reaches keyframe_angle_rad or its length reaches keyframe_dist_m."""
        if T_last_kf is None:
            return True
        T_rel = geometry.inv(T_last_kf) @ T_current
        rpy = np.abs(geometry.rpy_from_rotation(T_rel[:3, :3]))
        return bool(
            np.any(rpy >= self._cfg.keyframe_angle_rad) or np.linalg.norm(T_rel[:3, 3]) >= self._cfg.keyframe_dist_m
        )

    # --- local map ------------------------------------------------------------------------
    def select_local_keyframes(self, stamp_s: float) -> np.ndarray:
        """Indices (sorted) of the keyframes that make the local map for a scan at ``stamp_s``."""
        n = len(self._keyframes)
        if n == 0:
            return np.empty(0, dtype=np.int64)
        positions = self._poses[:, :3, 3]
        if self._position_tree is None:
            self._position_tree = small_gicp.KdTree(np.ascontiguousarray(positions), num_threads=1)
        radius = self._cfg.keyframe_search_radius_m
        last = positions[-1]
        # Within the radius, ascending: a pass over the positions (a few thousand at most).
        offset = positions - last
        near = np.flatnonzero(np.einsum("ij,ij->i", offset, offset) <= radius * radius)
        # One keyframe per density cell: the one nearest the cell's centroid (LIO-SAM keeps
        # the keyframe nearest each voxel-filtered position).
        centroids = _voxelise(positions[near], self._cfg.keyframe_density_m)
        picked, _ = self._position_tree.batch_nearest_neighbor_search(np.ascontiguousarray(centroids))
        recent = np.flatnonzero(stamp_s - self._stamps_s < self._cfg.recent_keyframe_s)
        chosen = np.union1d(np.asarray(picked, dtype=np.int64), recent)
        # As LIO-SAM's extractCloud: nothing farther than the search radius from the newest.
        return chosen[np.linalg.norm(positions[chosen] - last, axis=1) <= radius]

    def local_map(self, stamp_s: float) -> LocalMap:
        """The LocalMap for a scan at ``stamp_s`` (seconds); cached while nothing changed.

        Usually one new keyframe joins and an old one drops out at the radius. Rather than
        voxelising every selected keyframe again (LIO-SAM's cost), the new keyframes' points are
        merged into the previous map's voxels (a voxel it already holds keeps its point), and
        keyframes that left the selection stay until the next full rebuild: after
        ``MAX_STALE_KEYFRAMES`` of them, or when any pose moved (a loop or GPS correction). A few
        extra keyframes just past the radius do no harm to matching.
        """
        selected = self.select_local_keyframes(stamp_s)
        key = (selected.tobytes(), self._pose_rev[selected].tobytes())
        if self._local_map is not None and key == self._local_map_key:
            return self._local_map

        built = self._built_revs
        new = [int(i) for i in selected if int(i) not in built]
        kept_moved = self._moved_since_built(
            [int(i) for i in selected if int(i) in built and built[int(i)] != self._pose_rev[int(i)]]
        )
        stale = len(set(built) - set(int(i) for i in selected))
        if (
            self._local_map is not None
            and not kept_moved
            and 0 < len(new) < KEYFRAMES_PER_INCREMENT
            and stale <= MAX_STALE_KEYFRAMES
            and len(self._keyframes) > KEYFRAMES_PER_INCREMENT * 5
        ):
            # One new keyframe overlaps the map almost entirely (it is 1 m or 0.2 rad from the
            # last): wait for the next before voxelising again.
            return self._local_map
        full = self._local_map is None or kept_moved or stale > MAX_STALE_KEYFRAMES or not new
        if full:
            corners, surfs = self._map_frame_clouds([int(i) for i in selected])
            self._built_revs = {int(i): int(self._pose_rev[int(i)]) for i in selected}
            self._built_poses = {int(i): self._poses[int(i)].copy() for i in selected}
            self.local_map_full_builds += 1
        else:
            corners, surfs = self._map_frame_clouds(new)
            for i in new:
                self._built_revs[i] = int(self._pose_rev[i])
                self._built_poses[i] = self._poses[i].copy()
        # Bound the cache to what the map uses (LIO-SAM clears its cache past 1000 entries).
        keep = set(int(i) for i in selected)
        for i in [i for i in self._map_frame_features if i not in keep]:
            del self._map_frame_features[i]

        for voxels, clouds in ((self._corner_map, corners), (self._surf_map, surfs)):
            if full:
                voxels.clear()
            if clouds:
                voxels.add(_voxelise(np.concatenate(clouds), voxels.leaf_m), skip_known=not full)
        self._local_map = LocalMap(self._corner_map, self._surf_map)
        self._local_map_key = key
        self.local_map_builds += 1
        self.last_selection = selected
        return self._local_map

    def _moved_since_built(self, indices: list[int]) -> bool:
        """A keyframe of ``indices`` (in the map, its pose revised since) moved enough to
        matter: loop and GPS corrections are often millimetres for most keyframes, and a full
        rebuild for those buys nothing. All at once: with loops or GPS every pose of the map is
        revised at each optimisation, and one by one this was a fifth of the local map's time."""
        if not indices:  # every keyframe in the map has its pose in _built_poses (set with _built_revs)
            return False
        moved_m, moved_rad = geometry.pose_changes(
            np.stack([self._built_poses[i] for i in indices]), self._poses[indices]
        )
        return bool(np.any((moved_m > MOVED_TRANSLATION_M) | (moved_rad > MOVED_ROTATION_RAD)))

    def map_parts(self, kind: str, poses: np.ndarray) -> MapParts:
        """Every keyframe's ``kind`` ("corner" or "surf") features at ``poses`` (K,4,4), one
        float32 part per keyframe: ``assemble_map``'s points (leaf 0), made part by part."""
        poses = np.array(poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(poses) != len(self._keyframes):
            raise ValueError(f"{len(poses)} poses for {len(self._keyframes)} keyframes")
        keyframes = list(self._keyframes)
        n_points = sum(kf.sizes[kind] for kf in keyframes)

        def make():
            for T, kf in zip(poses, keyframes):
                xyz = geometry.transform(T, getattr(kf, f"{kind}_lidar")).astype(np.float32)
                yield xyz, np.asarray(getattr(kf, f"{kind}_intensity"), dtype=np.float32).reshape(-1)

        return MapParts(n_points, make)

    def _map_frame_clouds(self, indices: list[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
        corners, surfs = [], []
        for i in indices:
            cached = self._map_frame_features.get(i)
            if cached is None:
                kf, T = self._keyframes[i], self._poses[i]
                cached = (geometry.transform(T, kf.corner_lidar), geometry.transform(T, kf.surf_lidar))
                self._map_frame_features[i] = cached
            corners.append(cached[0])
            surfs.append(cached[1])
        return corners, surfs
