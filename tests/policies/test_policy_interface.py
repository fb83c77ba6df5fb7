"""The one policy interface: ``act_batch`` on observation columns, ``act`` on the per-agent dicts on top of it."""

from __future__ import annotations

import numpy as np
import pytest

import flockenv
from policies import NLDMPF, OlfatiSaber
from policies.learned import RandomPolicy, ZeroPolicy
from policies.rollout import run_episode
from policies.student import pretrained

POLICIES = {
    "nldmpf": (lambda: NLDMPF.from_paper("obstacles"), {}),
    "nldmpf-batched": (lambda: NLDMPF.from_paper("obstacles", qp_solver="batched"), {}),
    "olfati-saber": (OlfatiSaber.from_paper, {"dt": 0.02}),
    "student": (lambda: pretrained("obstacles"), {}),
    "zero": (ZeroPolicy, {}),
    "random": (lambda: RandomPolicy(0), {}),
}


def make(name: str, steps: int):
    factory, options = POLICIES[name]
    policy = factory()
    env = flockenv.parallel_env(scenario="obstacles", obs_mode=policy.obs_mode, initial_states="paper",
                                max_steps=steps, **policy.env_kwargs, **options)
    return policy, env


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_columns_and_dicts_give_the_same_episode_bit_for_bit(name):
    """run_episode reads the env's observation columns (act_batch); a plain loop over act() the per-agent dicts."""
    policy, env = make(name, 12)
    record = run_episode(env, policy, seed=0, progress=False)
    policy, env = make(name, 12)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    while env.agents:
        columns = env.observation_columns()
        assert (columns.shape[0] if isinstance(columns, np.ndarray) else len(columns["state"])) == len(env.agents)
        obs, *_ = env.step(policy.act(obs))
    np.testing.assert_array_equal(record.states[-1], env.states)


def test_act_batch_checks_its_rows():
    policy, env = make("olfati-saber", 3)
    env.reset(seed=0)
    policy.reset(env)
    columns = env.observation_columns()
    assert policy.act_batch(columns).shape == (len(env.agents), 2)  # rows: every agent, in order
    with pytest.raises(ValueError, match="rows of observations"):
        policy.act_batch(columns, env.agents[:3])
    with pytest.raises(ValueError, match="unknown agent"):
        policy.act_batch(columns, ["nobody", *env.agents[1:]])
    with pytest.raises(ValueError, match="unknown agent"):
        policy.act({"nobody": {}})
    assert policy.act({}) == {}
