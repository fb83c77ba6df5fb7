"""Speed benchmarks of the project, one section per component.

    python -m experiments.benchmark env            # ParallelEnv steps/s
    python -m experiments.benchmark vector         # BatchedFlockingEnv agent-steps/s for B = 1 .. 4096
    python -m experiments.benchmark scale          # single-swarm step cost vs N, fitted exponent
    python -m experiments.benchmark compare --python /tmp/benchvenv/bin/python   # vs MPE2 and VMAS
    python -m experiments.benchmark all            # every registered section
    python experiments/benchmark.py env --out results/benchmark --repeats 5

``compare`` times MPE2's simple_spread and VMAS's flocking scenario side by side with our envs,
alternating repeats. It runs them in this interpreter when ``mpe2`` and ``vmas`` import here
(``pip install -e '.[bench]'``), else in a worker process of the interpreter given by ``--python``,
e.g. a venv that reuses this one's packages (torch included) and adds only theirs::

    python -m venv /tmp/benchvenv
    echo "import site; site.addsitedir('$(python -c 'import site; print(site.getsitepackages()[0])')')" \
        > /tmp/benchvenv/lib/python3.11/site-packages/zz_parent.pth
    /tmp/benchvenv/bin/pip install mpe2 vmas      # check that it keeps torch: pip install --dry-run

Each section is a function ``(args) -> dict`` registered in :data:`SECTIONS`; its result is
printed as a table and merged into ``<out>/benchmark.json`` under the section's name (other
sections already in the file are kept). Timings use ``time.perf_counter``; every figure is the
median over ``--repeats`` repeats. Add a section (e.g. ``nldmpf``, ``vector``, ``scale``) by
writing a function and registering it with :func:`section`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SECTIONS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {}
"""Benchmark sections by name; ``all`` runs every one of them."""


def section(name: str) -> Callable:
    """Register a benchmark section under ``name``."""

    def register(fn: Callable[[argparse.Namespace], dict[str, Any]]) -> Callable:
        SECTIONS[name] = fn
        return fn

    return register


# ------------------------------------------------------------------ env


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


# ------------------------------------------------------------------ nldmpf

PAPER_S_PER_AGENT_STEP = {1: 0.057, 3: 0.109, 10: 0.279, 100: 0.527}
"""The original MATLAB implementation's average time per agent and step [s] (reference notes)."""


