"""The ``vector`` and ``scale`` sections: BatchedFlockingEnv over B swarms, and the step cost against N."""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, load_average, section, timed_rate
from experiments.benchmark.env import box_side, make_bench_env


def _bench_box(n_agents: int) -> dict[str, tuple[float, float]]:
    half = box_side(n_agents) / 2.0
    return {"init_low": (-half, -half), "init_high": (half, half)}


class BatchedBench:
    """A :class:`~flockenv.vector.BatchedFlockingEnv` of B swarms with random actions, for timing."""

    def __init__(self, n_envs: int, n_agents: int, scenario: str, seed: int = 0, **kwargs: Any) -> None:
        from flockenv.vector import BatchedFlockingEnv

        self.venv = BatchedFlockingEnv(n_envs=n_envs, scenario=scenario, n_agents=n_agents, initial_states="random",
                                       max_steps=10**7, seed=seed, **_bench_box(n_agents), **kwargs)
        t0 = time.perf_counter()
        self.venv.reset()
        self.reset_ms = 1e3 * (time.perf_counter() - t0)
        rng = np.random.default_rng(seed)
        self.pool = [self.venv.sample_actions(rng) for _ in range(4)]  # sampled before timing

    def rate(self, min_time: float, cpu: list[float] | None = None) -> float:
        venv, pool = self.venv, self.pool
        return timed_rate(lambda k: venv.step(pool[k % len(pool)]), min_time, cpu=cpu)


class ParallelBench:
    """A :class:`~flockenv.env.FlockingEnv` (ParallelEnv, per-agent dicts) with random actions, for timing."""

    def __init__(self, n_agents: int, scenario: str, seed: int = 0, infos: str = "full") -> None:
        self.env = make_bench_env(n_agents, "flat", scenario, max_steps=10**7, infos=infos)
        self.env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        u_max = np.asarray(self.env.scenario.u_max, dtype=np.float32)
        self.pool = [dict(zip(self.env.possible_agents, rng.uniform(-u_max, u_max, (n_agents, 2)).astype(np.float32),
                              strict=True)) for _ in range(8)]

    def rate(self, min_time: float, cpu: list[float] | None = None) -> float:
        env, pool = self.env, self.pool
        return timed_rate(lambda k: env.step(pool[k % len(pool)]), min_time, cpu=cpu)


@section("vector")
def bench_vector(args: argparse.Namespace) -> dict[str, Any]:
    """Batched agent-steps/s of BatchedFlockingEnv (B swarms of N robots, random actions) for several B."""
    n = args.robots_per_swarm
    load_before = load_average()
    rows = []
    for b in args.batch_sizes:
        bench = BatchedBench(b, n, args.scenario)
        rates = [bench.rate(args.min_time) for _ in range(args.repeats)]
        rate = statistics.median(rates)
        rows.append({"n_envs": b, "n_agents": n, "rows": b * n, "steps_per_s": rate, "env_steps_per_s": rate * b,
                     "agent_steps_per_s": rate * b * n, "ms_per_step": 1e3 / rate, "reset_ms": bench.reset_ms,
                     "neighbour_search": bench.venv.neighbour_search, "all_steps_per_s": rates})
        print(f"  B={b:5d} N={n}: {rate * b * n:12.0f} agent-steps/s", file=sys.stderr, flush=True)
        del bench
    table = format_table(rows, [("n_envs", "B", "d"), ("n_agents", "N", "d"), ("rows", "rows", "d"),
                                ("steps_per_s", "batched steps/s", ".1f"), ("env_steps_per_s", "env-steps/s", ".0f"),
                                ("agent_steps_per_s", "agent-steps/s", ".0f"), ("ms_per_step", "ms/step", ".3f"),
                                ("reset_ms", "reset ms", ".1f")])
    best = max(rows, key=lambda r: r["agent_steps_per_s"])
    table += (f"\nbest: {best['agent_steps_per_s']:.0f} agent-steps/s at B={best['n_envs']} "
              f"(scenario {args.scenario}, random actions)")
    training = _batched_vs_supersuit(args)
    table += "\n\n" + training["table"] + f"\nload average: before {load_before}, after {load_average()}"
    return {"rows": rows, "best": {"n_envs": best["n_envs"], "agent_steps_per_s": best["agent_steps_per_s"]},
            "training_vec_envs": training, "scenario": args.scenario, "load_average_before": load_before,
            "load_average_after": load_average(), "table": table}


def _batched_vs_supersuit(args: argparse.Namespace, copies: int = 4, n_agents: int = 20) -> dict[str, Any]:
    """train_rl's training VecEnv (its default 4 copies of 20 robots) against the field's route to SB3 for a
    ParallelEnv, SuperSuit's ``concat_vec_envs_v1(pettingzoo_env_to_vec_env_v1(env), B)`` (one FlockingEnv per
    copy, minimal infos, the same observations), alternating: agent-steps/s."""
    try:
        import supersuit as ss
    except ImportError:
        return {"skipped": "supersuit is not installed", "table": "training VecEnvs: skipped (pip install supersuit)"}
    from flockenv.env import FlockingEnv

    env = FlockingEnv(scenario=args.scenario, n_agents=n_agents, initial_states="random", max_steps=10**7,
                      infos="minimal", record_trajectory=False, **_bench_box(n_agents))
    theirs_env = ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), copies, num_cpus=0,
                                       base_class="stable_baselines3")
    theirs_env.reset()
    batched = BatchedBench(copies, n_agents, args.scenario)
    pool = batched.pool
    mine, theirs = [], []
    for _ in range(args.repeats):
        mine.append(batched.rate(args.min_time))
        theirs.append(timed_rate(lambda k: theirs_env.step(pool[k % len(pool)]), args.min_time))
    b, w = statistics.median(mine), statistics.median(theirs)
    rows = copies * n_agents
    table = (f"training VecEnvs, {copies} copies of {n_agents} robots: BatchedFlockingEnv {b * rows:.0f}, "
             f"SuperSuit concat_vec_envs of FlockingEnvs {w * rows:.0f} agent-steps/s -> {b / w:.1f}x")
    return {"copies": copies, "n_agents": n_agents, "batched_agent_steps_per_s": b * rows,
            "supersuit_agent_steps_per_s": w * rows, "ratio": b / w, "table": table}


