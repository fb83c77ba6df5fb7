"""The PettingZoo ParallelEnv: API conformance, bad input, episode semantics, observations."""

import math
import pickle
import warnings

import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test, state_test
from pettingzoo.utils import parallel_to_aec

import flockenv
from flockenv import metrics
from flockenv.dynamics import DoubleIntegrator, Unicycle
from flockenv.env import REWARD_INFO_KEYS, SUMMARY_INFO_KEYS
from flockenv.rewards import RewardConfig

# one table for every PettingZoo check: both scenarios x both observation modes
CASES = [(scenario, obs_mode) for scenario in ("free_flocking", "obstacles") for obs_mode in ("flat", "local")]
CASE_IDS = [f"{s}-{o}" for s, o in CASES]
SHORT = 20  # max_steps of the API checks: 6 s, past the 5 s transient_skip of the episode summary

# PettingZoo warns about unbounded state spaces; the state (positions, speeds) is unbounded by design
pytestmark = pytest.mark.filterwarnings("ignore:Environment's (minimum|maximum) state space value:UserWarning")


def zero_actions(env):
    return {a: np.zeros(2, dtype=np.float32) for a in env.agents}


def random_actions(env, rng):
    return {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in env.agents}


# ---------------------------------------------------------------- PettingZoo conformance


@pytest.mark.parametrize("scenario, obs_mode", CASES, ids=CASE_IDS)
def test_parallel_api(scenario, obs_mode):
    env = flockenv.parallel_env(scenario=scenario, obs_mode=obs_mode, max_steps=SHORT)
    parallel_api_test(env, num_cycles=2 * SHORT)


@pytest.mark.parametrize("scenario, obs_mode", CASES, ids=CASE_IDS)
def test_parallel_seed(scenario, obs_mode):
    def env_fn():
        return flockenv.parallel_env(scenario=scenario, obs_mode=obs_mode, max_steps=SHORT, initial_states="random")

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. no "Live agent was not given ..." warnings
        parallel_seed_test(env_fn, num_cycles=2 * SHORT)


@pytest.mark.parametrize("scenario, obs_mode", CASES, ids=CASE_IDS)
@pytest.mark.filterwarnings("ignore:render_mode='human' needs a display")  # headless: test_animation checks it
def test_render(scenario, obs_mode):
    def env_fn(render_mode=None):
        return parallel_to_aec(flockenv.parallel_env(scenario=scenario, obs_mode=obs_mode, max_steps=SHORT,
                                                     render_mode=render_mode))

    render_test(env_fn)


@pytest.mark.parametrize("scenario, obs_mode", CASES, ids=CASE_IDS)
def test_state(scenario, obs_mode):
    kwargs = dict(scenario=scenario, obs_mode=obs_mode, max_steps=SHORT)
    state_test(flockenv.raw_env(**kwargs), flockenv.parallel_env(**kwargs), num_cycles=SHORT + 2)


def test_registered_with_pettingzoo():
    par = pettingzoo.make("parallel", "flockenv/flocking-v0", scenario="free_flocking", max_steps=3)
    assert isinstance(par, flockenv.FlockingEnv)
    obs, _ = par.reset(seed=0)
    assert set(obs) == set(par.possible_agents)
    aec = pettingzoo.make("aec", "flockenv/flocking-v0", scenario="free_flocking", max_steps=3)
    assert isinstance(aec, pettingzoo.AECEnv)


def test_aec_env_runs_to_truncation():
    env = flockenv.env(scenario="free_flocking", max_steps=2)
    env.reset(seed=0)
    steps = 0
    for agent in env.agent_iter():
        _, _, terminated, truncated, info = env.last()
        env.step(None if terminated or truncated else env.action_space(agent).sample())
        steps += 1
    assert steps == 2 * 10 + 10  # two parallel steps, then one dead step per agent
    assert info["summary_J_q_final"] >= 0.0


# ---------------------------------------------------------------- bad input


