"""Train one shared PPO policy for all flockenv robots with RLlib (new API stack).

Copy this file anywhere flockenv and ``ray[rllib]`` are installed. The env is registered with
``ray.tune.registry.register_env`` through RLlib's ``ParallelPettingZooEnv`` wrapper; every robot is
mapped to the policy ``"shared"``; sampling runs on ``--num-env-runners`` Ray worker processes, learning
in this process. Each iteration's stats are printed and written to ``progress.csv`` and
``progress.json`` (with ``config.json``) in the results folder printed at the end.

    python -m experiments.integrations.rllib_ppo --scenario free_flocking --n-agents 5 --iterations 20
    python -m experiments.integrations.rllib_ppo --obs-mode local --max-steps 100 --out runs/rllib_local
    python rllib_ppo.py --address auto --num-env-runners 8   # the same config on a running Ray cluster

``--obs-mode local`` gives RLlib a ``Dict`` observation; RLlib's default encoders take flat vectors only,
so an env-to-module ``FlattenObservations`` connector concatenates the entries first.

An iteration's flocking metrics (Table 1's, :data:`flockenv.metrics.SUMMARY_FIELDS`, of each episode that
ended in it) are means of their finite values; ``<key>_finite`` is the fraction of those episodes in which
the value was finite. A metric infinite in every one of them is ``inf`` (d_a_final, min_d_a, J_q_final: no
two robots within r_c; min_d_o: no obstacle ever within r_beta, always so on free_flocking); NaN means that
no episode ended in the iteration (RLlib's mean over no value, as for episode_return_mean). t_o is 0 when
no robot came within r_beta of an obstacle. ``--address`` is checked first
(:func:`experiments.sweep.check_address`): one line naming the cause (the token, a firewall, a version
mismatch) if Ray cannot use it, before the results folder is made.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.connectors.env_to_module import FlattenObservations
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

import flockenv
from experiments.io import jsonable, usage_error
from experiments.sweep import RayAddressError, connect_ray
from flockenv.metrics import SUMMARY_FIELDS

ENV_NAME = "flockenv"
POLICY = "shared"
SUMMARY_KEYS = SUMMARY_FIELDS
STAT_KEYS = ("iteration", "env_steps_sampled", "agent_steps_sampled", "episodes", "episode_return_mean",
             "return_per_robot_mean", "episode_len_mean", "total_loss", "policy_loss", "vf_loss", "entropy",
             *SUMMARY_KEYS, *(f"{key}_finite" for key in SUMMARY_KEYS), "time_s")
WINDOW = 100
"""At most this many of an iteration's episodes per env runner go into a flocking metric's mean (RLlib's window;
RLlib 2.60 empties it at every iteration, and over several env runners takes the mean of their means)."""


def make_env(env_config: dict[str, Any]) -> ParallelPettingZooEnv:
    """The RLlib multi-agent env: ``flockenv.parallel_env(**env_config)`` in ``ParallelPettingZooEnv``."""
    return ParallelPettingZooEnv(flockenv.parallel_env(**{"record_trajectory": False, **env_config}))  # no log


def _number(value: Any) -> float:
    """``value`` as a float (NaN when it is missing or not a number)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def log_flocking_summary(*, episode: Any, metrics_logger: Any, **kwargs: Any) -> None:
    """RLlib ``on_episode_end`` callback: log the env's episode summary (the last info) as ``flocking/<key>``.

    flockenv puts Table 1's metrics of the episode into every robot's last info as ``summary_<key>`` entries;
    some are infinite by definition in an episode (d_a_final when no two robots are within r_c, min_d_o when no
    obstacle came within r_beta). Only finite values go into the mean ``flocking/<key>``; ``flocking/<key>_finite``
    (1 or 0 per episode) counts them, so that :func:`iteration_stats` tells "inf in every episode" from "no episode".
    """
    info = next(iter(episode.get_infos(-1).values()), {})
    for key in SUMMARY_KEYS:
        value = _number(info.get(f"summary_{key}"))
        metrics_logger.log_value(("flocking", f"{key}_finite"), float(math.isfinite(value)), reduce="mean",
                                 window=WINDOW)
        if math.isfinite(value):
            metrics_logger.log_value(("flocking", key), value, reduce="mean", window=WINDOW)


def flocking_metric(flocking: dict[str, Any], key: str) -> float:
    """One flocking metric of an iteration: the mean of its finite values, ``inf`` if it was infinite in every
    episode that ended, NaN if none ended (RLlib then reports NaN or nothing)."""
    mean, finite = _number(flocking.get(key)), _number(flocking.get(f"{key}_finite"))
    if not math.isnan(mean):
        return mean
    return math.inf if finite == 0.0 else math.nan


def build_config(env_config: dict[str, Any], num_env_runners: int = 1, batch_size: int = 1000,
                 seed: int = 0) -> PPOConfig:
    """A PPO config with one policy shared by all robots; ``batch_size`` env steps per iteration."""
    config = (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config)
        .multi_agent(policies={POLICY}, policy_mapping_fn=lambda agent_id, *args, **kwargs: POLICY)
        .env_runners(num_env_runners=num_env_runners, num_envs_per_env_runner=1, rollout_fragment_length="auto")
        .learners(num_learners=0)  # learn in the driver process (CPU)
        .training(train_batch_size_per_learner=batch_size, minibatch_size=min(256, batch_size), num_epochs=4,
                  lr=3e-4, gamma=0.99, lambda_=0.95)
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[64, 64], fcnet_activation="tanh"))
        .callbacks(on_episode_end=log_flocking_summary)
        .debugging(seed=seed)
    )
    if env_config.get("obs_mode") == "local":  # Dict observations -> one flat float32 vector per robot
        config.env_runners(env_to_module_connector=lambda env, spaces=None, device=None:
                           FlattenObservations(multi_agent=True))
    return config


