"""policies.registry: policies by name and the env each reads; NLDMPF's public seams (plans_of, on_solve)."""

import numpy as np
import pytest

from policies import NLDMPF
from policies.olfati_saber import OlfatiSaber
from policies.registry import POLICY_NAMES, check_spec, make_env, make_policy, split_spec


def test_every_name_makes_its_policy_and_the_env_it_reads():
    for spec in POLICY_NAMES:
        policy = make_policy(spec, "obstacles")
        env = make_env(policy, "obstacles", initial_states="paper", duration=1.0)
        assert env.obs_mode == policy.obs_mode
        if policy.dt is not None:
            assert env.dt == policy.dt
        if "dtype" in policy.env_kwargs:  # the controllers read float64 observations
            assert env.dtype == np.dtype(policy.env_kwargs["dtype"])
        policy.reset(env)  # binds: the env is the one the policy expects
        obs, _ = env.reset(seed=0)
        actions = policy.act(obs)
        assert set(actions) == set(env.agents)
    assert make_policy("nldmpf").config.sqp.hessian == "cost"
    assert make_policy("nldmpf-original").config.sqp.hessian == "bfgs"
    assert make_policy("nldmpf", nldmpf={"qp_solver": "batched"}).config.qp_solver == "batched"
    assert isinstance(make_policy("os"), OlfatiSaber) and isinstance(make_policy("olfati_saber"), OlfatiSaber)
    assert make_policy("mine=nldmpf").name == "mine"


def test_make_env_puts_overrides_on_top_of_what_the_policy_needs():
    policy = make_policy("olfati-saber")
    env = make_env(policy, "free_flocking", initial_states="random", duration=3.0, n_agents=5)
    assert env.dt == policy.dt == 0.02 and env.scenario.n_agents == 5 and env.max_steps == 150


def test_specs_are_checked_with_a_clear_error(tmp_path):
    check_spec("nldmpf")
    with pytest.raises(ValueError, match="no saved model at"):
        check_spec(str(tmp_path / "model.zip"))  # checked before any run, not when it loads
    with pytest.raises(ValueError, match="unknown policy 'nonsense'"):
        make_policy("nonsense")
    with pytest.raises(ValueError, match="STEM.npz with STEM.json"):
        check_spec(str(tmp_path / "student.npz"))
    assert split_spec("early=runs/a/model.zip") == ("early", "runs/a/model.zip")
    assert split_spec("runs/a=b/model.zip") == (None, "runs/a=b/model.zip")


def test_nldmpf_plans_of_and_on_solve():
    policy = make_policy("nldmpf", "obstacles")
    env = make_env(policy, "obstacles", initial_states="paper", max_steps=3)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    assert np.all(policy.plans_of(env.agents[:2]) == 0)
    seen = []
    policy.on_solve = lambda k, probs, start, result: seen.append((k, len(probs.x0), result.iterations.copy()))
    actions = policy.act(obs)
    plans = policy.plans_of(env.agents)
    assert plans.shape == (20, policy.config.horizon, 2)
    np.testing.assert_array_equal(plans[:, 0], np.stack([actions[a] for a in env.agents]))
    plans[:] = 7.0  # a copy: the controller's plans stay
    assert not np.any(policy.plans_of(env.agents) == 7.0)
    assert [k for k, _, _ in seen] == [0] and seen[0][1] == 20
    assert isinstance(policy, NLDMPF)
