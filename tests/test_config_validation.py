"""Every config of policies/ and the reward config refuse bad values (type, NaN, inf, sign, range) with a
ValueError that names the field (issue 26: no silent fallback, no error deep inside numpy)."""

import math

import numpy as np
import pytest

from flockenv.rewards import RewardConfig
from flockenv.validation import boolean, integer, real, real_sequence
from policies.network import BernoulliLossNetwork, BurstyLossNetwork, DelayedNetwork, LossyDelayedNetwork
from policies.nldmpf import NLDMPFConfig
from policies.ocp import CostWeights
from policies.olfati_saber import OlfatiSaberConfig
from policies.sqp import SQPSettings

BAD = [
    *[(NLDMPFConfig, {name: value}, name) for name, value in
      [("d", -7.0), ("d", math.nan), ("d", "7"), ("d_beta", 0.0), ("d_l", math.inf), ("dt", -0.3), ("dt", True),
       ("epsilon", 0.0), ("epsilon", math.nan), ("horizon", 0), ("horizon", 2.5), ("horizon", True),
       ("max_plan_age", -1), ("workers", 0)]],
    (NLDMPFConfig, {"weights": {"q_rep": 1.0}}, "weights"),
    (NLDMPFConfig, {"sqp": 10}, "sqp"),
    *[(CostWeights, {name: value}, name) for name, value in
      [("q_rep", 0.0), ("q_attr", -1.0), ("q_obs", math.nan), ("q_obs", "1.2"), ("input_weight", (0.2, -0.1)),
       ("input_weight", "0.2"), ("input_weight", ()), ("align_weight", (0.0, math.inf)),
       ("ref_weight", (0.1, -0.1, 0.0, 0.0, 0.0))]],
    *[(SQPSettings, {name: value}, name) for name, value in
      [("n_sqp", 0), ("n_sqp", 1.5), ("n_sqp", "10"), ("tol", -1e-4), ("tol", math.nan), ("line_search", "no"),
       ("armijo_eta", 0.0), ("armijo_eta", 1.0), ("backtrack", 1.0), ("max_backtracks", -1),
       ("hessian", "exact"), ("merit", "l2")]],
    *[(OlfatiSaberConfig, {name: value}, name) for name, value in
      [("dt", 0.0), ("d", math.nan), ("h_alpha", 1.0), ("h_beta", 0.0), ("c1_alpha", -0.1), ("c2_gamma", math.inf),
       ("saturate", "no"), ("saturate", 1), ("u_max", (1.0, -1.0)), ("u_max", (1.0,)), ("mass", -1.0),
       ("inertia", 0.0), ("beta_geometry", "square")]],
    *[(RewardConfig, {name: value}, name) for name, value in
      [("lattice", -1.0), ("collision", math.nan), ("effort", "1"), ("terminate_on_collision", "yes")]],
]


@pytest.mark.parametrize(("make", "kwargs", "field"), BAD, ids=[f"{m.__name__}-{k}" for m, k, _ in BAD])
def test_a_bad_value_is_refused_naming_its_field(make, kwargs, field):
    with pytest.raises(ValueError, match=field):
        make(**kwargs)


@pytest.mark.parametrize(("make", "args", "field"), [
    (BernoulliLossNetwork, ("0.3",), "loss probability p"), (BernoulliLossNetwork, (1.5,), "loss probability p"),
    (BernoulliLossNetwork, (math.nan,), "loss probability p"), (BernoulliLossNetwork, (0.1, -3.0), "comm_range"),
    (BurstyLossNetwork, (0.1, 2.0), "p_recover"), (BurstyLossNetwork, (None, 0.5), "p_bad"),
    (DelayedNetwork, (-1,), "delay"), (DelayedNetwork, (1.5,), "delay"), (DelayedNetwork, (2, 1), "max_delay"),
    (LossyDelayedNetwork, (0.2, -1), "delay"),
])
def test_a_bad_network_is_refused_naming_its_argument(make, args, field):
    with pytest.raises(ValueError, match=field):
        make(*args)


def test_good_values_pass_and_keep_their_type():
    assert NLDMPFConfig.from_paper("obstacles").weights.q_attr == 0.1
    assert OlfatiSaberConfig.from_paper().saturate is True
    assert BernoulliLossNetwork(np.float64(0.3)).p == 0.3 and DelayedNetwork(np.int64(2)).delay == 2
    assert SQPSettings(n_sqp=np.int64(3), tol=None).n_sqp == 3
    config = NLDMPFConfig(horizon=5.0, sqp=SQPSettings(n_sqp=10.0))  # whole floats become ints, stored so
    assert type(config.horizon) is int and type(config.sqp.n_sqp) is int
    assert CostWeights(input_weight=np.array([0.2, 0.1])).q_rep == 1.0
    assert real("x", np.float32(2.5), positive=True) == 2.5 and integer("k", 4.0, 0) == 4
    assert boolean("b", np.bool_(True)) is True and real_sequence("w", [1, 2]) == (1.0, 2.0)