def iteration_stats(result: dict[str, Any], iteration: int, n_agents: int, seconds: float) -> dict[str, float]:
    """The numbers of one ``Algorithm.train()`` result that ``progress.csv`` records."""
    runners = result.get("env_runners", {})
    learner = result.get("learners", {}).get(POLICY, {})
    episode_return = _number(runners.get("episode_return_mean"))
    return {
        "iteration": iteration,
        "env_steps_sampled": _number(result.get("num_env_steps_sampled_lifetime")),
        "agent_steps_sampled": _number(runners.get("num_module_steps_sampled_lifetime", {}).get(POLICY)),
        "episodes": _number(runners.get("num_episodes_lifetime")),
        "episode_return_mean": episode_return,  # summed over the robots of an episode
        "return_per_robot_mean": episode_return / n_agents,
        "episode_len_mean": _number(runners.get("episode_len_mean")),
        "total_loss": _number(learner.get("total_loss")),
        "policy_loss": _number(learner.get("policy_loss")),
        "vf_loss": _number(learner.get("vf_loss")),
        "entropy": _number(learner.get("entropy")),
        **{key: flocking_metric(runners.get("flocking", {}), key) for key in SUMMARY_KEYS},
        **{f"{key}_finite": _number(runners.get("flocking", {}).get(f"{key}_finite")) for key in SUMMARY_KEYS},
        "time_s": seconds,
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=10, help="Algorithm.train() calls")
    p.add_argument("--num-env-runners", type=int, default=1, help="Ray worker processes that sample (>= 1)")
    p.add_argument("--n-agents", type=int, default=5)
    p.add_argument("--scenario", default="free_flocking", choices=sorted(flockenv.SCENARIOS))
    p.add_argument("--obs-mode", default="flat", choices=("flat", "local"))
    p.add_argument("--max-steps", type=int, default=100, help="episode length (steps of dt)")
    p.add_argument("--batch-size", type=int, default=1000, help="env steps sampled per iteration")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--address", default=None, help="the Ray cluster's head, HOST:PORT (or 'auto', "
                   "'ray://host:10001'); with Ray's token authentication export RAY_AUTH_MODE=token and the head's "
                   "token first (docs/sweeps.md); default: a new local Ray on this machine")
    p.add_argument("--out", default=None, help="results folder (default results/rllib_ppo_<time>)")
    args = p.parse_args(argv)
    if args.num_env_runners < 1:
        p.error("--num-env-runners must be >= 1 (sampling runs on Ray workers)")
    return args


def start_ray(address: str | None, num_env_runners: int) -> bool:
    """Join the cluster at ``address`` (:func:`experiments.sweep.connect_ray`: one line and exit status 2 if Ray
    cannot) or start a local Ray of one CPU per env runner and one for the learner; False if Ray was running."""
    if ray.is_initialized():
        return False
    if address:
        try:
            connect_ray(address, log_to_driver=True)
        except RayAddressError as err:
            usage_error(f"--address: {err}")
        return True
    cpus = max(2, num_env_runners + 1)
    print(f"starting a local Ray of {cpus} CPUs ...", flush=True)
    t0 = time.perf_counter()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # send no usage report
    # "local": never join a cluster named by RAY_ADDRESS
    ray.init(address="local", num_cpus=cpus, include_dashboard=False)
    print(f"Ray started in {time.perf_counter() - t0:.1f} s", flush=True)
    return True


def main(argv: list[str] | None = None) -> list[dict[str, float]]:
    """Train, print and write per-iteration stats; returns them (one dict per iteration)."""
    args = parse_args(argv)
    env_config = {"scenario": args.scenario, "n_agents": args.n_agents, "obs_mode": args.obs_mode,
                  "max_steps": args.max_steps, "initial_states": "random"}
    started_ray = start_ray(args.address, args.num_env_runners)  # before the folder: a bad --address makes none
    out = Path(args.out) if args.out else Path("results") / f"rllib_ppo_{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, float]] = []
    try:
        register_env(ENV_NAME, make_env)
        config = build_config(env_config, args.num_env_runners, args.batch_size, args.seed)
        (out / "config.json").write_text(json.dumps({"args": vars(args), "env_config": env_config}, indent=2))
        print(f"building PPO: {args.num_env_runners} env runner(s) (Ray actors, each making the env) and the "
              "learner; RLlib takes a while here ...", flush=True)
        t0 = time.perf_counter()
        algo = config.build_algo()
        print(f"PPO built in {time.perf_counter() - t0:.1f} s; {args.iterations} iteration(s) of {args.batch_size} "
              "env steps, the first one slowest ...", flush=True)
        try:
            for i in range(1, args.iterations + 1):
                t0 = time.perf_counter()
                result = algo.train()
                rows.append(iteration_stats(result, i, args.n_agents, time.perf_counter() - t0))
                r = rows[-1]
                print(f"iter {i:3d}  env steps {r['env_steps_sampled']:8.0f}  episode return "
                      f"{r['episode_return_mean']:10.3f}  per robot {r['return_per_robot_mean']:9.3f}  "
                      f"loss {r['total_loss']:9.4f}  d_a_final {r['d_a_final']:6.2f}  {r['time_s']:.1f} s",
                      flush=True)
        finally:
            algo.stop()
    finally:
        if started_ray:
            ray.shutdown()
    with open(out / "progress.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=STAT_KEYS)
        writer.writeheader()
        writer.writerows(rows)
    (out / "progress.json").write_text(json.dumps(jsonable(rows), indent=2))  # NaN -> null, inf -> "inf"
    print(f"results: {out.resolve()}")
    return rows


if __name__ == "__main__":
    main()
