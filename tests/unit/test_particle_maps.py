"""GMapping's particle maps in shared patches: each particle's map must be exactly the grid it
would have on its own, and memory must follow what was seen and shared."""

from __future__ import annotations

import numpy as np
import pytest
from test_slam2d_units import ANGLES, cast

from lio.slam2d import grid as grid_mod
from lio.slam2d.particle_maps import PATCH, PATCH_BYTES, ParticleMaps

SPEC = grid_mod.GridSpec((-2.0, -2.0), 0.05, (200, 260))  # 13 x 10 m around the 6 x 4 m room
MAX_URANGE = 3.5


def _scan(T):
    return cast(T, ANGLES).astype(np.float32)


def _dense(spec, poses, ranges_list):
    """The grid one particle would have alone: every scan it took, cast into one full grid."""
    g = grid_mod.CountGrid(spec)
    for T, r in zip(poses, ranges_list):
        g.add_scans(T[None], ANGLES[None], r[None], np.array([0.0]), MAX_URANGE)
    return g


def _whole(maps, p):
    """Particle p's four grids over the whole spec, from its patches."""
    rows, cols = maps.spec.shape
    return maps.window(p, 0, rows, 0, cols)


def test_each_particle_map_equals_its_own_dense_grid_through_resampling():
    rng = np.random.default_rng(4)
    P = 5
    maps = ParticleMaps(SPEC, P, 64 << 20)
    history = [[] for _ in range(P)]  # (pose, ranges) each particle's map holds, through its ancestors
    poses = np.tile([1.0, 1.0, 0.0], (P, 1))
    for step in range(12):
        poses = poses + rng.normal(0, [0.15, 0.1, 0.1], (P, 3)) + [0.3, 0.15, 0.05]
        poses[:, 0] = np.clip(poses[:, 0], 0.5, 5.5)
        poses[:, 1] = np.clip(poses[:, 1], 0.5, 3.5)
        r = _scan(poses[0])  # one scan seen from every particle's own pose: the maps differ
        maps.add_scan(poses, ANGLES, r, 0.0, np.inf, MAX_URANGE)
        for p in range(P):
            history[p].append((poses[p].copy(), r))
        if step % 3 == 2:
            idx = np.array([0, 0, 2, 2, 4]) if step % 2 else np.array([1, 3, 3, 3, 0])
            maps.resample(idx)
            poses = poses[idx]
            history = [list(history[i]) for i in idx]
    for p in range(P):
        want = _dense(SPEC, *zip(*history[p]))
        got = _whole(maps, p)
        for a, b in zip(got, (want.hits, want.visits, want.sum_x, want.sum_y)):
            np.testing.assert_array_equal(a, b)
    assert maps.peak_patches < P * maps.table[0].size  # some patches were never touched or were shared


def test_resampled_particles_share_patches_until_one_writes():
    maps = ParticleMaps(SPEC, 3, 64 << 20)
    T = np.array([[1.5, 2.0, 0.0], [1.5, 2.0, 0.0], [1.5, 2.0, 0.0]])
    maps.add_scan(T, ANGLES, _scan(T[0]), 0.0, np.inf, MAX_URANGE)
    one = int(np.count_nonzero(maps.table[0] >= 0))
    assert np.count_nonzero(maps.refs) == 3 * one  # first touch: one patch each
    maps.resample(np.array([1, 1, 1]))
    assert np.count_nonzero(maps.refs) == one and set(maps.refs[maps.refs > 0]) == {3}
    moved = T.copy()
    moved[0] = [4.5, 1.0, 1.0]  # particle 0 goes elsewhere, 1 and 2 stay
    r0, r1 = _scan(T[0]), _scan(moved[0])
    maps.add_scan(moved, ANGLES, r1, 0.0, np.inf, MAX_URANGE)
    want = {0: _dense(SPEC, [T[0], moved[0]], [r0, r1]), 1: _dense(SPEC, [T[0], T[1]], [r0, r1])}
    for p in (0, 1, 2):  # each as if alone: no write went through a shared patch
        w = want[min(p, 1)]
        for a, b in zip(_whole(maps, p), (w.hits, w.visits, w.sum_x, w.sum_y)):
            np.testing.assert_array_equal(a, b)
    assert np.any(maps.table[0] == maps.table[1]) and np.any(maps.table[0] != maps.table[1])  # shared where unwritten


def test_beams_beyond_max_range_are_left_out_and_memory_follows_the_area_seen():
    big = grid_mod.GridSpec((-100.0, -100.0), 0.05, (4000, 4000))  # 200 m square: 11.5 GB as 30 whole grids
    maps = ParticleMaps(big, 30, 1 << 30)
    assert maps.used_bytes < 8 << 20  # the patch tables only
    T = np.tile([1.5, 2.0, 0.0], (30, 1))
    r = _scan(T[0])
    r[::4] = 50.0  # "no return" readings at the laser's range_max
    maps.add_scan(T, ANGLES, r, 0.0, 49.99, MAX_URANGE)
    near = int(np.count_nonzero(maps.refs))
    assert near * PATCH_BYTES < 30 * 60 * PATCH * PATCH * 24  # a few metres around the laser per particle
    without = np.where(r <= 49.99, r, np.nan)  # +inf too: beyond max_range, as ROS GMapping drops it
    want = _dense(big, [T[0]], [without])
    got = maps.window(29, 1800, 2300, 1800, 2300)
    for a, b in zip(got, (want.hits, want.visits, want.sum_x, want.sum_y)):
        np.testing.assert_array_equal(a, b[1800:2300, 1800:2300])
    assert got[1].sum() == want.visits.sum() > 0  # nothing written outside the window


def test_a_pool_that_would_outgrow_its_bound_raises_memory_error():
    tables = ParticleMaps(SPEC, 4, 1 << 20).table.nbytes
    maps = ParticleMaps(SPEC, 4, tables + 3 * PATCH_BYTES)  # room for three patches
    T = np.tile([1.5, 2.0, 0.0], (4, 1))
    with pytest.raises(MemoryError):
        maps.add_scan(T, ANGLES, _scan(T[0]), 0.0, np.inf, MAX_URANGE)
