"""IPPO / MAPPO on flockenv with TorchRL (after TorchRL's multi-agent PPO tutorial).

    python -m experiments.integrations.torchrl_mappo --algorithm mappo --iterations 5

The PettingZoo ParallelEnv is wrapped by ``torchrl.envs.PettingZooWrapper``: all robots form
one group, ``"robot"``, whose tensors are stacked along an agent dimension. The policy is one
Gaussian (TanhNormal, squashed into the action box) shared by all robots; the critic is shared
too and reads either the robot's own observation (IPPO) or all robots' observations (MAPPO,
``MultiAgentMLP(centralised=True)``). Per-iteration stats go to ``stats.csv`` and ``stats.json``.
Needs ``torchrl`` (0.15: ``Collector``; older releases call it ``SyncDataCollector``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torchrl.data.replay_buffers import ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.data.replay_buffers.storages import LazyTensorStorage
from torchrl.envs import PettingZooWrapper, RewardSum, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal
from torchrl.objectives import ClipPPOLoss, ValueEstimators

import flockenv

try:  # torchrl >= 0.15
    from torchrl.collectors import Collector
except ImportError:  # torchrl <= 0.14
    from torchrl.collectors import SyncDataCollector as Collector

GROUP = "robot"  # PettingZooWrapper groups "robot_0", "robot_1", ... into one group by their prefix


def make_env(seed: int = 0, **env_kwargs: Any) -> TransformedEnv:
    """``flockenv.parallel_env(**env_kwargs)`` as a TorchRL env, with each robot's episode return summed."""
    env = PettingZooWrapper(flockenv.parallel_env(**{"record_trajectory": False, **env_kwargs}), seed=seed)  # no log
    assert list(env.group_map) == [GROUP], env.group_map
    return TransformedEnv(env, RewardSum(in_keys=[env.reward_key], out_keys=[(GROUP, "episode_reward")]))


def make_policy(env: TransformedEnv, hidden: int = 64) -> ProbabilisticActor:
    """A shared-parameter Gaussian policy: each robot's observation -> TanhNormal over its action box."""
    n_agents = len(env.group_map[GROUP])
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    action_spec = env.full_action_spec_unbatched[env.action_key]
    net = torch.nn.Sequential(
        MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=2 * action_spec.shape[-1], n_agents=n_agents,
                      centralised=False, share_params=True, depth=2, num_cells=hidden, activation_class=torch.nn.Tanh),
        NormalParamExtractor(),  # splits the output into loc and a positive scale
    )
    module = TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    return ProbabilisticActor(module, spec=action_spec, in_keys=[(GROUP, "loc"), (GROUP, "scale")],
                              out_keys=[env.action_key], distribution_class=TanhNormal,
                              distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
                              return_log_prob=True)


def make_critic(env: TransformedEnv, centralised: bool, hidden: int = 64) -> TensorDictModule:
    """A shared value network: the robot's own observation (IPPO) or all robots' observations (MAPPO)."""
    n_agents = len(env.group_map[GROUP])
    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    net = MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=1, n_agents=n_agents, centralised=centralised,
                        share_params=True, depth=2, num_cells=hidden, activation_class=torch.nn.Tanh)
    return TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")])


