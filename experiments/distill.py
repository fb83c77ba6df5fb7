"""Distil NLDMPF into a parameter-shared student by imitation: behaviour cloning, then DAgger.

Round 0 (behaviour cloning): NLDMPF (the expert, :class:`policies.NLDMPF` with the paper's settings) flies
``--episodes`` episodes: the paper's start and random starts of random swarm sizes (``--agents LOW HIGH``, the
start box scaled to keep the robots' density, robots at least ``--min-separation`` apart) and, in the obstacle
scenario, obstacle layouts jittered about the paper's (``--obstacle-jitter``). Every robot-step gives a sample:
the robot's flat observation (:meth:`flockenv.env.FlockingEnv.flat_observations`, the student's input) and the
expert's input (the label). The student (:mod:`policies.student`: an SB3 ``ActorCriticPolicy``, 2 x 256 tanh by
default) is fitted to the labels (mean squared error of its mean action).

Rounds 1, 2, ... (DAgger, Ross et al. 2011): the student drives; each robot applies the expert's input with
probability beta_r = ``beta0 * beta_decay^(r-1)`` and the student's otherwise, NLDMPF labels every robot-step of
the states so reached (it keeps its own plans as in closed loop: its warm start and the plans it broadcasts are
its own, whatever was applied), the data set grows and the student is trained on all of it.

Safety fine-tuning (``--safety-steps N``, after the last round): N Adam steps on all the data (5% held out) of
the imitation loss plus ``--safety-weight`` times a safety term, :func:`predicted_intrusion`: how far the
student's input, held for ``--safety-horizon`` steps of eq. 30 with every sensed neighbour moving on at its sensed
velocity, brings a neighbour inside ``--safety-radius``. Close encounters are a few in a thousand samples, so the
mean squared error alone averages NLDMPF's hard evasive inputs away; this term uses the known dynamics to make
those errors cost.

Every episode is a run of a sweep (:mod:`experiments.sweep`: ``--workers N`` on a local Ray, ``--resume``), its
samples in ``OUT/data/KEY.npz``; the student of each round is ``OUT/students/round_R.npz`` (+ ``.json``), the
fine-tuned one ``OUT/students/safety.npz``, the last of them also ``OUT/student.npz``; ``OUT/distill.json``
records every round (samples, beta, losses, the episodes' metrics and collisions, wall times) and the
fine-tuning. ``--ship`` also writes the final student into the package source tree
(``policies/data/distilled_<scenario>``, what :func:`policies.student.pretrained` loads), replacing the shipped
student: it refuses, before the first episode, unless ``policies`` is a writable source checkout (inside a git
work tree, not site-packages) and the files it would replace are the project's own students; commit them yourself.

The shipped students (``--workers 2`` on two cores), then a smoke run:

    python -m experiments.distill --scenario obstacles --rounds 6 --short-episodes 36 --safety-steps 4000 --ship
    python -m experiments.distill --scenario free_flocking --episodes 24 --workers 2 --ship
    python -m experiments.distill --scenario free_flocking --rounds 2 --episodes 4 --duration 15 --quick-train
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from importlib import resources
from pathlib import Path

import flockenv
from experiments.io import claim_output_dir
from experiments.nldmpf_cli import add_nldmpf_arguments, check_nldmpf_arguments, nldmpf_options
from experiments.sweep import Run, add_sweep_arguments, check_sweep_arguments, run_sweep
from policies.learning.distillation import SAFETY_LOSSES, TARGETS, DistillConfig, distill
from policies.student import STUDENT_FORMAT, read_student, save_student

SHIPPED_NAME = "distilled"
"""The ``name`` in the JSON of the project's shipped students (``policies/data/distilled_<scenario>``)."""


def ship_target(scenario: str, folder: str | Path | None = None) -> Path:
    """The stem ``--ship`` writes (``policies/data/distilled_<scenario>``, or in ``folder``), once it is safe to:
    the folder is writable and inside a git work tree (a source checkout, not site-packages), and any file there of
    that stem is one of the project's shipped students. Raises ValueError otherwise."""
    folder = Path(str(resources.files("policies").joinpath("data")) if folder is None else folder).resolve()
    stem = folder / f"distilled_{scenario}"
    if {"site-packages", "dist-packages"} & set(folder.parts) or not any(
            (parent / ".git").exists() for parent in folder.parents):
        raise ValueError(f"--ship writes into the package source tree, but {folder} is not in a source checkout "
                         f"(a git work tree, installed with pip install -e .); use the student in --out instead")
    if not os.access(folder, os.W_OK):
        raise ValueError(f"--ship: {folder} is not writable")
    meta_path = stem.with_suffix(".json")
    if meta_path.exists() or stem.with_suffix(".npz").exists():
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError):
            meta = None
        if not (isinstance(meta, dict) and meta.get("format") == STUDENT_FORMAT and meta.get("name") == SHIPPED_NAME):
            raise ValueError(f"--ship would overwrite {stem}.npz/.json, which is not a shipped student "
                             f"(format {STUDENT_FORMAT}, name {SHIPPED_NAME!r} in {meta_path.name})")
    return stem


def sweep_mapper(out: Path, workers: int, address: str | None, resume: bool, progress: bool):
    """The episodes of a round as a sweep of runs (:mod:`experiments.sweep`: ``OUT/runs``, ``--workers`` on a local
    Ray or ``--address``, ``--resume``)."""

    def map_episodes(episode, runs, desc):
        return run_sweep(episode, [Run(key, settings) for key, settings in runs], out / "runs", workers=workers,
                         address=address, resume=resume, progress=progress, desc=desc)

    return map_episodes


