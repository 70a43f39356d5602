"""A seeded town to scan: terrain, a street grid lined with buildings, trees, poles, parked cars.

Everything is an Open3D triangle mesh and is rendered by ray casting, so a LiDAR sees surfaces
the way a real one does (occlusion, grazing ground, gaps between houses). The frame is ENU
(x east, y north, z up), metres. Streets run along x = i * BLOCK_X_M and y = j * BLOCK_Y_M;
routes drive their centre lines (see trajectory.py).

Options (off by default; the default worlds are built exactly as without them): vegetation
(leafy, partly transparent crowns, bushes, hedges and clutter, see vegetation.py), more parked
cars (with traffic), and the lanes moving agents follow (traffic.py). ``build_tunnel`` is a
long featureless road tunnel through a hill with some town outside its portals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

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
# Classes of the optional extras: pedestrians, street clutter (bins, benches, signs) and the
# ego vehicle or operator itself. Worlds with extras hold all of ALL_CLASSES, in this order.
EXTRA_CLASSES = ("person", "clutter", "ego")
ALL_CLASSES = CLASSES + EXTRA_CLASSES
# Mean return intensity per class (0-255 like a VLP-16), and its spread.
CLASS_INTENSITY = np.array([18.0, 55.0, 32.0, 140.0, 95.0, 40.0, 80.0, 60.0], dtype=np.float32)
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


@dataclass(frozen=True)
class Kerb:
    """A straight kerb clear of intersections: points start + s * along (0 <= s <= length);
    ``out`` is the unit normal from the road onto the sidewalk."""

    start: tuple[float, float]
    along: tuple[float, float]
    out: tuple[float, float]
    length: float

    def at(self, s, offset) -> np.ndarray:
        """xy at distance s along and ``offset`` metres onto the sidewalk (negative: the road)."""
        s, offset = np.asarray(s, float), np.asarray(offset, float)
        return np.stack(
            [
                self.start[0] + s * self.along[0] + offset * self.out[0],
                self.start[1] + s * self.along[1] + offset * self.out[1],
            ],
            axis=-1,
        )


@dataclass(frozen=True)
class LaneSpec:
    """A closed loop moving agents follow: a rectangle with rounded corners (see traffic.py)."""

    name: str
    kind: str  # "car" or "person"
    rect: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax of the loop's centre line
    corner_r: float
    clockwise: bool


@dataclass
class World:
    terrain: Terrain | FlatTerrain
    scene: o3d.t.geometry.RaycastingScene
    meshes: dict[str, o3d.geometry.TriangleMesh]  # one merged mesh per class
    bounds_xy: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax
    classes: tuple[str, ...] = CLASSES  # geometry id -> class name
    lanes: tuple[LaneSpec, ...] = ()  # where moving agents may go
    crowns: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # tree crowns: x, y, z centre, radius
    info: dict = field(default_factory=dict)  # what the options added, for metadata.json
    traffic: object | None = None  # traffic.Traffic: moving agents, rendered at each ray's time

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


class _Parts(dict):
    """Meshes per class while a world is built, and what later placements must keep clear of."""

    def __init__(self, leaf_rng: np.random.Generator | None = None):
        super().__init__({c: [] for c in ALL_CLASSES})
        self.leaf_rng = leaf_rng  # vegetation: crowns of leaf facets drawn from this stream
        self.occupied: list[tuple[float, float, float, str]] = []  # x, y, radius, kind
        self.crowns: list[tuple[float, float, float, float]] = []
        self.parks: list[tuple[float, float, float, float]] = []


def _scene(parts: _Parts, classes: tuple[str, ...]):
    """One merged mesh per class, added to the scene in class order (geometry id = class index)."""
    meshes = {}
    scene = o3d.t.geometry.RaycastingScene()
    for cls in classes:
        merged = o3d.geometry.TriangleMesh()
        # Nothing of a class here: a speck under the floor keeps the ids.
        for m in parts[cls] or [_box(0.0, 0.0, 0.01, 0.01, -5.0, -4.99)]:
            merged += m
        meshes[cls] = merged
        gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(merged))
        assert gid == classes.index(cls)
    return scene, meshes


def build_world(seed: int, vegetation: bool = False, more_parked: bool = False) -> World:
    """The town. ``vegetation``: leafy crowns, bushes, hedges, clutter; ``more_parked``: the kerbs
    filled up with parked cars (with traffic). Both draw from their own streams: the buildings,
    trees and poles stay where they are without them."""
    rng = np.random.default_rng([seed, 1])
    terrain = Terrain(rng)
    xmin = GRID_I[0] * BLOCK_X_M - MARGIN_M
    xmax = GRID_I[1] * BLOCK_X_M + MARGIN_M
    ymin = GRID_J[0] * BLOCK_Y_M - MARGIN_M
    ymax = GRID_J[1] * BLOCK_Y_M + MARGIN_M
    bounds = (xmin, xmax, ymin, ymax)
    parts = _Parts(np.random.default_rng([seed, 10]) if vegetation else None)
    parts["ground"].append(_terrain_mesh(terrain, bounds))

    setback = ROAD_HALF_WIDTH_M + SIDEWALK_M  # street centre line to building front
    for i in range(GRID_I[0], GRID_I[1]):
        for j in range(GRID_J[0], GRID_J[1]):
            x0, x1 = i * BLOCK_X_M + setback, (i + 1) * BLOCK_X_M - setback
            y0, y1 = j * BLOCK_Y_M + setback, (j + 1) * BLOCK_Y_M - setback
            if rng.uniform() < 0.12:  # a park: trees only, an open place like real towns have
                parts.parks.append((x0, x1, y0, y1))
                for _ in range(rng.integers(6, 14)):
                    _add_tree(parts, terrain, rng, rng.uniform(x0 + 3, x1 - 3), rng.uniform(y0 + 3, y1 - 3))
                continue
            _add_block_buildings(parts, terrain, rng, x0, x1, y0, y1)
    _add_street_furniture(parts, terrain, rng)
    return _finish(parts, terrain, bounds, seed, vegetation, more_parked, _town_kerbs(), _town_lanes())


def _finish(parts, terrain, bounds, seed, vegetation, more_parked, kerbs, lanes, classes=CLASSES, info=None):
    """Options' extras, then the scene. Extras make the world hold ALL_CLASSES."""
    from lio.sim import vegetation as veg  # vegetation.py builds on this module's helpers

    info = dict(info or {})
    if vegetation:
        info["vegetation"] = veg.add_vegetation(parts, terrain, np.random.default_rng([seed, 11]), kerbs)
    if more_parked:
        info["extra_parked_cars"] = _add_more_parked(parts, terrain, np.random.default_rng([seed, 12]), kerbs)
    if vegetation or more_parked:
        classes = ALL_CLASSES
    scene, meshes = _scene(parts, classes)
    crowns = np.array(parts.crowns, float).reshape(-1, 4)
    return World(terrain, scene, meshes, bounds, classes, tuple(lanes), crowns, info)