@pytest.fixture
def env():
    e = flockenv.parallel_env(scenario="obstacles", max_steps=5)
    e.reset(seed=0)
    return e


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_names_the_agent(env, bad):
    actions = zero_actions(env)
    actions["robot_3"] = np.array([0.0, bad], dtype=np.float32)
    with pytest.raises(ValueError, match="robot_3.*not finite"):
        env.step(actions)


@pytest.mark.parametrize("shape", [(3,), (1, 2), (), (2, 1)])
def test_wrong_action_shape_names_the_agent(env, shape):
    actions = zero_actions(env)
    actions["robot_7"] = np.zeros(shape)
    with pytest.raises(ValueError, match="robot_7.*shape"):
        env.step(actions)


def test_wrong_shape_everywhere(env):
    with pytest.raises(ValueError, match="shape"):
        env.step({a: np.zeros(3) for a in env.agents})


def test_unconvertible_action_names_the_agent(env):
    actions = zero_actions(env)
    actions["robot_2"] = "fast"
    with pytest.raises(ValueError, match="robot_2"):
        env.step(actions)


def test_unknown_missing_and_non_dict_actions(env):
    actions = zero_actions(env)
    actions["robot_99"] = np.zeros(2)
    with pytest.raises(ValueError, match="robot_99"):
        env.step(actions)
    actions = zero_actions(env)
    del actions["robot_4"]
    with pytest.raises(ValueError, match="robot_4"):
        env.step(actions)
    with pytest.raises(ValueError, match="dict"):
        env.step([np.zeros(2)] * 20)
    with pytest.raises(ValueError, match="dict"):
        env.step(np.zeros((20, 2)))
    with pytest.raises(ValueError, match="robot_99"):
        env.action_space("robot_99")
    with pytest.raises(ValueError, match="robot_99"):
        env.observation_space("robot_99")
    # none of the rejected calls advanced the env
    assert env.trajectory()[1].shape[0] == 1


def test_out_of_box_actions_saturate_and_are_counted(env):
    actions = zero_actions(env)
    actions["robot_0"] = np.array([5.0, -3.0])
    actions["robot_1"] = np.array([1.0, -1.0])  # on the bounds: not saturated
    actions["robot_2"] = np.array([0.2, 1.5])
    _, _, _, _, infos = env.step(actions)
    assert infos["robot_0"]["saturated"] and infos["robot_2"]["saturated"]
    assert not infos["robot_1"]["saturated"] and not infos["robot_5"]["saturated"]
    _, _, _, _, infos = env.step(actions)
    assert infos["robot_0"]["saturation_count"] == 2 and infos["robot_1"]["saturation_count"] == 0
    applied = env.trajectory()[2]
    np.testing.assert_array_equal(applied[0, 0], [1.0, -1.0])
    np.testing.assert_array_equal(applied[0, 2], [0.2, 1.0])
    x0 = env.trajectory()[1][0]
    np.testing.assert_allclose(env.trajectory()[1][1], Unicycle().step(x0, applied[0]))


def test_unknown_option_raises_type_error_naming_it():
    with pytest.raises(TypeError, match="max_step"):
        flockenv.parallel_env(scenario="obstacles", max_step=5)
    with pytest.raises(TypeError, match="r_beeta"):
        flockenv.parallel_env(r_beeta=3.0)


@pytest.mark.parametrize("kwargs, match", [
    (dict(obs_mode="global"), "obs_mode"),
    (dict(render_mode="ansi"), "render_mode"),
    (dict(initial_states="paperr"), "initial_states"),
    (dict(scenario="stampede"), "scenario"),
    (dict(dynamics="bicycle"), "dynamics"),
    (dict(max_steps=0), "max_steps"),
    (dict(max_neighbours=-1), "max_neighbours"),
    (dict(initial_states=np.zeros((20, 4))), "shape"),
    (dict(initial_states=np.zeros((19, 5))), "shape"),
    (dict(initial_states=np.full((20, 5), np.nan)), "NaN"),
    (dict(n_agents=7, initial_states="paper"), "paper"),
])
def test_invalid_arguments_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        flockenv.parallel_env(**kwargs)


def test_invalid_initial_states_option_at_reset(env):
    with pytest.raises(ValueError, match="shape"):
        env.reset(options={"initial_states": np.zeros((3, 5))})


