"""Every public constructor and config tried with hostile and valid values, one field at a time (issue 26, item 7).

The property, for each field of each constructor: construction either

* raises ``ValueError`` or ``TypeError`` whose message names the field (never another exception type, never a
  message that leaves the user guessing which argument was wrong), or
* succeeds, the value is one the field's documentation allows (:mod:`tests.reliability.fields`: an accepted NaN,
  negative, wrongly typed or out-of-range value is a silent wrong answer), and a short use works: the env reset and
  stepped twice with random actions, the policy acting on a small swarm, the network delivering, the training and
  distillation settings making their envs, the student acting; every output finite. The env alone may instead raise
  the ``FloatingPointError`` it documents for finite settings that overflow (dt = 1e300, noise 1e300, ...); a field
  whose validity depends on the env (a weight vector's length, a start box too small for the swarm) may be refused
  at use with a ``ValueError`` naming it.

Cases (hypothesis examples per run, N <= 8 robots): FlockingEnv 200 (35 fields), unknown env options 20,
BatchedFlockingEnv 60, RewardConfig 60, NLDMPFConfig 60, CostWeights 40, SQPSettings 40, OlfatiSaberConfig 100, the
networks 80, TrainConfig 150, DistillConfig 120, StudentSpec 50: 980 examples; plus 3 sizes too large to allocate
(one subprocess under a memory limit), 2 overflow messages (the setting named) and 2 checks of
the property itself: 987 cases.
"""

from __future__ import annotations

import math
import os
import string
import subprocess
import sys
import textwrap
from importlib import resources
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import flockenv
from flockenv.rewards import RewardConfig
from tests.reliability.fields import (
    SIZE_CAP,
    Field,
    boolean,
    choice,
    finite,
    integer,
    is_int,
    is_real,
    mapping,
    nonnegative,
    optional,
    positive,
    real_any,
    reals,
    unit,
    widths,
)

pytestmark = pytest.mark.filterwarnings("ignore")
SETTINGS = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.filter_too_much,
                                                        HealthCheck.data_too_large],
            "derandomize": os.environ.get("FLOCKENV_EXPLORE") is None, "database": None}
"""Every run draws the same examples (a suite that passes passes again); ``FLOCKENV_EXPLORE=1`` draws new ones
(with ``--hypothesis-seed``), to look for more."""


def attempt(f: Field, value: Any, make, use, allow_overflow: bool = False) -> str:
    """The property (module docstring) for ``make(value)`` then ``use(obj)``; what happened (a hypothesis event:
    ``--hypothesis-show-statistics`` shows the share of each)."""
    outcome = _attempt(f, value, make, use, allow_overflow)
    event(outcome)
    return outcome


def _attempt(f: Field, value: Any, make, use, allow_overflow: bool) -> str:
    try:
        obj = make(value)
    except (ValueError, TypeError) as err:
        assert f.named_in(str(err)), f"{f.name}={value!r}: {type(err).__name__} does not name the field: {err}"
        return "refused"
    assert f.ok(value), f"{f.name}={value!r} was accepted, which its documentation does not allow"
    try:
        use(obj)
    except FloatingPointError as err:
        assert allow_overflow and "overflow" in str(err), f"{f.name}={value!r}: {err}"
        return "overflow refused"
    except ValueError as err:
        if not (f.use_error and f.named_in(str(err))):
            raise
        return "refused at use"
    return "used"


def cases(fields: list[Field]) -> st.SearchStrategy:
    """A field and a value for it (valid or hostile)."""
    return st.sampled_from(fields).flatmap(lambda f: st.tuples(st.just(f), f.values()))


def all_finite(x: Any) -> bool:
    if isinstance(x, dict):
        return all(all_finite(v) for v in x.values())
    arr = np.asarray(x)
    return arr.dtype.kind not in "fc" or bool(np.all(np.isfinite(arr)))


ACTIONS = np.random.default_rng(0).uniform(-1.5, 1.5, (64, 2))
"""Random actions (outside the default box too: they saturate)."""


