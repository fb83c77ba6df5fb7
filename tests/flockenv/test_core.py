"""flockenv.core: B swarms in one core are B cores of one swarm, bit for bit, whatever the blocks; the
online metrics are the trajectory functions of flockenv.metrics."""

import numpy as np
import pytest

from flockenv import metrics
from flockenv.core import SWARM_INFO_KEYS, SwarmCore
from flockenv.settings import make_settings

OPTIONS = {
    "flat": dict(scenario="obstacles", n_agents=5, initial_states="random", init_low=(20.0, 20.0),
                 init_high=(36.0, 36.0), max_steps=6),
    "flat-noisy": dict(scenario="obstacles", n_agents=5, initial_states="random", init_low=(20.0, 20.0),
                       init_high=(36.0, 36.0), max_steps=6, position_noise=0.2, state_noise=0.05,
                       actuator_noise=0.3),
    "local-noisy": dict(scenario="obstacles", n_agents=5, initial_states="random", init_low=(20.0, 20.0),
                        init_high=(36.0, 36.0), max_steps=6, obs_mode="local", dtype="float64", position_noise=0.2),
    "double-integrator": dict(scenario="free_flocking", n_agents=5, initial_states="random", max_steps=6,
                              dynamics="double_integrator", init_high=(12.0, 12.0)),
}


def seeded(core, seed):
    core.generators = [np.random.default_rng(seed + b) for b in range(core.n_swarms)]
    return core


def rows(obs, r):
    return {key: value[r] for key, value in obs.items()} if isinstance(obs, dict) else obs[r]


def assert_same(a, b):
    if isinstance(a, dict):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    else:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("block_rows", [1, 10, 4096])  # one swarm a block, two swarms a block, one block
@pytest.mark.parametrize("case", list(OPTIONS))
def test_b_swarms_are_b_single_swarm_cores(case, block_rows):
    settings = make_settings(**OPTIONS[case])
    big = seeded(SwarmCore(settings, n_swarms=3, block_rows=block_rows), 7)
    singles = [seeded(SwarmCore(settings), 7 + b) for b in range(3)]
    big.reset(np.arange(3))
    for core in singles:
        core.reset(np.zeros(1, dtype=np.int64))
    rng = np.random.default_rng(0)
    N = settings.n_agents
    for _ in range(5):
        u = rng.uniform(-2.0, 2.0, (3 * N, 2))
        saturated = big.step(u)
        for b, core in enumerate(singles):
            r = slice(b * N, (b + 1) * N)
            np.testing.assert_array_equal(saturated[r], core.step(u[r]))
            assert_same(rows(big.observations, r), core.observations)
            np.testing.assert_array_equal(big.rewards[r], core.rewards)
            np.testing.assert_array_equal(big.x[r], core.x)
            assert big.swarm_metrics()[b] == core.swarm_metrics()[0]
            assert big.summaries(np.array([b]))[0] == core.summaries(np.zeros(1, dtype=np.int64))[0]
            terminated, truncated = big.episode_ends()
            one = core.episode_ends()  # a single swarm's scalar path gives the same
            assert (terminated[b], truncated[b]) == (one[0][0], one[1][0])
            assert big.info_rows(saturated, big.reward_terms)[r] == core.info_rows(saturated[r], core.reward_terms)


def test_partial_reset_keeps_the_other_swarms():
    settings = make_settings(**OPTIONS["flat-noisy"])
    core = seeded(SwarmCore(settings, n_swarms=3), 1)
    core.reset(np.arange(3))
    core.step(np.zeros((15, 2)))
    before_x, before_obs = core.x.copy(), core.observations.copy()
    core.reset(np.array([1]))
    np.testing.assert_array_equal(core.x[:5], before_x[:5])
    np.testing.assert_array_equal(core.x[10:], before_x[10:])
    np.testing.assert_array_equal(core.observations[:5], before_obs[:5])
    assert not np.array_equal(core.x[5:10], before_x[5:10])
    assert core.steps.tolist() == [1, 0, 1]


def test_online_statistics_are_the_trajectory_metrics():
    settings = make_settings(scenario="obstacles", max_steps=40, transient_skip=3.0)
    core = seeded(SwarmCore(settings, n_swarms=2, block_rows=20), 3)
    core.reset(np.arange(2))
    states, inputs = [core.x.copy()], []
    rng = np.random.default_rng(1)
    for _ in range(40):
        core.step(rng.uniform(-1.0, 1.0, (40, 2)))
        states.append(core.x.copy())
        inputs.append(core.applied_inputs.copy())
    sc = settings.scenario
    t = np.arange(41) * sc.dt
    for b, summary in enumerate(core.summaries(np.arange(2))):
        x = np.stack(states)[:, b * 20:(b + 1) * 20]
        u = np.stack(inputs)[:, b * 20:(b + 1) * 20]
        ref = metrics.episode_summary(t, x, u, d=sc.d, r_c=sc.r_c, obstacles=sc.obstacle_array, r_beta=sc.r_beta,
                                      transient_skip=3.0)
        for key, value in ref.as_dict().items():
            assert getattr(summary, key) == pytest.approx(value, rel=1e-12), key
        swarm = core.swarm_metrics()[b]
        assert list(swarm) == list(SWARM_INFO_KEYS)
        assert swarm["J_q"] == metrics.lattice_irregularity(x[-1], sc.d, sc.r_c)
        assert swarm["d_a"] == metrics.min_agent_distance(x[-1], sc.r_c)
        assert swarm["connected"] == metrics.is_connected(x[-1], sc.r_c)
