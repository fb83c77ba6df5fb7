"""What RL clients need of the env (issue 13): PettingZoo's checks over swarm sizes, scenarios, observation modes
and dynamics; numeric infos with a fixed key set; float32 spaces; no zero-size spaces; rejected settings."""

import math
import warnings

import numpy as np
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test, seed_test

import flockenv
from flockenv import metrics
from flockenv.env import INFO_KEYS, SUMMARY_INFO_KEYS

SIZES = (1, 2, 8, 50)
MATRIX = [(n, scenario, obs_mode, dynamics) for n in SIZES for scenario in ("free_flocking", "obstacles")
          for obs_mode in ("flat", "local") for dynamics in ("unicycle", "double_integrator")]
MATRIX_IDS = [f"N{n}-{s}-{o}-{d}" for n, s, o, d in MATRIX]
SHORT = 8

pytestmark = pytest.mark.filterwarnings("ignore:Environment's (minimum|maximum) state space value:UserWarning",
                                        "ignore:reset option 'options' is unknown:UserWarning")


def make(n, scenario, obs_mode, dynamics, **kwargs):
    kwargs.setdefault("max_steps", SHORT)
    return flockenv.parallel_env(scenario=scenario, n_agents=n, obs_mode=obs_mode, dynamics=dynamics,
                                 initial_states="random", **kwargs)


class Module:
    """A module-like object for PettingZoo's ``max_cycles_test`` (it calls ``mod.parallel_env`` and ``mod.env``)."""

    def __init__(self, **kwargs):
        self.kwargs = kwargs

    def parallel_env(self, **kwargs):
        return flockenv.parallel_env(**self.kwargs, **kwargs)

    def env(self, **kwargs):
        return flockenv.env(**self.kwargs, **kwargs)


@pytest.mark.parametrize("n, scenario, obs_mode, dynamics", MATRIX, ids=MATRIX_IDS)
def test_pettingzoo_checks(n, scenario, obs_mode, dynamics):
    parallel_api_test(make(n, scenario, obs_mode, dynamics), num_cycles=2 * SHORT)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "Live agent was not given ..." warnings, no NaN in the infos
        parallel_seed_test(lambda: make(n, scenario, obs_mode, dynamics), num_cycles=2 * SHORT)
    max_cycles_test(Module(scenario=scenario, n_agents=n, obs_mode=obs_mode, dynamics=dynamics,
                           initial_states="random"))


@pytest.mark.parametrize("n, scenario, obs_mode, dynamics", MATRIX[::5], ids=MATRIX_IDS[::5])
@pytest.mark.filterwarnings("ignore:render_mode='human' needs a display")
def test_aec_checks(n, scenario, obs_mode, dynamics):
    kwargs = dict(scenario=scenario, n_agents=n, obs_mode=obs_mode, dynamics=dynamics, initial_states="random",
                  max_steps=SHORT)
    api_test(flockenv.env(**kwargs), num_cycles=2 * SHORT)
    seed_test(lambda: flockenv.env(**kwargs), num_cycles=2 * SHORT)
    render_test(lambda render_mode=None: flockenv.env(render_mode=render_mode, **kwargs))


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("infos", ["full", "verbose"])
def test_infos_are_numbers_with_one_key_set_at_every_step(n, infos):
    env = flockenv.parallel_env(scenario="obstacles", n_agents=n, initial_states="random", max_steps=4, infos=infos)
    _, reset_infos = env.reset(seed=1)
    keys = set(INFO_KEYS) | ({"neighbours"} if infos == "verbose" else set())
    seen = [reset_infos]
    rng = np.random.default_rng(0)
    while env.agents:
        seen.append(env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})[4])
    for step_infos in seen:
        assert set(step_infos) == set(env.possible_agents)
        for info in step_infos.values():
            assert set(info) == keys
            for key in INFO_KEYS:
                assert isinstance(info[key], (bool, int, float)) and not math.isnan(info[key]), key
    if n == 1:  # no edge at all: J_q, d_a inf (documented), never NaN
        assert seen[-1]["robot_0"]["J_q"] == math.inf and seen[-1]["robot_0"]["d_a"] == math.inf
    assert "episode" not in seen[-1]["robot_0"]  # SB3's Monitor / gymnasium's RecordEpisodeStatistics key


