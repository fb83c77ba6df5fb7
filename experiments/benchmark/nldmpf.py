"""The ``nldmpf`` section: NLDMPF cost per agent-step against the original's, and IPOPT on the same NLPs."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, section

PAPER_S_PER_AGENT_STEP = {1: 0.057, 3: 0.109, 10: 0.279, 100: 0.527}
"""The original MATLAB implementation's average time per agent and step [s] (reference notes)."""


TRANSIENT = slice(3, 103)
"""Control steps of the transient (robots still far from the lattice, most SQP iterations) timed on their own."""


def time_nldmpf(n_sqp: int, steps: int, capture_every: int = 0, solver: str = "exact",
                startup: str = "original", qp_solver: str = "clarabel") -> tuple[dict[str, Any], list]:
    """Run NLDMPF on the paper's obstacle scenario; per-step wall times and (optionally) captured NLPs."""
    import flockenv
    from policies import NLDMPF
    from policies.rollout import run_episode

    policy = NLDMPF.from_paper("obstacles", n_sqp=n_sqp, solver=solver, startup=startup, qp_solver=qp_solver)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **policy.env_kwargs)
    captured = []

    def record(k, probs, start, result):
        if k % capture_every == 0:
            captured.append((probs, start))

    if capture_every:
        policy.on_solve = record  # NLDMPF's per-solve hook
    episode = run_episode(env, policy, seed=0, progress=False)
    n = env.scenario.n_agents
    stats = episode.policy_stats
    times = episode.act_time_s  # wall time of each control step (the policy's act)
    transient = times[TRANSIENT]
    row = {"solver": solver, "qp_solver": qp_solver, "n_sqp": n_sqp, "steps": steps, "n_agents": n,
           "ms_per_agent_step": 1e3 * float(np.median(times)) / n,
           "mean_ms_per_agent_step": 1e3 * float(times.mean()) / n,
           "transient_ms_per_agent_step": 1e3 * float(transient.mean()) / n if len(transient) else float("nan"),
           "ms_per_control_step": 1e3 * float(np.median(times)),
           "mean_sqp_iterations": stats["mean_sqp_iterations"], "qp_failures": stats["qp_failures"],
           "paper_ms_per_agent_step": 1e3 * PAPER_S_PER_AGENT_STEP[n_sqp]}
    row["speedup_vs_paper"] = row["paper_ms_per_agent_step"] / row["ms_per_agent_step"]
    return row, captured


def time_ipopt(captured: list, n_sqp: int = 10, max_problems: int = 60) -> dict[str, Any]:
    """IPOPT (CasADi) solving the same per-agent NLPs to convergence, against our SQP on them."""
    import flockenv
    from policies import NLDMPFConfig
    from policies.ipopt_reference import IpoptNLP
    from policies.ocp import NLDMPFProblem
    from policies.sqp import SQPSettings, SQPSolver

    cfg = NLDMPFConfig.from_paper("obstacles", n_sqp=n_sqp)
    model = flockenv.parallel_env(scenario="obstacles").model
    problem = NLDMPFProblem(model, cfg.horizon, cfg.epsilon, cfg.d, cfg.d_beta, cfg.weights)
    sqp = SQPSolver(problem)
    solvers: dict[tuple[int, int], IpoptNLP] = {}
    settings = SQPSettings(n_sqp=n_sqp, tol=cfg.sqp.tol)
    ipopt_s, sqp_s, gaps = [], [], []
    count = 0
    for probs, start in captured:
        for b in range(len(probs.x0)):
            if count >= max_problems:
                break
            one, s1 = probs.subset(np.array([b])), _subset_iterate(start, b)
            V, W = int(one.n_neighbours[0]), int(one.n_obstacles[0])
            one = _compact(one, V, W)
            s1 = _compact_iterate(s1, V, W)
            key = (V, W)
            if key not in solvers:  # compile once per shape, and warm both solvers' caches up
                solvers[key] = IpoptNLP(problem, V, W, tol=1e-8)
                solvers[key].solve(one, 0, s1)
                sqp.solve(one, s1, settings)
            t0 = time.perf_counter()
            U_ip, _, stats = solvers[key].solve(one, 0, s1)
            ipopt_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            result = sqp.solve(one, s1, settings)
            sqp_s.append(time.perf_counter() - t0)
            gaps.append(float(np.max(np.abs(result.iterate.U[0, 0] - U_ip[0]))))
            count += 1
    ipopt_ms, sqp_ms = 1e3 * float(np.median(ipopt_s)), 1e3 * float(np.median(sqp_s))
    return {"problems": count, "ipopt_ms_per_agent_step": ipopt_ms, "sqp_ms_per_agent_step": sqp_ms,
            "ipopt_over_sqp": ipopt_ms / sqp_ms, "median_first_input_gap": float(np.median(gaps)),
            "max_first_input_gap": float(np.max(gaps))}


