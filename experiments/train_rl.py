"""Train one parameter-shared RL policy (PPO or SAC, stable-baselines3) on a flockenv scenario.

Every robot of B env copies is one row of the training VecEnv, a :class:`~flockenv.vector.BatchedFlockingEnv`
(the swarm core's SB3 adapter, which steps all copies at once with every option of the env: noise, the double
integrator, ...), so one network acts for all robots. Observations (and rewards, for learning only) are
normalised with ``VecNormalize``. The output folder (printed at the end; an earlier one is never overwritten)
holds ``model.zip``, ``vecnormalize.pkl`` (observation statistics), ``config.json`` (this run's settings and
the env kwargs), ``progress.csv`` (SB3's logger, plus ``flocking/*``: the episode summaries of training
episodes), ``eval.csv`` (deterministic evaluations on the full swarm: mean episode reward per robot, J_q, d_a,
d_o and the episode summary), ``best_model.zip`` (+ ``best_model_vecnormalize.pkl``) and ``checkpoints/``.
Load the policy with :meth:`policies.learned.SB3Policy.load`; compare it with the controllers with ``python -m
experiments.compare --policies nldmpf olfati-saber OUT/model.zip``.

    python -m experiments.train_rl --scenario free_flocking --total-timesteps 1000000 --out /tmp/flockenv_rl/ff
    python -m experiments.train_rl --scenario obstacles --algo sac --n-envs 2 --episode-steps 300 --out runs/sac
    python -m experiments.train_rl --scenario free_flocking --curriculum --curriculum-agents 5 --out runs/cur
    python -m experiments.train_rl --scenario free_flocking --seeds 0 1 2 --workers 2 --out runs/ppo_seeds

``--seeds S ...`` trains one policy per seed, a sweep (:mod:`experiments.sweep`; ``--workers``, ``--address``,
``--resume``): each seed's folder is ``OUT/seed_S/`` as above, its result kept in ``OUT/runs/seed_S.json`` when it
ends, and ``OUT/learning_curves.csv``/``.png`` give the evaluations' mean and spread over the seeds
(:mod:`experiments.learning_curves`), ``OUT/seeds.csv`` each seed's final numbers.

``--shield`` trains inside the safety shield (:class:`policies.shield.ShieldedVecEnv`, docs/safety.md): the env applies
the shield's filtered input (the proposed action and the correction in the step infos; ``shield/*`` in
``progress.csv``), ``--shield-penalty W`` subtracts W |applied - proposed|^2 from each robot's reward; ``eval.csv`` and
the final comparison evaluate the policy inside the shield (``config.json``'s ``training.final_eval_unshielded``
and ``final_comparison.learned_unshielded``: without it). Evaluate the model inside the shield with ``python -m
experiments.compare --policies shielded:OUT/model.zip``::

    python -m experiments.train_rl --scenario obstacles --shield --scenario-options min_separation=2 --out runs/sppo

``--curriculum`` trains on smaller swarms first (``--curriculum-agents``, in a box scaled to keep
the robots' density, with as many env copies as keep ``B * N`` rows), then on the full N.
"""

from __future__ import annotations

import argparse
import ast
import csv
import inspect
import json
import re
import textwrap
import types
import typing
from dataclasses import fields, replace
from functools import partial
from pathlib import Path
from typing import Any

import flockenv
from experiments.io import claim_output_dir, remove_written, write_csv
from experiments.learning_curves import learning_curves, seed_table, write_learning_curves
from experiments.sweep import Run, add_sweep_arguments, check_sweep_arguments, run_sweep
from policies.learning.rl import ALGOS, TrainConfig, train


def parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_pairs(pairs: list[str], option: str = "KEY=VALUE pairs") -> dict[str, Any]:
    """``KEY=VALUE`` strings as a dict (the values as JSON where they parse, else strings); ``ValueError`` naming
    ``option`` for a malformed one."""
    out = {}
    for pair in pairs:
        if "=" not in pair or not pair.partition("=")[0]:
            raise ValueError(f"{option} takes KEY=VALUE, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key] = parse_value(value)
    return out


CHOICES: dict[str, Any] = {"scenario": sorted(flockenv.SCENARIOS), "algo": ALGOS, "initial_states": ("random", "paper"),
                           "dynamics": ("unicycle", "double_integrator"),
                           "lr_schedule": ("constant", "linear")}
"""The allowed values of the :class:`TrainConfig` fields that have a fixed set."""
FLAG_ALIASES = {"scenario_options": ("--scenario-option",)}
"""Further spellings of a field's option (earlier versions' names)."""


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of the dataclass ``cls`` (its documentation, reused as ``--help``)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, after in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr) \
                and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
            text = re.sub(r":\w+:`~?(?:[\w.]*\.)?(\w+)`", r"\1", " ".join(after.value.value.split()))  # RST roles
            docs[node.target.id] = text.replace("``", "").replace("%", "%%")
    return docs


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """One option per :class:`TrainConfig` field, from its type, default and docstring: ``--field-name VALUE``;
    a bool field is a switch (``--name`` if it defaults to False, ``--no-name`` if True), a list takes several
    values, a dict ``KEY=VALUE`` pairs."""
    hints, docs, default = typing.get_type_hints(TrainConfig), field_docs(TrainConfig), TrainConfig()
    for f in fields(TrainConfig):
        name, value, hint = f.name, getattr(default, f.name), hints[f.name]
        flag, help_ = "--" + name.replace("_", "-"), docs.get(name)
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if hint is bool:
            switch = f"--no-{name.replace('_', '-')}" if value else flag
            parser.add_argument(switch, dest=name, action="store_false" if value else "store_true", help=help_)
        elif origin is dict:
            parser.add_argument(flag, *FLAG_ALIASES.get(name, ()), dest=name, nargs="*", default=[],
                                metavar="KEY=VALUE", help=help_)
        elif origin is list:
            parser.add_argument(flag, dest=name, nargs="+", type=args[0], default=list(value), help=help_)
        else:
            scalar = next(a for a in args if a is not type(None)) if origin in (typing.Union, types.UnionType) \
                else hint
            parser.add_argument(flag, dest=name, type=scalar, default=value, choices=CHOICES.get(name), help=help_)


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The :class:`TrainConfig` of parsed options (``KEY=VALUE`` lists become dicts)."""
    hints = typing.get_type_hints(TrainConfig)
    values = {f.name: getattr(args, f.name) for f in fields(TrainConfig)}
    for name, value in values.items():
        if typing.get_origin(hints[name]) is dict:
            values[name] = parse_pairs(value, "--" + name.replace("_", "-"))
    return TrainConfig(**values)


def train_seed(config: dict[str, Any], root: str) -> dict[str, Any]:
    """One run of a ``--seeds`` sweep: :func:`train` with the :class:`TrainConfig` fields ``config`` into
    ``ROOT/seed_S`` (first removing what an interrupted attempt wrote, as the manifest lists it); returns the
    seed, the training record and final comparison of its ``config.json`` and its evaluations (``eval.csv``)."""
    cfg = TrainConfig(**config)
    folder = Path(root) / f"seed_{cfg.seed}"
    remove_written(root, under=folder.name)  # what an interrupted attempt wrote (the manifest's files only)
    folder.mkdir(parents=True, exist_ok=True)
    train(cfg, folder)
    record = json.loads((folder / "config.json").read_text())
    evaluations = []
    if (folder / "eval.csv").exists():
        with open(folder / "eval.csv", newline="") as fh:
            evaluations = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(fh)]
    return {"seed": cfg.seed, "folder": folder.name, "training": record["training"],
            "final_comparison": record.get("final_comparison"), "eval": evaluations}


def train_seeds(cfg: TrainConfig, seeds: list[int], out: Path, workers: int = 1, address: str | None = None,
                resume: bool = False) -> list[dict[str, Any]]:
    """:func:`train_seed` for every seed (``cfg`` with that seed, as a sweep kept in ``OUT/runs``), then
    ``OUT/learning_curves.csv``/``.png`` (with evaluations) and ``OUT/seeds.csv``; the seeds' results."""
    runs = [Run(f"seed_{seed}", {"config": replace(cfg, seed=seed, progress=False).record()}) for seed in seeds]
    results = run_sweep(partial(train_seed, root=str(out)), runs, out / "runs", workers=workers, address=address,
                        resume=resume, progress=cfg.progress, desc="training seeds")
    if all(result["eval"] for result in results):
        write_learning_curves({cfg.name or cfg.algo: learning_curves([r["eval"] for r in results])}, out,
                              title=f"{cfg.name or cfg.algo} on {cfg.scenario}")
    write_csv(out / "seeds.csv", seed_table(results))
    return results


def main(argv: list[str] | None = None) -> Path:
    """Train one policy (returns its ``model.zip``) or, with ``--seeds``, one per seed (returns the folder)."""
    p = argparse.ArgumentParser(description="Train a parameter-shared SB3 policy on a flockenv scenario.")
    p.add_argument("--out", required=True, help="output folder (a new one if it already holds results)")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="train one policy per seed (OUT/seed_S), a sweep with learning curves over the seeds")
    add_sweep_arguments(p)
    add_config_arguments(p)
    a = p.parse_args(argv)
    check_sweep_arguments(p, a)
    if a.seeds is None and (a.workers > 1 or a.address is not None or a.resume):
        p.error("--workers, --address and --resume run a sweep of --seeds; give --seeds")
    if a.seeds is not None and (any(s < 0 for s in a.seeds) or len(set(a.seeds)) != len(a.seeds)):
        p.error(f"--seeds must be distinct integers >= 0, got {a.seeds}")
    try:
        cfg = config_from_args(a)
        cfg.stages()
    except ValueError as err:
        p.error(str(err))
    out = claim_output_dir(a.out, a.force, a.resume)
    if a.seeds is not None:
        results = train_seeds(cfg, a.seeds, out, a.workers, a.address, a.resume)
        for row in seed_table(results):
            print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        print(f"results written to {out.resolve()}")
        return out
    model_path = train(cfg, out)
    config = json.loads((out / "config.json").read_text())
    training = config["training"]
    print(f"trained {training['timesteps']} timesteps in {training['wall_time_s']:.0f} s "
          f"({training['timesteps_per_s']:.0f} steps/s)")
    comparison = config.get("final_comparison")
    if comparison:
        print("mean episode reward per robot: " + ", ".join(f"{k} {v['mean']:.2f}" for k, v in comparison.items()))
    print(f"model written to {model_path.resolve()}")
    return model_path


if __name__ == "__main__":
    main()
