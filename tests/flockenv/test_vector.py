"""BatchedFlockingEnv: equivalence with FlockingEnv, auto-reset, seeding, time limits, spaces, SB3."""


import numpy as np
import pytest

import flockenv
from flockenv.env import INFO_KEYS, SWARM_INFO_KEYS
from flockenv.rewards import TERM_NAMES, RewardConfig
from flockenv.scenarios import paper_initial_states
from flockenv.vector import BatchedFlockingEnv

SWARM_KEYS = SWARM_INFO_KEYS


def stacked(observations, env):
    """A FlockingEnv's per-agent observations as the batched env's rows (arrays or dicts of arrays)."""
    first = observations[env.possible_agents[0]]
    if isinstance(first, dict):
        return {key: np.stack([observations[a][key] for a in env.possible_agents]) for key in first}
    return np.stack([observations[a] for a in env.possible_agents])


def rows_of(obs, rows):
    return {key: value[rows] for key, value in obs.items()} if isinstance(obs, dict) else obs[rows]


def assert_same_observations(mine, ref):
    """Bit for bit: the same arrays (or dicts of arrays), dtypes included."""
    if isinstance(ref, dict):
        assert list(mine) == list(ref)
        for key in ref:
            assert mine[key].dtype == ref[key].dtype, key
            np.testing.assert_array_equal(mine[key], ref[key], err_msg=key)
    else:
        assert mine.dtype == ref.dtype
        np.testing.assert_array_equal(mine, ref)


END_KEYS = {"episode", "episode_summary", "terminal_observation", "TimeLimit.truncated"}  # Monitor-style, at ends


def run_side_by_side(kw, n_envs, steps, seed=5, neighbour_search="auto", action_scale=1.5, block_rows=4096):
    """Step a BatchedFlockingEnv and n_envs FlockingEnvs (reset with seed + b) with the same actions: the same
    observations, rewards, dones, infos and episode summaries, bit for bit."""
    venv = BatchedFlockingEnv(n_envs=n_envs, seed=seed, neighbour_search=neighbour_search, infos="full",
                              block_rows=block_rows, **kw)
    n = venv.n_agents
    envs = [flockenv.parallel_env(neighbour_search=neighbour_search, **kw) for _ in range(n_envs)]
    obs = venv.reset()
    for b, env in enumerate(envs):
        ref, _ = env.reset(seed=seed + b)
        assert_same_observations(rows_of(obs, slice(b * n, (b + 1) * n)), stacked(ref, env))
    rng = np.random.default_rng(0)
    n_done = 0
    for _ in range(steps):
        actions = rng.uniform(-action_scale, action_scale, (venv.num_envs, 2)).astype(np.float32)
        obs, rewards, dones, infos = venv.step(actions)
        for b, env in enumerate(envs):
            rows = slice(b * n, (b + 1) * n)
            o, r, term, trunc, inf = env.step(dict(zip(env.possible_agents, actions[rows], strict=True)))
            done = any(term.values()) or any(trunc.values())
            assert (dones[rows] == done).all()
            ref_r = np.array([r[a] for a in env.possible_agents])
            np.testing.assert_array_equal(venv.last_rewards[rows], ref_r)
            np.testing.assert_array_equal(rewards[rows], ref_r.astype(np.float32))
            if done:
                final = infos[b * n:(b + 1) * n]
                final = stacked({a: i["terminal_observation"] for a, i in zip(env.possible_agents, final,
                                                                               strict=True)}, env)
            else:
                final = rows_of(obs, rows)
            assert_same_observations(final, stacked(o, env))
            for k, agent in enumerate(env.possible_agents):
                mine, ref = infos[b * n + k], inf[agent]
                assert set(mine) - END_KEYS == set(ref) | {"copy_index", "agent_index"}
                assert {key: mine[key] for key in ref} == ref  # the same numbers, bit for bit
            if done:
                n_done += 1
                first = infos[b * n]
                assert first["TimeLimit.truncated"] == (any(trunc.values()) and not any(term.values()))
                assert first["episode_summary"] == env.episode_summary().as_dict()
                ref_obs, _ = env.reset()  # the FlockingEnv continues its generator, as the swarm does
                assert_same_observations(rows_of(obs, rows), stacked(ref_obs, env))
    return n_done


# ---------------------------------------------------------------- equivalence with FlockingEnv

