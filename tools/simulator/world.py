"""A seeded town to scan: terrain, a street grid lined with buildings, trees, poles, parked cars.

Everything is an Open3D triangle mesh and is rendered by ray casting, so a LiDAR sees surfaces
the way a real one does (occlusion, grazing ground, gaps between houses). The frame is ENU
(x east, y north, z up), metres. Streets run along x = i * BLOCK_X_M and y = j * BLOCK_Y_M;
routes drive their centre lines (see trajectory.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

BLOCK_X_M = 100.0  # street spacing along x
BLOCK_Y_M = 70.0  # street spacing along y
ROAD_HALF_WIDTH_M = 6.0  # kerb to centre line
SIDEWALK_M = 3.5  # kerb to building front
GRID_I = (-1, 4)  # street indices covered by the town, x
GRID_J = (-1, 2)  # street indices covered by the town, y
MARGIN_M = 60.0  # open terrain around the town, so the far beams hit ground

# Surface classes; the value is the geometry id order in the scene.
CLASSES = ("ground", "building", "tree", "pole", "car")
# Mean return intensity per class (0-255 like a VLP-16), and its spread.
CLASS_INTENSITY = np.array([18.0, 55.0, 32.0, 140.0, 95.0], dtype=np.float32)
INTENSITY_SIGMA = 3.0

# Terrain: (amplitude m, wavelength x m, wavelength y m). Grade <= sum(A * 2 pi / L) < 3 %.
_TERRAIN_WAVES = ((0.8, 420.0, 900.0), (0.22, 170.0, -260.0), (0.08, -90.0, 140.0))


class Terrain:
    """Smooth height field z = h(x, y) as a sum of low-frequency plane waves."""

    def __init__(self, rng: np.random.Generator):
        self.amp = np.array([w[0] for w in _TERRAIN_WAVES])
        self.kx = np.array([2 * np.pi / w[1] for w in _TERRAIN_WAVES])
        self.ky = np.array([2 * np.pi / w[2] for w in _TERRAIN_WAVES])
        self.phase = rng.uniform(0.0, 2 * np.pi, len(_TERRAIN_WAVES))

    def _arg(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase

    def height(self, x, y) -> np.ndarray:
        return np.sin(self._arg(np.asarray(x, float), np.asarray(y, float))) @ self.amp

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        c = np.cos(self._arg(np.asarray(x, float), np.asarray(y, float)))
        return c @ (self.amp * self.kx), c @ (self.amp * self.ky)

    def max_grade(self) -> float:
        return float(np.sum(self.amp * np.hypot(self.kx, self.ky)))


class FlatTerrain:
    """z = 0 everywhere: the floor of the corridor world."""

    def height(self, x, y) -> np.ndarray:
        return np.zeros(np.broadcast(np.asarray(x, float), np.asarray(y, float)).shape)

    def gradient(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        zero = self.height(x, y)
        return zero, zero.copy()

    def max_grade(self) -> float:
        return 0.0


@dataclass
class World:
    terrain: Terrain | FlatTerrain
    scene: o3d.t.geometry.RaycastingScene
    meshes: dict[str, o3d.geometry.TriangleMesh]  # one merged mesh per class
    bounds_xy: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax

    def intensity(self, class_id: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        base = CLASS_INTENSITY[class_id]
        return np.clip(base + rng.normal(0.0, INTENSITY_SIGMA, base.shape).astype(np.float32), 0.0, 255.0)

    def distance(self, xyz_world: np.ndarray) -> np.ndarray:
        """Unsigned distance from each point to the nearest surface, metres."""
        q = o3d.core.Tensor(np.asarray(xyz_world, dtype=np.float32))
        return self.scene.compute_distance(q).numpy()


def _box(cx: float, cy: float, sx: float, sy: float, z0: float, z1: float, yaw: float = 0.0):
    m = o3d.geometry.TriangleMesh.create_box(sx, sy, z1 - z0)
    m.translate((-sx / 2, -sy / 2, 0.0))
    if yaw:
        m.rotate(m.get_rotation_matrix_from_xyz((0.0, 0.0, yaw)), center=(0.0, 0.0, 0.0))
    m.translate((cx, cy, z0))
    return m


def _terrain_mesh(terrain: Terrain, bounds, step_m: float = 2.0):
    xmin, xmax, ymin, ymax = bounds
    xs = np.arange(xmin, xmax + step_m, step_m)
    ys = np.arange(ymin, ymax + step_m, step_m)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    verts = np.stack([gx.ravel(), gy.ravel(), terrain.height(gx.ravel(), gy.ravel())], axis=1)
    nx = len(xs)
    i = np.arange(len(ys) - 1)[:, None] * nx + np.arange(nx - 1)[None, :]
    i = i.ravel()
    tris = np.concatenate([np.stack([i, i + 1, i + nx + 1], 1), np.stack([i, i + nx + 1, i + nx], 1)])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))


def _ground_under(terrain: Terrain, cx, cy, sx, sy) -> tuple[float, float]:
    """Lowest and highest terrain height under a footprint, so objects never float."""
    x = cx + np.array([-1, 1, 1, -1, 0]) * sx / 2
    y = cy + np.array([-1, -1, 1, 1, 0]) * sy / 2
    h = terrain.height(x, y)
    return float(h.min()), float(h.max())


def _street_side_lots(rng, along0, along1, gap_range=(2.0, 9.0)):
    """Split a block edge [along0, along1] into building fronts with gaps: (start, length) pairs."""
    lots, s = [], along0 + rng.uniform(0.0, 4.0)
    while True:
        length = rng.uniform(8.0, 24.0)
        if s + length > along1:
            break
        lots.append((s, length))
        s += length + rng.uniform(*gap_range)
    return lots


def build_world(seed: int) -> World:
    rng = np.random.default_rng([seed, 1])
    terrain = Terrain(rng)
    xmin = GRID_I[0] * BLOCK_X_M - MARGIN_M
    xmax = GRID_I[1] * BLOCK_X_M + MARGIN_M
    ymin = GRID_J[0] * BLOCK_Y_M - MARGIN_M
    ymax = GRID_J[1] * BLOCK_Y_M + MARGIN_M
    bounds = (xmin, xmax, ymin, ymax)
    parts: dict[str, list] = {c: [] for c in CLASSES}
    parts["ground"].append(_terrain_mesh(terrain, bounds))

    setback = ROAD_HALF_WIDTH_M + SIDEWALK_M  # street centre line to building front
    for i in range(GRID_I[0], GRID_I[1]):
        for j in range(GRID_J[0], GRID_J[1]):
            x0, x1 = i * BLOCK_X_M + setback, (i + 1) * BLOCK_X_M - setback
            y0, y1 = j * BLOCK_Y_M + setback, (j + 1) * BLOCK_Y_M - setback
            if rng.uniform() < 0.12:  # a park: trees only, an open place like real towns have
                for _ in range(rng.integers(6, 14)):
                    _add_tree(parts, terrain, rng, rng.uniform(x0 + 3, x1 - 3), rng.uniform(y0 + 3, y1 - 3))
                continue
            _add_block_buildings(parts, terrain, rng, x0, x1, y0, y1)
    _add_street_furniture(parts, terrain, rng)

    meshes = {}
    scene = o3d.t.geometry.RaycastingScene()
    for cls in CLASSES:
        merged = o3d.geometry.TriangleMesh()
        for m in parts[cls]:
            merged += m
        meshes[cls] = merged
        gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(merged))
        assert gid == CLASSES.index(cls)
    return World(terrain, scene, meshes, bounds)


def _add_block_buildings(parts, terrain, rng, x0, x1, y0, y1):
    # Fronts parallel to the four streets around the block; depths vary, so backs stay hidden.
    for side in ("s", "n", "w", "e"):
        along = (x0, x1) if side in "sn" else (y0, y1)
        for start, length in _street_side_lots(rng, *along):
            depth = rng.uniform(8.0, 16.0)
            height = rng.uniform(5.0, 24.0)
            c_along = start + length / 2
            if side == "s":
                cx, cy, sx, sy = c_along, y0 + depth / 2, length, depth
            elif side == "n":
                cx, cy, sx, sy = c_along, y1 - depth / 2, length, depth
            elif side == "w":
                cx, cy, sx, sy = x0 + depth / 2, c_along, depth, length
            else:
                cx, cy, sx, sy = x1 - depth / 2, c_along, depth, length
            lo, hi = _ground_under(terrain, cx, cy, sx, sy)
            parts["building"].append(_box(cx, cy, sx, sy, lo - 1.0, hi + height))


def _add_tree(parts, terrain, rng, x, y):
    z = float(terrain.height(x, y))
    r_trunk, h_trunk = rng.uniform(0.15, 0.3), rng.uniform(2.0, 3.5)
    trunk = o3d.geometry.TriangleMesh.create_cylinder(r_trunk, h_trunk + 0.5, resolution=10, split=1)
    trunk.translate((x, y, z - 0.5 + (h_trunk + 0.5) / 2))
    r_crown = rng.uniform(1.5, 3.0)
    crown = o3d.geometry.TriangleMesh.create_sphere(r_crown, resolution=6)
    crown.scale(1.0, center=(0, 0, 0))
    crown.translate((x, y, z + h_trunk + 0.8 * r_crown))
    parts["tree"].append(trunk)
    parts["tree"].append(crown)


def _add_street_furniture(parts, terrain, rng):
    """Trees and poles on the sidewalks, parked cars at the kerb, clear of intersections."""
    kerb = ROAD_HALF_WIDTH_M
    for axis in ("x", "y"):
        lines = range(GRID_J[0], GRID_J[1] + 1) if axis == "x" else range(GRID_I[0], GRID_I[1] + 1)
        span = (
            (GRID_I[0] * BLOCK_X_M, GRID_I[1] * BLOCK_X_M)
            if axis == "x"
            else (GRID_J[0] * BLOCK_Y_M, GRID_J[1] * BLOCK_Y_M)
        )
        block = BLOCK_X_M if axis == "x" else BLOCK_Y_M
        for line in lines:
            c = line * (BLOCK_Y_M if axis == "x" else BLOCK_X_M)
            for side in (-1.0, 1.0):
                s = span[0] + rng.uniform(0, 10)
                while s < span[1]:
                    in_block = (s - span[0]) % block
                    clear = kerb + 4.0 < in_block < block - kerb - 4.0
                    off = side * (kerb + rng.uniform(1.0, 2.0))
                    px, py = (s, c + off) if axis == "x" else (c + off, s)
                    if clear:
                        if rng.uniform() < 0.45:
                            _add_tree(parts, terrain, rng, px, py)
                        else:
                            _add_pole(parts, terrain, rng, px, py)
                    s += rng.uniform(12.0, 28.0)
                s = span[0] + rng.uniform(0, 8)
                while s < span[1]:
                    in_block = (s - span[0]) % block
                    if kerb + 8.0 < in_block < block - kerb - 8.0 and rng.uniform() < 0.5:
                        off = side * (kerb - 1.2)
                        px, py = (s, c + off) if axis == "x" else (c + off, s)
                        _add_car(parts, terrain, rng, px, py, 0.0 if axis == "x" else np.pi / 2)
                    s += rng.uniform(6.0, 14.0)


def _add_pole(parts, terrain, rng, x, y):
    z = float(terrain.height(x, y))
    h = rng.uniform(5.0, 8.0)
    pole = o3d.geometry.TriangleMesh.create_cylinder(0.1, h + 0.5, resolution=8, split=1)
    pole.translate((x, y, z - 0.5 + (h + 0.5) / 2))
    parts["pole"].append(pole)


def _add_car(parts, terrain, rng, x, y, yaw):
    length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
    lo, _ = _ground_under(terrain, x, y, length, length)
    # Body raised on its wheels: a 0.3 m gap under it, a second box for the cabin.
    parts["car"].append(_box(x, y, length, width, lo + 0.3, lo + 0.3 + 0.55 * height, yaw))
    cab = 0.55 * length
    parts["car"].append(_box(x, y, cab, width * 0.9, lo + 0.3 + 0.55 * height, lo + 0.3 + height, yaw))


# The corridor world: a straight hallway along +x with plain walls, floor and ceiling, nothing
# else. Its axis is unobservable from the scans (LiDAR odometry degenerates along it); its
# ends lie beyond the LiDAR's range from where the route runs.
CORRIDOR_HALF_WIDTH_M = 2.0
CORRIDOR_HEIGHT_M = 3.0
CORRIDOR_X_M = (-200.0, 800.0)


def build_corridor(seed: int) -> World:
    x0, x1 = CORRIDOR_X_M
    w, h = CORRIDOR_HALF_WIDTH_M, CORRIDOR_HEIGHT_M
    length = x1 - x0
    parts = {c: [] for c in CLASSES}
    parts["ground"].append(_box(0.5 * (x0 + x1), 0.0, length, 2 * w + 2.0, -0.5, 0.0))
    parts["building"] += [_box(0.5 * (x0 + x1), y, length, 0.5, 0.0, h) for y in (-w - 0.25, w + 0.25)]
    parts["building"].append(_box(0.5 * (x0 + x1), 0.0, length, 2 * w + 2.0, h, h + 0.3))  # ceiling
    for cls in ("tree", "pole", "car"):  # no such things here: a speck under the floor keeps the ids
        parts[cls].append(_box(0.0, 0.0, 0.01, 0.01, -5.0, -4.99))
    scene = o3d.t.geometry.RaycastingScene()
    meshes = {}
    for cls in CLASSES:
        merged = o3d.geometry.TriangleMesh()
        for m in parts[cls]:
            merged += m
        meshes[cls] = merged
        gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(merged))
        assert gid == CLASSES.index(cls)
    return World(FlatTerrain(), scene, meshes, (x0, x1, -w, w))
