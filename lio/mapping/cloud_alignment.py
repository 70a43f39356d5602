"""Coarse-to-fine point-to-plane ICP of one cloud onto another, both in one frame (the map).

Used wherever a guess can be metres off: the first two scans of a bag that starts moving, a
LiDAR-only scan whose constant-velocity guess is wrong, and loop verification (lio.loop.icp
adds LIO-SAM's acceptance test and the loop factor's information).

The correspondence gate starts at ``coarse_gate_m`` and shrinks through ``fine_gates_m``, each
stage starting where the last ended: a wide gate pairs points with unrelated surfaces, a
narrow one cannot reach a far guess. The ICP is small_gicp's point-to-plane on one thread:
Open3D's gave a different result on every call for the same input (8 calls, 8 results), and
a rerun must reproduce a run byte for byte; small_gicp's parallel reductions are not ordered
either, so it runs on one thread. The target's normals may use ``threads``: each point's
normal comes from its own neighbours alone, the same on any number of threads (this step is
most of a loop verification's time).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import small_gicp

from lio.features.voxel import voxel_downsample

FINE_GATES_M = (1.0, 0.5)
MIN_POINTS = 100  # below this an ICP fit says nothing
NORMAL_NEIGHBOURS = 20  # target normals from the 20 nearest points
# Per-stage convergence: an update below 0.006 deg and 0.1 mm.
CONVERGED_ROT_RAD = 1e-4
CONVERGED_TRANS_M = 1e-4


@dataclass
class Alignment:
    """Result of ``align``: the correction and how well the clouds then agree."""

    T_correction: np.ndarray  # (4,4) applied to the source: aligned = T_correction @ source
    fitness_score: float  # m², mean squared nearest-target distance within the coarse gate (PCL's)
    overlap: float  # share of source points with a target point within the finest gate
    inlier_rmse_m: float  # RMS of those nearest distances
    fine_gate_m: float
    source_xyz: np.ndarray  # (N,3) the voxelised source, aligned
    target_xyz: np.ndarray  # (M,3)
    target_normals: np.ndarray  # (M,3)
    nn_index: np.ndarray  # (N,) nearest target point of each aligned source point
    nn_dist_m: np.ndarray  # (N,) its distance; inf beyond the coarse gate

    @property
    def fine(self) -> np.ndarray:
        """Source points within the finest gate."""
        return self.nn_dist_m <= self.fine_gate_m


def voxelise(xyz: np.ndarray, leaf_m: float) -> np.ndarray:
    """Centroid per voxel (lio.features.voxel's grid); leaf_m <= 0 returns the points."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if leaf_m <= 0.0 or len(xyz) == 0:
        return xyz
    return voxel_downsample(xyz, np.zeros(len(xyz), dtype=np.float32), leaf_m)[0]


@dataclass
class Target:
    """A target cloud made ready once for several alignments onto it: its tree and normals."""

    xyz: np.ndarray
    cloud: object
    tree: object

    @classmethod
    def of(cls, target_xyz: np.ndarray, threads: int = 1, normal_neighbours: int = NORMAL_NEIGHBOURS) -> Target:
        xyz = np.ascontiguousarray(np.asarray(target_xyz, dtype=np.float64).reshape(-1, 3))
        cloud = small_gicp.PointCloud(xyz)
        tree = small_gicp.KdTree(cloud, num_threads=1)
        if len(xyz) >= MIN_POINTS:
            small_gicp.estimate_normals(cloud, tree, num_neighbors=normal_neighbours, num_threads=max(int(threads), 1))
        return cls(xyz, cloud, tree)


def align(
    source_xyz: np.ndarray,
    target_xyz: np.ndarray | Target,
    T_init: np.ndarray,
    *,
    coarse_gate_m: float = 5.0,
    fine_gates_m: tuple[float, ...] = FINE_GATES_M,
    iterations: int = 30,
    leaf_m: float = 0.4,
    threads: int = 1,
    normal_neighbours: int = NORMAL_NEIGHBOURS,
) -> Alignment | None:
    """Point-to-plane ICP of ``source_xyz`` (voxelised at ``leaf_m``) onto ``target_xyz`` (or
    a prepared ``Target``) from ``T_init``, coarse to fine; None when either cloud has fewer
    than MIN_POINTS points. ``threads`` estimate the target's normals (the answer does not
    depend on it), each from its ``normal_neighbours`` nearest target points (a prepared
    ``Target`` has its normals already)."""
    source = voxelise(source_xyz, leaf_m)
    prepared = target_xyz if isinstance(target_xyz, Target) else None
    target_xyz = (
        prepared.xyz
        if prepared is not None
        else np.ascontiguousarray(np.asarray(target_xyz, dtype=np.float64).reshape(-1, 3))
    )
    if len(source) < MIN_POINTS or len(target_xyz) < MIN_POINTS:
        return None
    prepared = prepared if prepared is not None else Target.of(target_xyz, threads, normal_neighbours)
    target, tree = prepared.cloud, prepared.tree
    source_cloud = small_gicp.PointCloud(source)
    gates = [coarse_gate_m] + [g for g in fine_gates_m if g < coarse_gate_m]
    T = np.asarray(T_init, dtype=np.float64)
    for gate_m in gates:
        result = small_gicp.align(
            target,
            source_cloud,
            tree,
            T,
            registration_type="PLANE_ICP",
            max_correspondence_distance=gate_m,
            num_threads=1,
            max_iterations=iterations,
            rotation_epsilon=CONVERGED_ROT_RAD,
            translation_epsilon=CONVERGED_TRANS_M,
        )
        T = np.asarray(result.T_target_source, dtype=np.float64)
    aligned = source @ T[:3, :3].T + T[:3, 3]
    nn_dist_m, nn_index = nearest_within(tree, target_xyz, aligned, coarse_gate_m)
    near = np.isfinite(nn_dist_m)
    fine = nn_dist_m <= gates[-1]
    return Alignment(
        T_correction=T,
        fitness_score=float(np.mean(nn_dist_m[near] ** 2)) if near.any() else np.inf,
        overlap=float(np.mean(fine)),
        inlier_rmse_m=float(np.sqrt(np.mean(nn_dist_m[fine] ** 2))) if fine.any() else np.inf,
        fine_gate_m=gates[-1],
        source_xyz=aligned,
        target_xyz=target_xyz,
        target_normals=np.asarray(target.normals())[:, :3],
        nn_index=np.minimum(nn_index, len(target_xyz) - 1),
        nn_dist_m=nn_dist_m,
    )


def nearest_within(tree, target_xyz: np.ndarray, xyz: np.ndarray, gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance m, index) of each point's nearest target point, inf and len(target) beyond
    ``gate_m``: scipy's cKDTree query with distance_upper_bound (its answer to the bit: the
    distance is the same sum of squares, and the bound is strict), from the ICP's own tree
    instead of building a second one (which was most of this step's time)."""
    index, _ = tree.batch_nearest_neighbor_search(xyz)
    index = np.asarray(index, dtype=np.int64)
    dist_m = np.sqrt(((xyz - target_xyz[index]) ** 2).sum(axis=1))
    near = dist_m < gate_m
    return np.where(near, dist_m, np.inf), np.where(near, index, len(target_xyz))


def good_overlap(result: Alignment | None, max_rmse_m: float = 0.3, min_overlap: float = 0.3) -> bool:
    """The clouds agree after alignment: enough of the source near the target, closely."""
    return result is not None and result.inlier_rmse_m <= max_rmse_m and result.overlap >= min_overlap