EQUIVALENCE = {
    "obstacles-unicycle": dict(scenario="obstacles", n_agents=6, initial_states="random", max_steps=7,
                               init_low=(20.0, 20.0), init_high=(40.0, 40.0)),
    "obstacles-double-integrator": dict(scenario="obstacles", n_agents=6, initial_states="random", max_steps=7,
                                        dynamics="double_integrator", init_low=(20.0, 20.0), init_high=(40.0, 40.0)),
    "free-flocking": dict(scenario="free_flocking", n_agents=10, initial_states="random", max_steps=9,
                          init_high=(12.0, 12.0)),
    "few-robots-padding": dict(scenario="free_flocking", n_agents=3, initial_states="random", max_steps=5,
                               max_neighbours=5, init_high=(6.0, 6.0)),
    "paper-states": dict(scenario="obstacles", max_steps=6, transient_skip=0.6),
    "sensor-and-actuator-noise": dict(scenario="obstacles", n_agents=6, initial_states="random", max_steps=7,
                                      init_low=(20.0, 20.0), init_high=(40.0, 40.0), position_noise=0.2,
                                      state_noise=0.05, actuator_noise=0.3),
    "local-float64-noisy": dict(scenario="obstacles", n_agents=6, initial_states="random", max_steps=7,
                                init_low=(20.0, 20.0), init_high=(40.0, 40.0), obs_mode="local", dtype="float64",
                                position_noise=0.2),
    "local-float32-double-integrator": dict(scenario="free_flocking", n_agents=5, initial_states="random",
                                            max_steps=6, obs_mode="local", dynamics="double_integrator",
                                            init_high=(12.0, 12.0)),
}


@pytest.mark.parametrize("search", ["dense", "grid", "kdtree"])
@pytest.mark.parametrize("case", list(EQUIVALENCE))
def test_same_obs_rewards_dones_infos_as_flocking_env(case, search):
    assert run_side_by_side(EQUIVALENCE[case], n_envs=3, steps=16, neighbour_search=search) > 0


@pytest.mark.parametrize("block_rows", [1, 12])
def test_same_as_flocking_env_block_by_block(block_rows):
    kw = EQUIVALENCE["obstacles-unicycle"]  # 6 robots: blocks of 1 swarm, or of 2 swarms and 1 swarm
    venv = BatchedFlockingEnv(n_envs=3, block_rows=block_rows, **kw)
    assert len(venv._core.blocks) == (3 if block_rows == 1 else 2)
    assert run_side_by_side(kw, n_envs=3, steps=16, block_rows=block_rows) > 0


def test_same_as_flocking_env_with_collision_terminations():
    kw = dict(scenario="free_flocking", n_agents=6, initial_states="random", max_steps=40, init_high=(6.0, 6.0),
              reward=RewardConfig(terminate_on_collision=True, collision_radius=2.5))
    assert run_side_by_side(kw, n_envs=4, steps=12, action_scale=1.0, block_rows=12) > 0


# ---------------------------------------------------------------- large-N path

def test_grid_and_kdtree_paths_agree_with_dense_path():
    kw = dict(scenario="obstacles", n_agents=90, initial_states="random", max_steps=50,
              init_low=(-33.0, -33.0), init_high=(33.0, 33.0))
    dense = BatchedFlockingEnv(n_envs=2, seed=1, neighbour_search="dense", **kw)
    others = [BatchedFlockingEnv(n_envs=2, seed=1, neighbour_search=s, **kw) for s in ("grid", "kdtree")]
    auto = BatchedFlockingEnv(n_envs=2, seed=1, **kw)
    assert auto.neighbour_search == "grid"  # 90 robots > DENSE_MAX_AGENTS
    assert [v.neighbour_search for v in (dense, *others)] == ["dense", "grid", "kdtree"]
    first = dense.reset()
    for venv in others:
        np.testing.assert_array_equal(venv.reset(), first)
    rng = np.random.default_rng(2)
    for _ in range(5):
        actions = dense.sample_actions(rng)
        o1, _, d1, _ = dense.step(actions)
        for venv in others:
            o2, _, d2, _ = venv.step(actions)
            np.testing.assert_array_equal(o1, o2)  # the same neighbours and distances, bit for bit
            np.testing.assert_array_equal(dense.last_rewards, venv.last_rewards)
            assert (d1 == d2).all()


def test_thousand_robots_kdtree_step():
    venv = BatchedFlockingEnv(n_envs=1, seed=0, scenario="obstacles", n_agents=1000, initial_states="random",
                              init_low=(-110.0, -110.0), init_high=(110.0, 110.0))
    assert venv.neighbour_search == "grid"
    obs = venv.reset()
    obs, rewards, dones, _ = venv.step(venv.sample_actions(np.random.default_rng(0)))
    assert obs.shape == (1000, 50) and np.isfinite(obs).all() and np.isfinite(rewards).all()


