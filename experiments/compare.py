"""Table 1 and Figs. 3-4: NLDMPF against Olfati-Saber flocking (and learned policies).

Default run (no arguments): the paper's obstacle scenario (Sec. 4.2) from the paper's
initial states, 300 s; NLDMPF at dt = 0.3 s with N_SQP = 10 and Olfati-Saber with
handle-point feedback linearisation at dt = 0.02 s. Prints Table 1 beside the paper's
rows and writes into an output folder (printed at the end; an earlier one is never
overwritten): ``summary.json``, ``table.csv``, ``fig3_distances.png``,
``fig4_trajectories.png`` and ``trajectory_<policy>.npz``.

Both controllers use the original simulation's start-up (no neighbours at the first control
step, :data:`policies.base.STARTUPS`). NLDMPF is run with this project's exact-Hessian SQP (row
``nldmpf``); ``--solver both`` adds ``nldmpf-original``, the original's quasi-Newton SQP emulated
(:meth:`policies.sqp.SQPSettings.original`; about seven minutes), ``--solver original`` runs it alone.

``min_d_a`` leaves out the first ``--transient-skip`` seconds (default 5 s): the paper's
Table 1 value leaves out the initial transient, in which the randomly placed robots are
still closer than d (see the reference notes). ``--transient-skip 0`` keeps everything.

    python -m experiments.compare                      # the paper's comparison
    python -m experiments.compare --solver both        # + the original's solver emulated (~7 min more)
    python -m experiments.compare --qp-solver batched  # NLDMPF's QPs in one compiled call (6-10x faster)
    python -m experiments.compare --seeds 20           # Monte Carlo over random initial states
    python -m experiments.compare --perturb 1e-3       # spread over 8 perturbations of the paper's start
    python -m experiments.compare --policies nldmpf olfati-saber runs/ppo/model.zip
    python -m experiments.compare --policies nldmpf olfati-saber distilled --seeds 10 --min-separation 2
    python -m experiments.compare --solver exact --animate   # + animation.mp4 / .gif of the runs
    python -m experiments.compare --policies zero random distilled --shield   # each inside the safety shield

``--shield`` puts every compared policy inside the safety shield (:class:`policies.shield.SafetyShield`,
docs/safety.md): its rows are named ``shielded:<name>``; ``shielded:SPEC`` shields one policy of a list.

``--nldmpf-actors K`` plays the comparison's NLDMPF rows with the agents split over K Ray actors
(:class:`experiments.ray_nldmpf.RayNLDMPF`: one barrier per control step, the same results as one process, bit for
bit), on a local Ray or, with ``--address``, spread over a cluster's nodes::

    python -m experiments.compare --policies nldmpf --qp-solver batched --nldmpf-actors 2 --address HEAD:6379
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

import flockenv
from experiments.io import claim_output_dir, json_float, save_figure, usage_error, write_csv, write_json, write_npz
from experiments.nldmpf_cli import (
    add_nldmpf_arguments,
    check_nldmpf_arguments,
    check_policy_specs,
    nldmpf_options,
)
from experiments.sweep import Run, add_sweep_arguments, check_sweep_arguments, run_sweep
from flockenv.metrics import SUMMARY_FIELDS
from policies import registry
from policies.registry import check_spec, make_policy, split_spec  # noqa: F401 - the scripts' names for them
from policies.rollout import EpisodeRecord, run_episode

TABLE_KEYS = (*SUMMARY_FIELDS, "collisions", "obstacle_entries", "wall_time_s")
"""Table 1's columns, J_q_final, the RMS input, the collision counts (samples,
:func:`flockenv.metrics.collision_counts`) and the wall time."""
PAPER_TABLE_1 = {
    "nldmpf": {"d_a_final": 6.48, "min_d_a": 6.14, "min_d_o": 5.0, "t_o": 90.9},
    "olfati-saber": {"d_a_final": 6.01, "min_d_a": 5.85, "min_d_o": 3.81, "t_o": 123.9},
}
"""Table 1 of the paper ("proposed" and "non-predictive")."""
PAPER_ROW_OF = {"nldmpf": "nldmpf", "nldmpf-original": "nldmpf", "olfati-saber": "olfati-saber"}
"""Which paper row a policy name is compared with."""
QUICK_DURATION = 15.0
NLDMPF_BY_SOLVER = {solver: name for name, solver in registry.NLDMPF_NAMES.items()}
"""Policy name of each NLDMPF solver mode (NLDMPFConfig.from_paper's ``solver``)."""


def expand_specs(specs: list[str], solver: str) -> list[str]:
    """Replace ``nldmpf`` (and ``shielded:nldmpf``) by the NLDMPF row(s) of ``--solver`` (exact, original or both)."""
    from policies.nldmpf import SOLVERS

    if solver not in (*SOLVERS, "both"):
        raise ValueError(f"solver must be one of {SOLVERS} or both, got {solver!r}")
    modes = list(SOLVERS) if solver == "both" else [solver]
    out: list[str] = []
    shield = registry.SHIELD_PREFIX
    for spec in specs:
        if spec == "nldmpf":
            out += [NLDMPF_BY_SOLVER[m] for m in modes]
        elif spec == f"{shield}nldmpf":
            out += [f"{shield}{NLDMPF_BY_SOLVER[m]}" for m in modes]
        else:
            out.append(spec)
    return list(dict.fromkeys(out))  # each row once


def make_env(policy: Any, scenario: str, initial_states: str | np.ndarray, duration: float | None,
             transient_skip: float, min_separation: float | None = None):
    """The env ``policy`` reads (:func:`policies.registry.make_env`) for one run of this script; ``min_separation``
    [m]: random initial positions at least that far apart (:attr:`flockenv.scenarios.Scenario.min_separation`)."""
    options: dict[str, Any] = {}
    if duration is not None:
        options["duration"] = duration
    if min_separation is not None:
        options["min_separation"] = min_separation
    return registry.make_env(policy, scenario, initial_states=initial_states, transient_skip=transient_skip,
                             **options)


def table_row(name: str, record: EpisodeRecord) -> dict[str, Any]:
    row = {"policy": name}
    row.update({k: record.summary[k] for k in TABLE_KEYS if k != "wall_time_s"})
    row["wall_time_s"] = record.wall_time_s
    return row


def run_policies(specs: list[str], scenario: str, initial_states: str, duration: float | None,
                 transient_skip: float, seed: int, progress: bool, min_separation: float | None = None,
                 nldmpf: dict[str, Any] | None = None, nldmpf_actors: int | None = None,
                 address: str | None = None) -> list[tuple[str, EpisodeRecord, Any]]:
    """One episode of each policy. ``nldmpf_actors``: NLDMPF's rows on that many Ray actors (on the cluster at
    ``address``, else a local Ray; :class:`experiments.ray_nldmpf.RayNLDMPF`)."""
    policies = [make_policy(spec, scenario, nldmpf) for spec in specs]
    if nldmpf_actors:
        policies = [on_ray_actors(policy, nldmpf_actors, address) for policy in policies]
    runs = []
    for name, policy in zip(unique_row_names([p.name for p in policies]), policies, strict=True):
        env = make_env(policy, scenario, initial_states, duration, transient_skip, min_separation)
        try:
            record = run_episode(env, policy, seed=seed, progress=progress, desc=name)
        finally:
            _close_ray_actors(policy)  # a row's actors (and the Ray it started) end with its run
        runs.append((name, record, env))  # two models of one algorithm keep separate files
    return runs


def on_ray_actors(policy: Any, actors: int, address: str | None = None) -> Any:
    """An NLDMPF row as the same controller on ``actors`` Ray actors (:class:`experiments.ray_nldmpf.RayNLDMPF`;
    a shielded one: the policy inside the shield); any other policy as it is."""
    from experiments.ray_nldmpf import RayNLDMPF
    from policies.nldmpf import NLDMPF
    from policies.shield import SafetyShield

    if isinstance(policy, NLDMPF):
        return RayNLDMPF.from_policy(policy, actors, address)
    if isinstance(policy, SafetyShield) and isinstance(policy.policy, NLDMPF):
        policy.policy = RayNLDMPF.from_policy(policy.policy, actors, address)
    return policy


def _close_ray_actors(policy: Any) -> None:
    from policies.shield import SafetyShield

    inner = policy.policy if isinstance(policy, SafetyShield) else policy
    if type(inner).__name__ == "RayNLDMPF":  # (experiments.ray_nldmpf imported only when it is used)
        inner.close()


def unique_row_names(names: list[str]) -> list[str]:
    """The rows' names of one comparison: a repeated name gets ``_2``, ``_3``, ... (never a name another row has);
    ``ValueError`` if two rows would share a file name (:func:`check_file_names`). Checked before any run."""
    taken, last, out = set(names), {}, []
    for name in names:
        if name not in last:
            last[name] = 1
            out.append(name)
            continue
        k = last[name]
        while f"{name}_{k}" in taken or k == 1:
            k += 1
        last[name] = k
        taken.add(f"{name}_{k}")
        out.append(f"{name}_{k}")
    check_file_names(out)
    return out


def check_file_names(names: list[str]) -> None:
    """``ValueError`` if two of ``names`` give one file name (:func:`_file_safe`: ``"a b"`` and ``"a_b"``)."""
    by_file: dict[str, list[str]] = {}
    for name in names:
        by_file.setdefault(_file_safe(name), []).append(name)
    clash = next((group for group in by_file.values() if len(group) > 1), None)
    if clash:
        raise ValueError(f"policy names {clash} would share the file name {_file_safe(clash[0])!r}: name them "
                         "apart (NAME=SPEC)")


def format_value(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.3f}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def print_table(rows: list[dict[str, Any]], with_paper: bool) -> None:
    width = {k: max(12, len(k) + 1) for k in TABLE_KEYS}
    header = f"{'policy':<22}" + "".join(f"{k:>{width[k]}}" for k in TABLE_KEYS)
    print(header)
    print("-" * len(header))
    groups = [PAPER_ROW_OF.get(row["policy"]) for row in rows]
    for k, row in enumerate(rows):
        print(f"{row['policy']:<22}" + "".join(f"{format_value(row.get(c)):>{width[c]}}" for c in TABLE_KEYS))
        paper = PAPER_TABLE_1.get(groups[k]) if with_paper and groups[k] not in groups[k + 1:] else None
        if paper:  # once, under the last row it compares with
            print(f"{'  paper (Table 1)':<22}" + "".join(f"{format_value(paper.get(c)):>{width[c]}}"
                                                          for c in TABLE_KEYS))


def plot_distances(runs: list[tuple[str, EpisodeRecord, Any]], path: Path, t_max: float = 200.0) -> None:
    """Fig. 3: d_a (solid) and d_o (dashed) over time for every policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.8))
    for k, (name, record, env) in enumerate(runs):
        sc = env.scenario
        series = record.series(sc.d, sc.r_c, sc.obstacle_array, sc.r_beta)
        keep = series["t"] <= t_max
        color = f"C{k}"
        ax.plot(series["t"][keep], series["d_a"][keep], color=color, label=f"{name}: $d_a$")
        d_o = np.where(np.isfinite(series["d_o"]), series["d_o"], np.nan)
        ax.plot(series["t"][keep], d_o[keep], color=color, linestyle="--", label=f"{name}: $d_o$")
    sc = runs[0][2].scenario
    ax.axhline(sc.d, color="0.5", linewidth=0.8, linestyle=":")
    ax.axhline(sc.d_beta, color="0.5", linewidth=0.8, linestyle=":")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance [m]")
    ax.set_title("minimum inter-agent ($d_a$) and agent-obstacle ($d_o$) distances (cf. Fig. 3)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    save_figure(fig, path, dpi=150)
    plt.close(fig)


def plot_trajectories(runs: list[tuple[str, EpisodeRecord, Any]], path: Path) -> None:
    """Fig. 4: every swarm's paths, obstacles, target, start (o) and end (x) markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 5), squeeze=False)
    for ax, (name, record, env) in zip(axes[0], runs, strict=True):
        sc = env.scenario
        q = record.states[..., :2]
        for i in range(q.shape[1]):
            ax.plot(q[:, i, 0], q[:, i, 1], linewidth=0.7, color=f"C{i % 10}")
        ax.plot(q[0, :, 0], q[0, :, 1], "o", color="k", markersize=4, label="start")
        ax.plot(q[-1, :, 0], q[-1, :, 1], "x", color="tab:red", markersize=5, label="end")
        for x, y, r in sc.obstacle_array:
            ax.add_patch(Circle((x, y), r, color="0.35"))
        if sc.target is not None:
            ax.plot(*sc.target, marker="*", color="gold", markeredgecolor="k", markersize=14, label="target")
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="upper left")
    fig.suptitle("agent trajectories (cf. Fig. 4)")
    fig.tight_layout()
    save_figure(fig, path, dpi=150)
    plt.close(fig)


