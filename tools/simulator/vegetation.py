"""Vegetation and street clutter for ``simulate(vegetation=True)``.

Crowns, bushes and hedges are clouds of small, randomly oriented leaf facets inside an
ellipsoid or a box, not closed surfaces: a ray can pass through a crown, hit a leaf near its
front or deep inside, or graze one at its edge, so returns scatter in depth and some rays
reach what is behind, as with real trees. Leaf density is chosen per kind from the optical
depth wanted (a ray through a crown's centre meets 2 leaves on average: ~15 % pass there,
more towards the rim).
Clutter (bins, benches, signs) is small solid geometry on the sidewalks. Everything is seeded
and placed clear of the trees, poles and cars already there.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from lio.sim.world import _add_tree, _box, _clear_of, _ground_under

LEAF_SIZE_M = (0.08, 0.2)  # circumradius of a leaf facet (a clump of leaves, really)
# Mean projected area of a randomly oriented facet: half its area, E[area] = 1.3 E[s^2].
_S2 = (LEAF_SIZE_M[1] ** 3 - LEAF_SIZE_M[0] ** 3) / (3 * (LEAF_SIZE_M[1] - LEAF_SIZE_M[0]))
_LEAF_CROSS_SECTION_M2 = 0.5 * 1.299 * _S2
CROWN_LEAVES_ACROSS = 2.0  # mean leaves met through a crown's centre
BUSH_LEAVES_ACROSS = 2.5
HEDGE_LEAVES_PER_M = 3.0  # hedges are dense: ~90 % of rays stop within 0.7 m
MAX_LEAVES = 6000


def _facets(rng: np.random.Generator, centres: np.ndarray) -> o3d.geometry.TriangleMesh:
    """A small equilateral triangle of random size and orientation at each centre."""
    n = len(centres)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(u, rng.normal(size=(n, 3)))
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-9)
    s = rng.uniform(*LEAF_SIZE_M, (n, 1))
    ang = np.deg2rad([90.0, 210.0, 330.0])
    corners = centres[:, None, :] + s[:, None, :] * (
        np.cos(ang)[None, :, None] * u[:, None, :] + np.sin(ang)[None, :, None] * v[:, None, :]
    )
    tris = np.arange(3 * n).reshape(n, 3)
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(corners.reshape(-1, 3)), o3d.utility.Vector3iVector(tris)
    )


def _in_ellipsoid(rng, n: int, radii, shell_bias: float) -> np.ndarray:
    """n points in an ellipsoid, denser towards its surface (leaves grow where the light is)."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rho = rng.uniform(size=(n, 1)) ** (1.0 / (3.0 + shell_bias))
    return d * rho * np.asarray(radii, float)


def _leaf_count(volume_m3: float, density_per_m3: float) -> int:
    return int(np.clip(round(volume_m3 * density_per_m3), 20, MAX_LEAVES))


def leaf_crown(rng: np.random.Generator, centre, r: float) -> o3d.geometry.TriangleMesh:
    """A tree crown of radius r (a little flattened) made of leaf facets."""
    radii = (r, r, 0.85 * r)
    density = CROWN_LEAVES_ACROSS / (_LEAF_CROSS_SECTION_M2 * 2.0 * r)
    n = _leaf_count(4.0 / 3.0 * np.pi * np.prod(radii), density)
    return _facets(rng, np.asarray(centre, float) + _in_ellipsoid(rng, n, radii, 1.0))


def bush(rng, terrain, x: float, y: float, r: float) -> o3d.geometry.TriangleMesh:
    radii = (r, r * rng.uniform(0.8, 1.2), 0.8 * r)
    z = float(terrain.height(x, y)) + 0.7 * radii[2]
    density = BUSH_LEAVES_ACROSS / (_LEAF_CROSS_SECTION_M2 * 2.0 * r)
    n = _leaf_count(4.0 / 3.0 * np.pi * np.prod(radii), density)
    return _facets(rng, np.array([x, y, z]) + _in_ellipsoid(rng, n, radii, 0.5))


def hedge(rng, terrain, centre_xy, along, length: float, width: float, height: float):
    """A box of leaves along ``along``, its top a little uneven."""
    lo, _ = _ground_under(terrain, centre_xy[0], centre_xy[1], length, length)
    density = HEDGE_LEAVES_PER_M / _LEAF_CROSS_SECTION_M2
    n = _leaf_count(length * width * height, density)
    a = rng.uniform(-0.5, 0.5, n) * length
    b = rng.uniform(-0.5, 0.5, n) * width
    top = height * (1.0 + 0.08 * np.sin(2 * np.pi * a / rng.uniform(1.5, 3.0) + rng.uniform(0, 2 * np.pi)))
    c = rng.uniform(0.0, 1.0, n) ** 0.7 * top  # fuller towards the top, as clipped hedges are
    ux, uy = along
    pts = np.column_stack([centre_xy[0] + a * ux - b * uy, centre_xy[1] + a * uy + b * ux, lo + c])
    return _facets(rng, pts)