# ---------------------------------------------------------------- auto-reset, time limits, seeding

def test_auto_reset_resets_only_the_finished_swarm():
    kw = dict(scenario="free_flocking", n_agents=4, initial_states="random", max_steps=100,
              reward=RewardConfig(terminate_on_collision=True))
    venv = BatchedFlockingEnv(n_envs=3, seed=0, **kw)
    far = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [7.0, 0.0, 0.0, 0.0, 0.0], [0.0, 7.0, 0.0, 0.0, 0.0],
                    [7.0, 7.0, 0.0, 0.0, 0.0]])
    crash = far.copy()
    crash[1, :2] = [0.1, 0.0]  # robots 0 and 1 of swarm 1 collide
    venv.set_options([{"initial_states": crash if r // 4 == 1 else far} for r in range(12)])
    obs0 = venv.reset()
    np.testing.assert_array_equal(venv.states[1], crash)
    obs, rewards, dones, infos = venv.step(np.zeros((12, 2), dtype=np.float32))
    assert dones.tolist() == [False] * 4 + [True] * 4 + [False] * 4
    assert venv.steps.tolist() == [1, 0, 1]
    for r in range(4, 8):
        assert infos[r]["TimeLimit.truncated"] is False
        assert infos[r]["episode"]["l"] == 1
        assert infos[r]["copy_index"] == 1 and infos[r]["agent_index"] == r - 4
        assert "terminal_observation" in infos[r]
    for r in (0, 11):
        assert "terminal_observation" not in infos[r]
    assert not np.allclose(venv.states[1], crash)  # new random episode (options are used once)
    assert np.allclose(venv.states[0][:, :2], far[:, :2])  # the others go on
    single = flockenv.parallel_env(**{**kw, "initial_states": venv.states[1]})  # the new start, alone
    np.testing.assert_array_equal(obs[4:8], stacked(single.reset()[0], single))
    assert not np.array_equal(obs[4:8], obs0[4:8])


def test_truncation_at_max_steps_with_monitor_infos():
    venv = BatchedFlockingEnv(n_envs=2, seed=3, scenario="obstacles", n_agents=5, initial_states="random",
                              max_steps=3)
    venv.reset()
    returns = np.zeros(10)
    for k in range(3):
        obs, rewards, dones, infos = venv.step(np.full((10, 2), 0.5, dtype=np.float32))
        returns += venv.last_rewards
        assert dones.all() == (k == 2) and dones.any() == (k == 2)
    for r, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["episode"]["l"] == 3
        assert info["episode"]["r"] == pytest.approx(returns[r])
        assert set(info["episode_summary"]) <= set(info["episode"])
        assert info["terminal_observation"].shape == (50,)
        assert not np.array_equal(info["terminal_observation"], obs[r])
    assert venv.steps.tolist() == [0, 0]


def test_seeding_per_swarm():
    kw = dict(scenario="obstacles", n_agents=5, initial_states="random", max_steps=4)
    venv = BatchedFlockingEnv(n_envs=3, **kw)
    seeds = venv.seed(11)
    assert seeds == [11] * 5 + [12] * 5 + [13] * 5
    venv.reset()
    for b in range(3):
        env = flockenv.parallel_env(**kw)
        env.reset(seed=11 + b)
        np.testing.assert_array_equal(venv.states[b], env.states)
    assert not np.allclose(venv.states[0], venv.states[1])
    # a second env with the same seed draws the same episodes, auto-resets included
    other = BatchedFlockingEnv(n_envs=3, seed=11, **kw)
    other.reset()
    actions = np.zeros((15, 2), dtype=np.float32)
    for _ in range(6):
        o1, *_ = venv.step(actions)
        o2, *_ = other.step(actions)
        np.testing.assert_array_equal(o1, o2)
    # seeding again reproduces the first reset
    venv.seed(11)
    np.testing.assert_array_equal(venv.reset(), other.__class__(n_envs=3, seed=11, **kw).reset())


def test_unseeded_swarms_are_independent():
    venv = BatchedFlockingEnv(n_envs=4, scenario="obstacles", n_agents=5, initial_states="random")
    venv.reset()
    states = venv.states
    assert len({states[b].tobytes() for b in range(4)}) == 4


def test_paper_states_in_every_swarm():
    venv = BatchedFlockingEnv(n_envs=2, scenario="obstacles")
    venv.reset()
    np.testing.assert_array_equal(venv.states[0], venv.states[1])
    np.testing.assert_array_equal(venv.states[0], paper_initial_states(venv.scenario))


# ---------------------------------------------------------------- spaces, API, errors

def test_spaces_and_shapes():
    venv = BatchedFlockingEnv(n_envs=4, seed=0, scenario="obstacles", n_agents=8, initial_states="random")
    env = flockenv.parallel_env(scenario="obstacles", n_agents=8, initial_states="random")
    assert venv.num_envs == 32
    assert venv.observation_space == env.observation_space("robot_0")
    assert venv.action_space == env.action_space("robot_0")
    obs = venv.reset()
    assert obs.shape == (32, 50) and obs.dtype == np.float32
    assert len(venv.reset_infos) == 32
    obs, rewards, dones, infos = venv.step(venv.sample_actions())
    assert all(venv.observation_space.contains(o) for o in obs)
    assert rewards.shape == (32,) and rewards.dtype == np.float32
    assert dones.shape == (32,) and dones.dtype == bool
    assert len(infos) == 32 and all(info == {} for info in infos)  # infos="minimal"
    assert tuple(venv.last_reward_terms) == TERM_NAMES
    np.testing.assert_allclose(sum(venv.last_reward_terms.values()), venv.last_rewards)
    metrics = venv.swarm_metrics()
    assert all(metrics[key].shape == (4,) for key in SWARM_KEYS)
    obs2, *_ = venv.step(venv.sample_actions().reshape(-1))  # flat actions are accepted too
    assert obs2 is not obs


def test_vec_env_attribute_methods():
    venv = BatchedFlockingEnv(n_envs=2, seed=0, scenario="free_flocking", n_agents=3, initial_states="random")
    venv.reset()
    assert venv.get_attr("n_agents") == [3] * 6
    assert venv.get_attr("n_swarms", indices=[0, 5]) == [2, 2]
    assert venv.get_attr("render_mode") == [None] * 6
    venv.set_attr("max_steps", 2)
    assert venv.max_steps == 2
    assert venv.env_method("swarm_metrics", indices=1)[0]["t"].tolist() == [0.0, 0.0]
    assert venv.env_is_wrapped(object) == [False] * 6
    assert venv.has_attr("scenario") and not venv.has_attr("no_such_thing")
    _, _, dones, _ = venv.step(np.zeros((6, 2)))
    _, _, dones, _ = venv.step(np.zeros((6, 2)))
    assert dones.all()


def test_bad_actions_and_arguments():
    venv = BatchedFlockingEnv(n_envs=2, seed=0, scenario="free_flocking", n_agents=3, initial_states="random")
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((6, 2)))
    with pytest.raises(RuntimeError, match="reset"):
        venv.checked_actions(np.zeros((6, 2)))
    venv.reset()
    bad = np.zeros((6, 2))
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match=r"row 4 \(swarm 1, robot_1\)"):
        venv.step(bad)
    with pytest.raises(ValueError, match=r"row 4 \(swarm 1, robot_1\)"):
        venv.checked_actions(bad)
    flat = venv.checked_actions(np.arange(12, dtype=np.float32) / 100)  # the rows flat, as step takes them
    assert flat.dtype == np.float64 and flat.shape == (6, 2) and flat[5, 1] == np.float32(0.11)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((5, 2)))
    big = np.zeros((6, 2))
    big[0] = [5.0, -5.0]
    venv.step(big)
    assert venv.saturation_count.tolist() == [1, 0, 0, 0, 0, 0]
    with pytest.raises(ValueError, match="obs_mode"):
        BatchedFlockingEnv(obs_mode="global")
    with pytest.raises(ValueError, match="n_envs"):
        BatchedFlockingEnv(n_envs=0)
    with pytest.raises(ValueError, match="neighbour_search"):
        BatchedFlockingEnv(neighbour_search="octree")
    with pytest.raises(TypeError, match="unknown scenario option"):
        BatchedFlockingEnv(n_envs=1, no_such_option=1)
    with pytest.raises(ValueError, match="position_noise"):
        BatchedFlockingEnv(n_envs=1, position_noise=-0.1)
    with pytest.raises(ValueError, match="render_mode"):
        BatchedFlockingEnv(n_envs=1, render_mode="human")