@pytest.mark.parametrize("scenario", ["free_flocking", "obstacles"])
def test_online_summary_equals_the_trajectory_summary(scenario):
    env = flockenv.parallel_env(scenario=scenario, initial_states="random", max_steps=60, dt=0.3)
    _, _ = env.reset(seed=2)
    rng = np.random.default_rng(3)
    while env.agents:
        _, _, _, _, infos = env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
    t, states, actions = env.trajectory()
    sc = env.scenario
    offline = metrics.episode_summary(t, states, actions, d=sc.d, r_c=sc.r_c, obstacles=sc.obstacle_array,
                                      r_beta=sc.r_beta, transient_skip=env.transient_skip).as_dict()
    online = env.episode_summary().as_dict()
    assert online.keys() == offline.keys()
    for key, value in offline.items():
        assert online[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
        if key in metrics.SUMMARY_FIELDS:
            assert infos["robot_0"][f"summary_{key}"] == online[key]
    assert online["collisions"] > 0  # random starts 2 m apart collide at random inputs: the counts are exercised
    # without the log: the same summary, and trajectory() says why it cannot answer
    lean = flockenv.parallel_env(scenario=scenario, initial_states="random", max_steps=60, record_trajectory=False)
    lean.reset(seed=2)
    rng = np.random.default_rng(3)
    while lean.agents:
        lean.step({a: rng.uniform(-1, 1, 2) for a in lean.agents})
    assert lean.episode_summary() == env.episode_summary()
    assert len(lean._states_log) == 1
    with pytest.raises(RuntimeError, match="record_trajectory"):
        lean.trajectory()


def test_float32_by_default_float64_on_request():
    flat = flockenv.parallel_env(scenario="obstacles")
    obs, _ = flat.reset(seed=0)
    assert flat.state_space.dtype == flat.state().dtype == np.float32
    assert flat.observation_space("robot_0").dtype == obs["robot_0"].dtype == np.float32
    local = flockenv.parallel_env(scenario="obstacles", obs_mode="local")
    obs, _ = local.reset(seed=0)
    for key, space in local.observation_space("robot_0").spaces.items():
        assert obs["robot_0"][key].dtype == space.dtype, key
        if space.dtype.kind == "f":
            assert space.dtype == np.float32, key
    wide = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64")
    obs, _ = wide.reset(seed=0)
    assert obs["robot_0"]["state"].dtype == wide.state().dtype == np.float64
    np.testing.assert_array_equal(obs["robot_0"]["state"], wide.states[0])
    assert flockenv.parallel_env(dtype=np.float64).dtype == np.float64
    for bad in ("float16", "int32", 3, None):
        with pytest.raises(ValueError, match="dtype"):
            flockenv.parallel_env(dtype=bad)


def test_controllers_warn_on_float32_observations():
    from policies.olfati_saber import OlfatiSaber

    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dt=0.02)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="float64"):
        OlfatiSaber.from_paper().reset(env)


@pytest.mark.parametrize("n, scenario", [(1, "obstacles"), (2, "free_flocking"), (10, "free_flocking")])
def test_no_zero_size_space(n, scenario):
    env = flockenv.parallel_env(scenario=scenario, n_agents=n, obs_mode="local", initial_states="random")
    obs, _ = env.reset(seed=0)
    space = env.observation_space("robot_0")
    for key, sub in space.spaces.items():
        assert np.prod(sub.shape) > 0, key
    assert space.contains(obs["robot_0"])
    if scenario == "free_flocking":  # one masked beta slot: nothing to sense
        assert obs["robot_0"]["beta_mask"].tolist() == [0] and not obs["robot_0"]["beta_points"].any()
    if n == 1:
        assert obs["robot_0"]["neighbour_mask"].tolist() == [0] and obs["robot_0"]["neighbour_ids"].tolist() == [-1]
    with pytest.raises(ValueError, match="max_obstacles"):
        flockenv.parallel_env(scenario=scenario, obs_mode="local", max_obstacles=0)


def test_accepted_forms_of_settings():
    env = flockenv.parallel_env(scenario="obstacles", obstacles=np.array([[35.0, 35.0, 6.0]]),
                                target=np.array([85, 85]), u_max=np.array([2.0, 1.0]), max_steps=10.0,
                                n_agents=np.int64(5), dt=np.float32(0.25), render_speed=np.float32(2.0))
    assert env.n_obstacles == 1 and env.max_steps == 10 and env.scenario.n_agents == 5
    assert env.scenario.u_max == (2.0, 1.0) and env.scenario.target == (85.0, 85.0)
    assert flockenv.parallel_env(scenario="obstacles", obstacles=None).n_obstacles == 0


def test_running_summary_resets_whole_swarms():
    summary = metrics.RunningSummary(4, 3, 0.3, 5.0, 8.4)
    summary.u_sq_sum[:] = 1.0
    summary.reset(slice(2, 4))
    np.testing.assert_array_equal(summary.u_sq_sum, [1.0] * 6 + [0.0] * 6)
    summary.reset(np.array([0]))
    np.testing.assert_array_equal(summary.u_sq_sum, [0.0] * 3 + [1.0] * 3 + [0.0] * 6)


