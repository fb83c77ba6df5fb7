"""Run one policy on one env for one episode, recording what the experiments need (trajectory, Table 1's metrics,
collision counts, controller statistics, timing).

    >>> from policies.registry import make_env, make_policy
    >>> from policies.rollout import run_episode
    >>> policy = make_policy("olfati-saber")
    >>> record = run_episode(make_env(policy, initial_states="paper", duration=20.0), policy, seed=0)
    >>> record.summary["min_d_o"]  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from flockenv import metrics


@dataclass
class EpisodeRecord:
    """A finished episode: trajectory, Table 1 metrics, controller statistics, timing."""

    policy: str
    t: np.ndarray  # (T+1,) sample times [s]
    states: np.ndarray  # (T+1, N, n)
    actions: np.ndarray  # (T, N, m) applied (saturated) inputs
    summary: dict[str, float]
    policy_stats: dict[str, Any]
    wall_time_s: float
    act_time_s: np.ndarray  # (T,) wall time of each policy.act call
    total_reward: float
    controller_info: dict[str, int] = field(default_factory=dict)

    def series(self, d: float, r_c: float, obstacles: np.ndarray, r_beta: float) -> dict[str, np.ndarray]:
        """J_q (eq. 31), d_a and d_o at every sample (flockenv.metrics)."""
        return {"t": self.t, "J_q": metrics.lattice_irregularity_series(self.states, d, r_c),
                "d_a": metrics.min_agent_distance_series(self.states, r_c),
                "d_o": metrics.min_obstacle_distance_series(self.states, obstacles, r_beta)}


def run_episode(env: Any, policy: Any, seed: int | None = None, progress: bool = True,
                desc: str | None = None, options: dict | None = None,
                safety_radius: float | None = None,
                on_step: Callable[[dict[str, Any], dict[str, float], dict[str, dict]], None] | None = None
                ) -> EpisodeRecord:
    """Reset ``env`` and ``policy`` and step until every agent is done.

    The record's summary is the env's episode summary (:class:`flockenv.metrics.EpisodeSummary`, kept online), its
    ``collisions`` and ``obstacle_entries`` counted at the env's collision radius (``RewardConfig.collision_radius``,
    default :data:`flockenv.metrics.SAFETY_RADIUS`); ``safety_radius``: count them at another radius instead, from
    the trajectory (:func:`flockenv.metrics.collision_counts`).

    The policy's per-agent diagnostics (``policy.info``, e.g. QP failures) are merged
    into the step's infos under ``"controller"`` and their counts summed in the record. On an unwrapped env
    the policy reads the observations as columns (``act_batch(env.observation_columns(), env.agents)``: the
    same numbers as ``act(observations)``, without splitting and re-stacking them per agent). ``on_step``:
    called after every step with that step's actions, rewards and infos (e.g. to log a series).
    """
    observations, infos = env.reset(seed=seed, options=options)
    policy.reset(env)
    base = getattr(env, "unwrapped", env)
    columns = env is base and hasattr(base, "observation_columns") and hasattr(policy, "act_batch")
    act_times = []
    total_reward = 0.0
    counts: dict[str, int] = {}
    start = time.perf_counter()
    with tqdm(total=base.max_steps, desc=desc or getattr(policy, "name", "policy"), disable=not progress,
              unit="step", leave=False) as bar:
        while env.agents:
            t0 = time.perf_counter()
            if columns:
                agents = list(env.agents)
                actions = dict(zip(agents, policy.act_batch(base.observation_columns(), agents), strict=True))
            else:
                actions = policy.act(observations)
            act_times.append(time.perf_counter() - t0)
            observations, rewards, _, _, infos = env.step(actions)
            total_reward += float(sum(rewards.values()))
            for agent, info in getattr(policy, "info", {}).items():
                if agent in infos:
                    infos[agent]["controller"] = info
                for key, value in info.items():
                    if isinstance(value, (bool, int, np.integer, np.bool_)):
                        counts[key] = counts.get(key, 0) + int(value)
            if on_step is not None:
                on_step(actions, rewards, infos)
            bar.update(1)
    wall = time.perf_counter() - start
    t, states, actions_log = base.trajectory()
    summary = base.episode_summary().as_dict()
    if safety_radius is not None:
        summary.update(metrics.collision_counts(t, states, base.scenario.obstacle_array, safety_radius,
                                                base.transient_skip))
    stats = policy.stats() if hasattr(policy, "stats") else {}
    return EpisodeRecord(getattr(policy, "name", type(policy).__name__), t, states, actions_log, summary, stats,
                         wall, np.asarray(act_times), total_reward, counts)
