"""RLlib (new API stack) trains PPO on flockenv through experiments/integrations/rllib_ppo.py.

Skipped where ray[rllib] is not installed. One local Ray (2 CPUs, no dashboard) serves the module.
"""

import csv
import json
import math
import os

import pytest

pytest.importorskip("ray.rllib")

import gymnasium  # noqa: E402
import ray  # noqa: E402

from experiments.integrations import rllib_ppo  # noqa: E402

N_AGENTS, MAX_STEPS, BATCH = 3, 30, 120  # 4 episodes of 30 steps per iteration


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray for the whole module (starting one takes seconds)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def train(tmp_path, *extra: str) -> list[dict[str, float]]:
    """rllib_ppo.main for 2 iterations on a 3-robot swarm; checks the files it writes."""
    rows = rllib_ppo.main(["--iterations", "2", "--num-env-runners", "1", "--n-agents", str(N_AGENTS),
                           "--max-steps", str(MAX_STEPS), "--batch-size", str(BATCH), "--seed", "0",
                           "--out", str(tmp_path), *extra])
    assert [r["iteration"] for r in rows] == [1, 2]
    with open(tmp_path / "progress.csv") as fh:
        written = list(csv.DictReader(fh))
    assert [float(r["env_steps_sampled"]) for r in written] == [r["env_steps_sampled"] for r in rows]
    assert len(json.loads((tmp_path / "progress.json").read_text())) == 2
    assert json.loads((tmp_path / "config.json").read_text())["env_config"]["n_agents"] == N_AGENTS
    return rows


def check_training(rows: list[dict[str, float]]) -> None:
    """Both iterations sampled on the worker, finished episodes and took finite PPO updates."""
    steps = [r["env_steps_sampled"] for r in rows]
    assert steps[0] >= BATCH and steps[1] >= steps[0] + BATCH  # lifetime counters
    for r in rows:
        assert r["agent_steps_sampled"] == N_AGENTS * r["env_steps_sampled"]  # every robot -> "shared"
        assert r["episodes"] >= 1 and r["episode_len_mean"] == MAX_STEPS  # truncation ends episodes
        for key in ("episode_return_mean", "total_loss", "policy_loss", "vf_loss", "entropy"):
            assert math.isfinite(r[key]), (key, r)
        assert r["return_per_robot_mean"] == pytest.approx(r["episode_return_mean"] / N_AGENTS)
        # the env's last info reached the on_episode_end callback through RLlib's episode (the summary's
        # rms_input is > 0 for a stochastic policy; d_a_final is inf, so left out, when no two robots meet)
        assert math.isfinite(r["rms_input"]) and r["rms_input"] > 0, r
        assert math.isnan(r["d_a_final"]) or r["d_a_final"] > 0, r


def test_wrapped_env_follows_rllib_multi_agent_api():
    """The registered env: one Box action per robot, '__all__' truncation at max_steps (no Ray needed)."""
    env = rllib_ppo.make_env({"scenario": "free_flocking", "n_agents": N_AGENTS, "max_steps": 3})
    agents = {f"robot_{i}" for i in range(N_AGENTS)}
    assert set(env.observation_space.spaces) == set(env.action_space.spaces) == agents
    obs, infos = env.reset(seed=0)
    assert set(obs) == agents
    for step in range(3):
        actions = {a: env.action_space[a].sample() for a in obs}
        obs, rewards, terminateds, truncateds, infos = env.step(actions)
        assert set(rewards) == agents and all(math.isfinite(r) for r in rewards.values())
        assert truncateds["__all__"] is (step == 2) and terminateds["__all__"] is False
        assert all(env.observation_space[a].contains(o) for a, o in obs.items())


def test_ppo_flat_observations(local_ray, tmp_path):
    """Default flat Box observations: PPO, one shared policy, sampling on one Ray worker."""
    check_training(train(tmp_path))


@pytest.mark.parametrize("scenario", ["free_flocking", "obstacles"])
def test_ppo_local_dict_observations(local_ray, tmp_path, scenario):
    """obs_mode='local' (a Dict; free flocking has no obstacles) flattened by the env-to-module connector."""
    env = rllib_ppo.make_env({"scenario": scenario, "n_agents": N_AGENTS, "obs_mode": "local"})
    assert isinstance(env.observation_space["robot_0"], gymnasium.spaces.Dict)
    check_training(train(tmp_path, "--obs-mode", "local", "--scenario", scenario))
