"""The paper's scenarios (Sec. 4) and their initial states."""

import math

import numpy as np
import pytest

from flockenv.scenarios import (
    PAPER_OBSTACLES,
    Scenario,
    clear_random_start,
    free_flocking,
    initial_states,
    make_scenario,
    obstacles,
    paper_initial_states,
    random_initial_states,
    scaled_start_box,
)


def test_free_flocking_matches_sec_4_1():
    sc = free_flocking()
    assert (sc.n_agents, sc.dt, sc.d, sc.r_c, sc.epsilon, sc.mass, sc.inertia) == (10, 0.3, 7.0, 8.4, 10.0, 1.0, 0.25)
    assert sc.u_max == (1.0, 1.0) and sc.target is None and sc.obstacles == ()
    assert sc.max_steps == round(50.0 / 0.3) == 167
    assert (sc.init_low, sc.init_high) == ((0.0, 0.0), (25.0, 25.0))


def test_obstacles_matches_sec_4_2():
    sc = obstacles()
    assert sc.n_agents == 20 and sc.target == (85.0, 85.0)
    assert sc.obstacles == ((35, 35, 6), (60, 35, 3), (30, 60, 2), (55, 55, 1), (75, 45, 2), (15, 45, 1))
    assert sc.obstacles == PAPER_OBSTACLES
    assert (sc.r_beta, sc.d_beta, sc.d_l) == (8.4, 6.0, 2.0)
    assert sc.max_steps == 1000
    assert sc.obstacle_array.shape == (6, 3)
    np.testing.assert_array_equal(sc.target_array, [85.0, 85.0])


@pytest.mark.parametrize("factory, n, low, high", [(free_flocking, 10, 0.0, 25.0), (obstacles, 20, -15.0, 15.0)])
def test_paper_initial_states_fit_sec_4(factory, n, low, high):
    x0 = paper_initial_states(factory())
    assert x0.shape == (n, 5)
    assert np.all((x0[:, :2] >= low) & (x0[:, :2] <= high))
    assert np.all(np.abs(x0[:, 3]) <= 1.0)
    np.testing.assert_array_equal(x0[:, 4], 0.0)
    x0[0, 0] = 1e9  # a copy: the cached file contents stay intact
    assert paper_initial_states(factory())[0, 0] != 1e9


def test_random_initial_states_follow_sec_4():
    sc = obstacles()
    x = random_initial_states(sc, np.random.default_rng(0))
    assert x.shape == (20, 5)
    assert np.all((x[:, :2] >= -15) & (x[:, :2] <= 15))
    assert np.all((x[:, 2] >= 0) & (x[:, 2] <= 2 * math.pi))
    assert np.all(np.abs(x[:, 3]) <= 1.0)
    np.testing.assert_array_equal(x[:, 4], 0.0)
    np.testing.assert_array_equal(x, random_initial_states(sc, np.random.default_rng(0)))
    assert not np.array_equal(x, random_initial_states(sc, np.random.default_rng(1)))
    # double integrator: same draw, velocity v (cos psi, sin psi)
    xd = random_initial_states(sc, np.random.default_rng(0), state_dim=4)
    np.testing.assert_array_equal(xd[:, :2], x[:, :2])
    np.testing.assert_allclose(xd[:, 2:], x[:, 3:4] * np.column_stack([np.cos(x[:, 2]), np.sin(x[:, 2])]))
    with pytest.raises(ValueError):
        random_initial_states(sc, np.random.default_rng(0), state_dim=3)


def test_initial_states_dispatch():
    sc = free_flocking()
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(initial_states(sc, "paper", rng), paper_initial_states(sc))
    xd = initial_states(sc, "paper", rng, state_dim=4)
    p = paper_initial_states(sc)
    np.testing.assert_allclose(xd[:, 2], p[:, 3] * np.cos(p[:, 2]))
    explicit = np.ones((10, 5))
    out = initial_states(sc, explicit, rng)
    np.testing.assert_array_equal(out, explicit)
    out[0, 0] = 5.0
    assert explicit[0, 0] == 1.0  # copied
    with pytest.raises(ValueError, match="shape"):
        initial_states(sc, np.ones((10, 4)), rng)
    with pytest.raises(ValueError, match="NaN"):
        initial_states(sc, np.full((10, 5), np.nan), rng)
    with pytest.raises(ValueError, match="initial_states"):
        initial_states(sc, "papr", rng)


