"""Reliability: property-based tests, a long NLDMPF soak run, determinism across processes."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import flockenv
from flockenv import metrics
from policies import NLDMPF

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


def random_scenario(rng: np.random.Generator, n: int, n_obstacles: int, target: bool) -> dict:
    obstacles = [(float(rng.uniform(10, 40)), float(rng.uniform(10, 40)), float(rng.uniform(0.5, 4)))
                 for _ in range(n_obstacles)]
    return {"scenario": "obstacles", "n_agents": n, "initial_states": "random", "obstacles": tuple(obstacles),
            "target": (45.0, 45.0) if target else None, "init_low": (-10.0, -10.0), "init_high": (10.0, 10.0)}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 12), n_obstacles=st.integers(0, 4), target=st.booleans(), seed=st.integers(0, 2**31 - 1),
       scale=st.floats(0.0, 50.0), mode=st.sampled_from(["flat", "local"]))
def test_no_nan_or_inf_reaches_a_state_or_an_observation(n, n_obstacles, target, seed, scale, mode):
    rng = np.random.default_rng(seed)
    env = flockenv.parallel_env(obs_mode=mode, max_steps=8, **random_scenario(rng, n, n_obstacles, target))
    obs, _ = env.reset(seed=seed)
    while env.agents:
        actions = {a: rng.normal(0, scale, 2) for a in env.agents}  # often far outside the box
        obs, rewards, _, _, infos = env.step(actions)
        assert np.all(np.isfinite(env.state()))
        for a, o in obs.items():
            values = [o] if mode == "flat" else list(o.values())
            assert all(np.all(np.isfinite(v)) for v in values)
            assert env.observation_space(a).contains(o)
            assert np.isfinite(rewards[a])


@settings(max_examples=30, deadline=None)
@given(bad=st.sampled_from([np.nan, np.inf, -np.inf]), index=st.integers(0, 1), shape=st.integers(0, 4))
def test_malformed_actions_raise_naming_the_agent(bad, index, shape):
    env = flockenv.parallel_env(scenario="free_flocking", max_steps=3)
    env.reset(seed=0)
    action = np.zeros(2)
    action[index] = bad
    actions = {a: np.zeros(2) for a in env.agents}
    actions["robot_3"] = action
    with pytest.raises(ValueError, match="robot_3"):
        env.step(actions)
    if shape != 2:
        actions["robot_3"] = np.zeros(shape)
        with pytest.raises(ValueError, match="robot_3"):
            env.step(actions)


@settings(max_examples=30, deadline=None)
@given(option=st.sampled_from(["d", "r_c", "r_beta", "dt", "duration", "mass"]),
       value=st.sampled_from([0.0, -1.0, np.nan, np.inf]))
def test_malformed_configs_raise(option, value):
    with pytest.raises(ValueError, match=option):
        flockenv.parallel_env(scenario="obstacles", **{option: value})


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), angle=st.floats(-np.pi, np.pi), shift=st.tuples(finite, finite))
def test_metrics_are_invariant_under_translation_and_rotation(seed, angle, shift):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-12, 12, (15, 2))
    obstacles = np.column_stack([rng.uniform(-10, 10, (3, 2)), rng.uniform(0.5, 3, 3)])
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    q2 = q @ rot.T + np.asarray(shift)
    ob2 = np.column_stack([obstacles[:, :2] @ rot.T + np.asarray(shift), obstacles[:, 2]])
    pairs_1 = metrics.edge_distances(q, 8.4)
    pairs_2 = metrics.edge_distances(q2, 8.4)
    if len(pairs_1) == len(pairs_2):  # a distance within rounding of r_c can flip membership
        assert np.isclose(metrics.lattice_irregularity(q, 7, 8.4), metrics.lattice_irregularity(q2, 7, 8.4),
                          equal_nan=True, atol=1e-6)
        assert np.isclose(metrics.min_agent_distance(q, 8.4), metrics.min_agent_distance(q2, 8.4), atol=1e-6)
    assert np.isclose(metrics.min_obstacle_distance(q, obstacles, 8.4),
                      metrics.min_obstacle_distance(q2, ob2, 8.4), atol=1e-6) or \
        not np.isfinite(metrics.min_obstacle_distance(q, obstacles, 8.4))


@given(rows=st.integers(1, 5), cols=st.integers(2, 5), d=st.floats(1.0, 10.0))
def test_jq_is_zero_for_a_perfect_alpha_lattice(rows, cols, d):
    # triangular lattice with spacing d: every pair within r_c = 1.2 d is exactly d apart
    q = np.array([[d * (c + 0.5 * (r % 2)), d * r * np.sqrt(3) / 2] for r in range(rows) for c in range(cols)])
    assert metrics.lattice_irregularity(q, d, 1.2 * d) == pytest.approx(0.0, abs=1e-20)
    assert metrics.min_agent_distance(q, 1.2 * d) == pytest.approx(d)


@pytest.mark.slow
def test_soak_nldmpf_10000_steps_on_random_swarms():
    """10,000 env steps of NLDMPF on random swarms and obstacles: no crash, every QP failure counted; with the batched
    QP backend (issue 24: no QP failure in such a soak; the Clarabel path's own soak took 93 s of the suite, and the
    Clarabel backend runs in the reproduction and reference tests)."""
    rng = np.random.default_rng(2026)
    steps = failures = fallbacks = 0
    while steps < 10_000:
        n = int(rng.integers(2, 7))
        kwargs = random_scenario(rng, n, int(rng.integers(0, 5)), bool(rng.integers(2)))
        env = flockenv.parallel_env(obs_mode="local", dtype="float64", max_steps=250, **kwargs)
        policy = NLDMPF.from_paper("obstacles", qp_solver="batched")
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        policy.reset(env)
        while env.agents:
            actions = policy.act(obs)
            assert all(np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1) for a in actions.values())
            assert sum(i["fallback"] for i in policy.info.values()) <= n
            obs, *_ = env.step(actions)
            steps += 1
        s = policy.stats()
        failures += s["qp_failures"]
        fallbacks += s["fallbacks"]
        assert s["fallbacks"] <= s["qp_failures"]
        assert np.all(np.isfinite(env.state()))
    print(f"soak: {steps} steps, {failures} QP failures, {fallbacks} fallbacks")
    assert failures == 0 and fallbacks == 0


ROLLOUT = textwrap.dedent("""
    import hashlib, numpy as np, flockenv
    from policies import NLDMPF
    from policies.network import BernoulliLossNetwork
    h = hashlib.sha256()
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                initial_states="random", max_steps=15,
                                actuator_noise=0.05, position_noise=0.05)
    policy = NLDMPF.from_paper("obstacles", network=BernoulliLossNetwork(0.2), seed=3)
    obs, _ = env.reset(seed=11)
    policy.reset(env)
    while env.agents:
        obs, *_ = env.step(policy.act(obs))
    t, states, actions = env.trajectory()
    h.update(states.tobytes()); h.update(actions.tobytes())
    try:
        from policies.olfati_saber import OlfatiSaber
        env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                    dt=0.02, initial_states="random",
                                    max_steps=200)
        policy = OlfatiSaber.from_paper()
        obs, _ = env.reset(seed=12)
        policy.reset(env)
        while env.agents:
            obs, *_ = env.step(policy.act(obs))
        h.update(env.trajectory()[1].tobytes())
    except ImportError:
        pass
    print(h.hexdigest())
""")


def test_same_seed_gives_bit_identical_trajectories_across_processes():
    digests = [subprocess.run([sys.executable, "-c", ROLLOUT], capture_output=True, text=True, check=True)
               .stdout.strip() for _ in range(2)]
    assert digests[0] == digests[1] and len(digests[0]) == 64
    assert hashlib.sha256(b"").hexdigest() not in digests
