"""flockenv.observations: the flat and the local observations, noiseless and noisy, against per-agent
references computed from the paper's formulas."""

import numpy as np
import pytest

import flockenv
from flockenv.geometry import beta_agents, lookahead_reference
from flockenv.scenarios import initial_states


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


@pytest.mark.parametrize("obs_mode", ["flat", "local"])
def test_noisy_observations_match_a_reference_from_the_same_draws(obs_mode):
    """Sensor noise: the true geometry picks who is sensed; each robot measures itself, then each neighbour
    slot, with independent noise (the generator's draws after the initial states), and projects beta-agents
    and the look-ahead reference from its own noisy position."""
    n, k, ko, sp, ss = 8, 4, 2, 0.3, 0.05
    env = flockenv.parallel_env(scenario="obstacles", n_agents=n, initial_states="random", init_low=(-12, -12),
                                init_high=(12, 12), max_neighbours=k, max_obstacles=ko, position_noise=sp,
                                state_noise=ss, obs_mode=obs_mode, dtype="float64")
    obs, _ = env.reset(seed=5)
    sc, x = env.scenario, env.states
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(initial_states(sc, "random", rng, 5), x)
    own, nb = rng.normal(0.0, 1.0, (n, 5)), rng.normal(0.0, 1.0, (n, k, 5))
    for noise in (own, nb):
        noise[..., :2] *= sp
        noise[..., 2:] *= ss
    xs = x + own
    dist = np.linalg.norm(x[:, None, :2] - x[None, :, :2], axis=-1)
    for a, agent in enumerate(env.possible_agents):
        dist[a, a] = np.inf
        near = [b for b in np.argsort(dist[a], kind="stable") if dist[a, b] < sc.r_c][:k]
        sensed_nb = [x[b] + nb[a, slot] for slot, b in enumerate(near)]
        _, true_bdist = beta_agents(x[a:a + 1, :2], sc.obstacle_array)
        seen = [o for o in np.argsort(true_bdist[0], kind="stable") if true_bdist[0, o] <= sc.r_beta][:ko]
        points, bdist = beta_agents(xs[a:a + 1, :2], sc.obstacle_array)  # from the own noisy position
        if obs_mode == "local":
            got = obs[agent]
            np.testing.assert_allclose(got["state"], xs[a], rtol=1e-13)
            assert got["neighbour_ids"][:len(near)].tolist() == near
            np.testing.assert_allclose(got["neighbour_states"][:len(near)], np.reshape(sensed_nb, (-1, 5)), rtol=1e-13)
            np.testing.assert_allclose(got["beta_points"][:len(seen)], points[0, seen], rtol=1e-13)
            assert got["beta_mask"].tolist() == [1] * len(seen) + [0] * (ko - len(seen))
            continue
        psi, q = xs[a, 2], xs[a, :2]
        rot = np.array([[np.cos(psi), np.sin(psi)], [-np.sin(psi), np.cos(psi)]])
        vel = lambda s: s[3] * np.array([np.cos(s[2]), np.sin(s[2])])  # noqa: E731 - unicycle velocity
        ref = [xs[a, 3], xs[a, 4]]
        for s in sensed_nb:
            gap = (np.linalg.norm(s[:2] - q) - sc.d) / sc.d
            ref += [*(rot @ (s[:2] - q)), *(rot @ (vel(s) - vel(xs[a]))), gap, 1.0]
        ref += [0.0] * 6 * (k - len(near))
        for o in seen:
            ref += [*(rot @ (points[0, o] - q)), (bdist[0, o] - sc.d_beta) / sc.d_beta, 1.0]
        ref += [0.0] * 4 * (ko - len(seen))
        look = lookahead_reference(q, sc.target_array, sc.d_l)
        ref += [*(rot @ (look - q)), np.linalg.norm(sc.target_array - q) / 100.0, 1.0]
        np.testing.assert_allclose(obs[agent], np.asarray(ref, dtype=np.float32), rtol=2e-6, atol=2e-6, err_msg=agent)


def test_flat_layout_is_where_the_kernel_writes():
    import flockenv
    from flockenv.observations import OBSTACLE_FEATURES, FlatLayout, observation_size

    env = flockenv.parallel_env(scenario="obstacles", n_agents=8, initial_states="random", max_neighbours=3,
                                max_obstacles=2)
    obs, _ = env.reset(seed=0)
    x = np.stack(list(obs.values()))
    layout = FlatLayout(3, 2)
    assert layout.size == observation_size(3, 2) == x.shape[1]
    nb = layout.neighbour_rows(x)
    assert nb.shape == (8, 3, 6)
    cols = env.unwrapped._core.neighbours().degree
    np.testing.assert_array_equal(nb[..., layout.NB_MASK].sum(axis=1), np.minimum(cols, 3))  # one mask per neighbour
    np.testing.assert_array_equal(x[:, layout.OWN], env.states[:, 3:5].astype(np.float32))  # (v, omega)
    obstacle_rows = x[:, layout.obstacles].reshape(8, 2, OBSTACLE_FEATURES)
    assert set(np.unique(obstacle_rows[..., layout.OB_MASK])) <= {0.0, 1.0}  # the beta-agents' masks
    assert (x[:, layout.target][:, layout.TG_MASK] == 1.0).all()  # the target's mask (the obstacle scenario has one)
    q, target = env.states[:, :2], env.scenario.target_array
    np.testing.assert_allclose(x[:, layout.target][:, layout.TG_DISTANCE],
                               np.linalg.norm(target - q, axis=1) / 100.0, rtol=1e-6)