def test_step_after_the_end_raises(env):
    for _ in range(5):
        env.step(zero_actions(env))
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset()
    env.step(zero_actions(env))  # fine again


# ---------------------------------------------------------------- episode semantics


def test_truncation_at_max_steps_with_episode_summary():
    env = flockenv.parallel_env(scenario="obstacles", max_steps=3)
    env.reset(seed=0)
    for k in range(1, 4):
        _, rewards, terms, truncs, infos = env.step(zero_actions(env))
        assert set(rewards) == set(env.possible_agents)
        assert not any(terms.values())
        assert all(truncs.values()) == (k == 3) and any(truncs.values()) == (k == 3)
        assert "episode" not in infos["robot_0"]  # SB3's Monitor and gymnasium's RecordEpisodeStatistics own it
    assert env.agents == []
    summary = {key[len("summary_"):]: infos["robot_5"][key] for key in SUMMARY_INFO_KEYS}
    assert {"d_a_final", "min_d_a", "min_d_o", "t_o", "rms_input", "J_q_final"} == set(summary)
    whole = env.episode_summary().as_dict()
    assert summary == {k: v for k, v in whole.items() if k not in ("transient_skip", "collisions", "obstacle_entries")}
    assert whole["collisions"] == whole["obstacle_entries"] == 0
    t, states, actions = env.trajectory()
    np.testing.assert_allclose(t, [0.0, 0.3, 0.6, 0.9])
    assert states.shape == (4, 20, 5) and actions.shape == (3, 20, 2)
    assert summary["J_q_final"] == pytest.approx(metrics.lattice_irregularity(states[-1], 7.0, 8.4))
    assert summary["rms_input"] == 0.0
    assert infos["robot_0"]["J_q"] == pytest.approx(summary["J_q_final"])


def test_default_max_steps_is_duration_over_dt():
    assert flockenv.parallel_env(scenario="free_flocking").max_steps == 167
    assert flockenv.parallel_env(scenario="obstacles").max_steps == 1000
    assert flockenv.parallel_env(scenario="obstacles", dt=0.02).max_steps == 15000


def test_terminate_on_collision_is_termination_not_truncation():
    x0 = np.zeros((10, 5))
    x0[:, 0] = 7.0 * np.arange(10)
    x0[1, 0] = 0.5  # robot 1 starts 0.5 m from robot 0 (collision radius 1)
    env = flockenv.parallel_env(scenario="free_flocking", initial_states=x0, max_steps=50,
                                reward=RewardConfig(terminate_on_collision=True))
    env.reset()
    _, rewards, terms, truncs, infos = env.step(zero_actions(env))
    assert all(terms.values()) and not any(truncs.values())
    assert env.agents == []
    assert infos["robot_9"]["summary_d_a_final"] == 0.5
    assert infos["robot_0"]["reward_collision"] == -10.0
    assert infos["robot_9"]["reward_collision"] == 0.0
    # without the flag the same collision is only penalised
    env = flockenv.parallel_env(scenario="free_flocking", initial_states=x0, max_steps=50)
    env.reset()
    _, _, terms, truncs, _ = env.step(zero_actions(env))
    assert not any(terms.values()) and not any(truncs.values()) and len(env.agents) == 10


def rollout(env, seed, steps):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    records = []
    for _ in range(steps):
        obs, rewards, *_ = env.step(random_actions(env, rng))
        records.append((obs, rewards))
    return env.trajectory()[1], records


def test_same_seed_same_random_rollout():
    kwargs = dict(scenario="obstacles", initial_states="random", max_steps=10)
    s1, r1 = rollout(flockenv.parallel_env(**kwargs), 7, 5)
    s2, r2 = rollout(flockenv.parallel_env(**kwargs), 7, 5)
    np.testing.assert_array_equal(s1, s2)
    for (o1, w1), (o2, w2) in zip(r1, r2, strict=True):
        assert w1 == w2
        for a in o1:
            np.testing.assert_array_equal(o1[a], o2[a])
    s3, _ = rollout(flockenv.parallel_env(**kwargs), 8, 5)
    assert not np.array_equal(s1[0], s3[0])
    # the paper's states: the same start whatever the seed
    paper = flockenv.parallel_env(scenario="obstacles")
    paper.reset(seed=1)
    x1 = paper.states
    paper.reset(seed=2)
    np.testing.assert_array_equal(x1, paper.states)