def test_spaces_dicts_and_max_cycles_alias():
    env = flockenv.parallel_env(scenario="free_flocking", max_cycles=7)
    assert env.max_steps == 7
    assert set(env.observation_spaces) == set(env.action_spaces) == set(env.possible_agents)
    assert env.observation_spaces["robot_3"] is env.observation_space("robot_3")
    assert env.action_spaces["robot_3"] is env.action_space("robot_3")
    assert flockenv.parallel_env(max_cycles=5, max_steps=5).max_steps == 5
    with pytest.raises(ValueError, match="max_cycles"):
        flockenv.parallel_env(max_cycles=5, max_steps=6)


BAD_SETTINGS = [
    (dict(obstacles=[(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)]), "obstacles"),  # three pairs, not one obstacle
    (dict(obstacles=[1.0, 2.0, 3.0]), "obstacles"),
    (dict(obstacles=[(1.0, 2.0, -1.0)]), "obstacles"),
    (dict(n_agents=3.0), "n_agents"),
    (dict(n_agents=True), "n_agents"),
    (dict(n_agents=0), "n_agents"),
    (dict(dt="0.3"), "dt"),
    (dict(u_max="1"), "u_max"),
    (dict(u_max=1.0), "u_max"),
    (dict(u_max=(1.0, -1.0)), "u_max"),
    (dict(transient_skip=float("nan")), "transient_skip"),
    (dict(transient_skip=-1.0), "transient_skip"),
    (dict(max_steps=10.5), "max_steps"),
    (dict(max_steps=True), "max_steps"),
    (dict(max_steps=0), "max_steps"),
    (dict(init_low=(10.0, 0.0), init_high=(5.0, 5.0)), "init_low"),
    (dict(init_low=(0.0,)), "init_low"),
    (dict(max_neighbours=2.5), "max_neighbours"),
    (dict(position_noise="a"), "position_noise"),
    (dict(reward={"goal": 1.0}), "reward"),
    (dict(record_trajectory="yes"), "record_trajectory"),
    (dict(obstacles=[["35", "35", "6"]]), "obstacles"),
    (dict(target=5.0), "target"),
    (dict(d_beta=float("inf")), "d_beta"),
    (dict(render_speed=True), "render_speed"),
    (dict(max_cycles=0), "max_cycles"),
]


@pytest.mark.parametrize("kwargs, field", BAD_SETTINGS, ids=[f"{f}-{i}" for i, (_, f) in enumerate(BAD_SETTINGS)])
def test_bad_setting_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        flockenv.parallel_env(scenario="obstacles", **kwargs)


def test_bad_reset_arguments():
    env = flockenv.parallel_env(scenario="free_flocking", initial_states="random")
    for seed in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="seed"):
            env.reset(seed=seed)
    env.reset(seed=np.int64(3))
    with pytest.raises(ValueError, match="did you mean 'initial_states'"):
        env.reset(options={"initial_state": "paper"})
    with pytest.warns(UserWarning, match="unknown and ignored"):
        env.reset(options={"colour": "red"})
    with pytest.raises(ValueError, match="options"):
        env.reset(options=[("initial_states", "random")])


def test_records_before_reset_raise():
    env = flockenv.parallel_env(scenario="free_flocking")
    for method in (env.trajectory, env.episode_summary, env.swarm_metrics):
        with pytest.raises(RuntimeError, match="reset"):
            method()


@pytest.mark.parametrize("action", [None, np.array([1j, 0.0]), [1 + 0j, 0.0], "ab", [None, 0.0], {"F": 1.0}])
def test_non_numeric_actions_name_the_agent(action):
    env = flockenv.parallel_env(scenario="obstacles", max_steps=5)
    env.reset(seed=0)
    actions = {a: np.zeros(2) for a in env.agents}
    actions["robot_6"] = action
    with pytest.raises(ValueError, match="robot_6"):
        env.step(actions)


def test_aec_bad_action_raises_at_that_agents_step():
    env = flockenv.env(scenario="free_flocking", max_steps=3)
    env.reset(seed=0)
    env.step(np.zeros(2))  # robot_0 acts
    assert env.agent_selection == "robot_1"
    with pytest.raises(ValueError, match="robot_1.*finite"):
        env.step(np.array([np.nan, 0.0]))  # not deferred to the last agent of the cycle
    with pytest.raises(ValueError, match="robot_1.*shape"):
        env.step(np.zeros(3))


def test_layout_warnings():
    with pytest.warns(UserWarning, match="target .* inside obstacle"):
        flockenv.parallel_env(scenario="obstacles", target=(35.0, 36.0))
    x0 = flockenv.scenarios.paper_initial_states(flockenv.obstacles())
    x0[4, :2] = (35.0, 35.0)  # in the centre of obstacle 0
    env = flockenv.parallel_env(scenario="obstacles", initial_states=x0)
    with pytest.warns(UserWarning, match="inside an obstacle"):
        env.reset()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flockenv.parallel_env(scenario="obstacles").reset(seed=0)  # the paper's layout: no warning
    assert SUMMARY_INFO_KEYS[0] == "summary_d_a_final"