def step_env(env, steps: int = 2) -> None:
    obs, infos = env.reset(seed=0)
    assert all_finite(obs) and all_finite(env.state())
    for _ in range(steps):
        if not env.agents:
            break
        obs, rewards, terminations, truncations, infos = env.step(
            {a: ACTIONS[k % len(ACTIONS)] for k, a in enumerate(env.agents)})
        assert all_finite(obs) and all_finite(env.state()) and all(math.isfinite(r) for r in rewards.values())
        for info in infos.values():
            assert not any(isinstance(v, float) and math.isnan(v) for v in info.values()), info


# ------------------------------------------------------------------ FlockingEnv


def array_like(v: Any, shape: tuple[int, ...]) -> bool:
    """A real (not bool, not complex) finite array of ``shape``."""
    if isinstance(v, (str, bytes, dict)) or v is None:
        return False
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError):
        return False
    return arr.shape == shape and arr.dtype.kind in "iuf" and bool(np.all(np.isfinite(arr)))


def pair(v: Any) -> bool:
    return array_like(v, (2,))


def obstacle_rows(v: Any) -> bool:
    if v is None or (hasattr(v, "__len__") and not isinstance(v, (str, bytes, dict)) and len(v) == 0):
        return True
    if isinstance(v, (str, bytes, dict)):
        return False
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError):
        return False
    return arr.ndim == 2 and arr.shape[1] == 3 and arr.dtype.kind in "iuf" and bool(np.all(np.isfinite(arr))) \
        and bool(np.all(arr[:, 2] > 0))


N = 4
ENV_BASE = {"scenario": "obstacles", "n_agents": N, "initial_states": "random"}
START = np.column_stack([np.arange(N) * 5.0, np.zeros(N), np.zeros(N), np.ones(N), np.zeros(N)])
ENV_FIELDS = [
    optional(integer("n_agents", 1, 8, strict=True, cap=SIZE_CAP)),
    positive("dt", 0.01, 1.0),
    optional(integer("max_steps", 1, 10**6)),
    optional(integer("max_cycles", 1, 100)),
    Field("max_neighbours", st.none() | st.integers(0, 3), lambda v: v is None or (is_int(v) and 0 <= v <= 64)),
    Field("max_obstacles", st.none() | st.integers(0, 6), lambda v: v is None or (is_int(v) and 0 <= v <= 64)),
    nonnegative("position_noise", 0.5), nonnegative("state_noise", 0.5), nonnegative("actuator_noise", 0.5),
    nonnegative("transient_skip", 10.0),
    choice("obs_mode", ("flat", "local")),
    choice("infos", ("full", "verbose", "minimal")),
    choice("dynamics", ("unicycle", "double_integrator")),
    choice("neighbour_search", ("auto", "dense", "grid", "kdtree")),
    Field("dtype", st.sampled_from(["float32", "float64", np.float32, np.float64, np.dtype("float64")]),
          lambda v: (isinstance(v, str) and v in ("float32", "float64"))
          or (isinstance(v, (type, np.dtype)) and np.dtype(v).name in ("float32", "float64"))),
    Field("render_mode", st.sampled_from([None, "rgb_array"]), lambda v: v is None or v in ("human", "rgb_array")),
    positive("render_speed", 0.1, 10.0),
    boolean("record_trajectory"),
    Field("initial_states", st.sampled_from(["random", "auto", START, START.tolist()]),
          lambda v: (isinstance(v, str) and v in ("random", "auto")) or array_like(v, (N, 5))),
    Field("scenario", st.sampled_from(["obstacles", "free_flocking", flockenv.free_flocking()]),
          lambda v: isinstance(v, flockenv.Scenario) or (isinstance(v, str) and v in flockenv.SCENARIOS)),
    Field("reward", st.sampled_from([None, RewardConfig(), RewardConfig(lattice=0.5)]),
          lambda v: v is None or isinstance(v, RewardConfig)),
    positive("d", 0.5, 8.0), positive("r_c", 1.0, 30.0), positive("r_beta", 1.0, 20.0), positive("d_l", 0.5, 5.0),
    positive("epsilon", 0.1, 50.0, top=1e100), positive("mass", 0.1, 10.0), positive("inertia", 0.05, 5.0),
    positive("duration", 1.0, 300.0),
    nonnegative("d_beta", 10.0), nonnegative("init_speed", 2.0),
    Field("min_separation", st.floats(0.0, 3.0), lambda v: finite(v) and float(v) >= 0, use_error=True),
    reals("u_max", 2, 0.1, 5.0),
    Field("target", st.none() | st.tuples(st.floats(-100, 100), st.floats(-100, 100)),
          lambda v: v is None or pair(v)),
    Field("obstacles", st.sampled_from([(), None, ((10.0, 10.0, 1.0),), ((35, 35, 6), (60, 35, 3))]), obstacle_rows),
    Field("init_low", st.tuples(st.floats(-30, -15), st.floats(-30, -15)), pair, names=("init_low",)),
    Field("init_high", st.tuples(st.floats(15, 30), st.floats(15, 30)), pair, names=("init_high",)),
]


