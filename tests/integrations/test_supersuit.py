"""SuperSuit's route to stable-baselines3 (pettingzoo_env_to_vec_env + concat_vec_envs) trains on the default env.

Before issue 13 the env's own ``infos[agent]["episode"]`` collided with SB3's Monitor key (``KeyError: 'r'``).
"""

import numpy as np
import pytest

ss = pytest.importorskip("supersuit")
sb3 = pytest.importorskip("stable_baselines3")

from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

import flockenv  # noqa: E402


def make_venv():
    env = flockenv.parallel_env(scenario="free_flocking", n_agents=4, initial_states="random", max_steps=20)
    return ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), 1, num_cpus=0, base_class="stable_baselines3")


@pytest.mark.parametrize("monitor", [False, True])
def test_supersuit_vec_env_trains_ppo_through_episode_ends(monitor):
    venv = make_venv()
    assert venv.num_envs == 4 and venv.observation_space.dtype == np.float32
    if monitor:
        venv = VecMonitor(venv)
    model = sb3.PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, verbose=0)
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(256)  # 64 steps of 4 robots: three episode ends (max_steps 20), logs after each update
    assert model.num_timesteps == 256
    assert any((p.detach() != b).any() for p, b in zip(model.policy.parameters(), before, strict=True))
    # SB3 takes infos["episode"] as Monitor info: only VecMonitor's reaches it, never one of the env's own
    assert len(model.ep_info_buffer) == (12 if monitor else 0)
    assert all(set(info) == {"r", "l", "t"} and np.isfinite(info["r"]) for info in model.ep_info_buffer)


# --- seeding: SB3's seed= through policies.learning.supersuit_vec (SuperSuit's own VecEnv has no seed) ---

from policies.learning.supersuit_vec import SeededVecEnv, supersuit_vec_env  # noqa: E402


def make_seeded_venv(copies=2, **kwargs):
    env = flockenv.parallel_env(scenario="free_flocking", n_agents=4, initial_states="random", max_steps=20)
    return supersuit_vec_env(env, copies=copies, **kwargs)


def test_supersuits_own_vec_env_cannot_be_seeded_by_sb3():
    """The SuperSuit 3.11 bug that SeededVecEnv works around (docs/rl/sb3.md): when this fails, SuperSuit seeds
    by itself and the docs and the wrapper can say so."""
    with pytest.raises(AttributeError, match="'ConcatVecEnv' object has no attribute 'seed'"):
        sb3.PPO("MlpPolicy", make_venv(), n_steps=32, batch_size=64, seed=0)


def rollout(venv, steps=25):
    """Observations and rewards of ``steps`` steps of fixed actions, through one episode end (max_steps 20)."""
    obs, rewards = [venv.reset()], []
    actions = np.tile(np.array([[1.0, 0.5]], np.float32), (venv.num_envs, 1))
    for _ in range(steps):
        o, r, _, _ = venv.step(actions)
        obs.append(o)
        rewards.append(r)
    return np.stack(obs), np.stack(rewards)


def test_seeded_vec_env_same_seed_same_rollout_other_seed_other():
    a, b, c, unseeded = (make_seeded_venv() for _ in range(4))
    assert a.num_envs == 8 and a.seed(3) == [3] * 4 + [4] * 4  # copy i is reset with seed + i
    b.seed(3)
    c.seed(4)
    (obs_a, rew_a), (obs_b, rew_b), (obs_c, _) = rollout(a), rollout(b), rollout(c)
    assert np.array_equal(obs_a, obs_b) and np.array_equal(rew_a, rew_b)  # the automatic reset at step 20 too
    assert not np.array_equal(obs_a[0], obs_c[0])
    assert not np.array_equal(obs_a[0, :4], obs_a[0, 4:])  # the two copies are not the same swarm
    assert np.array_equal(obs_c[0, :4], obs_a[0, 4:])  # seed 4's first copy is seed 3's second
    unseeded.seed(None)
    assert not np.array_equal(rollout(unseeded)[0][0], obs_a[0])
    a.seed(3)
    assert np.array_equal(a.reset(), obs_a[0])  # the seed holds for the next reset only, as in SB3's VecEnvs
    assert not np.array_equal(a.reset(), obs_a[0])


def trained(seed, monitor=False):
    venv = make_seeded_venv()
    model = sb3.PPO("MlpPolicy", VecMonitor(venv) if monitor else venv, n_steps=16, batch_size=64, n_epochs=1,
                    seed=seed, verbose=0).learn(256)  # two updates of 16 steps x 8 rows, through episode ends
    return np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()]), model


def test_ppo_seed_on_the_supersuit_route_gives_the_same_model_and_another_seed_another():
    params0, model = trained(0)
    assert model.num_timesteps == 256
    assert np.array_equal(params0, trained(0, monitor=True)[0])  # VecMonitor passes seed() on
    assert not np.array_equal(params0, trained(1)[0])


def test_supersuit_vec_env_refuses_settings_that_seed_two_copies_alike():
    with pytest.raises(ValueError, match="num_cpus"):
        make_seeded_venv(copies=3, num_cpus=2)
    with pytest.raises(ValueError, match="copies"):
        make_seeded_venv(copies=0)
    with pytest.raises(TypeError, match="SeededVecEnv wraps"):
        SeededVecEnv(object())
