"""Safety of policies with and without the safety shield, over swarm sizes (docs/safety.md).

Every policy spec (``shielded:SPEC`` puts one inside the shield, :mod:`policies.shield`) flies the obstacle scenario
from ``--seeds`` random starts of each size N of ``--sizes`` at the paper's density (the start box grown with
sqrt(N / 20), :func:`flockenv.scenarios.scaled_start_box`; robots at least ``--min-separation`` apart and 1 m
outside every obstacle, :func:`random_start`), and with
``--paper`` also the paper's start (N = 20). Each run's row: the smallest centre distance of any two robots at any
sample (first seconds included), the collision and obstacle-entry samples (:func:`flockenv.metrics.collision_counts`'
rule), J_q,final, t_o, min(d_o), the RMS input, the shield's counters; each run is kept in ``OUT/runs/`` as it ends
(``--resume`` continues). The table counts, per policy and size, the runs with a collision (two centres closer than
1 m after the first 5 s or closer than they started) and with an obstacle entry::

    python -m experiments.shield_sizes --policies zero shielded:zero random shielded:random distilled \\
        shielded:distilled --sizes 20 --seeds 10 --paper
    python -m experiments.shield_sizes --policies distilled shielded:distilled nldmpf --qp-solver batched \\
        --sizes 10 20 40 80 160 --seeds 3
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments.compare import _file_safe
from experiments.io import claim_output_dir, json_float, usage_error, write_csv, write_json
from experiments.nldmpf_cli import (
    add_nldmpf_arguments,
    check_nldmpf_arguments,
    check_policy_specs,
    nldmpf_options,
)
from experiments.sweep import Run, add_sweep_arguments, check_sweep_arguments, run_sweep
from flockenv import metrics
from policies.registry import make_env, make_policy

SCENARIO = "obstacles"
PAPER_N = 20
OBSTACLE_CLEARANCE = 1.0
"""[m] a random start keeps every robot at least this far outside every obstacle (:func:`random_start`)."""


def random_start(n_agents: int, seed: int, min_separation: float) -> tuple[np.ndarray, int]:
    """The env's random start of ``seed``: ``n_agents`` robots ``min_separation`` apart in the start box of the
    paper's density, every robot :data:`OBSTACLE_CLEARANCE` outside every obstacle
    (:func:`flockenv.scenarios.clear_random_start`). Returns the states and how many robots were placed again."""
    from flockenv.scenarios import clear_random_start, make_scenario, scaled_start_box

    sc = make_scenario(SCENARIO, min_separation=min_separation,
                       **scaled_start_box(make_scenario(SCENARIO), n_agents))
    return clear_random_start(sc, seed, OBSTACLE_CLEARANCE)


def min_centre_distance(states: np.ndarray) -> float:
    """The smallest distance between two robot centres at any sample of a trajectory (T, N, n) (inf for N = 1)."""
    if states.shape[1] < 2:
        return math.inf
    best = math.inf
    for x in states:  # one sample at a time: (N, N) per sample, not (T, N, N)
        q = x[:, :2]
        i, j, dist = metrics.neighbour_pairs(q, best if math.isfinite(best) else 1e9, return_distance=True)
        if len(dist):
            best = min(best, float(dist.min()))
    return best


def size_run(spec: str, n_agents: int, seed: int, start: str, duration: float | None, min_separation: float,
             nldmpf: dict[str, Any] | None = None) -> dict[str, Any]:
    """One run: ``spec`` on the obstacle scenario with ``n_agents`` robots from ``start`` ("paper", or "random":
    the seed's start at the paper's density, robots ``min_separation`` apart); its row (module docstring)."""
    from flockenv.scenarios import make_scenario, scaled_start_box
    from policies.rollout import run_episode

    policy = make_policy(spec, SCENARIO, nldmpf, seed=seed)
    options: dict[str, Any] = {} if duration is None else {"duration": duration}
    moved = 0
    if start == "paper":
        if n_agents != PAPER_N:
            raise ValueError(f"the paper's start has {PAPER_N} robots, not {n_agents}")
        env = make_env(policy, SCENARIO, initial_states="paper", **options)
    else:
        states, moved = random_start(n_agents, seed, min_separation)
        env = make_env(policy, SCENARIO, initial_states=states, min_separation=min_separation,
                       **scaled_start_box(make_scenario(SCENARIO), n_agents), **options)
    t0 = time.perf_counter()
    record = run_episode(env, policy, seed=seed, progress=False, safety_radius=metrics.SAFETY_RADIUS)
    wall = time.perf_counter() - t0
    s = record.summary
    stats = record.policy_stats
    return {"policy": policy.name, "n_agents": n_agents, "start": start, "seed": seed, "robots_placed_again": moved,
            "min_centre_distance": min_centre_distance(record.states), "collisions": int(s["collisions"]),
            "obstacle_entries": int(s["obstacle_entries"]), "J_q_final": s["J_q_final"], "t_o": s["t_o"],
            "min_d_o": s["min_d_o"], "rms_input": s["rms_input"],
            "max_speed": float(np.abs(record.states[..., 3]).max()),
            "shield_active": stats.get("shield_active"), "shield_infeasible": stats.get("shield_infeasible"),
            "shield_min_barrier": stats.get("shield_min_barrier"), "wall_time_s": wall,
            "ms_per_agent_step": 1e3 * float(record.act_time_s.mean()) / n_agents}


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (policy, N, start kind): runs, runs with a collision / an entry, the smallest centre distance,
    mean J_q,final (finite ones), mean and largest t_o, the shield's infeasible agent-steps, the mean wall time."""
    groups: dict[tuple[str, int, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["policy"], row["n_agents"], row["start"]), []).append(row)
    out = []
    for (policy, n, start), group in groups.items():
        jq = np.array([json_float(r["J_q_final"]) for r in group])
        out.append({"policy": policy, "n_agents": n, "start": start, "runs": len(group),
                    "runs_with_collision": sum(r["collisions"] > 0 for r in group),
                    "runs_with_entry": sum(r["obstacle_entries"] > 0 for r in group),
                    "min_centre_distance": min(json_float(r["min_centre_distance"]) for r in group),
                    "J_q_final": float(jq[np.isfinite(jq)].mean()) if np.isfinite(jq).any() else math.inf,
                    "finite_J_q": int(np.isfinite(jq).sum()),
                    "t_o": float(np.mean([json_float(r["t_o"]) for r in group])),
                    "t_o_max": float(np.max([json_float(r["t_o"]) for r in group])),
                    "shield_infeasible": sum(int(r["shield_infeasible"] or 0) for r in group),
                    "wall_time_s": float(np.mean([r["wall_time_s"] for r in group]))})
    return out