def _subset_iterate(it, b: int):
    from policies.ocp import Iterate

    return Iterate(*(x[b:b + 1] for x in it.arrays()))


def _compact(probs, V: int, W: int):
    from policies.ocp import LocalProblems

    return LocalProblems(probs.x0, probs.nb_pred[:, :V], probs.nb_mask[:, :V], probs.beta[:, :W],
                         probs.beta_mask[:, :W], probs.x_ref, probs.has_ref)


def _compact_iterate(it, V: int, W: int):
    from policies.ocp import Iterate

    return Iterate(it.U, it.X, it.s_minus[..., :V], it.s_plus[..., :V], it.s_beta[..., :W])


@section("nldmpf")
def bench_nldmpf(args: argparse.Namespace) -> dict[str, Any]:
    """Wall time per agent-step and per 20-robot control step of NLDMPF on the obstacle run."""
    rows, captured = [], []
    from policies.nldmpf import SOLVERS

    for solver in (SOLVERS if args.solver == "both" else [args.solver]):
        for n_sqp in args.n_sqp:
            for qp_solver in dict.fromkeys(args.qp_solver if solver == "exact" else ["clarabel"]):
                capture = 50 if n_sqp == 10 and solver == "exact" and qp_solver == "clarabel" else 0
                row, cap = time_nldmpf(n_sqp, args.nldmpf_steps, capture_every=capture, solver=solver,
                                       qp_solver=qp_solver)
                captured += cap
                _add_ratios_to_clarabel(row, rows, ("solver", "n_sqp"),
                                        {"mean_ms_per_agent_step": "mean_ms_per_agent_step_vs_clarabel",
                                         "transient_ms_per_agent_step": "transient_ms_per_agent_step_vs_clarabel"})
                rows.append(row)
                print(f"  {solver} N_SQP={n_sqp} QPs by {qp_solver}: {row['mean_ms_per_agent_step']:.2f} ms per "
                      f"agent-step", file=sys.stderr, flush=True)
    table = format_table(rows, [("solver", "solver", "s"), ("qp_solver", "QPs", "s"), ("n_sqp", "N_SQP", "d"),
                                ("ms_per_agent_step", "ms/agent-step", ".2f"),
                                ("mean_ms_per_agent_step", "mean", ".2f"),
                                ("transient_ms_per_agent_step", "steps 3-103", ".2f"),
                                ("mean_ms_per_agent_step_vs_clarabel", "x clarabel", ".1f"),
                                ("transient_ms_per_agent_step_vs_clarabel", "x (3-103)", ".1f"),
                                ("ms_per_control_step", "ms/20-robot step", ".1f"),
                                ("mean_sqp_iterations", "SQP iters", ".2f"),
                                ("paper_ms_per_agent_step", "paper ms", ".0f"),
                                ("speedup_vs_paper", "x paper", ".0f")])
    result: dict[str, Any] = {"rows": rows, "table": table}
    try:
        import casadi  # noqa: F401
    except ImportError:
        result["ipopt"] = "casadi not installed (pip install -e '.[test]')"
        return result
    if captured:
        ip = time_ipopt(captured)
        result["ipopt"] = ip
        result["table"] += (f"\nIPOPT (CasADi) on the same per-agent NLPs ({ip['problems']} problems, to 1e-8): "
                            f"{ip['ipopt_ms_per_agent_step']:.2f} ms vs SQP {ip['sqp_ms_per_agent_step']:.2f} ms "
                            f"per agent-step -> IPOPT/SQP = {ip['ipopt_over_sqp']:.1f}x; first-input gap median "
                            f"{ip['median_first_input_gap']:.1e}, max {ip['max_first_input_gap']:.1e}")
    return result


