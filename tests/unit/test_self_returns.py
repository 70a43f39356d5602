"""Returns from the sensor's own vehicle: found when they stay put while the scene moves."""

from __future__ import annotations

import numpy as np

from lio.io.self_returns import detect

WORLD = np.random.default_rng(0).uniform([-200, -30, -1.5], [200, 30, 5], (400, 3))  # poles, trees, corners


def _scene(rng, shift_m: float, with_vehicle: bool) -> np.ndarray:
    """Objects of a street seen from a sensor that moved ``shift_m`` along x, the ground, and
    the vehicle's roof."""
    objects = WORLD[np.repeat(np.arange(len(WORLD)), 20)] + rng.normal(0, 0.3, (20 * len(WORLD), 3))
    objects[:, 0] -= shift_m
    objects = objects[np.linalg.norm(objects, axis=1) < 60]
    ground = np.column_stack([rng.uniform(-40, 40, 3000), rng.uniform(-8, 8, 3000), np.full(3000, -1.8)])
    parts = [objects, ground]
    if with_vehicle:  # the roof and bonnet, 0.4-2.5 m away, where they always are
        roof = np.column_stack([rng.uniform(-2.0, 2.0, 800), rng.uniform(-0.8, 0.8, 800), np.full(800, -0.35)])
        parts.append(roof[np.linalg.norm(roof, axis=1) > 0.4])
    return np.concatenate(parts)


def test_the_vehicles_own_returns_are_found_when_the_scene_moves():
    rng = np.random.default_rng(3)
    moving = [_scene(rng, 12.0 * k, True) for k in range(6)]
    found = detect(moving)
    assert found is not None and 1.9 < found["radius_m"] < 2.4 and found["share"] > 0.05


def test_nothing_is_taken_for_the_vehicle_at_rest_or_without_one():
    rng = np.random.default_rng(4)
    assert detect([_scene(rng, 0.0, True) for _ in range(6)]) is None  # at rest the whole scene persists
    assert detect([_scene(rng, 12.0 * k, False) for k in range(6)]) is None