@settings(max_examples=200, **SETTINGS)
@given(case=cases(ENV_FIELDS))
def test_flocking_env_arguments(case):
    f, value = case
    attempt(f, value, lambda v: flockenv.parallel_env(**{**ENV_BASE, f.name: v}), step_env, allow_overflow=True)


ENV_ARGUMENTS = {f.name for f in ENV_FIELDS} | {"render_mode", "max_cycles", "neighbour_search"}


@settings(max_examples=20, **SETTINGS)
@given(name=st.text(string.ascii_letters + "_", min_size=1, max_size=12).filter(
    lambda s: s not in ENV_ARGUMENTS and s not in {f for f in flockenv.Scenario.__dataclass_fields__}))
def test_an_unknown_env_option_is_a_type_error_naming_it(name):
    with pytest.raises(TypeError, match=name):
        flockenv.parallel_env(**ENV_BASE, **{name: 1.0})


# ------------------------------------------------------------------ BatchedFlockingEnv


BATCHED_BASE = {"scenario": "free_flocking", "n_agents": 3, "initial_states": "random"}
BATCHED_FIELDS = [
    integer("n_envs", 1, 3, cap=SIZE_CAP),
    integer("block_rows", 1, 10**4),
    optional(integer("seed", 0, 2**40)),
    choice("infos", ("minimal", "full")),
    Field("render_mode", st.just(None), lambda v: v is None or v is False),
    optional(integer("n_agents", 1, 8, strict=True, cap=SIZE_CAP)),
    positive("dt", 0.01, 1.0),
    choice("obs_mode", ("flat", "local")),
    nonnegative("actuator_noise", 0.5),
    Field("max_neighbours", st.none() | st.integers(0, 3), lambda v: v is None or (is_int(v) and 0 <= v <= 64)),
]


def step_batched(venv) -> None:
    obs = venv.reset()
    assert all_finite(obs)
    rng = np.random.default_rng(0)
    for _ in range(2):
        obs, rewards, dones, infos = venv.step(venv.sample_actions(rng))
        assert all_finite(obs) and all_finite(rewards) and len(infos) == venv.num_envs


@settings(max_examples=60, **SETTINGS)
@given(case=cases(BATCHED_FIELDS))
def test_batched_env_arguments(case):
    pytest.importorskip("stable_baselines3")
    from flockenv.vector import BatchedFlockingEnv

    f, value = case
    attempt(f, value, lambda v: BatchedFlockingEnv(**{**BATCHED_BASE, f.name: v}), step_batched, allow_overflow=True)


# ------------------------------------------------------------------ RewardConfig


REWARD_FIELDS = [nonnegative(name, 5.0) for name in ("lattice", "isolation", "goal", "progress", "alignment",
                                                      "obstacle", "effort", "collision", "collision_radius")]
REWARD_FIELDS.append(boolean("terminate_on_collision"))


@settings(max_examples=60, **SETTINGS)
@given(case=cases(REWARD_FIELDS))
def test_reward_config(case):
    f, value = case
    attempt(f, value, lambda v: RewardConfig(**{f.name: v}),
            lambda r: step_env(flockenv.parallel_env(**ENV_BASE, reward=r)))