def _town_kerbs() -> list[Kerb]:
    """Both kerbs of every street between two intersections, 4 m clear of the crossing roads."""
    kerb, clear = ROAD_HALF_WIDTH_M, ROAD_HALF_WIDTH_M + 4.0
    out = []
    for j in range(GRID_J[0], GRID_J[1] + 1):  # streets along x
        for i in range(GRID_I[0], GRID_I[1]):
            for side in (-1.0, 1.0):
                x0 = i * BLOCK_X_M + clear
                out.append(Kerb((x0, j * BLOCK_Y_M + side * kerb), (1.0, 0.0), (0.0, side), BLOCK_X_M - 2 * clear))
    for i in range(GRID_I[0], GRID_I[1] + 1):  # streets along y
        for j in range(GRID_J[0], GRID_J[1]):
            for side in (-1.0, 1.0):
                y0 = j * BLOCK_Y_M + clear
                out.append(Kerb((i * BLOCK_X_M + side * kerb, y0), (0.0, 1.0), (side, 0.0), BLOCK_Y_M - 2 * clear))
    return out


# Lanes round each block, clockwise (traffic keeps right): cars 2.6 m from the centre line, so
# they never cross it (where the ego drives) and pass parked cars; pedestrians on the sidewalk
# between the trees (kerb + 1-2 m) and the house fronts, one lane each way.
CAR_LANE_M = 2.6
PERSON_LANES_M = ((8.55, True), (9.2, False))


def _town_lanes() -> list[LaneSpec]:
    lanes = []
    for i in range(GRID_I[0], GRID_I[1]):
        for j in range(GRID_J[0], GRID_J[1]):
            x0, x1, y0, y1 = i * BLOCK_X_M, (i + 1) * BLOCK_X_M, j * BLOCK_Y_M, (j + 1) * BLOCK_Y_M
            o = CAR_LANE_M
            lanes.append(LaneSpec(f"block {i},{j} road", "car", (x0 + o, x1 - o, y0 + o, y1 - o), 4.0, True))
            for o, cw in PERSON_LANES_M:
                name = f"block {i},{j} sidewalk {'cw' if cw else 'ccw'}"
                lanes.append(LaneSpec(name, "person", (x0 + o, x1 - o, y0 + o, y1 - o), 1.0, cw))
    return lanes


