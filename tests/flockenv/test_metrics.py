"""The paper's performance measures (eq. 31, d_a, d_o, t_o, RMS input) on hand-computed swarms."""

import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from flockenv import _kernels as kernels
from flockenv import metrics
from flockenv.neighbours import neighbour_pairs
from flockenv.scenarios import free_flocking, obstacles, paper_initial_states

# three robots: |q_01| = 7, |q_02| = 8, |q_12| = sqrt(113) = 10.63 > r_c; robot 3 far away
SWARM = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 8.0], [30.0, 30.0]])


def test_lattice_irregularity_by_hand():
    # ordered edges (0,1) (1,0) (0,2) (2,0) with deviations 0, 0, 1, 1: J_q = (0 + 0 + 1 + 1) / 4 = 0.5
    assert metrics.lattice_irregularity(SWARM, d=7.0, r_c=8.4) == pytest.approx(0.5, abs=1e-14)
    # states (N, 5) work as well as positions
    states = np.column_stack([SWARM, np.ones((4, 3))])
    assert metrics.lattice_irregularity(states, d=7.0, r_c=8.4) == pytest.approx(0.5, abs=1e-14)
    # with r_c = 11, edge (1,2) joins: (0 + 1 + (sqrt(113) - 7)^2) / 3
    expect = (0.0 + 1.0 + (math.sqrt(113) - 7.0) ** 2) / 3
    assert metrics.lattice_irregularity(SWARM, d=7.0, r_c=11.0) == pytest.approx(expect, abs=1e-12)
    # a perfect alpha-lattice (equilateral triangle, side d)
    tri = 7.0 * np.array([[0.0, 0.0], [1.0, 0.0], [0.5, math.sqrt(3) / 2]])
    assert metrics.lattice_irregularity(tri, d=7.0, r_c=8.4) == pytest.approx(0.0, abs=1e-24)
    # no edge: no lattice at all, inf (as d_a without a pair), never NaN (NaN != NaN breaks equality checks)
    assert metrics.lattice_irregularity(np.array([[0.0, 0.0], [9.0, 0.0]]), d=7.0, r_c=8.4) == math.inf


def test_min_agent_distance_by_hand():
    assert metrics.min_agent_distance(SWARM, r_c=8.4) == 7.0
    # a pair at exactly r_c is no edge, so it does not count
    assert metrics.min_agent_distance(np.array([[0.0, 0.0], [8.4, 0.0]]), r_c=8.4) == math.inf
    assert metrics.min_agent_distance(np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 8.0]]), r_c=8.4) == 5.0


def test_obstacle_distance_by_hand():
    # obstacle (10, 0) r = 2: robot 0 centre-to-boundary 10 - 2 = 8 (<= 8.4, counted), robot 1: 3 - 2 = 1,
    # robot 2: sqrt(164) - 2 = 10.8 (not counted). Far obstacle (100, 100) is never within r_beta.
    obst = np.array([[10.0, 0.0, 2.0], [100.0, 100.0, 1.0]])
    dist = metrics.obstacle_distances(SWARM, obst)
    np.testing.assert_allclose(dist[:3, 0], [8.0, 1.0, math.sqrt(164) - 2.0])
    assert metrics.min_obstacle_distance(SWARM, obst, r_beta=8.4) == pytest.approx(1.0)
    # only robot 0 near: its 8 is counted
    assert metrics.min_obstacle_distance(SWARM[[0, 2]], obst, r_beta=8.4) == pytest.approx(8.0)
    # exactly r_beta from the boundary is counted (eq. 21 is "<=")
    assert metrics.min_obstacle_distance(np.zeros((1, 2)), np.array([[10.4, 0.0, 2.0]]), r_beta=8.4) == 8.4
    assert metrics.min_obstacle_distance(SWARM[[2, 3]], obst, r_beta=8.4) == math.inf
    assert metrics.min_obstacle_distance(SWARM, np.zeros((0, 3)), r_beta=8.4) == math.inf


def one_robot_track(xs):
    """States (T, 1, 5) of one robot moving along the x axis."""
    return np.array([[[x, 0.0, 0.0, 0.0, 0.0]] for x in xs])