def test_pickled_copies_draw_different_random_episodes():
    env = flockenv.parallel_env(scenario="free_flocking", initial_states="random", max_steps=4, obs_mode="local")
    c1, c2 = pickle.loads(pickle.dumps(env)), pickle.loads(pickle.dumps(env))
    assert c1.obs_mode == "local" and c1.max_steps == 4
    c1.reset()
    c2.reset()
    assert not np.array_equal(c1.states, c2.states)
    c1.reset(seed=5)
    c2.reset(seed=5)
    np.testing.assert_array_equal(c1.states, c2.states)


def test_reset_option_initial_states():
    env = flockenv.parallel_env(scenario="free_flocking")
    x0 = np.random.default_rng(0).uniform(0, 20, size=(10, 5))
    env.reset(options={"initial_states": x0})
    np.testing.assert_array_equal(env.states, x0)
    env.reset()
    np.testing.assert_array_equal(env.states[:, :2], env.trajectory()[1][0][:, :2])


# ---------------------------------------------------------------- observations


@pytest.mark.parametrize("scenario, obs_mode", CASES, ids=CASE_IDS)
def test_observations_in_spaces(scenario, obs_mode):
    env = flockenv.parallel_env(scenario=scenario, obs_mode=obs_mode, max_steps=6)
    obs, infos = env.reset(seed=0)
    rng = np.random.default_rng(0)
    while True:
        assert set(obs) == set(env.possible_agents)
        for a, o in obs.items():
            assert env.observation_space(a).contains(o), a
        if not env.agents:
            break
        obs, *_ = env.step(random_actions(env, rng))


def test_flat_observation_layout():
    env = flockenv.parallel_env(scenario="obstacles")
    obs, _ = env.reset(seed=0)
    assert env.observation_space("robot_0").shape == (2 + 6 * 6 + 4 * 2 + 4,)
    o = obs["robot_0"]
    x = env.states
    np.testing.assert_allclose(o[:2], x[0, 3:5], rtol=1e-6)
    # the target entry: look-ahead of length d_l = 2 (far target), distance / 100, mask 1
    assert math.hypot(o[-4], o[-3]) == pytest.approx(2.0, rel=1e-6)
    assert o[-2] == pytest.approx(math.dist(x[0, :2], (85, 85)) / 100, rel=1e-6)
    assert o[-1] == 1.0
    # every neighbour slot: relative position in the body frame, |.| = distance, mask
    for k in range(6):
        slot = o[2 + 6 * k: 8 + 6 * k]
        if slot[5]:
            dist = math.hypot(slot[0], slot[1])
            assert slot[4] == pytest.approx((dist - 7.0) / 7.0, rel=1e-5, abs=1e-6)
        else:
            np.testing.assert_array_equal(slot, 0.0)


def brute_neighbours(q, a, r_c=8.4):
    dist = np.linalg.norm(q - q[a], axis=-1)
    others = [b for b in np.argsort(dist, kind="stable") if b != a and dist[b] < r_c]
    return others, dist


