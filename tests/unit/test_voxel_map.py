"""The voxel-hashed local map answers the registration's neighbour queries as a KD-tree does."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from lio.mapping.voxel_map import VoxelHashMap, fit_lines_and_planes, fit_neighbourhoods


def _cloud(rng, n, spread_m=6.0):
    # Points on two planes and a pole, around negative and positive coordinates.
    plane = np.column_stack([rng.uniform(-spread_m, spread_m, (n, 2)), rng.normal(0.0, 0.02, n)])
    wall = np.column_stack([rng.uniform(-spread_m, spread_m, n), np.full(n, -2.3), rng.uniform(-1, 3, n)])
    pole = np.column_stack([np.full(n // 4, 1.7), np.full(n // 4, 0.4), rng.uniform(-1, 4, n // 4)])
    return np.concatenate([plane, wall, pole]) + rng.normal(0, 0.01, (n * 2 + n // 4, 3))


@pytest.mark.parametrize("radius_m", [1.0, 0.35])
def test_knn_within_radius_matches_a_kd_tree(radius_m):
    rng = np.random.default_rng(3)
    pts = _cloud(rng, 3000)
    vm = VoxelHashMap(radius_m, 0.05)
    vm.add(pts, skip_known=False)
    assert len(vm) == len(pts)
    np.testing.assert_array_equal(vm.xyz, pts)
    queries = _cloud(rng, 400)
    queries += rng.normal(0, 0.2, queries.shape)
    queries = np.concatenate([queries, rng.uniform(-9, 9, (300, 3)) + (0, 0, 3)])  # some far from any point
    dist, idx = vm.query(queries, 5)
    ref_dist, ref_idx = cKDTree(pts).query(queries, k=5, distance_upper_bound=radius_m)
    np.testing.assert_allclose(dist, ref_dist, rtol=0, atol=1e-12)
    found = np.isfinite(ref_dist)
    assert found.sum() > 1000 and (~found).sum() > 100  # both cases are exercised
    np.testing.assert_array_equal(idx[found], ref_idx[found])
    assert np.all(idx[~found] == len(pts))  # missing neighbours as the KD-tree marks them


@pytest.mark.parametrize("radius_m", [3.0, 0.5])
def test_count_within_is_the_count_of_nearest_distances_below_the_radius(radius_m):
    """As the start alignment scored its hypotheses before: numpy's norm of the difference to
    each point's nearest map point (a KD-tree's), strictly below the radius."""
    rng = np.random.default_rng(5)
    lattice = np.array([[16.0 * i, 16.0 * j, 100.0] for i in range(5) for j in range(8)])  # far apart
    pts = np.concatenate([_cloud(rng, 3000) * 4.0, lattice])
    vm = VoxelHashMap(radius_m, 2.0 * radius_m)
    vm.add(pts, skip_known=False)
    queries = np.concatenate([pts[::3] + rng.normal(0.0, radius_m, (len(pts[::3]), 3)), rng.uniform(-40, 40, (500, 3))])
    on_bound = lattice + np.array([radius_m, 0.0, 0.0])  # the nearest map point exactly at the radius
    assert np.all(np.linalg.norm(on_bound - lattice, axis=1) == radius_m)
    queries = np.concatenate([queries, on_bound])
    _, nearest = cKDTree(pts).query(queries, k=1)
    below = np.linalg.norm(queries - pts[nearest], axis=1) < radius_m
    assert 0.2 < below.mean() < 0.95  # points either side of the radius
    assert vm.count_within(queries) == int(below.sum())
    for part in (queries[:1], queries[-40:], queries[:0]):
        _, nearest = cKDTree(pts).query(part, k=1) if len(part) else (None, np.zeros(0, dtype=int))
        assert vm.count_within(part) == int((np.linalg.norm(part - pts[nearest], axis=1) < radius_m).sum())


def test_new_points_in_held_leaf_voxels_are_dropped():
    vm = VoxelHashMap(1.0, 0.5)
    vm.add(np.array([[0.1, 0.1, 0.1], [-0.1, 0.1, 0.1], [0.2, 0.2, 0.2]]), skip_known=False)
    assert len(vm) == 3  # voxelised already: every point kept
    vm.add(np.array([[0.4, 0.4, 0.4], [0.6, 0.1, 0.1], [-0.4, 0.3, 0.2], [0.6, 0.2, 0.2]]))
    # (0.4,...) shares the first leaf, (-0.4,...) the second; (0.6, 0.1, 0.1) is new, and the
    # last point falls in the voxel that point has just opened.
    np.testing.assert_array_equal(vm.xyz[3:], [[0.6, 0.1, 0.1]])
    vm.clear()
    assert len(vm) == 0 and vm.query(np.zeros((2, 3)), 5)[1].tolist() == [[0] * 5] * 2


def test_growing_in_small_batches_gives_the_same_map():
    rng = np.random.default_rng(8)
    pts = _cloud(rng, 6000, spread_m=40.0)
    once, batched = VoxelHashMap(1.0, 0.2), VoxelHashMap(1.0, 0.2)
    once.add(pts)
    for part in np.array_split(pts, 37):  # the tables double several times on the way
        batched.add(part)
    np.testing.assert_array_equal(once.xyz, batched.xyz)
    queries = pts[::7] + 0.05
    for a, b in zip(once.query(queries, 5), batched.query(queries, 5)):
        np.testing.assert_array_equal(a, b)


def test_bad_points_are_refused():
    vm = VoxelHashMap(1.0, 0.2)
    with pytest.raises(ValueError, match="finite"):
        vm.add(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(ValueError, match="within"):
        vm.add(np.array([[1e6, 0.0, 0.0]]))
    with pytest.raises(ValueError):
        VoxelHashMap(0.0, 0.2)


def test_fitted_neighbourhoods_are_those_of_the_query():
    """VoxelHashMap.fit_neighbourhoods (query and fit in one pass) against query + fit_neighbourhoods."""
    rng = np.random.default_rng(11)
    pts = _cloud(rng, 5000, spread_m=20.0)
    vm = VoxelHashMap(1.0, 0.2)
    vm.add(pts)
    queries = _cloud(rng, 2000, spread_m=20.0) + rng.normal(0, 0.3, (4000 + 500, 3))
    dist, idx = vm.query(queries, 5)
    found = np.flatnonzero(dist[:, -1] < 1.0)
    for line, limit in ((False, 0.05), (True, 3.0)):
        ok, centre, axis = fit_neighbourhoods(vm.xyz, idx[found], line, limit)
        index, centre_1, axis_1 = vm.fit_neighbourhoods(queries, 5, line, limit)
        assert 100 < len(index) < len(found)  # some neighbourhoods found and rejected
        np.testing.assert_array_equal(index, found[ok])
        np.testing.assert_array_equal(centre_1, centre[ok])
        np.testing.assert_array_equal(axis_1, axis[ok])
    assert all(len(a) == 0 for a in VoxelHashMap(1.0, 0.2).fit_neighbourhoods(queries, 5, False, 0.2))


def test_lines_and_planes_in_one_pass_are_each_maps_own_answers():
    """fit_lines_and_planes (both maps, one loop) = fit_neighbourhoods on each map."""
    rng = np.random.default_rng(12)
    corners, surfs = VoxelHashMap(1.0, 0.2), VoxelHashMap(1.0, 0.4)
    corners.add(_cloud(rng, 800, spread_m=10.0))
    surfs.add(_cloud(rng, 6000, spread_m=20.0))
    corner_q = _cloud(rng, 300, spread_m=10.0) + rng.normal(0, 0.2, (600 + 75, 3))
    surf_q = _cloud(rng, 2000, spread_m=20.0) + rng.normal(0, 0.2, (4000 + 500, 3))
    lines, planes = fit_lines_and_planes(corners, corner_q, surfs, surf_q, 5, 3.0, 0.2)
    for got, want in ((lines, corners.fit_neighbourhoods(corner_q, 5, True, 3.0)),
                      (planes, surfs.fit_neighbourhoods(surf_q, 5, False, 0.2))):  # fmt: skip
        assert len(want[0]) > 50
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
    # A map with fewer than 5 points matches nothing; the other map still answers.
    few = VoxelHashMap(1.0, 0.2)
    few.add(corner_q[:4])
    lines, planes = fit_lines_and_planes(few, corner_q, surfs, surf_q, 5, 3.0, 0.2)
    assert len(lines[0]) == 0 and lines[1].shape == (0, 3)
    np.testing.assert_array_equal(planes[0], surfs.fit_neighbourhoods(surf_q, 5, False, 0.2)[0])
    lines, planes = fit_lines_and_planes(corners, np.zeros((0, 3)), surfs, surf_q[:0], 5, 3.0, 0.2)
    assert len(lines[0]) == len(planes[0]) == 0


def test_small_batches_on_the_calling_thread_answer_as_large_ones_on_all(monkeypatch):
    """match_in_place answers batches below SERIAL_BELOW on one thread and others on all: the
    same answers either way, written only into the rows asked for."""
    import lio.mapping.voxel_map as voxel_map

    rng = np.random.default_rng(8)
    corners, surfs = VoxelHashMap(1.0, 0.2), VoxelHashMap(1.0, 0.4)
    corners.add(_cloud(rng, 800, spread_m=10.0))
    surfs.add(_cloud(rng, 4000, spread_m=20.0))
    corner_q = _cloud(rng, 200, spread_m=10.0) + rng.normal(0, 0.2, (400 + 50, 3))
    surf_q = _cloud(rng, 1000, spread_m=20.0) + rng.normal(0, 0.2, (2000 + 250, 3))
    which_l, which_p = np.arange(0, len(corner_q), 3), np.arange(1, len(surf_q), 2)
    answers = []
    for below in (0, 10**9):  # every batch threaded, then every batch on the calling thread
        monkeypatch.setattr(voxel_map, "SERIAL_BELOW", below)
        out_l = (np.ones(len(corner_q), dtype=bool), np.full((len(corner_q), 3), 7.0), np.full((len(corner_q), 3), 7.0))
        out_p = (np.ones(len(surf_q), dtype=bool), np.full((len(surf_q), 3), 7.0), np.full((len(surf_q), 3), 7.0))
        voxel_map.match_in_place(corners, which_l, corner_q, out_l, surfs, which_p, surf_q, out_p, 5, 3.0, 0.2)
        answers.append(out_l + out_p)
    for threaded, serial in zip(*answers):
        np.testing.assert_array_equal(threaded, serial)
    found_l, centre_l, _, found_p, centre_p, _ = answers[0]
    assert 50 < found_p[which_p].sum() < len(which_p) and found_l[which_l].any()
    # Rows not asked for are untouched.
    rest_l, rest_p = np.setdiff1d(np.arange(len(corner_q)), which_l), np.setdiff1d(np.arange(len(surf_q)), which_p)
    assert found_l[rest_l].all() and found_p[rest_p].all() and (centre_p[rest_p] == 7.0).all()
    assert (centre_l[rest_l] == 7.0).all()
    # The asked rows hold what a query of those points alone gives.
    index, centre, _ = surfs.fit_neighbourhoods(surf_q[which_p], 5, False, 0.2)
    np.testing.assert_array_equal(np.flatnonzero(found_p[which_p]), index)
    np.testing.assert_array_equal(centre_p[which_p][found_p[which_p]], centre)


def test_queries_and_fits_are_the_same_on_one_thread_and_on_all():
    from lio.runtime import threads

    if threads.AVAILABLE < 2:
        pytest.skip("one core: the kernels run on one thread only")
    rng = np.random.default_rng(5)
    pts = _cloud(rng, 20000, spread_m=30.0)
    vm = VoxelHashMap(1.0, 0.2)
    vm.add(pts)
    queries = _cloud(rng, 8000, spread_m=30.0) + rng.normal(0, 0.1, (16000 + 2000, 3))
    answers = []
    try:
        for count in (1, threads.AVAILABLE):
            threads.use_threads(count)
            assert threads.threads() == count
            dist, idx = vm.query(queries, 5)
            found = np.flatnonzero(np.isfinite(dist[:, -1]))
            answers.append((dist, idx, *fit_neighbourhoods(vm.xyz, idx[found], False, 0.2)))
            answers[-1] += vm.fit_neighbourhoods(queries, 5, True, 3.0)
            answers[-1] += tuple(
                a for pair in fit_lines_and_planes(vm, queries, vm, queries, 5, 3.0, 0.2) for a in pair
            )
    finally:
        threads.use_threads(threads.AVAILABLE)
    assert len(answers[0][2]) > 1000
    for one, many in zip(*answers):
        np.testing.assert_array_equal(one, many)


def test_a_plane_needs_neighbours_spread_both_ways_not_one_ring():
    """Five map points along one ring on flat ground (an arc 7 m from the sensor, each pushed
    along its own ray by range noise) fit no plane: through a line any tilt fits, and PCA takes
    the tilt of the noise, a plane leaning towards the sensor that once saw them. A patch of
    the same ground spread both ways fits, with the vertical normal."""
    rng = np.random.default_rng(3)
    azimuth = np.linspace(-0.1, 0.1, 5)  # 1.4 m of arc
    ray = np.column_stack([np.cos(azimuth) * np.cos(0.26), np.sin(azimuth) * np.cos(0.26), -np.full(5, np.sin(0.26))])
    ring = 7.0 / np.cos(0.26) * ray + rng.normal(0.0, 0.03, (5, 1)) * ray  # 1.8 m below the sensor
    patch = np.array([[7.0, -0.6, 0.0], [7.0, 0.6, 0.0], [7.6, 0.0, 0.0], [6.4, 0.0, 0.0], [7.0, 0.0, 0.0]])
    patch[:, 2] = ring[:, 2].mean() + rng.normal(0.0, 0.005, 5)
    ok, _, axis = fit_neighbourhoods(np.vstack([ring, patch]), np.array([[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]), False, 0.2)
    assert not ok[0]
    assert ok[1] and abs(axis[1, 2]) > 0.999
