"""flockenv._kernels: the compiled loops against numpy formulas, bit for bit where the docstrings say so."""

import numpy as np
import pytest

from flockenv import _kernels as kernels
from flockenv import neighbours
from flockenv.geometry import beta_agents, lookahead_reference
from flockenv.rewards import INPUT_WEIGHTS, TERM_NAMES, RewardConfig

kdtree = neighbours.kdtree_neighbours
OBSTACLES = np.array([[3.0, 1.0, 2.0], [-6.0, 4.0, 1.5], [0.0, -7.0, 3.0]])


def swarms(n_swarms, n, seed, side=None):
    rng = np.random.default_rng(seed)
    side = 7.0 * np.sqrt(n) if side is None else side
    return rng.uniform(-side / 2, side / 2, (n_swarms * n, 2))


def numpy_graph(q, n, r_c, k):
    """The proximity graph and k nearest neighbours with numpy: dense distances, stable argsort."""
    M = len(q)
    B = M // n
    pair_i, pair_j, pair_dist, nb_idx, nb_dist, swarm_min = [], [], [], [], [], []
    for b in range(B):
        qb = q[b * n:(b + 1) * n]
        dx = qb[None, :, 0] - qb[:, None, 0]
        dy = qb[None, :, 1] - qb[:, None, 1]
        dist = np.sqrt(dx * dx + dy * dy)
        dist[np.arange(n), np.arange(n)] = np.inf
        i, j = np.nonzero(dist < r_c)
        pair_i.append(i + b * n)
        pair_j.append(j + b * n)
        pair_dist.append(dist[i, j])
        order = np.argsort(dist, axis=1, kind="stable")[:, :k]
        d_sorted = np.take_along_axis(dist, order, axis=1)
        valid = d_sorted < r_c
        idx = np.full((n, k), -1)
        dd = np.full((n, k), np.inf)
        idx[:, :order.shape[1]] = np.where(valid, order + b * n, -1)
        dd[:, :order.shape[1]] = np.where(valid, d_sorted, np.inf)
        nb_idx.append(idx)
        nb_dist.append(dd)
        swarm_min.append(dist[i, j].min() if len(i) else np.inf)
    return (np.concatenate(pair_i), np.concatenate(pair_j), np.concatenate(pair_dist), np.concatenate(nb_idx),
            np.concatenate(nb_dist), np.array(swarm_min), np.bincount(np.concatenate(pair_i), minlength=M))


@pytest.mark.parametrize("graph", [kernels.dense_graph, kernels.grid_graph])
@pytest.mark.parametrize(("n", "k"), [(1, 3), (2, 1), (8, 0), (8, 6), (20, 6), (40, 50), (300, 6)])
def test_neighbour_graphs_are_the_numpy_graph_bit_for_bit(graph, n, k):
    q = swarms(3, n, seed=n + k)
    q[1] = q[0] + [8.4, 0.0]  # exactly r_c apart: not neighbours
    q[2] = np.floor(q[2] / 8.4) * 8.4  # on cell corners of the grid
    got = graph(q, n, 8.4, k)
    names = ("pair_i", "pair_j", "pair_dist", "nb_idx", "nb_dist", "swarm_min", "degree")
    for name, a, b in zip(names, got, numpy_graph(q, n, 8.4, k), strict=True):
        np.testing.assert_array_equal(a, b, err_msg=name)


def test_grid_search_of_a_thinly_spread_swarm_falls_back_to_the_kd_tree(monkeypatch):
    q = swarms(1, 50, seed=1)
    q[0] = [1e9, -1e9]  # one robot far away: the grid would need about 1e16 cells
    calls = []
    monkeypatch.setattr(neighbours, "kdtree_neighbours", lambda *a: calls.append(a) or kdtree(*a))
    got = neighbours.grid_neighbours(q[None], 8.4, 6)
    assert calls
    np.testing.assert_array_equal(got.nb_idx, kernels.dense_graph(q, 50, 8.4, 6)[3])


