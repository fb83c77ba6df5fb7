"""Fig. 2: alpha-lattice irregularity J_q over time for N_SQP in {1, 3, 10, 100}.

The 10-robot free-flocking run (Sec. 4.1) from the paper's initial states, 50 s, NLDMPF
with the original settings and start-up, for both solver modes (``--solver both``): this
project's exact-Hessian SQP and the original's quasi-Newton SQP emulated
(:meth:`policies.sqp.SQPSettings.original`). Writes ``fig2_sqp_iterations.png`` (J_q over
0-15 s, one panel per solver, as Fig. 2; time axis as the original's plots, whose sample k
is the state after k + 1 steps), ``jq_series.csv`` and ``summary.json`` and prints the
numbers beside the paper's. Each (solver, N_SQP) run is a run of a sweep (:mod:`experiments.sweep`), kept
in ``OUT/runs/`` as it finishes: ``--workers 2`` runs two at once on a local Ray, ``--resume`` continues.

    python -m experiments.sqp_iterations [--n-sqp 1 3 10 100] [--solver both] [--duration 50] [--out DIR]
    python -m experiments.sqp_iterations --workers 2          # the 8 runs on a local Ray of 2 CPUs
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from experiments.io import claim_output_dir, json_float, save_figure, write_csv, write_json
from experiments.nldmpf_cli import add_nldmpf_arguments, check_nldmpf_arguments, nldmpf_options
from experiments.sweep import Run, add_sweep_arguments, check_sweep_arguments, run_sweep
from policies import NLDMPF, NLDMPFConfig
from policies.nldmpf import SOLVERS, backend_for
from policies.registry import make_env
from policies.rollout import run_episode

PAPER_JQ_FINAL = {1: 0.24, 3: 0.18, 10: 0.0, 100: 0.0}
"""J_q,final of Sec. 4.1 (N_SQP = 10 and 100 'converge to zero')."""


def value_at(t: np.ndarray, series: np.ndarray, time: float) -> float:
    """The series at the sample nearest to ``time``; NaN if the run ended before ``time`` (never the last value
    under another time's name)."""
    if time > t[-1] + 1e-9:
        return float("nan")
    return float(series[int(np.argmin(np.abs(t - time)))])


SOLVER_TITLES = {"exact": "exact-Hessian SQP (ours)", "original": "original solver (quasi-Newton, emulated)"}
"""Panel titles of the solver modes (policies.nldmpf.SOLVERS)."""


OWN_TOL = "own"
"""``tol`` value that keeps each solver's own early-stop tolerance."""


def run(n_sqp_values: list[int], duration: float, tol: float | None | str = OWN_TOL, progress: bool = True,
        solvers: tuple[str, ...] = ("exact",), startup: str = "original", folder: str | Path | None = None,
        workers: int = 1, address: str | None = None, resume: bool = False,
        nldmpf: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """One free-flocking run per (solver, N_SQP), a sweep kept in ``folder`` (default: a temporary one);
    ``tol`` None runs all N_SQP iterations; ``nldmpf`` the exact solver's backend options (``qp_solver``,
    ``workers``). Rows with the series ``t`` and ``J_q`` (lists)."""
    extra = {"nldmpf": dict(nldmpf)} if nldmpf else {}  # absent by default: sweeps written before it still resume
    runs = [Run(f"{solver}_nsqp{n_sqp}", {"solver": solver, "n_sqp": n_sqp, "duration": duration, "tol": tol,
                                          "startup": startup, **extra})
            for solver in solvers for n_sqp in n_sqp_values]
    with tempfile.TemporaryDirectory(prefix="flockenv_sqp_") as scratch:
        return run_sweep(run_one, runs, scratch if folder is None else folder, workers=workers, address=address,
                         resume=resume, progress=progress, desc="N_SQP runs")


def run_one(solver: str, n_sqp: int, duration: float, tol: float | None | str, startup: str,
            nldmpf: dict[str, Any] | None = None) -> dict[str, Any]:
    """The free-flocking run of NLDMPF with ``solver`` and ``n_sqp`` SQP iterations: J_q over time and its
    values at 5, 10 and 15 s and at the end."""
    config = NLDMPFConfig.from_paper("free_flocking", n_sqp=n_sqp, solver=solver, startup=startup,
                                     **backend_for(solver, nldmpf))
    if tol != OWN_TOL:  # the solver mode's settings with another stopping tolerance
        config = replace(config, sqp=replace(config.sqp, tol=tol))
    policy = NLDMPF(config)
    env = make_env(policy, "free_flocking", initial_states="paper", duration=duration)
    sc = env.scenario
    record = run_episode(env, policy, seed=0, progress=False)
    jq = record.series(sc.d, sc.r_c, sc.obstacle_array, sc.r_beta)["J_q"]
    return {
        "solver": solver,
        "n_sqp": n_sqp,
        "J_q_final": float(jq[-1]),
        "J_q_5s": value_at(record.t, jq, 5.0),
        "J_q_10s": value_at(record.t, jq, 10.0),
        "J_q_15s": value_at(record.t, jq, 15.0),
        "ms_per_agent_step": float(1e3 * np.median(record.act_time_s) / sc.n_agents),
        "mean_sqp_iterations": float(record.policy_stats["mean_sqp_iterations"]),
        "qp_failures": int(record.policy_stats["qp_failures"]),
        "paper_J_q_final": PAPER_JQ_FINAL.get(n_sqp),
        "t": record.t.tolist(), "J_q": jq.tolist(),
    }


SERIES = ("t", "J_q")
"""The keys of a row's series (not in ``summary.json``)."""


def plot(rows: list[dict], path: Path, dt: float = 0.3, t_max: float = 15.0) -> None:
    """Fig. 2: J_q over 0-15 s per N_SQP, one panel per solver, linear axis as the paper's.

    The time axis follows the original's plots (sample k is the state after k + 1 steps, plotted at
    k T), so the curves are shifted by one step against ours; the dotted lines mark the paper's
    J_q,final for N_SQP = 1 and 3.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    solvers = list(dict.fromkeys(r["solver"] for r in rows))
    fig, axes = plt.subplots(1, len(solvers), figsize=(5.5 * len(solvers), 3.6), squeeze=False, sharey=True)
    for ax, solver in zip(axes[0], solvers, strict=True):
        for k, row in enumerate(r for r in rows if r["solver"] == solver):
            t = np.array([json_float(v) for v in row["t"][1:]]) - dt
            jq = np.array([json_float(v) for v in row["J_q"][1:]])  # NaN (no edge) came back as None
            keep = t <= t_max
            ax.plot(t[keep], jq[keep], color=f"C{k}", label=f"$N_{{SQP}} = {row['n_sqp']}$")
        for value in (v for v in PAPER_JQ_FINAL.values() if v > 0):
            ax.axhline(value, color="0.4", linestyle=":", linewidth=0.9)
        ax.set_xlabel("t [s]")
        ax.set_title(SOLVER_TITLES.get(solver, solver), fontsize=10)
        ax.set_xlim(0, t_max)
        ax.set_ylim(0, 2.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    axes[0][0].set_ylabel("$J_q$ [m$^2$]")
    fig.suptitle("alpha-lattice irregularity (cf. Fig. 2; dotted: the paper's $J_{q,final}$ 0.24, 0.18)",
                 fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=150)
    plt.close(fig)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-sqp", type=int, nargs="+", default=list(PAPER_JQ_FINAL), choices=list(PAPER_JQ_FINAL),
                        help="SQP iterations per control step (the paper's settings exist for 1, 3, 10, 100)")
    parser.add_argument("--duration", type=float, default=50.0, help="simulated time [s] (paper: 50)")
    parser.add_argument("--solver", default="both", choices=[*SOLVERS, "both"],
                        help="NLDMPF's solver: exact-Hessian SQP, the original's quasi-Newton SQP emulated, or both")
    parser.add_argument("--startup", default="original", choices=["original", "algorithm"],
                        help="first control step without neighbours (original, default) or as Algorithm 1")
    parser.add_argument("--tol", type=float, default=None,
                        help="SQP early-stop tolerance (default: the solvers' own, 1e-4); "
                             "<= 0 runs all N_SQP iterations")
    add_nldmpf_arguments(parser)
    parser.add_argument("--out", default="results/sqp_iterations")
    add_sweep_arguments(parser)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    check_sweep_arguments(parser, args)
    check_nldmpf_arguments(parser, args)
    if len(set(args.n_sqp)) != len(args.n_sqp):
        parser.error(f"--n-sqp values must be distinct, got {args.n_sqp}")
    if not (np.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive, finite number of seconds, got {args.duration}")
    if args.tol is not None and not np.isfinite(args.tol):
        parser.error(f"--tol must be a finite number, got {args.tol}")
    out = claim_output_dir(args.out, args.force, args.resume)
    solvers = SOLVERS if args.solver == "both" else (args.solver,)
    tol = OWN_TOL if args.tol is None else (args.tol if args.tol > 0 else None)
    rows = run(args.n_sqp, args.duration, tol, not args.no_progress, solvers, args.startup, folder=out / "runs",
               workers=args.workers, address=args.address, resume=args.resume, nldmpf=nldmpf_options(args))
    t = rows[0]["t"]
    columns = {f"J_q_{r['solver']}_nsqp_{r['n_sqp']}": r["J_q"] for r in rows}
    write_csv(out / "jq_series.csv", [{"t": float(tk), **{name: json_float(jq[k]) for name, jq in columns.items()}}
                                      for k, tk in enumerate(t)])
    summary = [{k: v for k, v in r.items() if k not in SERIES} for r in rows]
    write_json(out / "summary.json", {"runs": summary, "duration_s": args.duration, "tol": tol,
                                      "startup": args.startup, "nldmpf": nldmpf_options(args)})
    plot(rows, out / "fig2_sqp_iterations.png")
    print(f"\n{'solver':>9} {'N_SQP':>6} {'J_q(5s)':>9} {'J_q(10s)':>9} {'J_q(15s)':>9} {'J_q,final':>10} {'paper':>7}"
          f" {'iters':>6} {'ms/agent-step':>14}")
    for r in summary:
        paper = "-" if r["paper_J_q_final"] is None else "~0" if r["paper_J_q_final"] == 0 else \
            f"{r['paper_J_q_final']:.2f}"
        jq = {k: json_float(r[k]) for k in ("J_q_5s", "J_q_10s", "J_q_15s", "J_q_final")}  # NaN without an edge
        print(f"{r['solver']:>9} {r['n_sqp']:>6} {jq['J_q_5s']:>9.4f} {jq['J_q_10s']:>9.4f} {jq['J_q_15s']:>9.4f}"
              f" {jq['J_q_final']:>10.2e} {paper:>7} {r['mean_sqp_iterations']:>6.2f} {r['ms_per_agent_step']:>14.2f}")
    print(f"\nresults written to {out.resolve()}")
    return out


if __name__ == "__main__":
    main()