def _clear_of(parts: _Parts, xy, radius: float, kinds=None) -> bool:
    """True when nothing recorded (of ``kinds``) lies within ``radius`` plus its own radius of xy."""
    if not parts.occupied:
        return True
    occ = np.array([o[:3] for o in parts.occupied if kinds is None or o[3] in kinds]).reshape(-1, 3)
    if len(occ) == 0:
        return True
    d = np.hypot(*(np.atleast_2d(xy)[:, None, :2] - occ[None, :, :2]).transpose(2, 0, 1))
    return bool(np.all(d > radius + occ[None, :, 2]))


def _add_more_parked(parts: _Parts, terrain, rng, kerbs) -> int:
    """Fill the kerbs' gaps with parked cars (traffic-heavy streets), clear of the others."""
    n = 0
    for k in kerbs:
        s = 4.0 + rng.uniform(0.0, 3.0)
        while s < k.length - 4.0:
            yaw = float(np.arctan2(k.along[1], k.along[0]))
            xy = k.at(s, -1.2)
            if rng.uniform() < 0.7 and _clear_of(parts, xy, 3.0, ("car",)):
                _add_car(parts, terrain, rng, float(xy[0]), float(xy[1]), yaw)
                n += 1
            s += rng.uniform(5.5, 8.0)
    return n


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
    zc = z + h_trunk + 0.8 * r_crown
    if parts.leaf_rng is not None:  # vegetation: a crown of leaves rays can pass through
        from lio.sim.vegetation import leaf_crown

        crown = leaf_crown(parts.leaf_rng, (x, y, zc), r_crown)
    else:
        crown = o3d.geometry.TriangleMesh.create_sphere(r_crown, resolution=6)
        crown.scale(1.0, center=(0, 0, 0))
        crown.translate((x, y, zc))
    parts["tree"].append(trunk)
    parts["tree"].append(crown)
    parts.occupied.append((x, y, r_trunk, "tree"))
    parts.crowns.append((x, y, zc, r_crown))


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
    parts.occupied.append((x, y, 0.1, "pole"))


def _add_car(parts, terrain, rng, x, y, yaw):
    length, width, height = rng.uniform(3.8, 4.9), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.7)
    lo, _ = _ground_under(terrain, x, y, length, length)
    # Body raised on its wheels: a 0.3 m gap under it, a second box for the cabin.
    parts["car"].append(_box(x, y, length, width, lo + 0.3, lo + 0.3 + 0.55 * height, yaw))
    cab = 0.55 * length
    parts["car"].append(_box(x, y, cab, width * 0.9, lo + 0.3 + 0.55 * height, lo + 0.3 + height, yaw))
    parts.occupied.append((x, y, 0.5 * length, "car"))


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
    parts = _Parts()
    parts["ground"].append(_box(0.5 * (x0 + x1), 0.0, length, 2 * w + 2.0, -0.5, 0.0))
    parts["building"] += [_box(0.5 * (x0 + x1), y, length, 0.5, 0.0, h) for y in (-w - 0.25, w + 0.25)]
    parts["building"].append(_box(0.5 * (x0 + x1), 0.0, length, 2 * w + 2.0, h, h + 0.3))  # ceiling
    scene, meshes = _scene(parts, CLASSES)  # no trees, poles or cars: specks under the floor
    return World(FlatTerrain(), scene, meshes, (x0, x1, -w, w))


# The tunnel world: a straight road tunnel of constant rectangular cross-section through a hill,
# on the first street of a closed loop (see trajectory.TUNNEL), some town outside. Inside, the
# walls, ceiling and floor are plain except three lamps and two lay-by niches far apart: the
# scans are degenerate along the axis for the length of the tunnel, and GPS is lost in it.
TUNNEL_X_M = (80.0, 330.0)
TUNNEL_HALF_WIDTH_M = 5.0
TUNNEL_HEIGHT_M = 6.0
TUNNEL_HILL_M = (40.0, 14.0)  # half width and height of the hill it runs through
TUNNEL_LAMPS_X_M = (125.0, 205.0, 285.0)
TUNNEL_NICHES = ((150.0, -1.0), (255.0, 1.0))  # (x start, side): 3.5 m long, 1.5 m deep, 3.2 m high
TUNNEL_LOOP_M = (-150.0, 550.0, 0.0, 140.0)  # the route's streets: x = -150, 550 and y = 0, 140
TUNNEL_BOUNDS_M = (-260.0, 760.0, -140.0, 300.0)