def save_trajectory(path: Path, record: EpisodeRecord, env: Any) -> None:
    """``t`` (T,), ``states`` (T, N, n) at the start of each step, ``actions`` (T, N, m), plus ``final_state``."""
    sc = env.scenario
    target = np.asarray(sc.target if sc.target is not None else (np.nan, np.nan), dtype=float)
    write_npz(path, t=record.t[:-1], states=record.states[:-1], actions=record.actions,
              final_state=record.states[-1], obstacles=sc.obstacle_array, target=target)


def confidence_interval(values: np.ndarray, level: float = 0.95) -> tuple[float, float, float, float]:
    """(mean, std, low, high) with a Student-t interval for the mean."""
    from scipy import stats

    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return (float("nan"),) * 4
    mean = float(values.mean())
    if len(values) < 2:
        return mean, float("nan"), float("nan"), float("nan")
    std = float(values.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, len(values) - 1) * std / math.sqrt(len(values)))
    return mean, std, mean - half, mean + half


def perturbed_initial_states(scenario: str, sigma: float, seed: int) -> np.ndarray:
    """The paper's initial states with every position moved by N(0, sigma^2) per coordinate [m] (seeded)."""
    from flockenv.scenarios import make_scenario, paper_initial_states

    states = paper_initial_states(make_scenario(scenario)).copy()
    states[:, :2] += np.random.default_rng(seed).normal(0.0, sigma, (len(states), 2))
    return states