# ------------------------------------------------------------------ NLDMPF


def act_on_small_swarm(policy, n: int = 3) -> None:
    from policies.registry import make_env

    env = make_env(policy, "obstacles", n_agents=n, initial_states="random", max_steps=3)
    obs, _ = env.reset(seed=1)
    policy.reset(env)
    u_max = np.asarray(env.scenario.u_max)
    for _ in range(2):
        actions = policy.act(obs)
        assert set(actions) == set(env.agents)
        assert all(np.all(np.isfinite(a)) for a in actions.values()), actions
        assert all(np.all(np.abs(a) <= u_max * (1 + 1e-9)) for a in actions.values()), actions
        obs, rewards, *_ = env.step(actions)
        assert all_finite(obs) and all(math.isfinite(r) for r in rewards.values())


def nldmpf_fields() -> list[Field]:
    import numba

    from policies.base import STARTUPS
    from policies.ocp import CostWeights
    from policies.sqp import SQPSettings

    return [
        integer("horizon", 1, 3, maximum=1000, cap=SIZE_CAP),
        positive("epsilon", 0.5, 50.0, top=1e100),
        optional(Field("d", st.floats(1.0, 8.0), lambda v: finite(v) and float(v) > 0, use_error=True)),
        optional(positive("d_beta", 0.5, 10.0)), optional(positive("d_l", 0.5, 5.0)),
        Field("dt", st.sampled_from([None, 0.3]) | st.floats(0.05, 1.0), lambda v: v is None or (finite(v) and v > 0)),
        integer("max_plan_age", 0, 5, maximum=10**9),
        choice("startup", STARTUPS),
        choice("qp_solver", ("clarabel", "batched")),
        integer("workers", 1, 2, maximum=numba.config.NUMBA_NUM_THREADS),
        Field("weights", st.sampled_from([CostWeights(), CostWeights(q_attr=0.1)]),
              lambda v: isinstance(v, CostWeights)),
        Field("sqp", st.sampled_from([SQPSettings(), SQPSettings(n_sqp=2)]), lambda v: isinstance(v, SQPSettings)),
    ]


@settings(max_examples=60, **SETTINGS)
@given(data=st.data())
def test_nldmpf_config(data):
    from policies.nldmpf import NLDMPF, NLDMPFConfig

    f, value = data.draw(cases(nldmpf_fields()))
    attempt(f, value, lambda v: NLDMPF(NLDMPFConfig(**{"horizon": 2, "qp_solver": "batched", f.name: v})),
            act_on_small_swarm, allow_overflow=True)


WEIGHT_FIELDS = [positive(name, 0.01, 10.0) for name in ("q_rep", "q_attr", "q_obs")] + [
    reals("input_weight", None, 0.01, 1.0, use_error=True),
    reals("align_weight", None, 0.0, 0.1, positive_only=False, use_error=True),
    reals("ref_weight", None, 0.0, 0.2, positive_only=False, use_error=True),
]


@settings(max_examples=40, **SETTINGS)
@given(case=cases(WEIGHT_FIELDS))
def test_cost_weights(case):
    from policies.nldmpf import NLDMPF, NLDMPFConfig
    from policies.ocp import CostWeights

    f, value = case
    attempt(f, value, lambda v: NLDMPF(NLDMPFConfig(horizon=2, qp_solver="batched",
                                                    weights=CostWeights(**{f.name: v}))), act_on_small_swarm)


SQP_FIELDS = [
    integer("n_sqp", 1, 3, cap=20), optional(positive("tol", 1e-8, 1e-2)), boolean("line_search"),
    unit("armijo_eta", open_low=True, open_high=True), unit("backtrack", open_low=True, open_high=True),
    integer("max_backtracks", 0, 12, cap=50), choice("hessian", ("cost", "lagrangian", "bfgs")),
    choice("bfgs_update", ("damped", "halving")), choice("merit", ("l1", "powell")),
    choice("derivatives", ("exact", "forward")), choice("slack_start", ("minimal", "zero")),
]