def test_dense_graph_orders_equal_distances_by_index_and_leaves_out_r_c():
    # robot 0 has 1, 2, 3 at distance 2 and 4 at 1; robot 5 lies at exactly r_c = 2.5 from robot 0
    q = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [1.0, 0.0], [0.0, -2.5]])
    pair_i, pair_j, _, nb_idx, nb_dist, _, degree = kernels.dense_graph(q, 6, 2.5, 3)
    assert nb_idx[0].tolist() == [4, 1, 2]
    assert nb_dist[0].tolist() == [1.0, 2.0, 2.0]
    assert degree[0] == 4 and 5 not in pair_j[pair_i == 0]


def test_beta_and_target_are_the_geometry_formulas_bit_for_bit():
    q = swarms(1, 30, seed=3)
    q[0] = OBSTACLES[1, :2]  # a robot at an obstacle centre: the +x boundary point
    target = np.array([4.0, -2.0])
    q[1] = target + [1.0, 1.0]  # within d_l of the target: the reference is the target itself
    dist, look, tdist = kernels.beta_and_target(q, OBSTACLES, target, True, 10.0)
    ref_points, ref_dist = beta_agents(q, OBSTACLES)
    ref_look, ref_tdist = lookahead_reference(q, target, 10.0, return_distance=True)
    idx = np.tile(np.arange(3), (30, 1))
    points = kernels.selected_beta_agents(q, OBSTACLES, idx, np.ones((30, 3), dtype=bool))
    np.testing.assert_array_equal(points, ref_points)
    np.testing.assert_array_equal(dist, ref_dist)
    np.testing.assert_array_equal(look, ref_look)
    np.testing.assert_array_equal(tdist, ref_tdist)
    np.testing.assert_array_equal(points[0, 1], [-4.5, 4.0])
    np.testing.assert_array_equal(look[1], target)
    dist, _, tdist = kernels.beta_and_target(q, np.zeros((0, 3)), np.zeros(2), False, 10.0)
    assert dist.shape == (30, 0) and not tdist.any()
    masked = kernels.selected_beta_agents(q, OBSTACLES, idx, np.zeros((30, 3), dtype=bool))
    assert masked.shape == (30, 3, 2) and not masked.any()


@pytest.mark.parametrize("ko", [0, 1, 2, 3, 5])
def test_nearest_beta_rows_is_a_stable_argsort(ko):
    rng = np.random.default_rng(ko)
    beta_dist = rng.choice([1.0, 2.0, 5.0, 9.0], size=(40, 3))  # many ties
    idx, mask = kernels.nearest_beta_rows(beta_dist, ko, 4.0)
    order = np.argsort(beta_dist, axis=1, kind="stable")[:, :ko]
    kk = order.shape[1]
    np.testing.assert_array_equal(idx[:, :kk], order)
    np.testing.assert_array_equal(mask[:, :kk], np.take_along_axis(beta_dist, order, axis=1) <= 4.0)
    assert not idx[:, kk:].any() and not mask[:, kk:].any()


def numpy_observations(q, vel, c, s, own, nb_idx, nb_dist, points, bdist, look, tdist, d, d_beta, r_beta, ko):
    """The flat observation with numpy, in the kernel's order of operations."""
    M, k = nb_idx.shape
    rot = lambda w: np.stack([w[..., 0] * c[:, None] + w[..., 1] * s[:, None],  # noqa: E731
                              w[..., 1] * c[:, None] - w[..., 0] * s[:, None]], axis=-1)
    mask = nb_idx >= 0
    safe = np.where(mask, nb_idx, np.arange(M)[:, None])
    nb = np.concatenate([rot(q[safe] - q[:, None]), rot(vel[safe] - vel[:, None]),
                         np.where(mask, (nb_dist - d) / d, 0.0)[..., None], np.ones((M, k, 1))], axis=-1)
    nb *= mask[..., None]
    order = np.argsort(bdist, axis=1, kind="stable")[:, :ko]
    seen = np.take_along_axis(bdist, order, axis=1) <= r_beta
    rows = np.arange(M)[:, None]
    ob = np.concatenate([rot(points[rows, order] - q[:, None]), ((bdist[rows, order] - d_beta) / d_beta)[..., None],
                         np.ones((M, ko, 1))], axis=-1) * seen[..., None]
    tg = np.column_stack([rot((look - q)[:, None])[:, 0], tdist / 100.0, np.ones(M)])
    return np.concatenate([own, nb.reshape(M, -1), ob.reshape(M, -1), tg], axis=1).astype(np.float32)


