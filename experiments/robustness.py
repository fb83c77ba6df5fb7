"""How NLDMPF and Olfati-Saber degrade under packet loss and delay (obstacle scenario).

For every loss probability p and delay (in control steps of each controller) both
controllers fly the paper's obstacle scenario; the table reports min_d_a, min_d_o, t_o,
collisions (samples at which two robot centres are closer than ``--safety-radius``) and
QP fallbacks. NLDMPF loses neighbour plans (it keeps the last plan shifted by its age);
Olfati-Saber, which uses measured neighbour states, loses those states.

    python -m experiments.robustness                 # p in {0, .1, .3, .5} x delay in {0, 1, 2}, 300 s
    python -m experiments.robustness --quick         # a 20 s smoke run of a smaller grid
    python -m experiments.robustness --workers 2     # the cases on a local Ray of 2 CPUs (pip install -e '.[ray]')
    python -m experiments.robustness --resume --out results/robustness   # continue an interrupted grid
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from experiments.io import claim_output_dir, json_float, save_figure, write_csv, write_json
from experiments.nldmpf_cli import add_nldmpf_arguments, check_nldmpf_arguments, nldmpf_options
from experiments.sweep import Run, add_sweep_arguments, check_sweep_arguments, run_sweep
from flockenv import metrics
from policies.network import BernoulliLossNetwork, IdealNetwork, LossyDelayedNetwork, Network
from policies.registry import make_env, make_policy
from policies.rollout import run_episode


def make_network(p: float, delay: int) -> Network:
    if p == 0 and delay == 0:
        return IdealNetwork()
    if delay == 0:
        return BernoulliLossNetwork(p)
    return LossyDelayedNetwork(p, delay)


def run_case(name: str, p: float, delay: int, duration: float | None, safety_radius: float, seed: int,
             progress: bool = False, nldmpf: dict[str, Any] | None = None) -> dict[str, Any]:
    """One case of the grid: the policy ``name`` under loss ``p`` and ``delay`` steps (NLDMPF with the backend
    options ``nldmpf``); its row of the table."""
    network = make_network(p, delay)
    policy = make_policy(name, "obstacles", nldmpf, network=network, seed=seed)
    options = {"duration": duration} if duration is not None else {}
    env = make_env(policy, "obstacles", initial_states="paper", **options)
    radius = None if safety_radius == env.reward_config.collision_radius else safety_radius  # None: the env's count
    record = run_episode(env, policy, seed=seed, progress=progress, desc=f"{name} p={p} delay={delay}",
                         safety_radius=radius)
    d_a = metrics.min_agent_distance_series(record.states, env.scenario.r_c)
    stats = record.policy_stats
    return {"policy": name, "loss": p, "delay_steps": delay, "delay_s": delay * env.dt,
            "min_d_a": record.summary["min_d_a"], "min_d_a_all": float(d_a.min()),
            "min_d_o": record.summary["min_d_o"], "t_o": record.summary["t_o"],
            "collisions": record.summary["collisions"], "qp_failures": int(stats.get("qp_failures", 0)),
            "fallbacks": int(stats.get("fallbacks", 0)),
            "packets_lost": network.lost, "packets_sent": network.sent, "wall_time_s": record.wall_time_s}


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("min_d_a", "min $d_a$ [m]"), ("min_d_o", "min $d_o$ [m]"), ("t_o", "$t_o$ [s]")]
    fig, axes = plt.subplots(1, len(keys), figsize=(13, 3.6))
    policies = sorted({r["policy"] for r in rows})
    delays = sorted({r["delay_steps"] for r in rows})
    for ax, (key, label) in zip(axes, keys, strict=True):
        for k, name in enumerate(policies):
            for m, delay in enumerate(delays):
                sel = sorted((r for r in rows if r["policy"] == name and r["delay_steps"] == delay),
                             key=lambda r: r["loss"])
                ax.plot([r["loss"] for r in sel], [json_float(r[key]) for r in sel], marker="os^"[m % 3], color=f"C{k}",
                        linestyle=["-", "--", ":"][m % 3], label=f"{name}, delay {delay}")
        ax.set_xlabel("packet loss probability p")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("robustness to packet loss and delay (obstacle scenario)")
    fig.tight_layout()
    save_figure(fig, path, dpi=150)
    plt.close(fig)


POLICIES = ("nldmpf", "olfati-saber")
QUICK = {"loss": [0.0, 0.3], "delay": [0, 1], "duration": 20.0}
"""``--quick``: a 20 s smoke run of a smaller grid."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The options, every one checked before the first simulation."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    parser.add_argument("--loss", type=float, nargs="+", default=None, help="loss probabilities (default 0 .1 .3 .5)")
    parser.add_argument("--delay", type=int, nargs="+", default=None, help="delays in control steps (default 0 1 2)")
    parser.add_argument("--duration", type=float, default=None, help="simulated time [s] (default 300)")
    parser.add_argument("--safety-radius", type=float, default=1.0,
                        help="centre distance [m] below which two robots count as colliding")
    parser.add_argument("--seed", type=int, default=0, help="seed of the packet losses")
    add_nldmpf_arguments(parser)
    parser.add_argument("--quick", action="store_true", help="20 s runs of p in {0, 0.3} x delay in {0, 1}")
    parser.add_argument("--out", default="results/robustness")
    add_sweep_arguments(parser)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    check_sweep_arguments(parser, args)
    check_nldmpf_arguments(parser, args)
    if args.quick and (args.loss is not None or args.delay is not None):
        parser.error("--quick sets its own --loss and --delay grid; give either --quick or the grid")
    if args.quick:
        args.loss, args.delay = QUICK["loss"], QUICK["delay"]
        args.duration = args.duration if args.duration is not None else QUICK["duration"]
    args.loss = [0.0, 0.1, 0.3, 0.5] if args.loss is None else args.loss
    args.delay = [0, 1, 2] if args.delay is None else args.delay
    if not all(np.isfinite(p) and 0.0 <= p < 1.0 for p in args.loss):
        parser.error(f"--loss values must be probabilities in [0, 1), got {args.loss}")
    if any(d < 0 for d in args.delay):
        parser.error(f"--delay values must be >= 0 control steps, got {args.delay}")
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive, finite number of seconds, got {args.duration}")
    if not (np.isfinite(args.safety_radius) and args.safety_radius > 0):
        parser.error(f"--safety-radius must be a positive, finite distance, got {args.safety_radius}")
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    for name in ("policies", "loss", "delay"):  # a repeated value would be one case twice (one run file)
        values = getattr(args, name)
        if len(set(values)) != len(values):
            parser.error(f"--{name} values must be distinct, got {values}")
    for p in args.loss:
        for delay in args.delay:
            try:
                make_network(p, delay)
            except ValueError as err:
                parser.error(f"--loss {p:g} with --delay {delay}: {err}")
    return args


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    out = claim_output_dir(args.out, args.force, args.resume)
    options = nldmpf_options(args)
    extra = {"nldmpf": options} if options else {}  # absent by default: sweeps written before it still resume
    runs = [Run(f"{name}_p{p:g}_delay{delay}", {"name": name, "p": p, "delay": delay, "duration": args.duration,
                                                "safety_radius": args.safety_radius, "seed": args.seed, **extra})
            for name in args.policies for delay in args.delay for p in args.loss]
    rows = run_sweep(run_case, runs, out / "runs", workers=args.workers, address=args.address, resume=args.resume,
                     progress=not args.no_progress, desc="robustness cases")
    write_json(out / "robustness.json", rows)
    write_csv(out / "robustness.csv", rows)
    plot(rows, out / "robustness.png")
    cols = ["policy", "loss", "delay_steps", "min_d_a", "min_d_a_all", "min_d_o", "t_o", "collisions",
            "fallbacks"]
    print("".join(f"{c:>13}" for c in cols))
    for r in rows:
        print("".join(f"{r[c]:>13.3f}" if isinstance(r[c], float) else f"{r[c]!s:>13}" for c in cols))
    print(f"\ncollisions: samples with two centres closer than {args.safety_radius} m (after 5 s, or closer than "
          "that pair started: flockenv.metrics.collision_counts); "
          f"min_d_a skips the first 5 s, min_d_a_all does not")
    print(f"results written to {out.resolve()}")
    return out


if __name__ == "__main__":
    main()