@pytest.mark.parametrize("max_neighbours", [None, 3])
def test_local_neighbours_are_true_neighbours_sorted_by_distance(max_neighbours):
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", max_neighbours=max_neighbours,
                                initial_states="random", infos="verbose")
    obs, _ = env.reset(seed=4)
    obs, _, _, _, infos = env.step(random_actions(env, np.random.default_rng(0)))
    x = env.states
    q = x[:, :2]
    k = env.max_neighbours
    assert k == (19 if max_neighbours is None else 3)
    for a, o in obs.items():
        i = env.agent_index[a]
        ids = o["neighbour_ids"][o["neighbour_mask"] == 1]
        others, dist = brute_neighbours(q, i)
        assert ids.tolist() == others[:k]
        assert np.all(np.diff(dist[ids]) >= 0) and np.all(dist[ids] < 8.4)
        assert np.all(o["neighbour_ids"][len(ids):] == -1)
        np.testing.assert_array_equal(o["neighbour_states"][:len(ids)], x[ids])
        np.testing.assert_array_equal(o["neighbour_states"][len(ids):], 0.0)
        np.testing.assert_array_equal(o["state"], x[i])
        np.testing.assert_array_equal(o["target"], [85.0, 85.0])
        assert o["target_mask"].tolist() == [1]
        # infos list the same neighbour set (all of them, by index)
        assert [env.agent_index[b] for b in infos[a]["neighbours"]] == sorted(others)


def test_local_beta_agents_are_detected_obstacles():
    x0 = np.zeros((20, 5))
    x0[:, 0] = 7.0 * np.arange(20)
    x0[:, 1] = 40.0
    x0[3, :2] = (35.0, 43.0)  # 43 - 35 - 6 = 2 from the boundary of obstacle 0 (radius 6)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", initial_states=x0)
    obs, _ = env.reset()
    o = obs["robot_3"]
    assert o["beta_mask"].shape == (6,)
    detected = o["beta_points"][o["beta_mask"] == 1]
    np.testing.assert_allclose(detected[0], [35.0, 41.0])  # nearest first: boundary point of obstacle 0
    dist_boundary = np.linalg.norm(x0[3, :2] - np.array([o[:2] for o in flockenv.scenarios.PAPER_OBSTACLES]),
                                   axis=-1) - np.array([o[2] for o in flockenv.scenarios.PAPER_OBSTACLES])
    assert o["beta_mask"].sum() == np.sum(dist_boundary <= 8.4)
    np.testing.assert_array_equal(o["beta_points"][o["beta_mask"] == 0], 0.0)


def rotate_setup(theta, x0, obstacles, target):
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    x = x0.copy()
    x[:, :2] = x0[:, :2] @ R.T
    x[:, 2] = x0[:, 2] + theta
    obst = obstacles.copy()
    obst[:, :2] = obstacles[:, :2] @ R.T
    return x, obst, R @ target


def test_flat_observation_is_rotation_invariant():
    sc = flockenv.obstacles()
    rng = np.random.default_rng(11)
    x0 = np.column_stack([rng.uniform(20, 45, size=(20, 2)), rng.uniform(0, 2 * np.pi, 20),
                          rng.uniform(-1, 1, 20), rng.uniform(-0.5, 0.5, 20)])
    obstacles, target = sc.obstacle_array, np.array(sc.target)
    envs = []
    for theta in (0.0, 1.1, -2.5):
        x, obst, tgt = rotate_setup(theta, x0, obstacles, target)
        envs.append(flockenv.parallel_env(scenario="obstacles", initial_states=x, obstacles=obst, target=tgt))
    outs = [e.reset()[0] for e in envs]
    actions = random_actions(envs[0], rng)
    for _ in range(3):
        for a in outs[0]:
            for other in outs[1:]:
                np.testing.assert_allclose(other[a], outs[0][a], rtol=1e-4, atol=1e-4)
        steps = [e.step(actions) for e in envs]
        outs = [s[0] for s in steps]
        for s in steps[1:]:
            for a in s[1]:
                assert s[1][a] == pytest.approx(steps[0][1][a], rel=1e-6, abs=1e-8)
    assert any(o[2 + 6 * 6 + 3] for o in outs[0].values())  # some robot did see an obstacle