def fit_exponent(n: Sequence[float], t: Sequence[float]) -> float:
    """Least-squares slope a of log t = a log N + c."""
    return float(np.polyfit(np.log(np.asarray(n, dtype=float)), np.log(np.asarray(t, dtype=float)), 1)[0])


@section("scale")
def bench_scale(args: argparse.Namespace) -> dict[str, Any]:
    """Single-swarm step cost vs N: FlockingEnv (ParallelEnv) and BatchedFlockingEnv(B=1), time ~ N^a fitted."""
    load_before = load_average()
    rows = []
    for n in args.scale_sizes:
        par, bat = ParallelBench(n, args.scenario), BatchedBench(1, n, args.scenario)
        lean = ParallelBench(n, args.scenario, infos="minimal")
        par_rates, bat_rates, lean_rates, par_cpu, bat_cpu = [], [], [], [], []
        for _ in range(args.repeats):  # alternate, so all see the same load
            par_rates.append(par.rate(args.min_time, par_cpu))
            lean_rates.append(lean.rate(args.min_time))
            bat_rates.append(bat.rate(args.min_time, bat_cpu))
        p, b, lm = statistics.median(par_rates), statistics.median(bat_rates), statistics.median(lean_rates)
        rows.append({"n_agents": n, "parallel_steps_per_s": p, "parallel_ms_per_step": 1e3 / p,
                     "parallel_minimal_infos_steps_per_s": lm,
                     "batched_steps_per_s": b, "batched_ms_per_step": 1e3 / b,
                     "parallel_cpu_steps_per_s": statistics.median(par_cpu),
                     "batched_cpu_steps_per_s": statistics.median(bat_cpu),
                     "batched_over_parallel": b / p, "neighbour_search": bat.venv.neighbour_search,
                     "parallel_all_steps_per_s": par_rates, "parallel_minimal_infos_all_steps_per_s": lean_rates,
                     "batched_all_steps_per_s": bat_rates})
        print(f"  N={n:5d}: ParallelEnv {p:9.1f} steps/s (minimal infos {lm:9.1f}), batched B=1 {b:9.1f} steps/s",
              file=sys.stderr, flush=True)
    sizes = [r["n_agents"] for r in rows]
    nlogn = [s * np.log(s) for s in sizes]
    fits: dict[str, Any] = {}
    for kind in ("parallel", "batched"):
        times = [r[f"{kind}_ms_per_step"] for r in rows]
        fits[kind] = {"a_all": fit_exponent(sizes, times)}
        if len(sizes) >= 2:
            fits[kind]["a_last_two"] = fit_exponent(sizes[-2:], times[-2:])
    fits["n_log_n"] = {"a_all": fit_exponent(sizes, nlogn)}
    if len(sizes) >= 2:
        fits["n_log_n"]["a_last_two"] = fit_exponent(sizes[-2:], nlogn[-2:])
    key = "a_last_two" if len(sizes) >= 2 else "a_all"
    for kind in ("parallel", "batched"):
        fits[kind]["no_faster_than_n_log_n"] = bool(fits[kind][key] <= fits["n_log_n"][key] + 1e-9)
    table = format_table(rows, [("n_agents", "N", "d"), ("parallel_steps_per_s", "ParallelEnv steps/s", ".1f"),
                                ("parallel_ms_per_step", "ms/step", ".3f"),
                                ("parallel_minimal_infos_steps_per_s", "ParallelEnv infos='minimal'", ".1f"),
                                ("batched_steps_per_s", "batched B=1 steps/s", ".1f"),
                                ("batched_ms_per_step", "ms/step", ".3f"),
                                ("batched_over_parallel", "batched/Parallel", ".1f"),
                                ("parallel_cpu_steps_per_s", "Parallel steps/CPU-s", ".1f"),
                                ("batched_cpu_steps_per_s", "batched steps/CPU-s", ".1f"),
                                ("neighbour_search", "search", "s")])
    span = f"N={sizes[-2]}..{sizes[-1]}" if len(sizes) >= 2 else ""
    for kind, label in (("parallel", "ParallelEnv"), ("batched", "batched B=1")):
        f = fits[kind]
        table += (f"\n{label}: time ~ N^a, a = {f['a_all']:.2f} over N={sizes[0]}..{sizes[-1]}"
                  + (f", a = {f['a_last_two']:.2f} over {span}" if "a_last_two" in f else "")
                  + f" (N log N: {fits['n_log_n'][key]:.2f}) -> "
                  + ("grows no faster than N log N" if f["no_faster_than_n_log_n"] else "grows FASTER than N log N"))
    table += f"\nload average: before {load_before}, after {load_average()}"
    return {"rows": rows, "fits": fits, "scenario": args.scenario, "load_average_before": load_before,
            "load_average_after": load_average(), "table": table}
