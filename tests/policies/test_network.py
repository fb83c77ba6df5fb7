"""Communication models (policies.network) and NLDMPF under loss and delay."""

from __future__ import annotations

import numpy as np
import pytest

import flockenv
from policies import NLDMPF
from policies.network import (
    BernoulliLossNetwork,
    BurstyLossNetwork,
    DelayedNetwork,
    IdealNetwork,
    LossyDelayedNetwork,
    Message,
)

POSITIONS = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 8.0], [30.0, 0.0]])  # 0-1 and 0-2 in range 8.4, 3 alone


def messages(step: int) -> list[Message]:
    return [Message(i, step, np.array([float(i)]), payload=step) for i in range(len(POSITIONS))]


def test_ideal_network_delivers_within_range_only():
    net = IdealNetwork()
    net.reset(8.4)
    inboxes = net.exchange(messages(0), POSITIONS, 0)
    assert sorted(inboxes[0]) == [1, 2] and sorted(inboxes[1]) == [0] and sorted(inboxes[2]) == [0]
    assert inboxes[3] == {}
    assert net.sent == 4 and net.lost == 0
    # a range of its own overrides r_c
    wide = IdealNetwork(comm_range=100.0)
    wide.reset(8.4)
    assert sorted(wide.exchange(messages(0), POSITIONS, 0)[3]) == [0, 1, 2]


@pytest.mark.parametrize("p", [0.0, 0.3, 1.0])
def test_bernoulli_loss_rate(p):
    net = BernoulliLossNetwork(p)
    net.reset(8.4, np.random.default_rng(1))
    received = sum(len(box) for k in range(2000) for box in net.exchange(messages(k), POSITIONS, k))
    sent = 4 * 2000
    assert net.sent == sent
    # binomial: 4 standard deviations
    assert abs(received / sent - (1 - p)) <= 4 * np.sqrt(p * (1 - p) / sent) + 1e-12


def test_bursty_loss_has_the_stationary_rate_and_bursts():
    net = BurstyLossNetwork(p_bad=0.05, p_recover=0.2)
    assert np.isclose(net.mean_loss, 0.05 / 0.25)
    net.reset(8.4, np.random.default_rng(2))
    got = np.array([1 in net.exchange(messages(k), POSITIONS, k)[0] for k in range(20000)])
    lost = ~got
    assert abs(lost.mean() - 0.2) < 0.03
    # losses cluster: P(lost | lost before) is far above the marginal rate (here 1 - p_recover = 0.8)
    assert lost[1:][lost[:-1]].mean() > 0.7


def test_fixed_and_random_delay():
    net = DelayedNetwork(2)
    net.reset(8.4)
    assert net.exchange(messages(0), POSITIONS, 0)[0] == {}
    assert net.exchange(messages(1), POSITIONS, 1)[0] == {}
    box = net.exchange(messages(2), POSITIONS, 2)[0]
    assert box[1].step == 0  # sent at step 0, arrived at step 2
    rnd = DelayedNetwork(1, 3)
    rnd.reset(8.4, np.random.default_rng(3))
    ages = []
    for k in range(300):
        box = rnd.exchange(messages(k), POSITIONS, k)[0]
        if 1 in box:
            ages.append(k - box[1].step)
    assert set(ages) <= {1, 2, 3} and len(set(ages)) > 1
    with pytest.raises(ValueError):
        DelayedNetwork(-1)
    with pytest.raises(ValueError):
        BernoulliLossNetwork(1.5)


def test_nldmpf_under_loss_and_delay_keeps_flocking():
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", max_steps=20)
    for network in (BernoulliLossNetwork(0.3), LossyDelayedNetwork(0.3, 1), BernoulliLossNetwork(1.0)):
        policy = NLDMPF.from_paper("obstacles", network=network)
        obs, _ = env.reset(seed=0)
        policy.reset(env)
        while env.agents:
            obs, _, _, _, infos = env.step(policy.act(obs))
        assert policy.stats()["qp_failures"] == 0
        assert infos["robot_0"]["summary_min_d_a"] > 2.0
        assert network.lost > 0


def test_stale_plans_are_shifted_by_their_age():
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", max_steps=5)
    policy = NLDMPF.from_paper("obstacles", network=DelayedNetwork(1))
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    obs, *_ = env.step(policy.act(obs))  # nothing arrives at step 0
    assert len(policy.received) == 0
    policy.act(obs)  # step 1: the step-0 messages arrive, one step old
    assert len(policy.received) > 0 and set(policy.received.ages(policy.k - 1).tolist()) == {1}


def test_olfati_saber_over_a_network_loses_neighbour_states():
    from policies import OlfatiSaber

    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", dt=0.02, max_steps=3)
    obs, _ = env.reset(seed=0)
    ideal, measured = OlfatiSaber.from_paper(network=IdealNetwork()), OlfatiSaber.from_paper()
    lossy = OlfatiSaber.from_paper(network=BernoulliLossNetwork(1.0))
    alone = OlfatiSaber.from_paper()
    for policy in (ideal, measured, lossy, alone):
        policy.reset(env)
    a_ideal, a_measured, a_lossy = ideal.act(obs), measured.act(obs), lossy.act(obs)
    assert all(np.allclose(a_ideal[a], a_measured[a]) for a in obs)  # ideal network = measuring
    no_neighbours = {a: {**o, "neighbour_mask": np.zeros_like(o["neighbour_mask"])} for a, o in obs.items()}
    a_alone = alone.act(no_neighbours)
    assert all(np.allclose(a_lossy[a], a_alone[a]) for a in obs)  # every packet lost = no neighbours
