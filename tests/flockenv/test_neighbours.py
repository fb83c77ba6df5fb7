"""flockenv.neighbours: the proximity graph E(q) and the K nearest neighbours (Sec. 2.2), every search
against brute force and against each other (bit for bit)."""

import math

import numpy as np
import pytest

from flockenv import neighbours
from flockenv.neighbours import (
    dense_neighbours,
    grid_neighbours,
    kdtree_neighbours,
    nearest_from_pairs,
    neighbour_pairs,
)


def brute_distances(q):
    return np.linalg.norm(q[:, None, :] - q[None, :, :], axis=-1)


def brute_nearest(q, r_c, k):
    """The k nearest neighbours within r_c (strict) of every robot, nearest first, ties by index: indices
    (N, k) (-1 pads) and distances (inf pads), by sorting all distances."""
    n = len(q)
    dist = brute_distances(q) if n else np.zeros((0, 0))
    idx, nd = np.full((n, k), -1, dtype=np.int64), np.full((n, k), np.inf)
    for a in range(n):
        others = [b for b in np.argsort(dist[a], kind="stable") if b != a and dist[a, b] < r_c][:k]
        idx[a, :len(others)] = others
        nd[a, :len(others)] = dist[a, others]
    return idx, nd


def kdtree_nearest(q, r_c, k):
    """The k nearest neighbours of one swarm from :func:`kdtree_neighbours`."""
    nbrs = kdtree_neighbours(np.asarray(q, dtype=float)[None], r_c, k)
    return nbrs.nb_idx, nbrs.nb_dist


def random_swarm(seed, n, side):
    return np.random.default_rng(seed).uniform(0, side, size=(n, 2))


def random_positions(n, seed, side_per_sqrt_n=7.0):
    rng = np.random.default_rng(seed)
    side = side_per_sqrt_n * np.sqrt(n)
    return rng.uniform(-side / 2, side / 2, (n, 2))


def test_neighbour_pairs_distance_exactly_r_c_is_not_a_neighbour():
    q = np.array([[0.0, 0.0], [8.4, 0.0], [0.0, 8.3999], [20.0, 20.0]])
    i, j = neighbour_pairs(q, 8.4)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 2), (2, 0)]


def test_neighbour_pairs_small_inputs():
    for q in (np.zeros((0, 2)), np.zeros((1, 2))):
        i, j = neighbour_pairs(q, 8.4)
        assert len(i) == len(j) == 0
    i, j = neighbour_pairs(np.array([[0.0, 0.0], [1.0, 0.0]]), 8.4)
    assert i.tolist() == [0, 1] and j.tolist() == [1, 0]


@pytest.mark.parametrize("seed", range(5))
def test_neighbour_pairs_match_brute_force(seed):
    n = 40 + 10 * seed
    q = random_swarm(seed, n, 7.0 * math.sqrt(n))
    q[1] = q[0] + [8.4, 0.0]  # one pair exactly at r_c
    dist = brute_distances(q)
    expect = {(a, b) for a in range(n) for b in range(n) if a != b and dist[a, b] < 8.4}
    i, j = neighbour_pairs(q, 8.4)
    assert set(zip(i.tolist(), j.tolist(), strict=True)) == expect
    assert len(i) == len(expect)  # no duplicates
    assert np.all(np.diff(i) >= 0)  # sorted by i
    for a in range(n):
        assert j[i == a].tolist() == sorted(b for b in range(n) if (a, b) in expect)


@pytest.mark.parametrize("k", [1, 3, 6, 50])
def test_kdtree_nearest_neighbours_match_brute_force(k):
    n = 60
    q = random_swarm(10 + k, n, 7.0 * math.sqrt(n))
    q[1] = q[0] + [0.0, 8.4]  # exactly r_c: not a neighbour
    dist = brute_distances(q)
    idx, d = kdtree_nearest(q, 8.4, k)
    assert idx.shape == d.shape == (n, k)
    for a in range(n):
        others = [b for b in np.argsort(dist[a], kind="stable") if b != a and dist[a, b] < 8.4][:k]
        assert idx[a, :len(others)].tolist() == others
        np.testing.assert_allclose(d[a, :len(others)], dist[a, others], rtol=1e-12)
        assert np.all(idx[a, len(others):] == -1) and np.all(np.isinf(d[a, len(others):]))
    assert 1 not in idx[0] and 0 not in idx[1]


