"""TorchRL integration: the default env passes check_env_specs; IPPO and MAPPO train (experiments/integrations)."""

import json
import math

import pytest

pytest.importorskip("torchrl")

import torch  # noqa: E402
from torchrl.envs import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import flockenv  # noqa: E402
from experiments.integrations import torchrl_mappo  # noqa: E402


def test_default_env_passes_check_env_specs():
    env = PettingZooWrapper(flockenv.parallel_env(), return_state=True, seed=0)
    check_env_specs(env)
    n = len(env.group_map["robot"])
    assert list(env.group_map) == ["robot"] and n == flockenv.parallel_env().scenario.n_agents
    td = env.rollout(3)
    assert td["next", "robot", "observation"].shape == (3, n, env.observation_spec["robot", "observation"].shape[-1])
    assert td["next", "robot", "observation"].dtype == torch.float32
    assert td["next", "state"].dtype == torch.float32  # BenchMARL's MAPPO critic reads it
    assert td["next", "robot", "reward"].shape == (3, n, 1)
    assert torch.isfinite(td["next", "robot", "reward"]).all()


@pytest.mark.parametrize("scenario", ["free_flocking", "obstacles"])
@pytest.mark.parametrize("n_agents", [1, 2])
def test_small_swarms_pass_check_env_specs_and_run_past_an_episode_end(scenario, n_agents):
    env = PettingZooWrapper(flockenv.parallel_env(scenario=scenario, n_agents=n_agents, obs_mode="flat",
                                                  initial_states="random", max_steps=5), return_state=True, seed=1)
    check_env_specs(env)
    td = env.rollout(12, break_when_any_done=False)  # two resets: infos and the end-of-episode entries stay tensors
    assert td.shape == (12,)
    assert td["next", "robot", "done"].shape == (12, n_agents, 1)
    assert td["next", "done"].squeeze(-1).tolist() == [i % 5 == 4 for i in range(12)]
    assert td["next", "state"].shape == (12, n_agents * 5)  # unicycle state (x, y, psi, v, omega) per robot


@pytest.mark.parametrize("algorithm", ["ippo", "mappo"])
def test_training_writes_stats_with_finite_losses(algorithm, tmp_path, capsys):
    out = torchrl_mappo.main(["--algorithm", algorithm, "--iterations", "2", "--frames-per-batch", "100",
                              "--minibatch-size", "50", "--n-agents", "4", "--max-steps", "50", "--seed", "0",
                              "--out", str(tmp_path / algorithm)])
    assert str(out.resolve()) in capsys.readouterr().out
    stats = json.loads((out / "stats.json").read_text())
    assert stats["config"]["algorithm"] == algorithm
    rows = stats["iterations"]
    assert [r["iteration"] for r in rows] == [0, 1] and [r["frames"] for r in rows] == [100, 200]
    for r in rows:
        for key in ("mean_reward", "loss_objective", "loss_critic", "loss_entropy", "mean_episode_return"):
            assert r[key] is not None and math.isfinite(r[key]), (key, r)
        assert r["episodes"] == 2  # 100 steps of 50-step episodes
        assert r["policy_change"] > 0  # the PPO update moved the policy
    assert (out / "stats.csv").read_text().count("\n") == 3  # header and two rows


def test_mappo_critic_is_centralised_and_ippo_critic_is_not():
    env = torchrl_mappo.make_env(n_agents=3, max_steps=10, initial_states="random")
    td = env.reset()
    for centralised in (False, True):
        torch.manual_seed(0)
        critic = torchrl_mappo.make_critic(env, centralised=centralised)
        value = critic(td.clone())["robot", "state_value"]
        assert value.shape == (3, 1)
        changed = td.clone()
        changed["robot", "observation"][2] += 1.0  # only robot 2 sees something else
        new = critic(changed)["robot", "state_value"]
        # a centralised critic's values of robots 0 and 1 depend on robot 2's observation, an independent one's not
        assert torch.equal(new[:2], value[:2]) != centralised
        assert not torch.equal(new[2], value[2])
