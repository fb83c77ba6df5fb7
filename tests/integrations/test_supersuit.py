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