def monte_carlo_run(spec: str, scenario: str, seed: int, duration: float | None, transient_skip: float,
                    perturb_m: float | None, min_separation: float | None = None,
                    nldmpf: dict[str, Any] | None = None, model_sha256: dict[str, str] | None = None
                    ) -> dict[str, Any]:
    """One run of the Monte Carlo study: the policy ``spec`` from the random initial states of ``seed`` (at least
    ``min_separation`` apart, if given; or, with ``perturb_m``, the paper's perturbed by
    :func:`perturbed_initial_states`); its Table 1 row. ``nldmpf``: NLDMPF's backend options. ``model_sha256``:
    the content of the model files the sweep was started with (:func:`model_files_sha256`), checked first."""
    if model_sha256 is not None and model_files_sha256(spec) != model_sha256:
        raise ValueError(f"the model files of {spec!r} changed since the sweep started: rerun it or resume it with "
                         "the same files")
    policy = make_policy(spec, scenario, nldmpf)
    start = "random" if perturb_m is None else perturbed_initial_states(scenario, perturb_m, seed)
    env = make_env(policy, scenario, start, duration, transient_skip, min_separation)
    record = run_episode(env, policy, seed=seed, progress=False)
    row = {**table_row(policy.name, record), "seed": seed}
    if perturb_m is not None:
        row["perturb_m"] = perturb_m
    return row


