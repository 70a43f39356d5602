"""The sensor's own carrier, seen by its lower (or rear) beams: ``simulate(self_returns=True)``.

The body is fixed in the LiDAR frame (x forward, z up), so its ranges are the same in every
scan: they are cast once per sensor model. A car (drive, tunnel): the sensor sits on a low
mount 0.25 m above the roof, with roof rails and cross bars; the lowest beams hit the roof
0.5-1.5 m away, and a steeper field of view also sees the windscreen, bonnet, mirrors and
boot. A walker (walk, corridor): the sensor is carried at chest height in front of the
operator, whose head, shoulders and arms fill part of the rear of every ring 0.3-0.6 m away.
Returns from the body are class "ego".
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from lio.sim.world import _box, _quad

FOOTPRINT_HALF_M = {"car": (2.6, 1.0), "person": (0.4, 0.4)}  # ego footprint for traffic placement


def _car_parts() -> list:
    # Heights from the sensor: roof top -0.25 (1.55 m above the road), bonnet and boot -0.8,
    # sills -1.5. The car is 5 m long, the sensor above its middle.
    roof, belt, sill = -0.25, -0.8, -1.5
    parts = [_box(-0.35, 0.0, 2.3, 1.5, roof - 0.1, roof)]  # roof: x from -1.5 to 0.8
    for y in (-0.62, 0.62):  # rails
        parts.append(_box(-0.35, y, 1.9, 0.05, roof, roof + 0.05))
    for x in (-0.8, 0.45):  # cross bars, the mount between them
        parts.append(_box(x, 0.0, 0.05, 1.3, roof + 0.05, roof + 0.11))
    for side in (-1.0, 1.0):
        # Windscreen and rear window (each in two halves), sloping down to bonnet and boot.
        parts.append(_quad((0.8, side * 0.75, roof), (0.75, side * 0.1, belt - roof), (0.0, -side * 0.75, 0.0), 2, 2))
        parts.append(_quad((-1.5, side * 0.75, roof), (-0.55, side * 0.1, belt - roof), (0.0, -side * 0.75, 0.0), 2, 2))
        parts.append(_box(1.25, side * 1.02, 0.2, 0.25, belt, belt + 0.18))  # mirrors
        parts.append(_box(-0.05, side * 0.88, 5.0, 0.05, sill, belt))  # flanks
    parts.append(_box(2.0, 0.0, 0.9, 1.8, belt - 0.2, belt))  # bonnet: to x = 2.45
    parts.append(_box(-2.3, 0.0, 0.5, 1.8, belt - 0.2, belt))  # boot: from x = -2.55
    return parts


def _person_parts() -> list:
    parts = [_box(-0.42, 0.0, 0.22, 0.19, 0.04, 0.29)]  # head, behind and above the sensor
    parts.append(_box(-0.43, 0.0, 0.12, 0.12, -0.05, 0.06))  # neck
    parts.append(_box(-0.45, 0.0, 0.26, 0.46, -0.65, -0.02))  # shoulders and torso
    for side in (-1.0, 1.0):  # upper arms down, forearms forward to the handles
        parts.append(_box(-0.42, side * 0.27, 0.12, 0.1, -0.35, -0.05))
        parts.append(_box(-0.2, side * 0.2, 0.36, 0.08, -0.38, -0.3))
    return parts


class SelfBody:
    def __init__(self, kind: str):
        if kind not in FOOTPRINT_HALF_M:
            raise ValueError(f"self body must be car or person, got {kind!r}")
        self.kind = kind
        merged = o3d.geometry.TriangleMesh()
        for m in _car_parts() if kind == "car" else _person_parts():
            merged += m
        self.mesh = merged
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(merged))
        self._cache: dict = {}

    @property
    def footprint_half_m(self) -> tuple[float, float]:
        return FOOTPRINT_HALF_M[self.kind]

    def ranges(self, model) -> tuple[np.ndarray, np.ndarray]:
        """Range (inf: no hit) and primitive id of every ray of a LidarModel, flat (H * n,)."""
        if model not in self._cache:
            d = model.directions_lidar().reshape(-1, 3)
            rays = np.concatenate([np.zeros_like(d), d], axis=1).astype(np.float32)
            hit = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
            self._cache = {model: (hit["t_hit"].numpy().astype(np.float64), hit["primitive_ids"].numpy())}
        return self._cache[model]
