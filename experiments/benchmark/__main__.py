"""``python -m experiments.benchmark``: see :mod:`experiments.benchmark`."""

from experiments.benchmark.cli import main

main()