def test_double_integrator_dynamics_option():
    env = flockenv.parallel_env(scenario="obstacles", dynamics="double_integrator", max_steps=4)
    obs, _ = env.reset(seed=0)
    assert isinstance(env.model, DoubleIntegrator)
    assert env.states.shape == (20, 4) and env.state_space.shape == (80,)
    x0 = env.states
    actions = {a: np.array([0.5, -0.5], dtype=np.float32) for a in env.agents}
    obs, rewards, *_ = env.step(actions)
    np.testing.assert_allclose(env.states, DoubleIntegrator(0.3).step(x0, np.tile([0.5, -0.5], (20, 1))))
    for a, o in obs.items():
        assert env.observation_space(a).contains(o)
        np.testing.assert_allclose(o[:2], env.states[env.agent_index[a], 2:4], rtol=1e-6)
    assert all(np.isfinite(list(rewards.values())))
    local = flockenv.parallel_env(scenario="free_flocking", dynamics="double_integrator", obs_mode="local")
    obs, _ = local.reset(seed=0)
    assert obs["robot_0"]["state"].shape == (4,) and obs["robot_0"]["neighbour_states"].shape[1] == 4


def test_state_matches_state_space(env):
    s = env.state()
    assert s.shape == env.state_space.shape == (100,) and s.dtype == env.state_space.dtype == np.float32
    assert env.state_space.contains(s)
    np.testing.assert_array_equal(s.reshape(20, 5), env.states.astype(np.float32))
    wide = flockenv.parallel_env(scenario="obstacles", max_steps=5, dtype="float64")
    wide.reset(seed=0)
    assert wide.state().dtype == wide.state_space.dtype == np.float64
    np.testing.assert_array_equal(wide.state().reshape(20, 5), wide.states)
    s[0] = 1e6  # a copy
    assert env.state()[0] != 1e6


def test_rgb_array_render():
    env = flockenv.parallel_env(scenario="obstacles", render_mode="rgb_array", max_steps=3)
    env.reset(seed=0)
    env.step(zero_actions(env))
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8 and img.shape[0] > 100
    assert img.min() < img.max()  # something was drawn
    env.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert flockenv.parallel_env(max_steps=3).render() is None  # no render_mode: warns, returns None


def test_infos_swarm_metrics(env):
    _, _, _, _, infos = env.step(zero_actions(env))
    info = infos["robot_0"]
    q = env.states[:, :2]
    assert info["J_q"] == pytest.approx(metrics.lattice_irregularity(q, 7.0, 8.4))
    assert info["d_a"] == pytest.approx(metrics.min_agent_distance(q, 8.4))
    assert info["d_o"] == metrics.min_obstacle_distance(q, env.scenario.obstacle_array, 8.4)
    assert info["n_edges"] == len(metrics.edge_distances(q, 8.4)) // 2
    assert info["connected"] == metrics.is_connected(q, 8.4)
    assert info["centroid_to_target"] == pytest.approx(math.dist(q.mean(axis=0), (85, 85)))
    assert info["t"] == pytest.approx(0.3)
    assert {k for k in info if k.startswith("reward_")} == {
        "reward_lattice", "reward_isolation", "reward_goal", "reward_progress", "reward_alignment", "reward_obstacle",
        "reward_effort", "reward_collision"}
    assert info["n_neighbours"] == np.sum((np.linalg.norm(q - q[0], axis=-1) < 8.4) & (np.arange(20) != 0))
    free = flockenv.parallel_env(scenario="free_flocking")
    _, infos = free.reset()
    assert infos["robot_0"]["centroid_to_target"] == math.inf  # no target
    assert infos["robot_0"]["d_o"] == math.inf  # no obstacle


def test_rewards_are_the_sum_of_terms(env):
    _, rewards, _, _, infos = env.step(random_actions(env, np.random.default_rng(0)))
    for a, r in rewards.items():
        assert isinstance(r, float)
        assert r == pytest.approx(sum(infos[a][k] for k in REWARD_INFO_KEYS), rel=1e-12, abs=1e-12)


def test_thousand_robots_random_states():
    side = 7.0 * math.sqrt(1000)
    for obs_mode in ("flat", "local"):
        env = flockenv.parallel_env(scenario="obstacles", n_agents=1000, obs_mode=obs_mode, initial_states="random",
                                    init_low=(-side / 2, -side / 2), init_high=(side / 2, side / 2), max_steps=3)
        obs, _ = env.reset(seed=0)
        assert len(obs) == 1000
        rng = np.random.default_rng(0)
        while env.agents:
            obs, rewards, _, truncs, infos = env.step(random_actions(env, rng))
        assert all(truncs.values()) and len(rewards) == 1000
        assert env.observation_space("robot_999").contains(obs["robot_999"])
        assert np.isfinite(infos["robot_0"]["summary_J_q_final"])


