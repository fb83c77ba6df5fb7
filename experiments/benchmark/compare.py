"""The ``compare`` section: MPE2 and VMAS side by side with our envs."""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from typing import Any

from experiments.benchmark.common import format_table, load_average, section
from experiments.benchmark.others import OtherSimulators
from experiments.benchmark.vector import BatchedBench, ParallelBench


@section("compare")
def bench_compare(args: argparse.Namespace) -> dict[str, Any]:
    """Side by side, in one run: MPE2 simple_spread vs our single env, VMAS flocking vs our batched env."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    other = OtherSimulators(args.python)
    try:
        versions = other("versions")
        result: dict[str, Any] = {"other": versions, "load_average_before": load_average()}
        lines = [f"other simulators: {versions['python']} (mpe2 {versions['mpe2']}, vmas {versions['vmas']}, "
                 f"torch {versions['torch']}, default {versions.get('torch_default_threads')} torch threads)"]
        if versions["mpe2"] is None and versions["vmas"] is None:
            note = ("mpe2 and vmas are not importable; pip install mpe2 vmas into a venv and pass its interpreter "
                    "with --python (see the module docstring)")
            print(f"  {note}", file=sys.stderr)
            return {**result, "skipped": note, "table": note}
        n = args.robots_per_swarm
        if versions["mpe2"] is not None:
            result["single"] = _compare_single(args, other, n)
            lines.append(result["single"]["table"])
        if versions["vmas"] is not None:
            result["batched"] = _compare_batched(args, other, n)
            lines.append(result["batched"]["table"])
        result["load_average_after"] = load_average()
        lines.append(f"load average: before {result['load_average_before']}, after {result['load_average_after']}")
        result["table"] = "\n\n".join(lines)
        return result
    finally:
        other.close()


def _compare_single(args: argparse.Namespace, other: OtherSimulators, n: int) -> dict[str, Any]:
    par, bat = ParallelBench(n, args.scenario), BatchedBench(1, n, args.scenario)
    lean = ParallelBench(n, args.scenario, infos="minimal")
    rates: dict[str, list[float]] = {"mpe2": [], "parallel": [], "parallel_minimal_infos": [], "batched": []}
    for _ in range(args.repeats):  # alternate the four
        rates["mpe2"].append(other("mpe2", n_agents=n, min_time=args.min_time))
        rates["parallel"].append(par.rate(args.min_time))
        rates["parallel_minimal_infos"].append(lean.rate(args.min_time))
        rates["batched"].append(bat.rate(args.min_time))
    med = {k: statistics.median(v) for k, v in rates.items()}
    rows = [{"env": "MPE2 simple_spread ParallelEnv", "steps_per_s": med["mpe2"], "ratio": 1.0},
            {"env": "FlockingEnv ParallelEnv", "steps_per_s": med["parallel"], "ratio": med["parallel"] / med["mpe2"]},
            {"env": "FlockingEnv ParallelEnv, infos='minimal'", "steps_per_s": med["parallel_minimal_infos"],
             "ratio": med["parallel_minimal_infos"] / med["mpe2"]},
            {"env": "BatchedFlockingEnv B=1", "steps_per_s": med["batched"], "ratio": med["batched"] / med["mpe2"]}]
    for row in rows:
        row["agent_steps_per_s"] = row["steps_per_s"] * n
    table = f"single env, {n} agents (steps/s, median of {args.repeats} alternating repeats):\n" + format_table(
        rows, [("env", "env", "s"), ("steps_per_s", "steps/s", ".1f"), ("agent_steps_per_s", "agent-steps/s", ".0f"),
               ("ratio", "x MPE2", ".2f")])
    return {"n_agents": n, "rows": rows, "all_steps_per_s": rates, "parallel_over_mpe2": rows[1]["ratio"],
            "parallel_minimal_infos_over_mpe2": rows[2]["ratio"], "batched_over_mpe2": rows[3]["ratio"],
            "table": table}


def _compare_batched(args: argparse.Namespace, other: OtherSimulators, n: int) -> dict[str, Any]:
    threads = args.torch_threads
    rows = []
    for b in args.vmas_batch_sizes:
        ours = BatchedBench(b, n, args.scenario)
        mine: list[float] = []
        theirs: dict[int, list[float]] = {t: [] for t in threads}
        for _ in range(args.repeats):  # alternate: ours, VMAS with each thread count, ours, ...
            mine.append(ours.rate(args.min_time))
            for t in threads:
                theirs[t].append(other("vmas", n_envs=b, n_agents=n, min_time=args.min_time, torch_threads=t))
        del ours
        m = statistics.median(mine)
        per_thread = {t: statistics.median(v) for t, v in theirs.items()}
        best_t = max(per_thread, key=per_thread.get)
        row = {"n_envs": b, "n_agents": n, "ours_agent_steps_per_s": m * b * n,
               "vmas_agent_steps_per_s": per_thread[best_t] * b * n, "vmas_torch_threads": best_t,
               "vmas_env_steps_per_s": per_thread[best_t] * b, "ratio": m / per_thread[best_t],
               "ours_all_steps_per_s": mine, "vmas_all_steps_per_s": {str(t): v for t, v in theirs.items()}}
        for t in threads:
            row[f"vmas_t{t}"] = per_thread[t] * b * n
        rows.append(row)
        print(f"  B={b:5d}: ours {m * b * n:12.0f}, VMAS {row['vmas_agent_steps_per_s']:12.0f} agent-steps/s",
              file=sys.stderr, flush=True)
    best_ours = max(rows, key=lambda r: r["ours_agent_steps_per_s"])
    best_vmas = max(rows, key=lambda r: r["vmas_agent_steps_per_s"])
    ratio = best_ours["ours_agent_steps_per_s"] / best_vmas["vmas_agent_steps_per_s"]
    columns = [("n_envs", "B", "d"), ("ours_agent_steps_per_s", "ours", ".0f")]
    columns += [(f"vmas_t{t}", f"VMAS {t} thr" if t else "VMAS default thr", ".0f") for t in threads]
    columns += [("vmas_env_steps_per_s", "VMAS best env-steps/s", ".0f"), ("ratio", "ours/VMAS best", ".1f")]
    table = (f"batched, {n} agents per env (agent-steps/s; VMAS flocking on CPU, torch; median of {args.repeats} "
             "alternating repeats):\n" + format_table(rows, columns)
             + f"\nbest: ours {best_ours['ours_agent_steps_per_s']:.0f} (B={best_ours['n_envs']}) vs VMAS "
               f"{best_vmas['vmas_agent_steps_per_s']:.0f} (B={best_vmas['n_envs']}, "
               f"{best_vmas['vmas_torch_threads'] or 'default'} torch threads) -> {ratio:.1f}x")
    return {"n_agents": n, "rows": rows, "best_ours": best_ours["n_envs"], "best_vmas": best_vmas["n_envs"],
            "best_over_best": ratio, "table": table}