def _bin(terrain, x, y, yaw):
    lo, _ = _ground_under(terrain, x, y, 0.6, 0.6)
    return [_box(x, y, 0.55, 0.55, lo - 0.05, lo + 1.0, yaw)]


def _bench(terrain, x, y, yaw, back_dir):
    """A seat 0.45 m up, a backrest on the side away from the road, two legs."""
    lo, _ = _ground_under(terrain, x, y, 1.7, 1.7)
    ux, uy = np.cos(yaw), np.sin(yaw)
    bx, by = back_dir
    parts = [_box(x, y, 1.7, 0.45, lo + 0.42, lo + 0.48, yaw)]
    parts.append(_box(x + 0.22 * bx, y + 0.22 * by, 1.7, 0.06, lo + 0.5, lo + 0.95, yaw))
    for s in (-0.7, 0.7):
        parts.append(_box(x + s * ux, y + s * uy, 0.08, 0.45, lo - 0.05, lo + 0.42, yaw))
    return parts


def _sign(terrain, x, y, yaw):
    """A post and a plate facing the road."""
    z = float(terrain.height(x, y))
    post = o3d.geometry.TriangleMesh.create_cylinder(0.035, 2.8, resolution=8, split=1)
    post.translate((x, y, z - 0.3 + 1.4))
    return [post, _box(x, y, 0.65, 0.03, z + 1.85, z + 2.5, yaw)]


def add_vegetation(parts, terrain, rng: np.random.Generator, kerbs) -> dict:
    """Hedges and bushes in the planting strip along the kerbs, bushes in the parks, and bins,
    benches and signs on the sidewalks; returns how many of each (for metadata.json)."""
    count = {"trees": 0, "hedges": 0, "bushes": 0, "bins": 0, "benches": 0, "signs": 0}
    for k in kerbs:
        yaw = float(np.arctan2(k.along[1], k.along[0]))
        s = rng.uniform(0.0, 6.0)
        while s < k.length - 1.0:
            u = rng.uniform()
            if u < 0.2:  # another street tree, between the poles and trees there are
                xy = k.at(s, rng.uniform(1.0, 2.0))
                if _clear_of(parts, xy, 4.0, ("tree", "pole", "clutter")) and _clear_of(parts, xy, 1.0):
                    _add_tree(parts, terrain, rng, float(xy[0]), float(xy[1]))
                    count["trees"] += 1
            elif u < 0.4:  # a hedge, 0.3-1.0 m behind the kerb
                length = min(rng.uniform(3.0, 10.0), k.length - s)
                width, height = rng.uniform(0.5, 0.8), rng.uniform(0.6, 1.3)
                line = k.at(s + np.arange(0.0, length + 1e-9, 0.5), 0.3 + 0.5 * width)
                if length > 1.5 and _clear_of(parts, line, 0.5 * width + 0.2):
                    c = k.at(s + 0.5 * length, 0.3 + 0.5 * width)
                    parts["tree"].append(hedge(rng, terrain, c, k.along, length, width, height))
                    parts.occupied += [(float(p[0]), float(p[1]), 0.5 * width, "hedge") for p in line[::2]]
                    count["hedges"] += 1
                s += length
            elif u < 0.6:  # a bush
                r = rng.uniform(0.35, 0.8)
                xy = k.at(s, rng.uniform(0.4, 1.8) + r)
                if _clear_of(parts, xy, r + 0.2):
                    parts["tree"].append(bush(rng, terrain, float(xy[0]), float(xy[1]), r))
                    parts.occupied.append((float(xy[0]), float(xy[1]), r, "bush"))
                    count["bushes"] += 1
            elif u < 0.8:  # clutter, between the kerb-side trees and the pedestrians' lanes
                which = rng.integers(3)
                off = (1.4, 1.9, 0.4)[which]
                xy = k.at(s, off)
                x, y = float(xy[0]), float(xy[1])
                if _clear_of(parts, xy, (0.5, 1.0, 0.4)[which]):
                    if which == 0:
                        parts["clutter"] += _bin(terrain, x, y, yaw)
                    elif which == 1:
                        parts["clutter"] += _bench(terrain, x, y, yaw, k.out)
                    else:
                        parts["clutter"] += _sign(terrain, x, y, yaw)
                    parts.occupied.append((x, y, (0.4, 0.9, 0.3)[which], "clutter"))
                    count[("bins", "benches", "signs")[which]] += 1
            s += rng.uniform(3.0, 9.0)
    for x0, x1, y0, y1 in parts.parks:  # shrubs scattered between the park's trees
        for _ in range(rng.integers(8, 20)):
            r = rng.uniform(0.4, 1.0)
            xy = np.array([rng.uniform(x0 + 2, x1 - 2), rng.uniform(y0 + 2, y1 - 2)])
            if _clear_of(parts, xy, r + 0.3):
                parts["tree"].append(bush(rng, terrain, float(xy[0]), float(xy[1]), r))
                parts.occupied.append((float(xy[0]), float(xy[1]), r, "bush"))
                count["bushes"] += 1
    count["leafy_crowns"] = len(parts.crowns)
    return count