def test_flat_observations_are_the_numpy_formulas_bit_for_bit():
    n, k, ko = 12, 4, 2
    rng = np.random.default_rng(5)
    q = swarms(2, n, seed=5, side=24.0)
    psi, v = rng.uniform(0, 2 * np.pi, 2 * n), rng.uniform(-1, 1, 2 * n)
    c, s = np.cos(psi), np.sin(psi)
    vel = np.column_stack([c * v, s * v])
    own = rng.normal(size=(2 * n, 2))
    _, _, _, nb_idx, nb_dist, _, _ = kernels.dense_graph(q, n, 8.4, k)
    assert (nb_idx < 0).any() and (nb_idx >= 0).any()
    target = np.array([20.0, 5.0])
    bdist, look, tdist = kernels.beta_and_target(q, OBSTACLES, target, True, 10.0)
    points, _ = beta_agents(q, OBSTACLES)
    sensing = kernels.Sensing(q, vel, c, s, own, q, vel, nb_idx, bdist)
    world = kernels.World(OBSTACLES, target, True, 7.0, 4.2, 10.0, 8.0, ko)
    got = kernels.flat_observations(*sensing, *world)
    ref = numpy_observations(q, vel, c, s, own, nb_idx, nb_dist, points, bdist, look, tdist, 7.0, 4.2, 8.0, ko)
    assert got.dtype == np.float32 and got.shape == (2 * n, 2 + 6 * k + 4 * ko + 4)
    assert (ref[:, 2 + 6 * k + 3::4][:, :ko] == 0).any()  # some obstacles undetected
    np.testing.assert_array_equal(got, ref)
    no_target = kernels.flat_observations(*sensing, *world._replace(with_target=False))
    assert not no_target[:, -4:].any()


def test_reward_table_matches_the_numpy_formulas():
    n = 15
    rng = np.random.default_rng(6)
    q = swarms(1, n, seed=6, side=20.0)
    q[0] = [60.0, 0.0]  # an isolated robot
    own, u = rng.normal(size=(n, 2)), rng.uniform(-1, 1, (n, 2))
    pair_i, pair_j, pair_dist, _, _, _, degree = kernels.dense_graph(q, n, 8.4, 6)
    target = np.array([30.0, 0.0])
    bdist, look, tdist = kernels.beta_and_target(q, OBSTACLES, target, True, 10.0)
    prev = tdist + rng.normal(size=n)
    eps, sigma = 0.1, lambda r: (np.sqrt(1 + 0.1**2 * r**2) - 1) / 0.1  # noqa: E731 - eq. 8
    w = RewardConfig(collision_radius=3.0)
    weights = np.array([getattr(w, name) for name in TERM_NAMES])
    graph = (pair_i, pair_j, pair_dist, degree)
    step = (own, u, q, look, tdist, prev, bdist)
    config = kernels.RewardWeights(weights, INPUT_WEIGHTS, 3.0, True, eps, sigma(7.0), sigma(4.2), 8.0)
    table, collided = kernels.reward_table(*graph, *step, *config)
    denom = np.maximum(degree, 1)
    near = np.where(bdist <= 8.0, np.maximum(sigma(4.2) - sigma(bdist), 0.0), 0.0)
    hits = np.bincount(pair_i, pair_dist < 3.0, minlength=n) + (bdist < 3.0).sum(axis=1)
    ref = {
        "lattice": -np.bincount(pair_i, (sigma(pair_dist) - sigma(7.0)) ** 2, minlength=n) / denom,
        "isolation": -1.0 * (degree == 0),
        "goal": -w.goal * ((look - q) ** 2).sum(axis=1),
        "progress": w.progress * (prev - tdist),
        "alignment": -w.alignment * np.bincount(pair_i, ((own[pair_i] - own[pair_j]) ** 2).sum(axis=1),
                                                minlength=n) / denom,
        "obstacle": -w.obstacle * (near**2).sum(axis=1),
        "effort": -w.effort * (u**2 @ INPUT_WEIGHTS),
        "collision": -w.collision * hits,
    }
    assert hits.any() and (degree == 0).any() and near.any()  # every term is exercised
    np.testing.assert_array_equal(collided, hits)
    for t, name in enumerate(TERM_NAMES):
        np.testing.assert_allclose(table[t], ref[name], rtol=1e-13, atol=1e-15, err_msg=name)
    off = kernels.reward_table(*graph, *step, *config._replace(weights=np.zeros(8), with_target=False))[0]
    assert not off.any()  # weight 0 (and no target): the term is 0