def parse_args(argv: list[str] | None = None) -> tuple[argparse.Namespace, DistillConfig]:
    """The options (every one checked before the first episode) and the :class:`DistillConfig` they make."""
    d = DistillConfig()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=d.scenario, choices=sorted(flockenv.SCENARIOS))
    p.add_argument("--rounds", type=int, default=d.rounds, help="round 0 behaviour cloning, then DAgger rounds")
    p.add_argument("--episodes", type=int, default=d.episodes, help="expert episodes per round")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per episode (default: scenario's)")
    p.add_argument("--short-episodes", type=int, default=d.short_episodes,
                   help="further random-start episodes per round, of --short-duration each (the start-up transient)")
    p.add_argument("--short-duration", type=float, default=d.short_duration)
    p.add_argument("--agents", type=int, nargs=2, default=list(d.agents), metavar=("LOW", "HIGH"),
                   help="swarm sizes of the random episodes")
    p.add_argument("--min-separation", type=float, default=d.min_separation)
    p.add_argument("--obstacle-jitter", type=float, default=d.obstacle_jitter)
    p.add_argument("--start-clearance", type=float, default=d.start_clearance,
                   help="place again every robot of a random start closer than this to an obstacle [m] "
                        "(0: the env's own start; a large swarm's start box covers obstacles)")
    p.add_argument("--beta0", type=float, default=d.beta0, help="expert share of round 1 (halved every round)")
    p.add_argument("--target", default=d.target, choices=TARGETS)
    p.add_argument("--net-arch", type=int, nargs="+", default=list(d.net_arch))
    p.add_argument("--gradient-steps", type=int, default=d.gradient_steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--learning-rate", type=float, default=d.learning_rate)
    p.add_argument("--safety-steps", type=int, default=d.safety_steps,
                   help="Adam steps of a final safety fine-tuning on all the data (0: none)")
    p.add_argument("--safety-loss", default=d.safety_loss, choices=SAFETY_LOSSES,
                   help="the fine-tuning's safety term: every predicted close pass, or only those the expert avoids")
    p.add_argument("--safety-weight", type=float, default=d.safety_weight,
                   help="weight of the safety term in the fine-tuning's loss")
    p.add_argument("--safety-radius", type=float, default=d.safety_radius)
    p.add_argument("--safety-obstacle-radius", type=float, default=d.safety_obstacle_radius,
                   help="the safety term also costs an input predicted to bring the robot within this of a sensed "
                        "obstacle [m] (0: neighbours only)")
    p.add_argument("--safety-learning-rate", type=float, default=d.safety_learning_rate)
    p.add_argument("--safety-horizon", type=int, default=d.safety_horizon)
    p.add_argument("--seed", type=int, default=d.seed)
    add_nldmpf_arguments(p)
    p.add_argument("--quick-train", action="store_true", help="300 gradient steps per round (smoke runs)")
    p.add_argument("--ship", action="store_true",
                   help="also write the student into the package source tree (policies/data/distilled_<scenario>, "
                        "replacing the shipped one; a git checkout only)")
    p.add_argument("--out", default="results/distill")
    add_sweep_arguments(p)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    check_sweep_arguments(p, args)
    check_nldmpf_arguments(p, args)
    if args.seed < 0:
        p.error(f"--seed must be >= 0, got {args.seed}")
    try:
        cfg = DistillConfig(scenario=args.scenario, rounds=args.rounds, episodes=args.episodes,
                            duration=args.duration, short_episodes=args.short_episodes,
                            short_duration=args.short_duration, agents=tuple(args.agents),
                            min_separation=args.min_separation, obstacle_jitter=args.obstacle_jitter,
                            start_clearance=args.start_clearance, beta0=args.beta0, target=args.target,
                            net_arch=tuple(args.net_arch),
                            gradient_steps=300 if args.quick_train else args.gradient_steps,
                            batch_size=args.batch_size, learning_rate=args.learning_rate,
                            safety_steps=args.safety_steps, safety_loss=args.safety_loss,
                            safety_weight=args.safety_weight, safety_radius=args.safety_radius,
                            safety_obstacle_radius=args.safety_obstacle_radius,
                            safety_horizon=args.safety_horizon, safety_learning_rate=args.safety_learning_rate,
                            seed=args.seed, nldmpf=nldmpf_options(args))
    except ValueError as err:
        p.error(str(err))
    if args.ship:
        try:
            ship_target(cfg.scenario)
        except ValueError as err:
            p.error(str(err))
    return args, cfg


def main(argv: list[str] | None = None) -> Path:
    args, cfg = parse_args(argv)
    if args.ship:
        print(f"--ship: the final student will replace {ship_target(cfg.scenario)}.npz/.json in the package source "
              f"tree (review and commit it yourself)", file=sys.stderr)
    out = claim_output_dir(args.out, args.force, args.resume)
    start = time.perf_counter()
    path = distill(cfg, out, sweep_mapper(out, args.workers, args.address, args.resume, not args.no_progress),
                   args.resume)
    print(f"distilled in {time.perf_counter() - start:.0f} s")
    if args.ship:
        policy, spec, stats, meta = read_student(path)
        shipped = save_student(ship_target(cfg.scenario), policy, spec, stats, {**meta, "name": SHIPPED_NAME})
        print(f"shipped as {shipped} (in the package source tree: commit it)")
    print(f"student written to {path.resolve()} (compare it: python -m experiments.compare --policies nldmpf "
          f"olfati-saber {path} --scenario {cfg.scenario})")
    return path


if __name__ == "__main__":
    main()