def test_obstacle_clearance_time_by_hand():
    # obstacle (0, 0) r = 1, r_beta = 8.4; boundary distances |x| - 1 at t = 0..5:
    #   x = -30, -10, 0, 30, 5, 50  ->  29, 9, -1, 29, 4, 49: within r_beta at t = 2 and t = 4 only
    # t_o = 4 - 2 = 2 (the first to the last such sample, the gap at t = 3 included)
    t = np.arange(6.0)
    states = one_robot_track([-30.0, -10.0, 0.0, 30.0, 5.0, 50.0])
    obst = np.array([[0.0, 0.0, 1.0]])
    assert metrics.obstacle_clearance_time(t, states, obst, r_beta=8.4) == 2.0
    np.testing.assert_array_equal(metrics.min_obstacle_distance_series(states, obst, 8.4),
                                  [np.inf, np.inf, -1.0, np.inf, 4.0, np.inf])
    # with a sampling time of 0.3 s the same samples give 0.6 s
    assert metrics.obstacle_clearance_time(0.3 * t, states, obst, 8.4) == pytest.approx(0.6)
    # never near: 0; near at one sample only: 0
    assert metrics.obstacle_clearance_time(t, one_robot_track([50.0] * 6), obst, 8.4) == 0.0
    assert metrics.obstacle_clearance_time(t, one_robot_track([50, 50, 3, 50, 50, 50]), obst, 8.4) == 0.0
    # two obstacles, two robots: robot 0 near obstacle A at t = 1, robot 1 near obstacle B at t = 4
    two = np.zeros((6, 2, 5))
    two[:, 0, 0] = [50, 0, 50, 50, 50, 50]
    two[:, 1, 0] = [90, 90, 90, 90, 100, 90]
    assert metrics.obstacle_clearance_time(t, two, np.array([[0, 0, 1.0], [100, 0, 1.0]]), 8.4) == 3.0


def test_rms_input_by_hand():
    # robot 0: |u|^2 = 25 then 0 -> sqrt(12.5) = 3.5355339059327378; robot 1: |u|^2 = 1, 1 -> 1; sum 4.535533905932738
    actions = np.array([[[3.0, 4.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, -1.0]]])
    assert metrics.rms_input(actions) == pytest.approx(4.535533905932738, abs=1e-14)
    assert metrics.rms_input(np.zeros((0, 3, 2))) == 0.0
    # constant inputs at the bounds |F| = |tau| = 1: sqrt(2) per robot
    assert metrics.rms_input(np.ones((10, 4, 2))) == pytest.approx(4 * math.sqrt(2))


def random_trajectory(seed, steps, n):
    rng = np.random.default_rng(seed)
    side = 7.0 * math.sqrt(n)
    q = rng.uniform(0, side, size=(n, 2)) + np.cumsum(rng.normal(scale=0.5, size=(steps, n, 2)), axis=0)
    return np.concatenate([q, rng.normal(size=(steps, n, 3))], axis=-1)


def test_series_match_per_time_functions():
    states = random_trajectory(0, 12, 15)
    obst = np.array([[10.0, 10.0, 2.0], [20.0, 5.0, 1.0]])
    np.testing.assert_allclose(metrics.lattice_irregularity_series(states, 7.0, 8.4),
                               [metrics.lattice_irregularity(x, 7.0, 8.4) for x in states], rtol=1e-12)
    np.testing.assert_allclose(metrics.min_agent_distance_series(states, 8.4),
                               [metrics.min_agent_distance(x, 8.4) for x in states], rtol=1e-12)
    np.testing.assert_allclose(metrics.min_obstacle_distance_series(states, obst, 8.4),
                               [metrics.min_obstacle_distance(x, obst, 8.4) for x in states], rtol=1e-12)


def test_series_of_a_swarm_without_edges():
    states = np.array([[[0.0, 0.0], [20.0, 0.0]], [[0.0, 0.0], [7.0, 0.0]]])
    assert np.isnan(metrics.lattice_irregularity_series(states, 7.0, 8.4)[0])
    np.testing.assert_array_equal(metrics.min_agent_distance_series(states, 8.4), [np.inf, 7.0])
    one = np.zeros((3, 1, 5))
    assert np.all(np.isinf(metrics.min_agent_distance_series(one, 8.4)))


def test_large_swarm_path_matches_dense_path(monkeypatch):
    assert metrics.SERIES_DENSE_MAX_AGENTS < 150
    states = random_trajectory(1, 4, 150)
    states[2, 1, :2] = states[2, 0, :2] + [8.4, 0.0]  # a pair exactly at r_c
    kd = (metrics.lattice_irregularity_series(states, 7.0, 8.4), metrics.min_agent_distance_series(states, 8.4))
    monkeypatch.setattr(metrics, "SERIES_DENSE_MAX_AGENTS", 10**6)
    dense = (metrics.lattice_irregularity_series(states, 7.0, 8.4), metrics.min_agent_distance_series(states, 8.4))
    for a, b in zip(kd, dense, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12)
    # and the other way round: a small swarm through the kd-tree path
    small = random_trajectory(2, 5, 12)
    dense_small = metrics.lattice_irregularity_series(small, 7.0, 8.4)
    monkeypatch.setattr(metrics, "SERIES_DENSE_MAX_AGENTS", 0)
    np.testing.assert_allclose(metrics.lattice_irregularity_series(small, 7.0, 8.4), dense_small, rtol=1e-12)


