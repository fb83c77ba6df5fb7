"""Stored reference rollouts: both controllers on the float64 env end where they ended before issue 13, and
both envs give the observations, rewards and infos they gave before issue 14.

``tests/data/reference_rollouts.json`` holds the final states and last rewards of short runs recorded at
commit 66f6602; refactors of the env or the controllers must reproduce them (to 1e-10: bit for bit on
this machine, with room for another BLAS's last digit).
"""

import json
from pathlib import Path

import numpy as np
import pytest

import flockenv
from policies.network import (
    BernoulliLossNetwork,
    BurstyLossNetwork,
    DelayedNetwork,
    IdealNetwork,
    LossyDelayedNetwork,
)
from policies.nldmpf import NLDMPF
from policies.olfati_saber import OlfatiSaber

REFERENCE = json.loads((Path(__file__).parent / "data" / "reference_rollouts.json").read_text())["rollouts"]
CASES = {  # name: (policy factory, scenario, steps, env options)
    "nldmpf_ff": (lambda: NLDMPF.from_paper("free_flocking"), "free_flocking", 12, {}),
    "nldmpf_obs": (lambda: NLDMPF.from_paper("obstacles"), "obstacles", 8, {}),
    "nldmpf_orig": (lambda: NLDMPF.from_paper("free_flocking", solver="original"), "free_flocking", 5, {}),
    "os_obs": (OlfatiSaber.from_paper, "obstacles", 300, {"dt": 0.02}),
    "os_ff": (OlfatiSaber.from_paper, "free_flocking", 200, {"dt": 0.02}),
}
TOLERANCE = {"nldmpf_orig": 1e-4}
"""Looser where the run amplifies rounding: the emulated quasi-Newton SQP (BFGS from the identity) moves the
states of nldmpf_orig by 1.2e-5 after 5 steps when the start moves by one ulp (measured), and by 1.8e-6 on
another CPU (AMD EPYC) than the one that recorded it. Every other case: 1e-10."""


@pytest.mark.parametrize("name", sorted(CASES))
def test_rollout_matches_the_stored_reference(name):
    make_policy, scenario, steps, options = CASES[name]
    policy = make_policy()
    env = flockenv.parallel_env(scenario=scenario, obs_mode="local", initial_states="paper", max_steps=steps,
                                **policy.env_kwargs, **options)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    while env.agents:
        obs, rewards, _, _, _ = env.step(policy.act(obs))
    tol = TOLERANCE.get(name, 1e-10)
    np.testing.assert_allclose(env.states, REFERENCE[name]["states"], rtol=tol, atol=tol)
    np.testing.assert_allclose(list(rewards.values()), REFERENCE[name]["rewards"], rtol=tol, atol=tol)


ENV_REFERENCE = np.load(Path(__file__).parent / "data" / "reference_env_rollouts.npz")


@pytest.fixture(scope="module")
def env_rollouts():
    from tests.env_rollouts import record

    return record()


@pytest.mark.parametrize("case", sorted({key.split("/")[0] for key in ENV_REFERENCE.files}))
def test_env_rollout_matches_the_stored_reference(case, env_rollouts):
    """Both envs' observations, rewards, dones and numeric infos as at commit c467ba4 (bit for bit on this
    machine; float32 to 1e-6 and float64 to 1e-10 for another libm's last digit)."""
    keys = sorted(key for key in ENV_REFERENCE.files if key.split("/")[0] == case)
    assert keys == sorted(key for key in env_rollouts if key.split("/")[0] == case)
    for key in keys:
        stored, now = ENV_REFERENCE[key], env_rollouts[key]
        assert now.dtype == stored.dtype and now.shape == stored.shape, key
        if stored.dtype.kind == "f":
            tol = 1e-6 if stored.dtype == np.float32 else 1e-10
            np.testing.assert_allclose(now, stored, rtol=tol, atol=tol, err_msg=key)
        else:
            np.testing.assert_array_equal(now, stored, err_msg=key)


NETWORK_REFERENCE = np.load(Path(__file__).parent / "data" / "reference_network_rollouts.npz")
NETWORKS = {  # recorded at commit febc6b6, before the network and NLDMPF's messages became arrays
    "ideal": lambda: IdealNetwork(), "bern": lambda: BernoulliLossNetwork(0.3),
    "bursty": lambda: BurstyLossNetwork(0.2, 0.3, 0.05, 0.9), "delay2": lambda: DelayedNetwork(2),
    "rdelay": lambda: DelayedNetwork(0, 3), "lossdelay": lambda: LossyDelayedNetwork(0.3, 1),
    "range5": lambda: BernoulliLossNetwork(0.1, comm_range=5.0),
}


@pytest.mark.parametrize("qp_solver,steps", [("batched", 60), ("clarabel", 8)])
@pytest.mark.parametrize("network", sorted(NETWORKS))
def test_nldmpf_over_every_network_matches_the_stored_reference(network, qp_solver, steps):
    """NLDMPF's inputs at every step under loss, delay and an own range, on the paper's obstacle run, as recorded
    before issue 24 (bit for bit on this machine; 1e-8 for another libm)."""
    policy = NLDMPF.from_paper("obstacles", network=NETWORKS[network](), seed=3, qp_solver=qp_solver)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **policy.env_kwargs)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    actions = []
    while env.agents:
        act = policy.act(obs)
        actions.append(np.stack(list(act.values())))
        obs, *_ = env.step(act)
    key = f"{qp_solver}/{network}/original"
    np.testing.assert_allclose(np.array(actions), NETWORK_REFERENCE[key], rtol=1e-8, atol=1e-8)
    assert [policy.network.sent, policy.network.lost] == NETWORK_REFERENCE[f"{key}/lost"].tolist()
