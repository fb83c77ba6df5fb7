"""flockenv.features: the per-step helpers both envs build on, against plain reference computations."""

import numpy as np
import pytest

import flockenv
from flockenv import features
from flockenv.features import dense_neighbours, grid_neighbours, kdtree_neighbours, nearest_from_pairs
from flockenv.geometry import beta_agents, lookahead_reference, nearest_neighbours, neighbour_pairs


def random_positions(n, seed, side_per_sqrt_n=7.0):
    rng = np.random.default_rng(seed)
    side = side_per_sqrt_n * np.sqrt(n)
    return rng.uniform(-side / 2, side / 2, (n, 2))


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
        monkeypatch.setattr(features, "PADDED_SORT_MAX_ELEMENTS", 0)
    q = random_positions(300, k, side_per_sqrt_n=4.0)
    i, j, dist = neighbour_pairs(q, 8.4, return_distance=True)
    idx, nd = features.nearest_from_pairs(len(q), i, j, dist, k)
    ref_idx, ref_nd = nearest_neighbours(q, 8.4, k)
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(nd, ref_nd, rtol=1e-12)


@pytest.mark.parametrize("padded", [True, False])
def test_nearest_from_pairs_orders_equal_distances_by_index(monkeypatch, padded):
    if not padded:
        monkeypatch.setattr(features, "PADDED_SORT_MAX_ELEMENTS", 0)
    # agent 0 has neighbours 1, 2, 3 at the same distance and 4 nearer
    q = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [1.0, 0.0]])
    i, j, dist = neighbour_pairs(q, 2.5, return_distance=True)
    idx, _ = features.nearest_from_pairs(5, i, j, dist, 4)
    assert idx[0].tolist() == [4, 1, 2, 3]


def test_beta_agents_and_lookahead_match_their_formulas():
    q = random_positions(30, 3)
    obstacles = np.array([[3.0, 1.0, 2.0], [-6.0, 4.0, 1.5]])
    points, dist = beta_agents(q, obstacles)
    for o, (cx, cy, r) in enumerate(obstacles):
        rel = q - [cx, cy]
        norm = np.linalg.norm(rel, axis=1)
        np.testing.assert_allclose(points[:, o], [cx, cy] + r * rel / norm[:, None], rtol=1e-14)
        np.testing.assert_allclose(dist[:, o], norm - r, rtol=1e-14)
    at_centre, _ = beta_agents(np.array([[3.0, 1.0]]), obstacles)
    np.testing.assert_allclose(at_centre[0, 0], [5.0, 1.0])  # the +x boundary point
    target = np.array([4.0, -2.0])
    ref, tdist = lookahead_reference(q, target, 10.0, return_distance=True)
    np.testing.assert_allclose(tdist, np.linalg.norm(target - q, axis=1), rtol=1e-14)
    near = tdist <= 10.0
    assert near.any() and (~near).any()
    np.testing.assert_array_equal(ref[near], np.broadcast_to(target, q.shape)[near])  # eq. 17
    np.testing.assert_allclose(np.linalg.norm(ref[~near] - q[~near], axis=1), 10.0)


@pytest.mark.parametrize("n_agents", [6, 80])  # dense and kd-tree neighbour search
def test_flat_observations_match_a_per_agent_reference(n_agents):
    env = flockenv.parallel_env(scenario="obstacles", n_agents=n_agents, initial_states="random",
                                init_low=(-15, -15), init_high=(15, 15), max_obstacles=2, max_neighbours=4)
    obs, _ = env.reset(seed=2)
    sc, x = env.scenario, env.states
    q, psi = x[:, :2], x[:, 2]
    vel = x[:, 3:4] * np.column_stack([np.cos(psi), np.sin(psi)])
    for a, agent in enumerate(env.possible_agents):
        rot = np.array([[np.cos(psi[a]), np.sin(psi[a])], [-np.sin(psi[a]), np.cos(psi[a])]])
        ref = [x[a, 3], x[a, 4]]
        dist = np.linalg.norm(q - q[a], axis=1)
        dist[a] = np.inf
        near = [b for b in np.argsort(dist, kind="stable") if dist[b] < sc.r_c][:4]
        for b in near:
            ref += [*(rot @ (q[b] - q[a])), *(rot @ (vel[b] - vel[a])), (dist[b] - sc.d) / sc.d, 1.0]
        ref += [0.0] * 6 * (4 - len(near))
        points, bdist = beta_agents(q[a:a + 1], sc.obstacle_array)
        seen = [o for o in np.argsort(bdist[0], kind="stable") if bdist[0, o] <= sc.r_beta][:2]
        for o in seen:
            ref += [*(rot @ (points[0, o] - q[a])), (bdist[0, o] - sc.d_beta) / sc.d_beta, 1.0]
        ref += [0.0] * 4 * (2 - len(seen))
        look = lookahead_reference(q[a], sc.target_array, sc.d_l)
        ref += [*(rot @ (look - q[a])), np.linalg.norm(sc.target_array - q[a]) / 100.0, 1.0]
        np.testing.assert_allclose(obs[agent], np.asarray(ref, dtype=np.float32), rtol=2e-6, atol=2e-6,
                                   err_msg=agent)