def _add_ratios_to_clarabel(row: dict[str, Any], rows: list[dict[str, Any]], same: tuple[str, ...],
                            ratios: dict[str, str]) -> None:
    """``row[name] = clarabel[key] / row[key]`` for each ``key: name`` of ``ratios``, against the Clarabel row of
    ``rows`` timed in the same run with the same ``same`` fields (NaN where there is none)."""
    base = next((r for r in rows if r["qp_solver"] == "clarabel" and all(r[k] == row[k] for k in same)), None)
    for key, name in ratios.items():
        row[name] = base[key] / row[key] if base is not None else float("nan")


def scaled_swarm_options(n: int, scenario: str = "obstacles") -> dict[str, Any]:
    """Scenario options of ``n`` robots at the paper's density (:func:`flockenv.scenarios.scaled_start_box`)."""
    import flockenv
    from flockenv.scenarios import scaled_start_box

    return scaled_start_box(flockenv.make_scenario(scenario), n)


def time_nldmpf_swarm(n: int, steps: int, qp_solver: str, seed: int = 0, workers: int = 1) -> dict[str, Any]:
    """Wall time of each NLDMPF control step (all agents' SQPs) for ``n`` robots from a random start."""
    import flockenv
    from policies import NLDMPF
    from policies.rollout import run_episode

    policy = NLDMPF.from_paper("obstacles", qp_solver=qp_solver, workers=workers)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="random", max_steps=steps,
                                **policy.env_kwargs, **scaled_swarm_options(n))
    episode = run_episode(env, policy, seed=seed, progress=False)
    times = 1e3 * episode.act_time_s
    stats = episode.policy_stats
    budget = 1e3 * policy.dt
    row = {"n_agents": n, "qp_solver": qp_solver, "workers": workers, "steps": steps,
           "mean_ms_per_control_step": float(times.mean()),
           "max_ms_per_control_step": float(times.max()), "real_time_budget_ms": budget,
           "x_real_time": budget / float(times.mean()), "ms_per_agent_step": float(times.mean()) / n,
           "mean_sqp_iterations": stats["mean_sqp_iterations"], "qp_failures": stats["qp_failures"]}
    from policies.nldmpf import PHASES

    for phase in PHASES:  # the controller's own clock (NLDMPF.stats): the share of each phase of its wall time
        row[f"share_{phase}"] = stats[f"time_{phase}_s"] / stats["wall_time_s"]
    return row


@section("nldmpf-scale")
def bench_nldmpf_scale(args: argparse.Namespace) -> dict[str, Any]:
    """NLDMPF's control step against the 300 ms real-time budget, N robots at the paper's density, per QP backend."""
    rows = []
    for n in args.nldmpf_sizes:
        for qp_solver in dict.fromkeys(args.qp_solver):
            for workers in dict.fromkeys(args.nldmpf_workers if qp_solver == "batched" else [1]):
                row = time_nldmpf_swarm(n, args.nldmpf_scale_steps, qp_solver, workers=workers)
                _add_ratios_to_clarabel(row, rows, ("n_agents",), {"mean_ms_per_control_step": "vs_clarabel"})
                rows.append(row)
                print(f"  N={n:5d} QPs by {qp_solver}, {workers} worker(s): {row['mean_ms_per_control_step']:.1f} ms "
                      f"per control step (max {row['max_ms_per_control_step']:.1f})", file=sys.stderr, flush=True)
    table = format_table(rows, [("n_agents", "N", "d"), ("qp_solver", "QPs", "s"), ("workers", "workers", "d"),
                                ("steps", "steps", "d"),
                                ("mean_ms_per_control_step", "ms/control step", ".1f"),
                                ("max_ms_per_control_step", "hardest", ".1f"),
                                ("x_real_time", "x real time", ".2f"), ("ms_per_agent_step", "ms/agent-step", ".3f"),
                                ("mean_sqp_iterations", "SQP iters", ".2f"), ("vs_clarabel", "x clarabel", ".1f")])
    from policies.nldmpf import PHASES

    shares = format_table([{**row, **{f"share_{p}": 100 * row[f"share_{p}"] for p in PHASES}} for row in rows],
                          [("n_agents", "N", "d"), ("qp_solver", "QPs", "s"), ("workers", "workers", "d")]
                          + [(f"share_{p}", f"{p} %", ".1f") for p in PHASES])
    return {"rows": rows, "table": table + "\n\nshare of each phase of the control step's wall time:\n" + shares}