def _quad(p0, eu, ev, nu: int = 1, nv: int = 1):
    """The parallelogram p0 + a eu + b ev (a, b in [0, 1]) as an nu x nv grid of triangle pairs:
    small triangles, so surface properties (dark patches, see lidar.py) vary across a wall."""
    a, b = np.meshgrid(np.linspace(0.0, 1.0, nu + 1), np.linspace(0.0, 1.0, nv + 1), indexing="ij")
    verts = np.asarray(p0, float) + a.reshape(-1, 1) * np.asarray(eu, float) + b.reshape(-1, 1) * np.asarray(ev, float)
    i = (np.arange(nu)[:, None] * (nv + 1) + np.arange(nv)[None, :]).ravel()
    tris = np.concatenate([np.stack([i, i + nv + 1, i + nv + 2], 1), np.stack([i, i + nv + 2, i + 1], 1)])
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))


def _wall_x(x0: float, x1: float, y: float, z0: float, z1: float):
    """A vertical wall along x at y, tessellated every ~5 m along and ~2 m up."""
    return _quad(
        (x0, y, z0),
        (x1 - x0, 0.0, 0.0),
        (0.0, 0.0, z1 - z0),
        max(1, round((x1 - x0) / 5.0)),
        max(1, round((z1 - z0) / 2.0)),
    )


def _add_tunnel(parts: _Parts) -> None:
    x0, x1 = TUNNEL_X_M
    w, h = TUNNEL_HALF_WIDTH_M, TUNNEL_HEIGHT_M
    hw, hh = TUNNEL_HILL_M
    walls = parts["building"]
    niches = {side: x for x, side in TUNNEL_NICHES}
    depth, n_len, n_h = 1.5, 3.5, 3.2
    for side in (-1.0, 1.0):
        y = side * w
        xa = niches.get(side)
        if xa is None:
            walls.append(_wall_x(x0, x1, y, 0.0, h))
            continue
        walls += [_wall_x(x0, xa, y, 0.0, h), _wall_x(xa + n_len, x1, y, 0.0, h), _wall_x(xa, xa + n_len, y, n_h, h)]
        yb = side * (w + depth)
        walls.append(_wall_x(xa, xa + n_len, yb, 0.0, n_h))  # back of the niche
        for xs in (xa, xa + n_len):  # its two ends
            walls.append(_quad((xs, y, 0.0), (0.0, yb - y, 0.0), (0.0, 0.0, n_h)))
        walls.append(_quad((xa, y, n_h), (n_len, 0.0, 0.0), (0.0, yb - y, 0.0)))  # its ceiling
    walls.append(_quad((x0, -w, h), (x1 - x0, 0.0, 0.0), (0.0, 2 * w, 0.0), round((x1 - x0) / 5.0), 2))  # ceiling
    # The hill: portal faces around the opening, its top and sides.
    for x in (x0, x1):
        walls.append(_quad((x, -hw, 0.0), (0.0, hw - w, 0.0), (0.0, 0.0, hh), 7, 3))
        walls.append(_quad((x, w, 0.0), (0.0, hw - w, 0.0), (0.0, 0.0, hh), 7, 3))
        walls.append(_quad((x, -w, h), (0.0, 2 * w, 0.0), (0.0, 0.0, hh - h), 2, 2))
    walls.append(_quad((x0, -hw, hh), (x1 - x0, 0.0, 0.0), (0.0, 2 * hw, 0.0), 25, 8))
    for y in (-hw, hw):
        walls.append(_wall_x(x0, x1, y, 0.0, hh))
    for x in TUNNEL_LAMPS_X_M:  # a lamp on a short stem under the ceiling, off the centre line
        parts["pole"].append(_box(x, 0.6 * w, 1.5, 0.3, h - 0.35, h - 0.2))
        parts["pole"].append(_box(x, 0.6 * w, 0.05, 0.05, h - 0.2, h))