def time_nldmpf(n_sqp: int, steps: int, capture_every: int = 0, solver: str = "exact",
                startup: str = "original") -> tuple[dict[str, Any], list]:
    """Run NLDMPF on the paper's obstacle scenario; per-step wall times and (optionally) captured NLPs."""
    import flockenv
    from policies import NLDMPF

    policy = NLDMPF.from_paper("obstacles", n_sqp=n_sqp, solver=solver, startup=startup)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **policy.env_kwargs)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    captured = []
    solve = policy.problem.solve

    def recording_solve(probs, start, settings):
        if capture_every and policy.k % capture_every == 0:
            captured.append((probs, start))
        return solve(probs, start, settings)

    policy.problem.solve = recording_solve
    times = []
    while env.agents:
        t0 = time.perf_counter()
        actions = policy.act(obs)
        times.append(time.perf_counter() - t0)
        obs, *_ = env.step(actions)
    n = env.scenario.n_agents
    stats = policy.stats()
    times = np.asarray(times)
    row = {"solver": solver, "n_sqp": n_sqp, "steps": steps, "n_agents": n,
           "ms_per_agent_step": 1e3 * float(np.median(times)) / n,
           "mean_ms_per_agent_step": 1e3 * float(times.mean()) / n,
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
    from policies.sqp import NLDMPFProblem, SQPSettings

    cfg = NLDMPFConfig.from_paper("obstacles", n_sqp=n_sqp)
    model = flockenv.parallel_env(scenario="obstacles").model
    problem = NLDMPFProblem(model, cfg.horizon, cfg.epsilon, cfg.d, cfg.d_beta, cfg.weights)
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
                problem.solve(one, s1, settings)
            t0 = time.perf_counter()
            U_ip, _, stats = solvers[key].solve(one, 0, s1)
            ipopt_s.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            result = problem.solve(one, s1, settings)
            sqp_s.append(time.perf_counter() - t0)
            gaps.append(float(np.max(np.abs(result.iterate.U[0, 0] - U_ip[0]))))
            count += 1
    ipopt_ms, sqp_ms = 1e3 * float(np.median(ipopt_s)), 1e3 * float(np.median(sqp_s))
    return {"problems": count, "ipopt_ms_per_agent_step": ipopt_ms, "sqp_ms_per_agent_step": sqp_ms,
            "ipopt_over_sqp": ipopt_ms / sqp_ms, "median_first_input_gap": float(np.median(gaps)),
            "max_first_input_gap": float(np.max(gaps))}


def _subset_iterate(it, b: int):
    from policies.sqp import Iterate

    return Iterate(*(x[b:b + 1] for x in it.arrays()))


def _compact(probs, V: int, W: int):
    from policies.sqp import LocalProblems

    return LocalProblems(probs.x0, probs.nb_pred[:, :V], probs.nb_mask[:, :V], probs.beta[:, :W],
                         probs.beta_mask[:, :W], probs.x_ref, probs.has_ref)


def _compact_iterate(it, V: int, W: int):
    from policies.sqp import Iterate

    return Iterate(it.U, it.X, it.s_minus[..., :V], it.s_plus[..., :V], it.s_beta[..., :W])


@section("nldmpf")
def bench_nldmpf(args: argparse.Namespace) -> dict[str, Any]:
    """Wall time per agent-step and per 20-robot control step of NLDMPF on the obstacle run."""
    rows, captured = [], []
    from policies.nldmpf import SOLVERS

    for solver in (SOLVERS if args.solver == "both" else [args.solver]):
        for n_sqp in args.n_sqp:
            capture = 50 if n_sqp == 10 and solver == "exact" else 0
            row, cap = time_nldmpf(n_sqp, args.nldmpf_steps, capture_every=capture, solver=solver)
            captured += cap
            rows.append(row)
            print(f"  {solver} N_SQP={n_sqp}: {row['ms_per_agent_step']:.2f} ms per agent-step", file=sys.stderr,
                  flush=True)
    table = format_table(rows, [("solver", "solver", "s"), ("n_sqp", "N_SQP", "d"),
                                ("ms_per_agent_step", "ms/agent-step", ".2f"),
                                ("mean_ms_per_agent_step", "mean", ".2f"),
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


# ------------------------------------------------------------------ vector, scale, compare
#
# Rates are measured adaptively: each repeat steps until it has run ``--min-time`` seconds and at
# least 3 steps, after a warm-up; the figure is the median over ``--repeats`` repeats. Where two
# simulators are compared, their repeats alternate (ours, theirs, ours, ...) so that both see the
# same load on this shared machine, and the ratio is the ratio of the medians.


def load_average() -> list[float] | None:
    return [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None


def timed_rate(step: Callable[[int], Any], min_time: float, min_steps: int = 3, warmup: int = 2,
               cpu: list[float] | None = None) -> float:
    """Steps per second of ``step(k)`` (k = 0, 1, ...): at least ``min_steps`` steps and ``min_time`` seconds.

    The rate is wall-clock (``time.perf_counter``); with ``cpu`` given, the rate in this process's CPU time
    (``time.process_time``, less sensitive to other jobs on a shared machine) is appended to it.
    """
    for k in range(warmup):
        step(k)
    count = 0
    c0 = time.process_time()
    t0 = time.perf_counter()
    while True:
        step(count)
        count += 1
        elapsed = time.perf_counter() - t0
        if count >= min_steps and elapsed >= min_time:
            if cpu is not None:
                cpu.append(count / max(time.process_time() - c0, 1e-9))
            return count / elapsed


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
    training = _batched_vs_swarm_vec_env(args)
    table += "\n\n" + training["table"] + f"\nload average: before {load_before}, after {load_average()}"
    return {"rows": rows, "best": {"n_envs": best["n_envs"], "agent_steps_per_s": best["agent_steps_per_s"]},
            "training_vec_envs": training, "scenario": args.scenario, "load_average_before": load_before,
            "load_average_after": load_average(), "table": table}


def _batched_vs_swarm_vec_env(args: argparse.Namespace, copies: int = 4, n_agents: int = 20) -> dict[str, Any]:
    """The two training VecEnvs of train_rl (its default 4 copies of 20 robots), alternating: agent-steps/s."""
    from flockenv.sb3_vec import SwarmVecEnv

    swarm = SwarmVecEnv(n_envs=copies, scenario=args.scenario, n_agents=n_agents, initial_states="random",
                        max_steps=10**7, seed=0, **_bench_box(n_agents))
    swarm.reset()
    batched = BatchedBench(copies, n_agents, args.scenario)
    pool = batched.pool
    mine, theirs = [], []
    for _ in range(args.repeats):
        mine.append(batched.rate(args.min_time))
        theirs.append(timed_rate(lambda k: swarm.step(pool[k % len(pool)]), args.min_time))
    b, w = statistics.median(mine), statistics.median(theirs)
    rows = copies * n_agents
    table = (f"training VecEnvs, {copies} copies of {n_agents} robots: BatchedFlockingEnv {b * rows:.0f}, "
             f"SwarmVecEnv {w * rows:.0f} agent-steps/s -> {b / w:.1f}x")
    return {"copies": copies, "n_agents": n_agents, "batched_agent_steps_per_s": b * rows,
            "swarm_agent_steps_per_s": w * rows, "ratio": b / w, "table": table}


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


# ---- the other simulators (run in this interpreter, or in a worker process of another one: --python)

_CACHE: dict[tuple, Any] = {}
_TORCH_DEFAULT_THREADS: dict[str, int] = {}


def other_versions() -> dict[str, Any]:
    """Versions of mpe2, vmas and torch importable here (an entry is None when the package is missing)."""
    out: dict[str, Any] = {"python": sys.executable, "numpy": np.__version__}
    for name in ("mpe2", "vmas", "torch"):
        try:
            module = __import__(name)
            out[name] = getattr(module, "__version__", "?")
        except ImportError:
            out[name] = None
    if out["torch"] is not None:
        import torch

        out["torch_default_threads"] = torch.get_num_threads()
    return out


def mpe2_simple_spread():
    """MPE2's newest simple_spread module (mpe2 1.1 ships ``simple_spread_v3``, 1.2 ``simple_spread_v4``)."""
    import importlib
    import pkgutil

    import mpe2

    versions = sorted((int(m.name.rsplit("_v", 1)[1]), m.name) for m in pkgutil.iter_modules(mpe2.__path__)
                      if m.name.startswith("simple_spread_v"))
    if not versions:
        raise ImportError(f"mpe2 {getattr(mpe2, '__version__', '?')} has no simple_spread module")
    return importlib.import_module(f"mpe2.{versions[-1][1]}")


def mpe2_rate(n_agents: int, min_time: float, seed: int = 0) -> float:
    """ParallelEnv steps/s of MPE2's simple_spread with N agents (default discrete actions, random)."""
    key = ("mpe2", n_agents)
    if key not in _CACHE:
        simple_spread = mpe2_simple_spread()
        env = simple_spread.parallel_env(N=n_agents, max_cycles=10**7)
        env.reset(seed=seed)
        for agent in env.possible_agents:
            env.action_space(agent).seed(seed)
        pool = [{a: env.action_space(a).sample() for a in env.agents} for _ in range(8)]
        _CACHE[key] = (env, pool)
    env, pool = _CACHE[key]
    return timed_rate(lambda k: env.step(pool[k % len(pool)]), min_time)


def vmas_rate(n_envs: int, n_agents: int, min_time: float, torch_threads: int, seed: int = 0) -> float:
    """Batched steps/s of VMAS's flocking scenario (N agents, B envs, CPU, continuous random actions)
    with ``torch_threads`` intra-op threads."""
    key = ("vmas", n_envs, n_agents)
    if key not in _CACHE:
        _CACHE.clear()  # one VMAS batch at a time: the large ones hold much memory
        import torch
        import vmas

        env = vmas.make_env("flocking", num_envs=n_envs, device="cpu", continuous_actions=True, n_agents=n_agents,
                            seed=seed)
        env.reset()
        pool = [[env.get_random_action(agent) for agent in env.agents] for _ in range(4)]
        _CACHE[key] = (env, pool, torch)
    env, pool, torch = _CACHE[key]
    _TORCH_DEFAULT_THREADS.setdefault("n", torch.get_num_threads())  # before any set_num_threads
    torch.set_num_threads(torch_threads or _TORCH_DEFAULT_THREADS["n"])
    with torch.no_grad():
        return timed_rate(lambda k: env.step(pool[k % len(pool)]), min_time)


OTHER_FNS: dict[str, Callable[..., Any]] = {"versions": other_versions, "mpe2": mpe2_rate, "vmas": vmas_rate}
_WORKER_TAG = "@@bench-worker "


def worker_loop() -> None:
    """Serve :data:`OTHER_FNS` over stdin/stdout, one JSON request and one tagged JSON answer per line."""
    for line in sys.stdin:
        request = json.loads(line)
        try:
            answer = {"ok": OTHER_FNS[request["fn"]](**request.get("kwargs", {}))}
        except Exception as err:  # report it to the parent; the worker keeps serving
            answer = {"error": f"{type(err).__name__}: {err}"}
        sys.stdout.write(_WORKER_TAG + json.dumps(answer) + "\n")
        sys.stdout.flush()


class OtherSimulators:
    """Calls :data:`OTHER_FNS` here, or in a persistent worker process running ``python`` (``--python``)."""

    def __init__(self, python: str | None = None) -> None:
        self.proc = None
        if python is not None and os.path.abspath(python) != os.path.abspath(sys.executable):
            import subprocess

            root = Path(__file__).resolve().parents[1]
            env = {**os.environ, "PYGAME_HIDE_SUPPORT_PROMPT": "1",
                   "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
            self.proc = subprocess.Popen([python, "-u", "-m", "experiments.benchmark", "--worker"], cwd=root,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)

    def __call__(self, fn: str, **kwargs: Any) -> Any:
        if self.proc is None:
            return OTHER_FNS[fn](**kwargs)
        self.proc.stdin.write(json.dumps({"fn": fn, "kwargs": kwargs}) + "\n")
        self.proc.stdin.flush()
        for line in self.proc.stdout:
            if line.startswith(_WORKER_TAG):
                answer = json.loads(line[len(_WORKER_TAG):])
                if "error" in answer:
                    raise RuntimeError(f"benchmark worker: {answer['error']}")
                return answer["ok"]
        raise RuntimeError("benchmark worker exited")

    def close(self) -> None:
        if self.proc is not None:
            self.proc.stdin.close()
            self.proc.wait(timeout=60)
            self.proc = None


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


# ------------------------------------------------------------------ output


def format_table(rows: list[dict[str, Any]], columns: list[tuple[str, str, str]]) -> str:
    """A plain-text table: ``columns`` are (key, header, format spec)."""
    cells = [[format(row[key], spec) for key, _, spec in columns] for row in rows]
    heads = [head for _, head, _ in columns]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) for c, w in zip(cell, widths, strict=True)) for cell in cells]
    return "\n".join(lines)


def machine_info() -> dict[str, Any]:
    return {"python": platform.python_version(), "numpy": np.__version__, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def write_results(out_dir: Path, results: dict[str, dict[str, Any]]) -> Path:
    """Merge ``results`` (by section) into ``out_dir/benchmark.json``; returns its path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "benchmark.json"
    data: dict[str, Any] = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            print(f"warning: {path} is not valid JSON; overwriting it", file=sys.stderr)
    data.update(results)
    path.write_text(json.dumps(data, indent=2, default=float) + "\n")
    return path


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("section", choices=[*SECTIONS, "all"], help="what to benchmark")
    parser.add_argument("--out", type=Path, default=Path("results/benchmark"),
                        help="folder of benchmark.json (default: results/benchmark)")
    parser.add_argument("--repeats", type=int, default=5, help="repeats per measurement; the median is reported")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 100, 1000], help="swarm sizes N (env)")
    parser.add_argument("--steps", type=int, default=0,
                        help="timed steps per repeat (env; default: scaled with N, 20..300)")
    parser.add_argument("--scenario", default="obstacles", help="scenario of the env section")
    parser.add_argument("--n-sqp", type=int, nargs="+", default=[1, 3, 10], help="N_SQP values (nldmpf)")
    parser.add_argument("--solver", default="both", choices=["exact", "original", "both"],
                        help="NLDMPF solver mode(s) (nldmpf)")
    parser.add_argument("--nldmpf-steps", type=int, default=1000,
                        help="control steps of the obstacle run (nldmpf; 1000 = the paper's 300 s)")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024, 4096],
                        help="numbers of swarms B (vector)")
    parser.add_argument("--robots-per-swarm", type=int, default=8, help="robots per swarm (vector, compare)")
    parser.add_argument("--scale-sizes", type=int, nargs="+", default=[8, 20, 100, 1000], help="swarm sizes N (scale)")
    parser.add_argument("--vmas-batch-sizes", type=int, nargs="+", default=[1, 4, 16, 64, 256, 1024, 4096, 8192],
                        help="batch sizes B of the VMAS comparison (compare)")
    parser.add_argument("--min-time", type=float, default=0.5,
                        help="seconds per timed repeat (vector, scale, compare)")
    parser.add_argument("--python", default=None,
                        help="interpreter that has mpe2 and vmas, run as a worker process (compare; default: this one)")
    parser.add_argument("--torch-threads", type=int, nargs="+", default=[1, 0],
                        help="torch thread counts to time VMAS with; its best counts (compare; 0 = torch's default)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    return args


def main(argv: list[str] | None = None) -> dict[str, dict[str, Any]]:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:  # serving the compare section from another interpreter
        worker_loop()
        return {}
    args = parse_args(argv)
    names = list(SECTIONS) if args.section == "all" else [args.section]
    results = {}
    for name in names:
        print(f"[{name}]", file=sys.stderr, flush=True)
        result = SECTIONS[name](args)
        result = {"machine": machine_info(), **result}
        results[name] = result
        print(f"\n== {name} ==\n{result.get('table', '')}\n")
    path = write_results(args.out, results)
    print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