def test_connectivity():
    assert not metrics.is_connected(SWARM, 8.4)
    assert metrics.is_connected(SWARM[:3], 8.4)
    assert metrics.graph_is_connected(1, np.zeros(0, int), np.zeros(0, int))
    # edges given in one direction only still connect
    assert metrics.graph_is_connected(3, np.array([0, 1]), np.array([1, 2]))
    assert not metrics.graph_is_connected(3, np.array([0]), np.array([1]))


@pytest.mark.parametrize("n", [2, 5, 20, 64, 65, 200, 1000])
def test_connectivity_matches_scipy(n):
    rng = np.random.default_rng(n)
    cases = []
    for side in (2.5, 4.0, 7.0):  # mostly connected ... mostly not
        q = rng.uniform(0, side * math.sqrt(n), size=(n, 2))
        cases.append(neighbour_pairs(q, 8.4))
    chain = np.arange(n - 1)
    cases += [(chain, chain + 1), (chain[1:], chain[1:] + 1), (np.zeros(0, int), np.zeros(0, int))]
    got = [metrics.graph_is_connected(n, i, j) for i, j in cases]
    scipy = [connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(n, n)), directed=False)
             for i, j in cases]
    assert got == [count == 1 for count, _ in scipy]
    assert [kernels.n_components(n, i, j) for i, j in cases] == [count for count, _ in scipy]
    assert got[3] and not got[4] and (n > 1) == (not got[5])