def test_reward_terms_match_their_formulas():
    env = flockenv.parallel_env(scenario="obstacles", n_agents=12, initial_states="random",
                                init_low=(-12, -12), init_high=(12, 12))
    env.reset(seed=4)
    actions = {a: np.array([0.7, -0.4], dtype=np.float32) for a in env.possible_agents}
    before = env.states
    _, rewards, _, _, infos = env.step(actions)
    sc, x, w = env.scenario, env.states, env.reward_config
    q, eps = x[:, :2], sc.epsilon
    sigma = lambda r: (np.sqrt(1 + eps**2 * r**2) - 1) / eps  # noqa: E731 - eq. 8
    for a, agent in enumerate(env.possible_agents):
        terms = {name[len("reward_"):]: value for name, value in infos[agent].items() if name.startswith("reward_")}
        dist = np.linalg.norm(q - q[a], axis=1)
        nbrs = [b for b in range(12) if b != a and dist[b] < sc.r_c]
        lattice = -np.mean([(sigma(dist[b]) - sigma(sc.d)) ** 2 for b in nbrs]) if nbrs else 0.0
        assert terms["lattice"] == pytest.approx(lattice, rel=1e-10, abs=1e-12)
        assert terms["isolation"] == (0.0 if nbrs else -1.0)
        align = -w.alignment * np.mean([np.sum((x[a, 3:5] - x[b, 3:5]) ** 2) for b in nbrs]) if nbrs else 0.0
        assert terms["alignment"] == pytest.approx(align, rel=1e-10, abs=1e-12)
        points, bdist = beta_agents(q[a:a + 1], sc.obstacle_array)
        obstacle = -w.obstacle * sum(max(0.0, sigma(sc.d_beta) - sigma(np.linalg.norm(q[a] - points[0, o]))) ** 2
                                     for o in range(len(sc.obstacles)) if bdist[0, o] <= sc.r_beta)
        assert terms["obstacle"] == pytest.approx(obstacle, rel=1e-9, abs=1e-12)
        look = lookahead_reference(q[a], sc.target_array, sc.d_l)
        assert terms["goal"] == pytest.approx(-w.goal * np.sum((look - q[a]) ** 2), rel=1e-12)
        progress = np.linalg.norm(sc.target_array - before[a, :2]) - np.linalg.norm(sc.target_array - q[a])
        assert terms["progress"] == pytest.approx(w.progress * progress, rel=1e-9, abs=1e-12)
        assert terms["effort"] == pytest.approx(-w.effort * (0.2 * 0.7**2 + 0.1 * 0.4**2), rel=1e-6)
        assert rewards[agent] == pytest.approx(sum(terms.values()), rel=1e-12, abs=1e-12)


# ---------------------------------------------------------------- neighbour searches (moved from test_vector.py)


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
        idx, dist = nearest_neighbours(q[b], 8.4, 6)
        rows = d.nb_idx[b * n:(b + 1) * n]
        np.testing.assert_array_equal(np.where(rows >= 0, rows - b * n, -1), idx)
        np.testing.assert_allclose(d.nb_dist[b * n:(b + 1) * n], dist, rtol=1e-12)


def test_nearest_from_pairs_without_edges():
    idx, dist = nearest_from_pairs(3, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0), 2)
    assert (idx == -1).all() and np.isinf(dist).all()