def test_reset_does_not_overwrite_handed_out_observations():
    venv = BatchedFlockingEnv(n_envs=2, seed=0, scenario="free_flocking", n_agents=3, initial_states="random")
    first = venv.reset()
    kept = first.copy()
    obs, *_ = venv.step(np.ones((6, 2)))
    venv.reset()
    np.testing.assert_array_equal(first, kept)
    assert obs is not first


# ---------------------------------------------------------------- SB3

def test_ppo_smoke_run():
    sb3 = pytest.importorskip("stable_baselines3")
    venv = BatchedFlockingEnv(n_envs=2, seed=0, scenario="free_flocking", n_agents=4, initial_states="random",
                              max_steps=20)
    model = sb3.PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=512)  # 2 rollouts of 32 steps x 8 rows
    assert model.num_timesteps >= 512
    assert len(model.ep_info_buffer) > 0  # SB3 read the Monitor-style "episode" infos
    assert {"r", "l", "t", "J_q_final"} <= set(model.ep_info_buffer[0])
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (8, 2)


def test_rows_infos_and_reproducible_runs():
    """Row b * N + i is robot i of swarm b; full infos hold FlockingEnv's keys and the reward terms sum to the
    reward; runs with auto-resets repeat with the same seed."""
    kw = dict(scenario="free_flocking", n_agents=4, initial_states="random")
    venv = BatchedFlockingEnv(n_envs=3, seed=0, infos="full", **kw)
    obs = venv.reset()
    assert obs.shape == (12, 50) and obs.dtype == np.float32 and all(venv.observation_space.contains(o) for o in obs)
    actions = np.zeros((12, 2), dtype=np.float32)
    actions[1 * 4 + 2] = (0.5, -0.25)  # robot 2 of swarm 1
    obs, rewards, dones, infos = venv.step(actions)
    assert rewards.dtype == np.float32 and dones.dtype == bool and not dones.any()
    assert [(i["copy_index"], i["agent_index"]) for i in infos[3:6]] == [(0, 3), (1, 0), (1, 1)]
    np.testing.assert_array_equal(venv._core.applied_inputs[6], (0.5, -0.25))
    assert np.count_nonzero(venv._core.applied_inputs) == 2
    for row, info in enumerate(infos):
        assert set(INFO_KEYS) <= set(info) and info["t"] == pytest.approx(0.3)
        assert np.isclose(sum(info[f"reward_{name}"] for name in TERM_NAMES), rewards[row], atol=1e-4)
    runs = []
    for _ in range(2):
        venv = BatchedFlockingEnv(n_envs=2, seed=3, max_steps=4, position_noise=0.1, actuator_noise=0.1, **kw)
        venv.reset()
        runs.append(np.stack([venv.step(np.zeros((8, 2)))[0] for _ in range(10)]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_local_observations_are_dicts_of_rows():
    venv = BatchedFlockingEnv(n_envs=2, seed=1, scenario="obstacles", n_agents=5, initial_states="random",
                              obs_mode="local", dtype="float64", max_steps=2)
    obs = venv.reset()
    assert set(obs) == set(venv.observation_space.spaces)
    assert obs["neighbour_states"].shape == (10, 4, 5) and obs["state"].dtype == np.float64
    assert obs["neighbour_ids"].max() < 5  # robot indices within the swarm
    obs, _, dones, infos = venv.step(np.zeros((10, 2)))
    obs, _, dones, infos = venv.step(np.zeros((10, 2)))
    assert dones.all() and set(infos[7]["terminal_observation"]) == set(obs)
    assert venv.observation_space.contains({key: value[7] for key, value in obs.items()})


def test_the_batched_env_checks_as_strictly_as_the_parallel_env():
    import warnings

    venv = BatchedFlockingEnv(n_envs=2, scenario="free_flocking", n_agents=4, initial_states="random", seed=0)
    venv.reset()
    good = venv.sample_actions()
    for bad, message in ((good.T, "shape"), (good.reshape(2, 4, 2), "shape"), (good[:-1], "shape"),
                         (good.astype(complex), "real numbers"), (np.full((8, 2), "1"), "real numbers")):
        with pytest.raises(ValueError, match=message):
            venv.step(bad)
    for kwargs, name in (({"n_envs": True}, "n_envs"), ({"n_envs": 1.5}, "n_envs"), ({"block_rows": 0}, "block_rows"),
                         ({"seed": 1.5}, "seed"), ({"seed": -1}, "seed")):
        with pytest.raises(ValueError, match=name):
            BatchedFlockingEnv(scenario="free_flocking", n_agents=4, **kwargs)
    with pytest.raises(ValueError, match="did you mean 'initial_states'"):
        venv.set_options({"inital_states": "paper"})
    with pytest.raises(ValueError, match="one per row"):
        venv.set_options([{}] * 3)
    venv.set_options(tuple({} for _ in range(8)))  # any sequence of one dict per row
    venv.reset()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        venv.set_options({"something": 1})
    assert "unknown and ignored" in str(caught[0].message)