def _loop_kerbs(loop, half_width: float, skip_x=None) -> list[Kerb]:
    """Kerbs along the four streets of a rectangular loop, 15 m clear of its corners and of
    the x interval ``skip_x`` on the first street (the tunnel)."""
    xa, xb, ya, yb = loop
    out = []
    for y in (ya, yb):
        spans = [(xa + 15.0, xb - 15.0)]
        if skip_x is not None and y == ya:
            spans = [(xa + 15.0, skip_x[0] - 8.0), (skip_x[1] + 8.0, xb - 15.0)]
        for s0, s1 in spans:
            for side in (-1.0, 1.0):
                out.append(Kerb((s0, y + side * half_width), (1.0, 0.0), (0.0, side), s1 - s0))
    for x in (xa, xb):
        for side in (-1.0, 1.0):
            out.append(Kerb((x + side * half_width, ya + 15.0), (0.0, 1.0), (side, 0.0), yb - ya - 30.0))
    return out


def build_tunnel(seed: int, vegetation: bool = False, more_parked: bool = False) -> World:
    """Flat ground, the hill with the tunnel, and buildings, trees, poles and parked cars along
    the loop's streets outside it (so a LIO has structure before and after the tunnel)."""
    rng = np.random.default_rng([seed, 1])
    terrain = FlatTerrain()
    parts = _Parts(np.random.default_rng([seed, 10]) if vegetation else None)
    parts["ground"].append(_terrain_mesh(terrain, TUNNEL_BOUNDS_M, step_m=4.0))
    _add_tunnel(parts)
    kerb = ROAD_HALF_WIDTH_M
    kerbs = _loop_kerbs(TUNNEL_LOOP_M, kerb, TUNNEL_X_M)
    hx0, hx1 = TUNNEL_X_M[0] - 6.0, TUNNEL_X_M[1] + 6.0
    for k in kerbs:
        yaw = float(np.arctan2(k.along[1], k.along[0]))
        # House fronts 3.5 m behind the kerb, with gaps, as in the town.
        for start, length in _street_side_lots(rng, 0.0, k.length, gap_range=(4.0, 14.0)):
            depth, height = rng.uniform(8.0, 16.0), rng.uniform(5.0, 20.0)
            c = k.at(start + 0.5 * length, SIDEWALK_M + 0.5 * depth)
            sx, sy = (length, depth) if k.along[0] else (depth, length)
            if hx0 - 0.5 * sx < c[0] < hx1 + 0.5 * sx and abs(c[1]) < TUNNEL_HILL_M[0] + 0.5 * sy:
                continue  # that is the hill
            parts["building"].append(_box(float(c[0]), float(c[1]), sx, sy, -1.0, height))
        s = rng.uniform(0.0, 10.0)
        while s < k.length:
            xy = k.at(s, rng.uniform(1.0, 2.0))
            if rng.uniform() < 0.45:
                _add_tree(parts, terrain, rng, float(xy[0]), float(xy[1]))
            else:
                _add_pole(parts, terrain, rng, float(xy[0]), float(xy[1]))
            s += rng.uniform(12.0, 28.0)
        s = rng.uniform(4.0, 10.0)
        while s < k.length - 4.0:
            if rng.uniform() < 0.4:
                xy = k.at(s, -1.2)
                _add_car(parts, terrain, rng, float(xy[0]), float(xy[1]), yaw)
            s += rng.uniform(6.0, 14.0)
    xa, xb, ya, yb = TUNNEL_LOOP_M
    o, far = 2.8, 80.0  # both directions of each long street, the loop's U-turns far beyond its corners
    lanes = [
        LaneSpec("tunnel road", "car", (xa - far, xb + far, ya - o, ya + o), o, False),
        LaneSpec("return road", "car", (xa - far, xb + far, yb - o, yb + o), o, False),
    ]
    info = {
        "tunnel": {
            "x_m": list(TUNNEL_X_M),
            "length_m": TUNNEL_X_M[1] - TUNNEL_X_M[0],
            "half_width_m": TUNNEL_HALF_WIDTH_M,
            "height_m": TUNNEL_HEIGHT_M,
            "lamps_x_m": list(TUNNEL_LAMPS_X_M),
            "niches": [{"x_m": [x, x + 3.5], "side": "left" if side > 0 else "right"} for x, side in TUNNEL_NICHES],
        }
    }
    return _finish(parts, terrain, TUNNEL_BOUNDS_M, seed, vegetation, more_parked, kerbs, lanes, ALL_CLASSES, info)


def in_tunnel(xy) -> np.ndarray:
    """Positions under the hill (no GPS there)."""
    xy = np.atleast_2d(np.asarray(xy, float))
    x0, x1 = TUNNEL_X_M
    return (xy[:, 0] > x0) & (xy[:, 0] < x1) & (np.abs(xy[:, 1]) < TUNNEL_HILL_M[0])