def test_kdtree_nearest_neighbours_degenerate():
    idx, d = kdtree_nearest(np.zeros((1, 2)), 8.4, 3)
    assert idx.tolist() == [[-1, -1, -1]] and np.all(np.isinf(d))
    idx, d = kdtree_nearest(np.zeros((3, 2)), 8.4, 0)
    assert idx.shape == (3, 0)
    # coincident agents are neighbours (distance 0 < r_c), never themselves
    idx, d = kdtree_nearest(np.zeros((3, 2)), 8.4, 2)
    for a in range(3):
        assert sorted(idx[a].tolist()) == sorted(set(range(3)) - {a})
    np.testing.assert_array_equal(d, 0.0)


@pytest.mark.parametrize("n", [2, 8, 50, 400])
def test_neighbour_pairs_with_distances_are_every_close_pair_sorted(n):
    q = random_positions(n, n)
    i, j, dist = neighbour_pairs(q, 8.4, return_distance=True)
    full = np.linalg.norm(q[None] - q[:, None], axis=-1)
    ref_i, ref_j = np.nonzero((full < 8.4) & ~np.eye(n, dtype=bool))  # row-major: sorted by (i, j)
    np.testing.assert_array_equal(i, ref_i)
    np.testing.assert_array_equal(j, ref_j)
    np.testing.assert_array_equal(dist, np.linalg.norm(q[j] - q[i], axis=-1))  # bit for bit
    assert np.array_equal(neighbour_pairs(q, 8.4)[0], i)


def test_neighbour_pairs_edge_at_exactly_r_c_is_left_out():
    q = np.array([[0.0, 0.0], [8.4, 0.0], [0.0, 3.0]])
    i, j, dist = neighbour_pairs(q, 8.4, return_distance=True)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [(0, 2), (2, 0)]
    assert dist.tolist() == [3.0, 3.0]


@pytest.mark.parametrize("padded", [True, False])
@pytest.mark.parametrize("k", [1, 3, 6, 40])
def test_nearest_from_pairs_both_sorts_match_the_kd_tree_query(monkeypatch, padded, k):
    if not padded:  # the lexsort path, for graphs too large for the padded matrix
        monkeypatch.setattr(neighbours, "PADDED_SORT_MAX_ELEMENTS", 0)
    q = random_positions(300, k, side_per_sqrt_n=4.0)
    i, j, dist = neighbour_pairs(q, 8.4, return_distance=True)
    idx, nd = neighbours.nearest_from_pairs(len(q), i, j, dist, k)
    ref_idx, ref_nd = brute_nearest(q, 8.4, k)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(nd, ref_nd, rtol=1e-12)


@pytest.mark.parametrize("padded", [True, False])
def test_nearest_from_pairs_orders_equal_distances_by_index(monkeypatch, padded):
    if not padded:
        monkeypatch.setattr(neighbours, "PADDED_SORT_MAX_ELEMENTS", 0)
    # agent 0 has neighbours 1, 2, 3 at the same distance and 4 nearer
    q = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [1.0, 0.0]])
    i, j, dist = neighbour_pairs(q, 2.5, return_distance=True)
    idx, _ = neighbours.nearest_from_pairs(5, i, j, dist, 4)
    assert idx[0].tolist() == [4, 1, 2, 3]



@pytest.mark.parametrize("n", [1, 2, 7, 60, 1000])
def test_neighbour_searches_match_geometry(n):
    rng = np.random.default_rng(n)
    q = rng.uniform(-3 * np.sqrt(n), 3 * np.sqrt(n), (2, n, 2))
    d, t, g = dense_neighbours(q, 8.4, 6), kdtree_neighbours(q, 8.4, 6), grid_neighbours(q, 8.4, 6)
    for field in ("pair_i", "pair_j", "pair_dist", "nb_idx", "nb_dist", "swarm_min", "degree"):
        np.testing.assert_array_equal(getattr(d, field), getattr(t, field), err_msg=field)
        np.testing.assert_array_equal(getattr(d, field), getattr(g, field), err_msg=field)
    for b in range(2):
        i, j = neighbour_pairs(q[b], 8.4)
        mine = (d.pair_i // n == b) if n else np.zeros(0, dtype=bool)
        np.testing.assert_array_equal(d.pair_i[mine] - b * n, i)
        np.testing.assert_array_equal(d.pair_j[mine] - b * n, j)
        idx, dist = brute_nearest(q[b], 8.4, 6)
        rows = d.nb_idx[b * n:(b + 1) * n]
        np.testing.assert_array_equal(np.where(rows >= 0, rows - b * n, -1), idx)
        np.testing.assert_allclose(d.nb_dist[b * n:(b + 1) * n], dist, rtol=1e-12)


def test_nearest_from_pairs_without_edges():
    idx, dist = nearest_from_pairs(3, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0), 2)
    assert (idx == -1).all() and np.isinf(dist).all()