@settings(max_examples=40, **SETTINGS)
@given(case=cases(SQP_FIELDS))
def test_sqp_settings(case):
    from policies.nldmpf import NLDMPF, NLDMPFConfig
    from policies.sqp import SQPSettings

    f, value = case
    attempt(f, value, lambda v: NLDMPF(NLDMPFConfig(horizon=2, qp_solver="clarabel", sqp=SQPSettings(**{f.name: v}))),
            act_on_small_swarm)


# ------------------------------------------------------------------ Olfati-Saber


OS_FIELDS = [
    positive("dt", 0.01, 0.1), positive("epsilon_sigma", 0.01, 1.0),
    unit("h_alpha", open_low=True, open_high=True), unit("h_beta", open_low=True, open_high=True),
    positive("phi_a", 0.5, 3.0), positive("phi_b", 2.0, 5.0),
    *[nonnegative(name, 2.0) for name in ("c1_alpha", "c2_alpha", "c1_beta", "c2_beta", "c1_gamma", "c2_gamma")],
    positive("d", 1.0, 8.0), positive("r_c", 7.5, 20.0), positive("d_beta", 1.0, 10.0),
    positive("handle_length", 0.1, 1.0), boolean("saturate"),
    optional(reals("u_max", 2, 0.1, 5.0)), optional(positive("mass", 0.1, 10.0)),
    optional(positive("inertia", 0.05, 5.0)), choice("beta_geometry", ("circle", "tangent")),
    choice("startup", ("algorithm", "original")),
]


@settings(max_examples=100, **SETTINGS)
@given(case=cases(OS_FIELDS))
def test_olfati_saber_config(case):
    from policies.olfati_saber import OlfatiSaber, OlfatiSaberConfig

    f, value = case
    attempt(f, value, lambda v: OlfatiSaber(OlfatiSaberConfig(**{f.name: v})), act_on_small_swarm,
            allow_overflow=True)


# ------------------------------------------------------------------ networks


def network_cases() -> list[tuple[str, Any, Field]]:
    from policies import network as nw

    comm = optional(positive("comm_range", 1.0, 20.0))
    delay = integer("delay", 0, 3, maximum=10**9)
    return [
        ("ideal", nw.IdealNetwork, comm),
        ("bernoulli p", nw.BernoulliLossNetwork, unit("loss probability p")),
        ("bernoulli range", lambda v: nw.BernoulliLossNetwork(0.1, v), comm),
        *[(f"bursty {name}", lambda v, name=name: nw.BurstyLossNetwork(**{"p_bad": 0.1, "p_recover": 0.5, name: v}),
           unit(name)) for name in ("p_bad", "p_recover", "loss_good", "loss_bad")],
        ("delayed", nw.DelayedNetwork, delay),
        ("delayed max", lambda v: nw.DelayedNetwork(1, v), optional(integer("max_delay", 1, 5, maximum=10**9))),
        ("lossy delayed p", lambda v: nw.LossyDelayedNetwork(v, 1), unit("loss probability p")),
        ("lossy delayed delay", lambda v: nw.LossyDelayedNetwork(0.2, v), delay),
    ]


