"""The ``flockenv`` command: every experiment script as a subcommand (``flockenv compare ...`` is
``python -m experiments.compare ...``, with the same options).

>>> main(["--help"])  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

COMMANDS = {
    "compare": ("experiments.compare", "Table 1 and Figs. 3-4: NLDMPF against Olfati-Saber (and learned policies)"),
    "sqp-iterations": ("experiments.sqp_iterations", "Fig. 2: J_q over time for several N_SQP"),
    "robustness": ("experiments.robustness", "both controllers under packet loss and delay"),
    "train-rl": ("experiments.train_rl", "train a parameter-shared PPO or SAC policy (stable-baselines3)"),
    "distill": ("experiments.distill", "distil NLDMPF into a student (behaviour cloning, DAgger, safety)"),
    "learning-curves": ("experiments.learning_curves", "learning curves over training seeds"),
    "animate": ("experiments.animate", "MP4/GIF of saved trajectories, side by side"),
    "benchmark": ("experiments.benchmark.cli", "speed benchmarks, one section per component"),
}
"""Subcommand -> (module with ``main(argv)``, one line of help). A module is imported only when its command runs."""
ALIASES = {"train": "train-rl"}
"""Other names of a subcommand."""


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    aliases = ", ".join(f"{alias} = {name}" for alias, name in ALIASES.items())
    return ("usage: flockenv COMMAND [options]   (flockenv COMMAND --help: the command's options; "
            "flockenv --version)\n\ncommands:\n" + "\n".join(lines) + f"\n\naliases: {aliases}")


def main(argv: list[str] | None = None) -> Any:
    """Run ``flockenv COMMAND ARGS``: the command's ``main(ARGS)``; exit status 2 for an unknown command."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return None
    if argv[0] in ("-V", "--version"):
        from importlib.metadata import PackageNotFoundError, version

        try:
            print(f"flockenv {version('flockenv')}")
        except PackageNotFoundError:  # run from a source tree that was never installed
            print("flockenv (not installed)")
        return None
    name, rest = ALIASES.get(argv[0], argv[0]), argv[1:]
    if name not in COMMANDS:
        import difflib

        close = difflib.get_close_matches(name, COMMANDS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        print(f"flockenv: unknown command {name!r}{hint}\n\n{usage()}", file=sys.stderr)
        raise SystemExit(2)
    module = importlib.import_module(COMMANDS[name][0])
    program = sys.argv[0]
    sys.argv[0] = f"flockenv {name}"  # the command's own --help and errors say "usage: flockenv NAME ..."
    try:
        return module.main(rest)
    finally:
        sys.argv[0] = program


if __name__ == "__main__":
    main()
