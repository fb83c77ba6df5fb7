"""The ``env`` section: ParallelEnv steps/s for several swarm sizes."""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, section


def box_side(n_agents: int) -> float:
    """Side [m] of the square of random initial positions: 7 sqrt(N) keeps the density of the
    paper's obstacle scenario (20 robots in 30 m x 30 m) for every N."""
    return 7.0 * float(np.sqrt(n_agents))


def make_bench_env(n_agents: int, obs_mode: str, scenario: str, max_steps: int, infos: str = "full"):
    import flockenv

    half = box_side(n_agents) / 2.0
    return flockenv.parallel_env(scenario=scenario, n_agents=n_agents, obs_mode=obs_mode,
                                 initial_states="random", max_steps=max_steps, infos=infos,
                                 init_low=(-half, -half), init_high=(half, half))


def time_env_steps(n_agents: int, obs_mode: str, scenario: str, steps: int, repeats: int,
                   warmup: int = 3, seed: int = 0) -> dict[str, Any]:
    """Median steps/s of ``env.step`` with uniformly random actions (sampled before timing)."""
    env = make_bench_env(n_agents, obs_mode, scenario, max_steps=warmup + steps + 1)
    rng = np.random.default_rng(seed)
    u_max = np.asarray(env.scenario.u_max, dtype=np.float32)
    pool = [dict(zip(env.possible_agents, rng.uniform(-u_max, u_max, (n_agents, 2)).astype(np.float32),
                     strict=True)) for _ in range(8)]
    rates, resets = [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        env.reset(seed=seed + r)
        resets.append(time.perf_counter() - t0)
        for k in range(warmup):
            env.step(pool[k % len(pool)])
        t0 = time.perf_counter()
        for k in range(steps):
            env.step(pool[k % len(pool)])
        rates.append(steps / (time.perf_counter() - t0))
    env.close()
    rate = statistics.median(rates)
    return {"n_agents": n_agents, "obs_mode": obs_mode, "scenario": scenario, "steps": steps,
            "repeats": repeats, "steps_per_s": rate, "agent_steps_per_s": rate * n_agents,
            "ms_per_step": 1e3 / rate, "reset_ms": 1e3 * statistics.median(resets),
            "box_side_m": box_side(n_agents), "all_steps_per_s": rates}


@section("env")
def bench_env(args: argparse.Namespace) -> dict[str, Any]:
    """steps/s of the ParallelEnv with random actions, for several swarm sizes and both obs modes."""
    rows = []
    for n in args.sizes:
        steps = args.steps if args.steps else max(20, min(300, 20000 // n))
        for mode in ("flat", "local"):
            rows.append(time_env_steps(n, mode, args.scenario, steps, args.repeats))
            row = rows[-1]
            print(f"  N={n:5d} {mode:5s}: {row['steps_per_s']:9.1f} steps/s", file=sys.stderr, flush=True)
    table = format_table(rows, [("n_agents", "N", "d"), ("obs_mode", "obs", "s"), ("steps_per_s", "steps/s", ".1f"),
                                ("agent_steps_per_s", "agent-steps/s", ".0f"), ("ms_per_step", "ms/step", ".3f"),
                                ("reset_ms", "reset ms", ".2f")])
    return {"rows": rows, "table": table}