def train(algorithm: str = "mappo", iterations: int = 3, frames_per_batch: int = 600, seed: int = 0,
          epochs: int = 4, minibatch_size: int = 200, lr: float = 3e-4, gamma: float = 0.99, lmbda: float = 0.95,
          **env_kwargs: Any) -> list[dict[str, float]]:
    """Train a PPO policy on ``flockenv.parallel_env(**env_kwargs)``; one dict of stats per iteration."""
    if algorithm not in ("ippo", "mappo"):
        raise ValueError(f"algorithm must be 'ippo' or 'mappo', got {algorithm!r}")
    torch.manual_seed(seed)
    env = make_env(seed=seed, **env_kwargs)
    check_env_specs(env)
    policy = make_policy(env)
    critic = make_critic(env, centralised=algorithm == "mappo")
    collector = Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=frames_per_batch * iterations)
    buffer = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement(),
                          batch_size=minibatch_size)
    loss_module = ClipPPOLoss(actor_network=policy, critic_network=critic, clip_epsilon=0.2, entropy_coeff=1e-3,
                              normalize_advantage=True, normalize_advantage_exclude_dims=(-2,))  # per robot
    loss_module.set_keys(reward=env.reward_key, action=env.action_key, value=(GROUP, "state_value"),
                         done=(GROUP, "done"), terminated=(GROUP, "terminated"))
    loss_module.make_value_estimator(ValueEstimators.GAE, gamma=gamma, lmbda=lmbda)
    optimiser = torch.optim.Adam(loss_module.parameters(), lr=lr)

    stats = []
    for iteration, batch in enumerate(collector):
        start = time.perf_counter()
        before = [p.detach().clone() for p in policy.parameters()]
        with torch.no_grad():  # advantages and value targets of the whole batch, before the update
            loss_module.value_estimator(batch, params=loss_module.critic_network_params,
                                        target_params=loss_module.target_critic_network_params)
        buffer.extend(batch.reshape(-1))
        losses: dict[str, list[float]] = {"loss_objective": [], "loss_critic": [], "loss_entropy": []}
        for _ in range(epochs):
            for _ in range(frames_per_batch // minibatch_size):
                values = loss_module(buffer.sample())
                loss = values["loss_objective"] + values["loss_critic"] + values["loss_entropy"]
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), 1.0)
                optimiser.step()
                optimiser.zero_grad()
                for key in losses:
                    losses[key].append(values[key].item())
        collector.update_policy_weights_()
        params = zip(policy.parameters(), before, strict=True)
        change = math.sqrt(sum(((p.detach() - b) ** 2).sum().item() for p, b in params))  # how far the update moved
        done = batch["next", GROUP, "done"]
        returns = batch["next", GROUP, "episode_reward"][done]
        row = {"iteration": iteration, "frames": (iteration + 1) * frames_per_batch,
               "mean_reward": batch["next", GROUP, "reward"].mean().item(),
               "mean_episode_return": returns.mean().item() if returns.numel() else math.nan,
               "episodes": int(batch["next", "done"].sum()),
               **{key: sum(v) / len(v) for key, v in losses.items()}, "policy_change": change,
               "train_s": time.perf_counter() - start}
        stats.append(row)
        print(f"[{algorithm}] iteration {iteration}: mean reward {row['mean_reward']:.4f}, "
              f"episode return {row['mean_episode_return']:.2f} ({row['episodes']} episodes), "
              f"critic loss {row['loss_critic']:.4f}")
    collector.shutdown()
    return stats


def write_stats(stats: list[dict[str, float]], out: Path, config: dict[str, Any]) -> Path:
    """``stats.csv`` and ``stats.json`` (with the run's configuration) in ``out``; returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "stats.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(stats[0]))
        writer.writeheader()
        writer.writerows(stats)
    # NaN (no episode finished in a batch) is written as null: strict JSON
    rows = [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()} for row in stats]
    (out / "stats.json").write_text(json.dumps({"config": config, "iterations": rows}, indent=2))
    return out


def main(argv: list[str] | None = None) -> Path:
    """Command line: train, write the stats, print and return the results folder."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithm", choices=("ippo", "mappo"), default="mappo")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--frames-per-batch", type=int, default=600, help="env steps per iteration")
    parser.add_argument("--minibatch-size", type=int, default=200)
    parser.add_argument("--n-agents", type=int, default=None, help="default: the scenario's")
    parser.add_argument("--scenario", default="free_flocking", help="free_flocking or obstacles")
    parser.add_argument("--max-steps", type=int, default=200, help="episode length (truncation)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="default: results/torchrl_<algorithm>_<time>")
    args = parser.parse_args(argv)
    env_kwargs = {"scenario": args.scenario, "n_agents": args.n_agents, "max_steps": args.max_steps,
                  "initial_states": "random"}
    stats = train(args.algorithm, iterations=args.iterations, frames_per_batch=args.frames_per_batch,
                  minibatch_size=min(args.minibatch_size, args.frames_per_batch), seed=args.seed, **env_kwargs)
    out = args.out or Path("results") / f"torchrl_{args.algorithm}_{time.strftime('%Y%m%d-%H%M%S')}"
    write_stats(stats, out, {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()})
    print(f"results: {out.resolve()}")
    return out


if __name__ == "__main__":
    main()