STEP_CASES = [(1, 0), (8, 1), (20, 2), (1000, 3)]


@pytest.mark.parametrize(("m", "seed"), STEP_CASES)
def test_compiled_steps_are_the_models_step_bit_for_bit(m, seed):
    from flockenv.dynamics import DoubleIntegrator, Unicycle

    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, (m, 2))
    for model, n in ((Unicycle(mass=1.3, inertia=0.27), 5), (DoubleIntegrator(), 4)):
        x = rng.normal(0.0, 30.0, (m, n))
        np.testing.assert_array_equal(model.step_rows(x, u), model.step(x, u), err_msg=type(model).__name__)
    x = rng.normal(0.0, 30.0, (m, 5))
    unicycle = Unicycle()
    velocity, cos, sin = unicycle.frame_rows(x)
    np.testing.assert_array_equal(velocity, unicycle.velocity(x))
    np.testing.assert_array_equal(cos, np.cos(unicycle.heading(x)))
    np.testing.assert_array_equal(sin, np.sin(unicycle.heading(x)))


@pytest.mark.parametrize(("m", "seed"), STEP_CASES)
def test_actuate_is_the_numpy_saturation_and_counters(m, seed):
    rng = np.random.default_rng(seed)
    u = rng.uniform(-2.0, 2.0, (m, 2))
    u[0] = [1.0, -1.0]  # on the bounds: not saturated
    high = np.array([1.0, 1.0])
    count, sq = rng.integers(0, 5, m), rng.uniform(0.0, 3.0, m)
    want_count, want_sq = count.copy(), sq.copy()
    applied, saturated = kernels.actuate(u, -high, high, count, sq)
    want = np.minimum(np.maximum(u, -high), high)
    np.testing.assert_array_equal(applied, want)
    np.testing.assert_array_equal(saturated, (want != u).any(axis=1))
    assert not saturated[0]
    np.testing.assert_array_equal(count, want_count + saturated)
    np.testing.assert_array_equal(sq, want_sq + np.add.reduce(want * want, axis=1))


def test_finite_rows_centroid_and_smallest():
    values = np.array([[1.0, -2.5], [3.0, 4.0]], dtype=np.float32)
    out, finite = kernels.finite_rows(values)
    assert finite and out.dtype == np.float64 and out.tolist() == [[1.0, -2.5], [3.0, 4.0]]
    for bad in (np.nan, np.inf, -np.inf):
        assert not kernels.finite_rows(np.array([[0.0, bad]]))[1]
    assert kernels.finite_rows(np.array([[1, 2]]))[0].tolist() == [[1.0, 2.0]]
    q = np.random.default_rng(4).normal(0.0, 50.0, (20, 5))[:, :2]  # a strided view, as model.position gives
    assert kernels.centroid(q) == tuple((np.add.reduce(q, axis=0) / 20).tolist())
    d = np.random.default_rng(5).normal(size=(7, 3))
    assert kernels.smallest(d) == d.min() and kernels.smallest(np.zeros((4, 0))) == np.inf