def test_sensor_noise_perturbs_observations_not_the_plant():
    import flockenv

    clean = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", max_steps=5)
    noisy = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                  max_steps=5, position_noise=0.5,
                                  state_noise=0.1)
    o_clean, _ = clean.reset(seed=3)
    o_noisy, _ = noisy.reset(seed=3)
    diff = np.array([o_noisy[a]["state"] - o_clean[a]["state"] for a in clean.agents])
    assert 0.2 < np.std(diff[:, :2]) < 0.8 and 0.03 < np.std(diff[:, 2:]) < 0.2
    actions = {a: np.array([0.3, -0.2]) for a in clean.agents}
    clean.step(actions)
    noisy.step(actions)
    assert np.array_equal(clean.state(), noisy.state())  # sensing noise never reaches the plant
    # same seed, same noise
    again = flockenv.parallel_env(scenario="obstacles", obs_mode="flat", max_steps=5, position_noise=0.5)
    a1, _ = again.reset(seed=4)
    a2, _ = again.reset(seed=4)
    assert all(np.array_equal(a1[a], a2[a]) for a in a1)


def test_actuator_noise_changes_the_plant_reproducibly():
    import flockenv

    env = flockenv.parallel_env(scenario="free_flocking", max_steps=3, actuator_noise=0.2)
    states = []
    for _ in range(2):
        env.reset(seed=1)
        env.step({a: np.zeros(2) for a in env.agents})
        states.append(env.state())
    assert np.array_equal(states[0], states[1])
    env0 = flockenv.parallel_env(scenario="free_flocking", max_steps=3)
    env0.reset(seed=1)
    env0.step({a: np.zeros(2) for a in env0.agents})
    assert not np.array_equal(states[0], env0.state())
    with pytest.raises(ValueError, match="actuator_noise"):
        flockenv.parallel_env(scenario="free_flocking", actuator_noise=-1.0)


def test_record_video_parallel_writes_a_video(tmp_path):
    pytest.importorskip("moviepy")
    from pettingzoo.utils.wrappers import RecordVideoParallel

    import flockenv

    env = RecordVideoParallel(flockenv.parallel_env(scenario="free_flocking", render_mode="rgb_array", max_steps=8),
                              video_folder=str(tmp_path), episode_trigger=lambda episode: True)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(2) for a in env.agents})
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_minimal_infos_same_steps_fewer_entries():
    full = flockenv.parallel_env(scenario="obstacles", max_steps=4)
    lean = flockenv.parallel_env(scenario="obstacles", max_steps=4, infos="minimal")
    o1, i1 = full.reset(seed=3)
    o2, i2 = lean.reset(seed=3)
    assert all(info == {} for info in i2.values())
    rng = np.random.default_rng(0)
    while full.agents:
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in full.agents}
        o1, r1, _, _, i1 = full.step(actions)
        o2, r2, _, _, i2 = lean.step(actions)
        assert r1 == r2
        for agent in full.possible_agents:
            np.testing.assert_array_equal(o1[agent], o2[agent])
        swarm = lean.swarm_metrics()
        assert {k: i1["robot_0"][k] for k in swarm} == swarm
    assert set(i2["robot_0"]) == set(SUMMARY_INFO_KEYS)
    assert i2["robot_0"] == {k: i1["robot_0"][k] for k in SUMMARY_INFO_KEYS}
    with pytest.raises(ValueError, match="infos"):
        flockenv.parallel_env(infos="some")