def test_episode_summary_by_hand():
    # robot 0 and 1 at distance 7 then 6 then 6.5 (t = 0, 5, 10 s); obstacle near only at t = 5
    t = np.array([0.0, 5.0, 10.0])
    states = np.zeros((3, 2, 5))
    states[:, 1, 0] = [7.0, 6.0, 6.5]
    obst = np.array([[0.0, 20.0, 1.0]])  # boundary 20 - 1 = 19 from robot 0 at y = 0 (not counted) ...
    states[1, :, 1] = 12.0  # ... at t = 5 both robots are at y = 12: robot 0 (0, 12) 8 - 1 = 7 (counted),
    #                          robot 1 (6, 12) sqrt(36 + 64) - 1 = 9 (> 8.4, not counted)
    actions = np.array([[[3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]])
    s = metrics.episode_summary(t, states, actions, d=7.0, r_c=8.4, obstacles=obst, r_beta=8.4, transient_skip=4.0)
    assert s.d_a_final == 6.5
    assert s.min_d_a == 6.0  # t = 0 (7.0) is in the transient, 6 and 6.5 remain
    assert s.min_d_o == pytest.approx(7.0)
    assert s.t_o == 0.0  # near at a single sample
    assert s.rms_input == pytest.approx(math.sqrt(12.5))  # robot 0: (25 + 0) / 2 = 12.5; robot 1: 0
    assert s.J_q_final == pytest.approx(0.25)  # (6.5 - 7)^2
    assert s.collisions == s.obstacle_entries == 0  # 6 m apart, 12 m from the obstacle's centre
    assert set(s.as_dict()) == {"d_a_final", "min_d_a", "min_d_o", "t_o", "rms_input", "J_q_final", "transient_skip",
                                "collisions", "obstacle_entries"}
    with pytest.raises(ValueError):
        metrics.episode_summary(t[:2], states, actions, d=7.0, r_c=8.4, obstacles=obst, r_beta=8.4)
    # all samples inside the transient: min over no sample is inf (like d_a without edges), never NaN
    short = metrics.episode_summary(t, states, actions, d=7.0, r_c=8.4, obstacles=obst, r_beta=8.4,
                                    transient_skip=20.0)
    assert short.min_d_a == math.inf and short.d_a_final == 6.5


def test_paper_free_flocking_initial_J_q_and_d_a():
    # Computed once by hand from flockenv/data/initial_states_10.json (the paper's 10 robots): the 15
    # undirected pairs with centre distance < 8.4 and their (|q_ij| - 7)^2 are
    #   (0,2) 6.060642 0.882394   (0,5) 3.406018 12.916707  (0,7) 3.708692 10.832709  (0,8) 6.827650 0.029704
    #   (1,3) 3.407417 12.906655  (1,6) 5.216264 3.181716   (2,7) 4.325539 7.152744   (2,8) 4.537565 6.063588
    #   (3,4) 7.083966 0.007050   (3,6) 7.062759 0.003939   (4,6) 8.244849 1.549649   (5,7) 4.886056 4.468758
    #   (5,8) 7.681765 0.464803   (5,9) 7.930935 0.866640   (7,8) 3.142130 14.883162
    # sum 76.210218 over 15 pairs (30 ordered pairs, same mean): J_q(0) = 5.080681; d_a(0) = |q_78| = 3.142130.
    x0 = paper_initial_states(free_flocking())
    assert metrics.lattice_irregularity(x0, d=7.0, r_c=8.4) == pytest.approx(5.080681244781107, abs=1e-9)
    assert metrics.min_agent_distance(x0, r_c=8.4) == pytest.approx(3.1421298496525916, abs=1e-9)
    series = metrics.lattice_irregularity_series(x0[None], 7.0, 8.4)
    assert series[0] == pytest.approx(5.080681244781107, abs=1e-9)


def test_paper_obstacle_initial_J_q_and_d_a():
    # Same hand computation on initial_states_20.json: 26 undirected pairs within 8.4,
    # J_q(0) = 1.2073121745116995, d_a(0) = 5.001492719651503; no robot starts within 8.4 of an obstacle.
    sc = obstacles()
    x0 = paper_initial_states(sc)
    assert metrics.lattice_irregularity(x0, d=7.0, r_c=8.4) == pytest.approx(1.2073121745116995, abs=1e-9)
    assert metrics.min_agent_distance(x0, r_c=8.4) == pytest.approx(5.001492719651503, abs=1e-9)
    assert len(metrics.edge_distances(x0, 8.4)) == 2 * 26


def test_collision_counts_by_hand(monkeypatch):
    """Three robots at t = 0, 2, 4, 6, 8 s (transient_skip 5 s): robots 0 and 1 start 0.5 m apart (closer than the
    1 m radius, so not a collision at first), close to 0.4 m at t = 2 (closer than they started: a collision),
    open to 0.6 m at t = 4 (below the radius but before 5 s and not closer than the start: none) and stay 0.6 m
    apart at t = 6 and 8 (after 5 s: collisions). Robot 2 enters the obstacle (centre (20, 0), R 2) at t = 6 only."""
    t = np.array([0.0, 2.0, 4.0, 6.0, 8.0])
    gaps = [0.5, 0.4, 0.6, 0.6, 0.6]
    x2 = [30.0, 30.0, 30.0, 21.0, 25.0]
    states = np.zeros((5, 3, 5))
    for k in range(5):
        states[k, 1, 0] = gaps[k]
        states[k, 2, 0] = x2[k]
    obstacles = np.array([[20.0, 0.0, 2.0]])
    expected = {"collisions": 3, "obstacle_entries": 1}
    assert metrics.collision_counts(t, states, obstacles, 1.0, 5.0) == expected
    assert metrics.collision_counts(t, states, obstacles, 1.0, 0.0) == {"collisions": 5, "obstacle_entries": 1}
    assert metrics.collision_counts(t, states, np.zeros((0, 3)), 0.3, 5.0) == {"collisions": 0,
                                                                               "obstacle_entries": 0}
    monkeypatch.setattr(metrics, "SERIES_DENSE_MAX_AGENTS", 0)  # the kd-tree path of large swarms
    assert metrics.collision_counts(t, states, obstacles, 1.0, 5.0) == expected


@pytest.mark.parametrize("n_swarms", [1, 2])  # the scalar path of one swarm and the array path of several
def test_running_summary_counts_collisions_as_collision_counts_does(n_swarms):
    """The hand case above, sample by sample through the env's online statistics: the same 3 collisions and
    1 obstacle entry, in every swarm."""
    gaps, x2 = [0.5, 0.4, 0.6, 0.6, 0.6], [30.0, 30.0, 30.0, 21.0, 25.0]
    stats = metrics.RunningSummary(n_swarms, 3, dt=2.0, transient_skip=5.0, r_beta=8.4, safety_radius=1.0)
    stats.reset()
    for k in range(5):
        q = np.array([[0.0, 0.0], [gaps[k], 0.0], [x2[k], 0.0]])
        beta_dist = np.hypot(*(q - (20.0, 0.0)).T)[:, None] - 2.0  # eq. 21: |q - y| - R
        pair_i = np.concatenate([np.array([0, 1]) + 3 * b for b in range(n_swarms)])
        pair_j = np.concatenate([np.array([1, 0]) + 3 * b for b in range(n_swarms)])
        pair_dist = np.full(2 * n_swarms, gaps[k])
        stats.add_sample(slice(None), np.full(n_swarms, k), np.full(n_swarms, gaps[k]),
                         np.tile(beta_dist, (n_swarms, 1)), (pair_i, pair_j, pair_dist))
    assert stats.collisions.tolist() == [3] * n_swarms
    assert stats.obstacle_entries.tolist() == [1] * n_swarms
    summary = stats.summaries(np.arange(n_swarms), np.full(n_swarms, 4), np.zeros(n_swarms))[0]
    assert (summary.collisions, summary.obstacle_entries) == (3, 1)
