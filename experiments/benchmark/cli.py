"""``python -m experiments.benchmark SECTION``: options, running the sections, writing the results."""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path
from typing import Any

from experiments.benchmark import (  # noqa: F401 - importing registers them
    compare,
    env,
    nldmpf,
    shield,
    student,
    sweep,
    vector,
)
from experiments.benchmark.common import SECTIONS, machine_info, write_results
from experiments.benchmark.nldmpf import PAPER_S_PER_AGENT_STEP
from experiments.benchmark.others import worker_loop

ORDER = ("env", "nldmpf", "nldmpf-scale", "student", "shield", "vector", "scale", "compare", "sweep")
"""The order of ``all`` (and of ``--help``); sections registered elsewhere follow."""


def section_names() -> list[str]:
    return [n for n in ORDER if n in SECTIONS] + [n for n in SECTIONS if n not in ORDER]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from experiments.nldmpf_cli import check_policy_specs  # (here: the worker of the other simulators imports
    from flockenv.scenarios import SCENARIOS  # this module without flockenv's dependencies)

    parser = argparse.ArgumentParser(description="Speed benchmarks of the project, one section per component.",
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("section", choices=[*section_names(), "all"], help="what to benchmark")
    parser.add_argument("--out", type=Path, default=Path("results/benchmark"),
                        help="folder of benchmark.json (default: results/benchmark)")
    parser.add_argument("--repeats", type=int, default=5, help="repeats per measurement; the median is reported")
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 100, 1000], help="swarm sizes N (env)")
    parser.add_argument("--steps", type=int, default=0,
                        help="timed steps per repeat (env; default: scaled with N, 20..300)")
    parser.add_argument("--scenario", default="obstacles", choices=sorted(SCENARIOS),
                        help="scenario of the env, vector, scale and compare sections")
    parser.add_argument("--n-sqp", type=int, nargs="+", default=[1, 3, 10], help="N_SQP values (nldmpf)")
    parser.add_argument("--solver", default="both", choices=["exact", "original", "both"],
                        help="NLDMPF solver mode(s) (nldmpf)")
    parser.add_argument("--qp-solver", nargs="+", default=["clarabel", "batched"], choices=["clarabel", "batched"],
                        help="NLDMPF QP backends, timed side by side (nldmpf; the original solver: clarabel only)")
    parser.add_argument("--nldmpf-sizes", type=int, nargs="+", default=[20, 100, 320, 1000],
                        help="swarm sizes N at the paper's density (nldmpf-scale)")
    parser.add_argument("--nldmpf-workers", type=int, nargs="+", default=[1, 2],
                        help="threads of the batched backend's kernels, timed side by side (nldmpf-scale)")
    parser.add_argument("--nldmpf-scale-steps", type=int, default=20,
                        help="control steps timed per size, from a random start (nldmpf-scale)")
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
    parser.add_argument("--sweep-seeds", type=int, default=8, help="random initial states of the sweep (sweep)")
    parser.add_argument("--sweep-duration", type=float, default=60.0, help="simulated seconds per run (sweep)")
    parser.add_argument("--sweep-policies", nargs="+", default=["nldmpf", "olfati-saber"], help="policies (sweep)")
    parser.add_argument("--sweep-workers", type=int, nargs="+", default=[2], help="Ray workers to time (sweep)")
    parser.add_argument("--student", default=None, help="student .npz to time (student; default: the shipped one)")
    parser.add_argument("--student-steps", type=int, default=200, help="control steps of the obstacle run (student)")
    parser.add_argument("--shield-steps", type=int, default=200,
                        help="control steps of the obstacle run (shield; NLDMPF for each --qp-solver)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    for name in ("nldmpf_steps", "nldmpf_scale_steps", "student_steps", "shield_steps", "robots_per_swarm",
                 "sweep_seeds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.steps < 0:
        parser.error(f"--steps must be >= 0 (0: scaled with N), got {args.steps}")
    for name in ("sizes", "scale_sizes", "batch_sizes", "vmas_batch_sizes", "n_sqp", "sweep_workers"):
        if min(getattr(args, name)) < 1:
            parser.error(f"--{name.replace('_', '-')} must all be >= 1, got {getattr(args, name)}")
    for name in ("min_time", "sweep_duration"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            parser.error(f"--{name.replace('_', '-')} must be a positive, finite number of seconds, "
                         f"got {getattr(args, name)}")
    if min(args.nldmpf_workers) < 1:
        parser.error(f"--nldmpf-workers must be >= 1, got {args.nldmpf_workers}")
    if min(args.nldmpf_sizes) < 1:
        parser.error(f"--nldmpf-sizes must be >= 1, got {args.nldmpf_sizes}")
    if min(args.torch_threads) < 0:
        parser.error(f"--torch-threads must be >= 0 (0: torch's default), got {args.torch_threads}")
    if any(n not in PAPER_S_PER_AGENT_STEP for n in args.n_sqp):
        parser.error(f"--n-sqp values must be N_SQP the paper timed, {sorted(PAPER_S_PER_AGENT_STEP)}, "
                     f"got {args.n_sqp}")
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"--out {args.out} is a file, not a folder (of benchmark.json): choose another --out")
    if args.student:
        if not args.student.endswith((".npz", ".json")):
            parser.error(f"--student takes a student's .npz (with its .json beside it), got {args.student!r}")
        check_policy_specs(parser, [args.student], "--student")
    check_policy_specs(parser, list(args.sweep_policies), "--sweep-policies")
    if args.python is not None and shutil.which(args.python) is None:
        parser.error(f"--python {args.python}: no such interpreter")
    return args


def main(argv: list[str] | None = None) -> dict[str, dict[str, Any]]:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:  # serving the compare section from another interpreter
        worker_loop()
        return {}
    args = parse_args(argv)
    names = section_names() if args.section == "all" else [args.section]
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