def deliver(network) -> None:
    network.reset(8.4, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for step in range(4):
        receivers, senders, sent = network.deliver(np.arange(5), rng.uniform(0, 12, (5, 2)), step)
        assert len(receivers) == len(senders) == len(sent)
        assert np.all((0 <= receivers) & (receivers < 5)) and np.all((0 <= senders) & (senders < 5))
        assert np.all(sent <= step) and np.all(receivers != senders)
    assert 0 <= network.lost <= network.sent


@settings(max_examples=80, **SETTINGS)
@given(data=st.data())
def test_networks(data):
    _, make, f = data.draw(st.sampled_from(network_cases()))
    attempt(f, data.draw(f.values()), make, deliver)


# ------------------------------------------------------------------ TrainConfig


STUDENT = str(resources.files("policies").joinpath("data", "distilled_free_flocking.npz"))


def train_fields() -> list[Field]:
    counts = [("total_timesteps", 1), ("seed", 0), ("n_steps", 1), ("batch_size", 1), ("n_epochs", 1),
              ("buffer_size", 1), ("learning_starts", 0), ("gradient_steps", 1), ("eval_freq", 0),
              ("eval_episodes", 1), ("checkpoint_freq", 0), ("final_eval_episodes", 0), ("torch_threads", 1),
              ("verbose", 0), ("critic_warmup", 0)]
    return [
        choice("scenario", tuple(flockenv.SCENARIOS)), choice("algo", ("ppo", "sac")),
        *[integer(name, minimum, minimum + 100) for name, minimum in counts],
        integer("n_envs", 1, 4), optional(integer("n_agents", 2, 6)),
        choice("initial_states", ("random", "paper"), valid=["random"]),
        optional(integer("episode_steps", 1, 100)), optional(positive("dt", 0.05, 1.0)),
        choice("dynamics", ("unicycle", "double_integrator")),
        Field("max_neighbours", st.integers(0, 6), lambda v: is_int(v) and 0 <= v <= 64),
        Field("max_obstacles", st.integers(0, 4), lambda v: is_int(v) and 0 <= v <= 64),
        mapping("scenario_options", [{}, {"d": 5.0}, {"init_high": [12, 12]}]),
        mapping("reward", [{}, {"lattice": 0.5}, {"terminate_on_collision": True}]),
        *[boolean(name) for name in ("normalize_obs", "normalize_reward", "curriculum", "tensorboard", "progress")],
        Field("curriculum_agents", st.sampled_from([[], [2]]),
              lambda v: isinstance(v, (list, tuple)) and all(is_int(n) and n >= 1 for n in v)),
        unit("curriculum_fraction", open_low=True, open_high=True),
        positive("learning_rate", 1e-5, 1e-2), choice("lr_schedule", ("constant", "linear")),
        unit("gamma", open_low=True), unit("gae_lambda"), positive("clip_range", 0.05, 0.5),
        nonnegative("ent_coef", 0.1), real_any("log_std_init", -20.0, 20.0), widths("net_arch"),
        Field("name", st.none() | st.text(string.ascii_letters, min_size=1, max_size=5),
              lambda v: v is None or (isinstance(v, str) and v != "")),
        Field("init_student", st.sampled_from([None, STUDENT]), lambda v: v is None or v == STUDENT),
        boolean("shield"),  # a penalty on the shield's correction needs the shield (off here: only 0 is valid)
        Field("shield_penalty", st.sampled_from([0, 0.0]), lambda v: finite(v) and float(v) == 0),
    ]


def make_train_envs(cfg) -> None:
    from flockenv.vector import BatchedFlockingEnv

    for n, copies, _ in cfg.stages():
        if n * copies > 64:
            continue
        venv = BatchedFlockingEnv(n_envs=copies, **cfg.env_kwargs(n))
        assert all_finite(venv.reset())
        obs, rewards, *_ = venv.step(venv.sample_actions(np.random.default_rng(0)))
        assert all_finite(obs) and all_finite(rewards)
        venv.close()


@settings(max_examples=150, **SETTINGS)
@given(data=st.data())
def test_train_config(data):
    pytest.importorskip("stable_baselines3")
    from policies.learning.rl import TrainConfig

    f, value = data.draw(cases(train_fields()))
    attempt(f, value, lambda v: TrainConfig(**{"n_agents": 3, f.name: v}), make_train_envs, allow_overflow=True)


# ------------------------------------------------------------------ DistillConfig and StudentSpec


def actor_size(obs_dim: int, arch: tuple[int, ...]) -> int:
    layers = (obs_dim, *arch, 2)
    return sum((a + 1) * b for a, b in zip(layers, layers[1:], strict=False))


def small_actor(obs_dim: Any, arch: Any) -> bool:
    return actor_size(int(obs_dim), tuple(int(w) for w in arch)) <= 10**8


def distill_fields() -> list[Field]:
    from policies.learning.distillation import SAFETY_LOSSES, TARGETS

    def agents_ok(v: Any) -> bool:
        return not isinstance(v, (str, bytes, dict)) and hasattr(v, "__len__") and len(v) == 2 \
            and all(is_int(n) for n in v) and 2 <= v[0] <= v[1] <= 10**6

    def slots_ok(name: str):
        def ok(v: Any) -> bool:
            k, ko = (v, 2) if name == "max_neighbours" else (6, v)
            return is_int(v) and v >= 0 and small_actor(2 + 6 * k + 4 * ko + 4, (256, 256))
        return ok

    return [
        choice("scenario", tuple(flockenv.SCENARIOS)),
        integer("rounds", 1, 5, maximum=10**6), integer("episodes", 1, 5, maximum=10**6),
        integer("short_episodes", 0, 3, maximum=10**6), optional(positive("duration", 1.0, 300.0)),
        positive("short_duration", 1.0, 50.0),
        Field("agents", st.integers(2, 5).flatmap(lambda lo: st.tuples(st.just(lo), st.integers(lo, 8))), agents_ok,
              names=("agents",)),
        Field("min_separation", st.floats(0.0, 3.0), lambda v: finite(v) and v >= 0, use_error=True),
        nonnegative("obstacle_jitter", 5.0), nonnegative("start_clearance", 2.0), unit("beta0"), unit("beta_decay"),
        choice("target", TARGETS), choice("safety_loss", SAFETY_LOSSES), choice("activation", ("tanh", "relu")),
        Field("net_arch", st.lists(st.integers(1, 64), min_size=1, max_size=3),
              lambda v: widths("w").ok(v) and small_actor(50, v)),
        *[integer(name, minimum, minimum + 50) for name, minimum in
          (("gradient_steps", 1), ("batch_size", 1), ("safety_steps", 0), ("safety_horizon", 1), ("seed", 0),
           ("torch_threads", 1))],
        Field("max_neighbours", st.integers(0, 8), slots_ok("max_neighbours")),
        Field("max_obstacles", st.integers(0, 4), slots_ok("max_obstacles")),
        positive("learning_rate", 1e-5, 1e-2),
        Field("validation", st.floats(0.01, 0.49), lambda v: finite(v) and 0 < v < 0.5),
        *[nonnegative(name, 10.0) for name in ("safety_weight", "safety_radius", "safety_obstacle_radius",
                                               "safety_learning_rate")],
        mapping("extra_scenario", [{}, {"d": 6.5}]),
        mapping("nldmpf", [{}, {"qp_solver": "batched"}]),
    ]


def make_episode_envs(cfg) -> None:
    for episode in cfg.episode_settings(0)[:2] + cfg.episode_settings(1)[:1]:
        options = episode["scenario_options"]
        if options.get("n_agents", 20) > 50:
            continue
        env = flockenv.parallel_env(scenario=episode["scenario"], initial_states=episode["initial_states"],
                                    obs_mode="local", **options)
        step_env(env, steps=1)


@settings(max_examples=120, **SETTINGS)
@given(data=st.data())
def test_distill_config(data):
    pytest.importorskip("stable_baselines3")
    from policies.learning.distillation import DistillConfig

    f, value = data.draw(cases(distill_fields()))
    attempt(f, value, lambda v: DistillConfig(**{"agents": (2, 6), f.name: v}), make_episode_envs)


STUDENT_FIELDS = [
    Field("obs_dim", st.integers(1, 60), lambda v: is_int(v) and v >= 1 and small_actor(v, (256, 256))),
    reals("action_high", 2, 0.1, 5.0),
    Field("net_arch", st.lists(st.integers(1, 32), min_size=1, max_size=3),
          lambda v: widths("w").ok(v) and small_actor(10, v)),
    choice("activation", ("tanh", "relu")),
    real_any("log_std_init", -20.0, 20.0),
]


def act_student(spec) -> None:
    import torch

    from policies.student import make_student

    policy = make_student(spec)
    with torch.no_grad():
        actions, values, log_prob = policy(torch.zeros(2, spec.obs_dim))
    assert actions.shape == (2, 2) and bool(torch.all(torch.isfinite(actions)))
    assert bool(torch.all(torch.isfinite(log_prob)))


@settings(max_examples=50, **SETTINGS)
@given(case=cases(STUDENT_FIELDS))
def test_student_spec(case):
    pytest.importorskip("stable_baselines3")
    from policies.student import StudentSpec

    f, value = case
    attempt(f, value, lambda v: StudentSpec(**{"obs_dim": 10, f.name: v}), act_student)


def test_the_field_contracts_accept_the_defaults():
    """The battery's contracts (``ok``) accept every default, so that an accepted hostile value is a real finding."""
    from policies.nldmpf import NLDMPFConfig
    from policies.ocp import CostWeights
    from policies.olfati_saber import OlfatiSaberConfig
    from policies.sqp import SQPSettings

    for fields, default in ((REWARD_FIELDS, RewardConfig()), (WEIGHT_FIELDS, CostWeights()),
                            (SQP_FIELDS, SQPSettings()), (OS_FIELDS, OlfatiSaberConfig()),
                            (nldmpf_fields(), NLDMPFConfig())):
        for f in fields:
            assert f.ok(getattr(default, f.name)), (type(default).__name__, f.name)
    assert not any(f.ok(math.nan) for f in ENV_FIELDS if f.name != "initial_states")
    assert all(is_real(v) for v in (1, 2.5, np.float32(1))) and not is_real(True)


# ------------------------------------------------------------------ sizes that cannot fit, overflow messages

LIMITED = textwrap.dedent("""
    import resource
    resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30))  # a guard that fails cannot take the machine
    import flockenv
    from flockenv.vector import BatchedFlockingEnv
    for make in (lambda: flockenv.parallel_env(scenario="free_flocking", n_agents=10**12, initial_states="random"),
                 lambda: BatchedFlockingEnv(n_envs=10**12, scenario="free_flocking", n_agents=3,
                                            initial_states="random"),
                 lambda: BatchedFlockingEnv(n_envs=10**5, scenario="free_flocking", n_agents=10**5,
                                            initial_states="random")):
        try:
            make().reset()
            print("accepted")
        except BaseException as err:
            print(type(err).__name__, str(err).splitlines()[0])
""")


def test_a_size_that_cannot_fit_is_refused_up_front():
    """n_agents or n_envs far beyond the memory: a ValueError naming them before anything is allocated (it was a
    MemoryError deep in an allocation)."""
    pytest.importorskip("stable_baselines3")
    result = subprocess.run([sys.executable, "-c", LIMITED], capture_output=True, text=True, timeout=120)
    lines = result.stdout.splitlines()
    assert len(lines) == 3, result.stdout + result.stderr
    for line, name in zip(lines, ("n_agents", "n_envs", "n_envs"), strict=True):
        assert line.startswith("ValueError") and name in line, line


@pytest.mark.parametrize(("options", "name"), [({"d": 1e-300}, r"\bd\b"), ({"u_max": (1e300, 1e300)}, "u_max")])
def test_an_overflow_names_the_setting_that_caused_it(options, name):
    import re

    try:
        env = flockenv.parallel_env(**{**ENV_BASE, **options})
        env.reset(seed=0)
        for _ in range(3):
            env.step({a: np.full(2, 1e300) for a in env.agents})
    except (ValueError, FloatingPointError) as err:
        assert re.search(name, str(err)), str(err)
    else:
        pytest.fail("no error")


def test_the_property_catches_a_silent_acceptance_a_stray_exception_and_a_nameless_message():
    """The battery's own check: each kind of failure it exists to find fails :func:`attempt`."""
    f = positive("gain")

    def silent(v):
        return v

    def stray(v):
        raise KeyError(v)

    def nameless(v):
        raise ValueError("bad value")

    for make in (silent, stray, nameless):
        with pytest.raises((AssertionError, KeyError)):
            _attempt(f, math.nan, make, lambda obj: None, False)
    assert _attempt(f, 2.0, silent, lambda obj: None, False) == "used"
    with pytest.raises(ValueError):  # an error at use that names nothing
        _attempt(f, 2.0, silent, nameless, False)
