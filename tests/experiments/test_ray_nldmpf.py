"""NLDMPF on Ray actors (experiments.ray_nldmpf): two actors of a local Ray give one process's inputs, plans,
trajectories and counters bit for bit, on both QP backends, with a lossy and a randomly delayed network, and with a
part of the swarm that has no live agent at a step; the errors."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from policies import NLDMPF
from policies.network import BernoulliLossNetwork, DelayedNetwork
from policies.nldmpf import Broadcast, NLDMPFConfig, batch_widths
from policies.registry import make_env
from policies.rollout import run_episode

pytest.importorskip("ray")
from experiments.ray_nldmpf import COUNTS, RayNLDMPF  # noqa: E402

STEPS = 30
"""Control steps of each paper run (9 s of the obstacle scenario's start, where the SQP works hardest)."""


@pytest.fixture(scope="module")
def local_ray():
    import ray

    ray.init(address="local", num_cpus=4, include_dashboard=False, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def _play(policy, steps: int = STEPS):
    """A paper run of ``steps`` control steps: its record, the policy's inputs (steps, N, m) and final plans."""
    env = make_env(policy, "obstacles", initial_states="paper", duration=steps * 0.3)
    inputs = []
    record = run_episode(env, policy, seed=0, progress=False,
                         on_step=lambda actions, rewards, infos: inputs.append(np.stack(list(actions.values()))))
    return record, np.array(inputs), policy.plans_of(policy.agents)


def _assert_same_run(one, remote) -> None:
    (r1, u1, p1), (r2, u2, p2) = one, remote
    assert u1.shape == (STEPS, 20, 2)
    np.testing.assert_array_equal(u2, u1)  # bit for bit: assert_array_equal compares exactly
    np.testing.assert_array_equal(r2.actions, r1.actions)
    np.testing.assert_array_equal(r2.states, r1.states)
    np.testing.assert_array_equal(p2, p1)
    assert r2.controller_info == r1.controller_info
    np.testing.assert_equal(r2.summary, r1.summary)  # (NaN equal to NaN)
    s1, s2 = r1.policy_stats, r2.policy_stats
    assert s2["steps"] == s1["steps"] == STEPS
    assert {k: s2[k] for k in COUNTS} == {k: s1[k] for k in COUNTS}
    assert s2["actors"] == 2 and len(s2["actor_stats"]) == 2 and len(s2["actor_nodes"]) == 2
    assert sum(p["agent_steps"] for p in s2["actor_stats"]) == 20 * STEPS  # each actor its 10 agents
    assert 0.0 <= s2["time_barrier_s"] <= s2["wall_time_s"]


@pytest.fixture(scope="module")
def batched(local_ray):
    """The paper's controller on the batched backend over a lossy network (p = 0.3): in one process, on 2 actors."""
    make = {"qp_solver": "batched"}
    one = NLDMPF.from_paper("obstacles", network=BernoulliLossNetwork(0.3), seed=3, **make)
    with RayNLDMPF.from_paper("obstacles", network=BernoulliLossNetwork(0.3), seed=3, actors=2, **make) as remote:
        yield one, remote


def test_two_actors_give_one_process_run_bit_for_bit_over_a_lossy_network(batched):
    one, remote = batched
    _assert_same_run(_play(one), _play(remote))
    assert remote.network.lost == one.network.lost > 0 and remote.network.sent == one.network.sent


def test_a_random_delay_and_algorithm_1s_start_up(local_ray):
    make = {"qp_solver": "batched", "startup": "algorithm"}
    one = NLDMPF.from_paper("obstacles", network=DelayedNetwork(0, 2), seed=1, **make)
    with RayNLDMPF.from_policy(NLDMPF.from_paper("obstacles", network=DelayedNetwork(0, 2), seed=1, **make),
                               actors=2) as remote:
        assert remote.config == one.config and remote.name == "nldmpf"
        _assert_same_run(_play(one), _play(remote))


def test_a_part_without_live_agents_still_keeps_step_with_the_swarm(batched):
    """Steps where only the first actor's agents act, then only the second's, then all: the same as one process
    acting for those agents (the other part's actor still delivers the messages and counts the step)."""
    one, remote = batched
    env = make_env(one, "obstacles", initial_states="paper", duration=30.0)
    env.reset(seed=0)
    one.reset(env)
    remote.reset(env)
    agents = list(env.agents)
    for live in [agents] * 3 + [agents[:10], agents[10:], agents[:7] + agents[12:], agents]:
        columns = env.observation_columns()
        rows = [agents.index(a) for a in live]
        part = {key: value[rows] for key, value in columns.items()}
        u1, u2 = one.act_batch(part, live), remote.act_batch(part, live)
        np.testing.assert_array_equal(u2, u1)
        assert remote.info == one.info and list(remote.info) == live
        np.testing.assert_array_equal(remote.plans_of(agents), one.plans_of(agents))
        actions = dict.fromkeys(agents, np.zeros(2)) | dict(zip(live, u1, strict=True))
        env.step(actions)
    assert remote.k == one.k == 7
    assert {k: remote.stats()[k] for k in COUNTS} == {k: one.stats()[k] for k in COUNTS}


def test_errors(batched, monkeypatch):
    one, remote = batched
    env = make_env(one, "obstacles", initial_states="paper", duration=3.0)
    env.reset(seed=0)
    remote.reset(env)
    columns = {key: value.copy() for key, value in env.observation_columns().items()}
    columns["state"][4, 0] = np.nan
    with pytest.raises(ValueError, match=r"non-finite state in the observation of \['robot_4'\]"):
        remote.act_batch(columns)
    for actors in (0, True, 1.5, -2):
        with pytest.raises(ValueError, match="actors must be an integer >= 1"):
            RayNLDMPF(NLDMPFConfig(qp_solver="batched"), actors=actors)
    hooked = NLDMPF.from_paper("obstacles", qp_solver="batched")
    hooked.on_solve = lambda *args: None
    with pytest.raises(ValueError, match="on_solve hook cannot run on Ray actors"):
        RayNLDMPF.from_policy(hooked)
    with pytest.raises(TypeError, match="takes an NLDMPF"):
        RayNLDMPF.from_policy(object())
    with pytest.raises(ValueError, match="RayNLDMPF needs qp_solver='batched', got 'clarabel': Clarabel's"):
        RayNLDMPF.from_paper("obstacles", actors=2)
    with pytest.raises(ValueError, match="needs qp_solver='batched'"):
        RayNLDMPF.from_paper("obstacles", solver="original")
    with pytest.raises(ValueError, match=r"3 NLDMPF actors of 2 CPU\(s\) each need 6 CPUs; the Ray cluster has 4:"):
        RayNLDMPF.from_paper("obstacles", actors=3, qp_solver="batched", workers=2).reset(env)
    fresh = RayNLDMPF.from_paper("obstacles", actors=2, qp_solver="batched")
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.act_batch(columns)
    assert fresh.stats()["agent_steps"] == 0
    import flockenv

    wrong_dt = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", dt=0.1)
    with pytest.raises(ValueError, match="dt=0.3 s but the env at dt=0.1 s"):
        fresh.reset(wrong_dt)  # NLDMPF's checks, before any actor starts
    with pytest.raises(ValueError, match="must be smaller than the env's r_c"):
        fresh2 = RayNLDMPF.from_paper("obstacles", actors=2, qp_solver="batched", d=50.0)
        fresh2.reset(env)
    assert fresh._actors == [] and fresh2._actors == []
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    with pytest.raises(ImportError, match=r"needs Ray: pip install -e '.\[ray\]'"):
        RayNLDMPF.from_paper("obstacles", qp_solver="batched").reset(env)


def test_a_broadcast_is_checked_by_the_controller():
    policy = NLDMPF.from_paper("obstacles")
    env = make_env(policy, "obstacles", initial_states="paper", duration=3.0)
    env.reset(seed=0)
    policy.reset(env)
    columns = env.observation_columns()
    agents = list(env.agents)
    plans = policy.plans_of(agents)
    with pytest.raises(ValueError, match="a broadcast of control step 2 to a controller at step 0"):
        policy.act_batch(columns, agents, Broadcast(2, agents, columns["state"], plans, batch_widths(columns)))
    with pytest.raises(ValueError, match=r"broadcast plans of shape \(3, 5, 2\), expected \(20, 5, 2\)"):
        policy.act_batch(columns, agents, Broadcast(0, agents, columns["state"], plans[:3], batch_widths(columns)))
    with pytest.raises(TypeError, match="broadcast must be a Broadcast"):
        policy.act_batch(columns, agents, {"step": 0})


@pytest.mark.parametrize("argv, message", [
    (["--nldmpf-actors", "0"], "--nldmpf-actors must be >= 1, got 0"),
    (["--nldmpf-actors", "2", "--seeds", "3"], "--nldmpf-actors splits the agents of one comparison's NLDMPF run"),
    (["--nldmpf-actors", "2", "--policies", "olfati-saber"], "--policies has none"),
    (["--nldmpf-actors", "2"], "--nldmpf-actors needs NLDMPF's batched backend (--qp-solver batched"),
    (["--nldmpf-actors", "2", "--qp-solver", "batched", "--solver", "both"], "needs NLDMPF's batched backend"),
    (["--address", "127.0.0.1:1"], "a single comparison is one run per policy"),  # as before, without actors
])
def test_compare_checks_the_option(argv, message, capsys):
    from experiments import compare

    with pytest.raises(SystemExit) as exit_:
        compare.parse_args(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err