def markdown(summary: list[dict[str, Any]]) -> str:
    """The summary as a Markdown table (docs/safety.md's)."""
    lines = ["| policy | N | start | runs with a collision / entry | min centre distance [m] | J_q,final "
             "| t_o [s] (largest) "
             "| infeasible agent-steps | wall time per run [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for r in summary:
        start = "paper" if r["start"] == "paper" else f"{r['runs']} random"
        jq = f"{r['J_q_final']:.3f}" + ("" if r["finite_J_q"] == r["runs"] else f" ({r['finite_J_q']} finite)")
        t_o = f"{r['t_o']:.1f} ({r['t_o_max']:.1f})"
        lines.append(f"| {r['policy']} | {r['n_agents']} | {start} | {r['runs_with_collision']} / "
                     f"{r['runs_with_entry']} | {r['min_centre_distance']:.2f} | {jq} | {t_o} | "
                     f"{r['shield_infeasible']} | {r['wall_time_s']:.1f} |")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Safety with and without the shield over swarm sizes.")
    parser.add_argument("--policies", nargs="+", required=True,
                        help="policy specs (policies.registry), shielded:SPEC inside the shield")
    parser.add_argument("--sizes", type=int, nargs="+", default=[PAPER_N], help="swarm sizes N")
    parser.add_argument("--seeds", type=int, default=10, help="random starts per size (seeds 0, 1, ...)")
    parser.add_argument("--paper", action="store_true", help="also the paper's start (N = 20)")
    parser.add_argument("--min-separation", type=float, default=2.0, metavar="M",
                        help="random starts at least M m apart (default 2)")
    parser.add_argument("--duration", type=float, default=None, help="simulated seconds (default 300)")
    parser.add_argument("--out", default="results/shield_sizes")
    add_nldmpf_arguments(parser)
    add_sweep_arguments(parser)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    check_sweep_arguments(parser, args)
    check_nldmpf_arguments(parser, args)
    check_policy_specs(parser, args.policies)
    if min(args.sizes) < 1:
        parser.error(f"--sizes must all be >= 1, got {args.sizes}")
    if args.seeds < 0 or (args.seeds == 0 and not args.paper):
        parser.error("give --seeds >= 1 or --paper")
    if not (math.isfinite(args.min_separation) and args.min_separation >= 0):
        parser.error(f"--min-separation must be a finite distance >= 0, got {args.min_separation}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive, finite number of seconds, got {args.duration}")
    return args


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    nldmpf = nldmpf_options(args)
    try:
        names = [make_policy(spec, SCENARIO, nldmpf).name for spec in args.policies]
    except (ValueError, OSError, KeyError) as err:
        usage_error(f"--policies: {err}")
    if len(set(names)) != len(names):
        usage_error(f"--policies: {names} name a policy twice: name them apart (NAME=SPEC)")
    out = claim_output_dir(args.out, args.force, args.resume)
    runs = []
    for spec, name in zip(args.policies, names, strict=True):
        starts = [(PAPER_N, "paper", 0)] if args.paper else []
        starts += [(n, "random", seed) for n in args.sizes for seed in range(args.seeds)]
        for n, start, seed in starts:
            settings = {"spec": spec, "n_agents": n, "seed": seed, "start": start, "duration": args.duration,
                        "min_separation": args.min_separation}
            if nldmpf:
                settings["nldmpf"] = dict(nldmpf)
            runs.append(Run(f"{_file_safe(name)}_N{n}_{start}{seed}", settings))
    rows = run_sweep(size_run, runs, out / "runs", workers=args.workers, address=args.address, resume=args.resume,
                     progress=not args.no_progress, desc="shield runs")
    summary = summarise(rows)
    write_json(out / "runs.json", rows)
    write_json(out / "summary.json", summary)
    write_csv(out / "summary.csv", summary)
    table = markdown(summary)
    (out / "table.md").write_text(table + "\n")
    print(table)
    print(f"\nresults written to {out.resolve()}")
    return out


if __name__ == "__main__":
    main()
