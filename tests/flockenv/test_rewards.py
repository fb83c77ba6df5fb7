"""flockenv.rewards: every reward term against its formula."""

import numpy as np
import pytest

import flockenv
from flockenv.geometry import beta_agents, lookahead_reference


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