@pytest.mark.parametrize("scenario, n_agents", [("obstacles", 20), ("free_flocking", 10), ("free_flocking", 4)])
def test_flat_observations_of_a_local_env_are_a_flat_envs(scenario, n_agents):
    """One state, both layouts: the flat observations a local env gives are those of a flat env in the same states
    (bit for bit), also for a swarm too small to fill the K = 6 slots."""
    local = flockenv.parallel_env(scenario=scenario, n_agents=n_agents, obs_mode="local", dtype="float64",
                                  initial_states="random")
    flat = flockenv.parallel_env(scenario=scenario, n_agents=n_agents, obs_mode="flat", initial_states="random")
    _, _ = local.reset(seed=3)
    expected, _ = flat.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        mine = local.flat_observations()
        assert set(mine) == set(expected)
        for agent in local.agents:
            np.testing.assert_array_equal(mine[agent], expected[agent])
        actions = {a: rng.uniform(-1, 1, 2) for a in local.agents}
        local.step(actions)
        expected, *_ = flat.step(actions)
    assert local.flat_observations(4, 1)[local.agents[0]].shape == (2 + 6 * 4 + 4 + 4,)
    noisy = flockenv.parallel_env(scenario=scenario, obs_mode="local", position_noise=0.1)
    noisy.reset(seed=0)
    with pytest.raises(ValueError, match="noise-free"):
        noisy.flat_observations()
    with pytest.raises(RuntimeError, match="before reset"):
        flockenv.parallel_env(scenario=scenario).flat_observations()


def test_state_states_and_render_before_reset_raise_as_trajectory_does():
    env = flockenv.parallel_env(n_agents=3, initial_states="random", render_mode="rgb_array")
    for name, call in (("state", env.state), ("states", lambda: env.states), ("render", env.render),
                       ("trajectory", env.trajectory)):
        with pytest.raises(RuntimeError, match=rf"{name}\(\) before reset\(\)"):
            call()
    env.reset(seed=0)
    assert env.state().shape == (15,) and env.states.shape == (3, 5) and env.render().ndim == 3


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copied_env_goes_on_exactly_where_it_was(how):
    import copy
    import pickle

    env = flockenv.parallel_env(n_agents=5, initial_states="random", position_noise=0.1, actuator_noise=0.05,
                                max_steps=20, render_mode="rgb_array")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    actions = [{a: rng.uniform(-1, 1, 2) for a in env.possible_agents} for _ in range(12)]
    for u in actions[:6]:
        env.step(u)
    twin = pickle.loads(pickle.dumps(env)) if how == "pickle" else copy.deepcopy(env)
    assert twin.agents == env.agents and twin.episode_summary() == env.episode_summary()
    for u in actions[6:]:
        a, b = env.step(u), twin.step(u)
        for x, y in zip(a[0].values(), b[0].values(), strict=True):  # the noise draws go on the same way
            np.testing.assert_array_equal(x, y)
        assert a[1:] == b[1:]
    np.testing.assert_array_equal(env.trajectory()[1], twin.trajectory()[1])
    assert twin.render().shape == env.render().shape


@pytest.mark.parametrize(("kwargs", "what"), [
    ({"dt": 1e200}, "rewards"), ({"mass": 1e-300}, "observations"), ({"position_noise": 1e300}, "observations"),
    ({"position_noise": 1e300, "obs_mode": "local"}, "observations"), ({"target": (1e300, 1e300)}, "observations"),
])
def test_no_nan_or_inf_leaves_the_env(kwargs, what):
    env = flockenv.parallel_env(scenario="obstacles", n_agents=4, initial_states="random", **kwargs)
    with pytest.raises(FloatingPointError, match=f"the {what} became NaN or infinite"), np.errstate(all="ignore"), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env.reset(seed=0)
        for _ in range(5):
            env.step({a: np.ones(2) for a in env.agents})


def test_absurd_observation_slots_are_refused_before_anything_is_allocated():
    with pytest.raises(ValueError, match="max_neighbours=1000000 slots, but at most 4 can ever be filled"):
        flockenv.parallel_env(n_agents=5, initial_states="random", max_neighbours=10**6)
    with pytest.raises(ValueError, match="max_obstacles"):
        flockenv.parallel_env(n_agents=5, initial_states="random", max_obstacles=10**5)
    env = flockenv.parallel_env(n_agents=3, initial_states="random", max_neighbours=6)  # a student's fixed layout
    assert env.max_neighbours == 6