def monte_carlo(specs: list[str], scenario: str, n_seeds: int, duration: float | None, transient_skip: float,
                out: Path, progress: bool, perturb: float | None = None, workers: int = 1,
                address: str | None = None, resume: bool = False,
                min_separation: float | None = None, nldmpf: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Every policy on ``n_seeds`` random initial states, as a sweep (:mod:`experiments.sweep`: ``workers``
    processes of a local Ray or a cluster at ``address``; each run kept in ``out/seeds/`` as it ends;
    ``resume`` continues an interrupted sweep whose settings were the same).

    With ``perturb`` (a standard deviation [m]) the runs start instead from the paper's initial
    states with the positions perturbed (:func:`perturbed_initial_states`): the spread of a metric
    that hinges on one close pass (min(d_o)) under tiny changes of the start.
    """
    runs, names = [], [make_policy(spec, scenario).name for spec in specs]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise ValueError(f"policies {twice} appear more than once: name each one, NAME=SPEC")
    check_file_names(names)
    for spec, name in zip(specs, names, strict=True):
        model = model_files_sha256(spec)
        for seed in range(n_seeds):
            settings = {"spec": spec, "scenario": scenario, "seed": seed, "duration": duration,
                        "transient_skip": transient_skip, "perturb_m": perturb, "min_separation": min_separation}
            if nldmpf:  # (absent by default, as in sweeps written before the backends: those still resume)
                settings["nldmpf"] = dict(nldmpf)
            if model:  # a model given by its path: its content, so that a resume never mixes two models
                settings["model_sha256"] = model
            runs.append(Run(f"{_file_safe(name)}_seed{seed}", settings))
    folder = out / ("perturbed" if perturb is not None else "seeds")
    results = run_sweep(monte_carlo_run, runs, folder, workers=workers, address=address, resume=resume,
                        progress=progress, desc="Monte Carlo runs")
    per_policy: dict[str, list[dict[str, Any]]] = {}
    for row in results:
        per_policy.setdefault(row["policy"], []).append(row)
    rows = []
    for name, seed_rows in per_policy.items():
        for key in TABLE_KEYS:
            values = np.array([json_float(r[key]) for r in seed_rows])
            mean, std, low, high = confidence_interval(values)
            finite = values[np.isfinite(values)]
            rows.append({"policy": name, "metric": key, "mean": mean, "std": std, "ci95_low": low,
                         "ci95_high": high, "min": float(finite.min()) if len(finite) else float("nan"),
                         "max": float(finite.max()) if len(finite) else float("nan"), "n": int(len(finite))})
    return rows


def model_files_sha256(spec: str) -> dict[str, str] | None:
    """The SHA-256 of each file a spec given by its path loads (an SB3 zip with its config and statistics,
    :meth:`policies.learned.SB3Policy.files`; a student's ``.npz`` and ``.json``); None for a policy by name."""
    from policies.learned import SB3Policy
    from policies.registry import POLICY_NAMES
    from policies.student import file_sha256

    path = split_spec(spec)[1]
    path = path.removeprefix(registry.SHIELD_PREFIX)  # a shielded model: the files of the model inside
    if path in POLICY_NAMES or not Path(path).exists():
        return None
    path = Path(path)
    files = [path.with_suffix(".npz"), path.with_suffix(".json")] if path.suffix in (".npz", ".json") else \
        SB3Policy.files(path)
    return {f.name: file_sha256(f) for f in files if f.is_file()}


def _file_safe(name: str) -> str:
    """``name`` with every character but letters, digits and ._- replaced by _ (a run's file name)."""
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name).lstrip(".") or "policy"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Reproduce Table 1 and Figs. 3-4 of the paper.")
    parser.add_argument("--policies", nargs="+", action="extend", default=None,
                        help="nldmpf, nldmpf-original, olfati-saber, distilled (the shipped student), zero, random "
                             "and/or paths of saved learned policies (an SB3 .zip or a student .npz); NAME=SPEC names "
                             "a policy's rows, shielded:SPEC puts one inside the safety shield (default: nldmpf "
                             "olfati-saber; given twice, both lists)")
    parser.add_argument("--shield", action="store_true",
                        help="run every policy inside the safety shield (policies.shield, docs/safety.md): rows "
                             "shielded:<name>")
    parser.add_argument("--solver", default="exact", choices=[*NLDMPF_BY_SOLVER, "both"],
                        help="NLDMPF's solver: this project's exact-Hessian SQP (row nldmpf), the original's "
                             "quasi-Newton SQP emulated (row nldmpf-original, ~7 min) or both; default exact")
    add_nldmpf_arguments(parser)
    parser.add_argument("--nldmpf-actors", type=int, default=None, metavar="K",
                        help="play the comparison's NLDMPF rows with the agents split over K Ray actors, one barrier "
                             "per control step, the same results as one process (experiments.ray_nldmpf; a local Ray, "
                             "or the cluster at --address, the actors spread over its nodes; default: one process)")
    parser.add_argument("--scenario", default="obstacles", choices=sorted(flockenv.SCENARIOS))
    parser.add_argument("--initial-states", default=None, choices=["paper", "random"],
                        help="the single comparison's start (default paper)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the single comparison's random initial states "
                                                                "(default 0)")
    parser.add_argument("--min-separation", type=float, default=None, metavar="M",
                        help="random initial positions at least M m apart (default: independent draws, as the paper)")
    parser.add_argument("--seeds", type=int, default=0, help="Monte Carlo over this many random initial states")
    parser.add_argument("--perturb", type=float, default=None, metavar="SIGMA",
                        help="spread over --perturb-seeds starts: the paper's initial positions + N(0, SIGMA^2) [m]")
    parser.add_argument("--perturb-seeds", type=int, default=None, help="number of perturbed starts (default 8)")
    parser.add_argument("--duration", type=float, default=None, help="simulated time [s] (default: scenario's, 300)")
    parser.add_argument("--transient-skip", type=float, default=5.0, help="seconds left out of min_d_a")
    parser.add_argument("--quick", action="store_true", help=f"a {QUICK_DURATION:.0f} s run for smoke tests")
    parser.add_argument("--out", default="results/compare")
    add_sweep_arguments(parser)
    parser.add_argument("--animate", action="store_true",
                        help="also write animation.mp4 and animation.gif of the runs side by side")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    study = args.seeds > 0 or args.perturb is not None
    if study and args.initial_states is not None:
        parser.error("--seeds and --perturb choose their own starts (random, or the paper's perturbed); "
                     "--initial-states is for the single comparison")
    if study and args.seed is not None:
        parser.error("--seeds runs seeds 0, 1, ... (and --perturb its own); --seed is for the single comparison")
    if args.min_separation is not None and (args.perturb is not None or
                                            (not study and (args.initial_states or "paper") == "paper")):
        parser.error("--min-separation spaces random starts; the paper's start (and --perturb's) is fixed: "
                     "use it with --initial-states random or --seeds")
    if args.perturb_seeds is not None and args.perturb is None:
        parser.error("--perturb-seeds counts the starts of a --perturb study; give --perturb SIGMA")
    args.perturb_seeds = 8 if args.perturb_seeds is None else args.perturb_seeds
    if args.nldmpf_actors is not None:
        if args.nldmpf_actors < 1:
            parser.error(f"--nldmpf-actors must be >= 1, got {args.nldmpf_actors}")
        if study:
            parser.error("--nldmpf-actors splits the agents of one comparison's NLDMPF run; a --seeds or --perturb "
                         "study spreads its runs instead (--workers, --address)")
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            parser.error("--nldmpf-actors runs NLDMPF on Ray actors: pip install -e '.[ray]'")
    if not study and (args.workers > 1 or (args.address is not None and args.nldmpf_actors is None)):
        parser.error("--workers and --address run a --seeds or --perturb study; a single comparison is one run "
                     "per policy")
    args.policies = args.policies or ["nldmpf", "olfati-saber"]
    bases = [split_spec(spec)[1].removeprefix(registry.SHIELD_PREFIX) for spec in args.policies]  # the policies
    if args.nldmpf_actors is not None and not any(base in registry.NLDMPF_NAMES for base in bases):
        parser.error("--nldmpf-actors plays NLDMPF's rows on Ray actors, and --policies has none")
    if args.nldmpf_actors is not None and (args.qp_solver != "batched" or args.solver != "exact"
                                           or "nldmpf-original" in bases):
        parser.error("--nldmpf-actors needs NLDMPF's batched backend (--qp-solver batched, the exact solver): "
                     "Clarabel's persistent solvers make an agent's solution depend on the QPs its process solved "
                     "before, so its agents split over processes would not give one process's run")
    args.initial_states = args.initial_states or "paper"
    args.seed = 0 if args.seed is None else args.seed
    check_sweep_arguments(parser, args)
    check_nldmpf_arguments(parser, args)
    check_policy_specs(parser, args.policies)
    if args.seeds < 0:
        parser.error(f"--seeds must be >= 0, got {args.seeds}")
    if args.min_separation is not None and not (np.isfinite(args.min_separation) and args.min_separation >= 0):
        parser.error(f"--min-separation must be a finite distance >= 0, got {args.min_separation}")
    if not (np.isfinite(args.transient_skip) and args.transient_skip >= 0):
        parser.error(f"--transient-skip must be a finite number of seconds >= 0, got {args.transient_skip}")
    if args.duration is not None and not (np.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive, finite number of seconds, got {args.duration}")
    if args.resume and not (args.seeds > 0 or args.perturb is not None):
        parser.error("--resume continues a --seeds or --perturb study; a single comparison run is not a sweep")
    if args.perturb is not None and not (np.isfinite(args.perturb) and args.perturb > 0 and args.perturb_seeds > 0):
        parser.error("--perturb needs a positive, finite SIGMA and --perturb-seeds >= 1")
    if args.perturb is not None and args.seeds > 0:
        parser.error("--perturb and --seeds are two different studies; choose one")
    if args.animate and (args.perturb is not None or args.seeds > 0):
        parser.error("--animate animates the single comparison run, not --seeds or --perturb studies")
    if args.animate:
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            parser.error("--animate writes an MP4 and needs imageio-ffmpeg: pip install -e '.[animation]'")
    return args


def check_rows(specs: list[str], scenario: str, study: bool, nldmpf: dict[str, Any] | None = None) -> list[str]:
    """The rows' names of ``specs`` (each policy made, so that a model that does not load fails here), checked as
    the run will (:func:`unique_row_names` for a comparison; distinct names and file names for a study): call it
    before the output folder is claimed. ``ValueError`` (or the loader's ``OSError``) says what is wrong."""
    names = [make_policy(spec, scenario, nldmpf).name for spec in specs]
    if not study:
        return unique_row_names(names)
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise ValueError(f"policies {twice} appear more than once: name each one, NAME=SPEC")
    check_file_names(names)
    return names


def run_study(args: argparse.Namespace, specs: list[str], duration: float | None, out: Path, progress: bool) -> None:
    """``--seeds`` (Monte Carlo over random starts) or ``--perturb`` (perturbed paper starts): files and a table."""
    n_runs = args.seeds if args.seeds > 0 else args.perturb_seeds
    rows = monte_carlo(specs, args.scenario, n_runs, duration, args.transient_skip, out, progress, args.perturb,
                       workers=args.workers, address=args.address, resume=args.resume,
                       min_separation=args.min_separation, nldmpf=nldmpf_options(args))
    stem = "montecarlo" if args.perturb is None else "perturbed"
    write_json(out / f"{stem}.json", rows)
    write_csv(out / f"{stem}.csv", rows)
    what = (f"{n_runs} random initial states" if args.perturb is None else
            f"{n_runs} starts: the paper's initial positions + N(0, {args.perturb:g}^2) m")
    print(f"\nMonte Carlo over {what} ({args.scenario}):")
    print(f"{'policy':<18}{'metric':<14}{'mean':>10}{'std':>10}{'min':>10}{'max':>10}{'95% CI':>24}")
    for r in rows:
        ci = f"[{format_value(r['ci95_low'])}, {format_value(r['ci95_high'])}]"
        print(f"{r['policy']:<18}{r['metric']:<14}{format_value(r['mean']):>10}{format_value(r['std']):>10}"
              f"{format_value(r['min']):>10}{format_value(r['max']):>10}{ci:>24}")


def write_comparison(args: argparse.Namespace, runs: list[tuple[str, EpisodeRecord, Any]], out: Path,
                     progress: bool) -> list[dict[str, Any]]:
    """Table 1's rows, diagnostics, trajectories, Figs. 3-4 (and the animations) of one comparison run."""
    rows = [table_row(name, record) for name, record, _ in runs]
    write_json(out / "summary.json", rows)
    write_csv(out / "table.csv", rows)
    diagnostics = {name: {"policy_stats": record.policy_stats, "controller_counts": record.controller_info,
                          "transient_skip_s": args.transient_skip, "dt": env.dt, "steps": len(record.actions),
                          "initial_states": args.initial_states, "scenario": args.scenario}
                   for name, record, env in runs}
    write_json(out / "diagnostics.json", diagnostics)
    for name, record, env in runs:
        save_trajectory(out / f"trajectory_{_file_safe(name)}.npz", record, env)  # a name may hold "/" or ".."
    plot_distances(runs, out / "fig3_distances.png")
    plot_trajectories(runs, out / "fig4_trajectories.png")
    if args.animate:
        from flockenv.animation import Trajectory, write_animation

        clips = [Trajectory.from_env(env, name) for name, _, env in runs]
        for name, kwargs in (("animation.mp4", {}), ("animation.gif", {"fps": 10.0, "speedup": 20.0, "panel_px": 320})):
            result = write_animation(clips, out / name, progress=progress, **kwargs)
            print(f"{name}: {result.frames} frames in {result.seconds:.1f} s")
    return rows


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(argv)
    duration = QUICK_DURATION if args.quick and args.duration is None else args.duration
    specs = expand_specs(args.policies, args.solver)
    if args.shield:
        specs = list(dict.fromkeys(registry.shielded_spec(spec) for spec in specs))
    try:  # every model loads and the rows' names are fine, before the folder is claimed
        check_rows(specs, args.scenario, args.seeds > 0 or args.perturb is not None, nldmpf_options(args))
    except (ValueError, OSError, KeyError) as err:
        usage_error(f"--policies: {err}")
    out = claim_output_dir(args.out, args.force, args.resume)
    progress = not args.no_progress
    if args.seeds > 0 or args.perturb is not None:
        run_study(args, specs, duration, out, progress)
        print(f"\nresults written to {out.resolve()}")
        return out
    runs = run_policies(specs, args.scenario, args.initial_states, duration, args.transient_skip,
                        args.seed, progress, args.min_separation, nldmpf_options(args), args.nldmpf_actors,
                        args.address)
    rows = write_comparison(args, runs, out, progress)
    with_paper = args.scenario == "obstacles" and args.initial_states == "paper" and duration is None
    print(f"\nTable 1 ({args.scenario}, initial states: {args.initial_states}, min_d_a skips the first "
          f"{args.transient_skip:g} s):")
    print_table(rows, with_paper)
    for name, record, _ in runs:
        stats = record.policy_stats
        if "qp_failures" in stats:
            print(f"{name} (QPs by {stats['qp_solver']}): {stats['mean_sqp_iterations']:.2f} SQP iterations per "
                  f"agent-step, {stats['ms_per_agent_step']:.2f} ms per agent-step, {stats['qp_failures']} QP "
                  f"failures, {stats['fallbacks']} fallbacks")
        if "actor_nodes" in stats:
            print(f"{name}: on {stats['actors']} Ray actors on {len(set(stats['actor_nodes']))} node(s), "
                  f"{1e3 * stats['wall_time_s'] / max(stats['steps'], 1):.1f} ms per control step of which "
                  f"{1e3 * stats['time_barrier_s'] / max(stats['steps'], 1):.2f} ms the barrier's")
        if "shield_agent_steps" in stats:
            print(f"{name}: the shield changed {stats['shield_active']} and found infeasible "
                  f"{stats['shield_infeasible']} of {stats['shield_agent_steps']} agent-steps' inputs (smallest "
                  f"barrier {stats['shield_min_barrier']:.3f} m, {stats['shield_ms_per_agent_step']:.4f} ms per "
                  "agent-step)")
    print(f"\nresults written to {out.resolve()}")
    return out

if __name__ == "__main__":
    main()