def test_options_and_validation():
    sc = obstacles(n_agents=30, target=[1, 2], obstacles=[[0, 0, 1]])
    assert sc.n_agents == 30 and sc.paper_states is None  # other N: no paper states
    assert sc.target == (1.0, 2.0) and sc.obstacles == ((0.0, 0.0, 1.0),)
    with pytest.raises(ValueError, match="no paper initial"):
        paper_initial_states(sc)
    with pytest.raises(TypeError, match="r_cc"):
        free_flocking(r_cc=5.0)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("stampede")
    assert make_scenario(free_flocking(), d=6.0).d == 6.0
    assert isinstance(make_scenario("obstacles"), Scenario)
    with pytest.raises(ValueError, match="r_c"):
        free_flocking(d=9.0)
    with pytest.raises(ValueError, match="obstacles"):
        obstacles(obstacles=[[0, 0, -1]])
    with pytest.raises(ValueError, match="target"):
        obstacles(target=(np.nan, 0.0))
    with pytest.raises(ValueError, match="n_agents"):
        free_flocking(n_agents=0)
    with pytest.raises(ValueError, match="dt"):
        free_flocking(dt=-0.1)


def test_min_separation_redraws_only_close_robots():
    sc = obstacles(n_agents=60)
    plain = random_initial_states(sc, np.random.default_rng(4))
    gaps = np.linalg.norm(plain[:, None, :2] - plain[None, :, :2], axis=-1)[np.triu_indices(60, 1)]
    assert gaps.min() < 1.0  # independent draws put two of 60 robots within 1 m
    apart = random_initial_states(sc.with_options(min_separation=2.0), np.random.default_rng(4))
    gaps = np.linalg.norm(apart[:, None, :2] - apart[None, :, :2], axis=-1)[np.triu_indices(60, 1)]
    assert gaps.min() >= 2.0
    kept = np.all(apart[:, :2] == plain[:, :2], axis=1)
    assert kept[0] and kept.sum() >= 30  # only robots too close to an earlier one moved (psi, v: later draws)
    loose = random_initial_states(sc.with_options(min_separation=1e-9), np.random.default_rng(4))
    np.testing.assert_array_equal(loose[:, :2], plain[:, :2])  # nobody that close: the same positions
    with pytest.raises(ValueError, match="cannot place 60 robots 10.0 m apart"):
        random_initial_states(sc.with_options(min_separation=10.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="min_separation"):
        obstacles(min_separation=-1.0)


def test_clear_random_start_moves_only_robots_near_an_obstacle():
    base = obstacles()
    small = obstacles(min_separation=2.0, **scaled_start_box(base, 20))  # the paper's box: clear of every obstacle
    states, moved = clear_random_start(small, 3, 1.0)
    assert moved == 0
    np.testing.assert_array_equal(states, random_initial_states(small, np.random.default_rng(3)))
    big = obstacles(min_separation=2.0, **scaled_start_box(base, 200))  # a box over the obstacles
    plain = random_initial_states(big, np.random.default_rng(3))
    states, moved = clear_random_start(big, 3, 1.0)
    centres, radii = np.asarray(PAPER_OBSTACLES)[:, :2], np.asarray(PAPER_OBSTACLES)[:, 2]
    def clearance(q):  # centre-to-boundary distance of each robot to its nearest obstacle (by hand)
        return (np.linalg.norm(q[:, None] - centres[None], axis=-1) - radii).min(axis=1)
    near = clearance(plain[:, :2]) < 1.0
    assert moved == near.sum() >= 1
    np.testing.assert_array_equal(states[~near], plain[~near])  # the others: the env's own start
    np.testing.assert_array_equal(states[near, 2:], plain[near, 2:])  # heading and speed kept
    assert clearance(states[:, :2]).min() >= 1.0
    gaps = np.linalg.norm(states[:, None, :2] - states[None, :, :2], axis=-1)[np.triu_indices(200, 1)]
    assert gaps.min() >= 2.0
    with pytest.raises(ValueError, match="cannot place robot .* 1000.0 m clear of the obstacles"):
        clear_random_start(big, 3, 1000.0)
    free = free_flocking(n_agents=5)
    np.testing.assert_array_equal(clear_random_start(free, 1, 1.0)[0],
                                  random_initial_states(free, np.random.default_rng(1)))
