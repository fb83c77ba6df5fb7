"""Speed benchmarks of the project, one section per component.

    python -m experiments.benchmark env            # ParallelEnv steps/s
    python -m experiments.benchmark vector         # BatchedFlockingEnv agent-steps/s for B = 1 .. 4096
    python -m experiments.benchmark scale          # single-swarm step cost vs N, fitted exponent
    python -m experiments.benchmark compare --python /tmp/benchvenv/bin/python   # vs MPE2 and VMAS
    python -m experiments.benchmark sweep          # compare --seeds in one process vs on a local Ray (--workers 2)
    python -m experiments.benchmark student        # the shipped student's cost per agent-step beside NLDMPF's
    python -m experiments.benchmark shield         # the safety shield's cost per agent-step beside NLDMPF's
    python -m experiments.benchmark all            # every registered section
    python -m experiments.benchmark env --out results/benchmark --repeats 5

``compare`` times MPE2's simple_spread and VMAS's flocking scenario side by side with our envs,
alternating repeats. It runs them in this interpreter when ``mpe2`` and ``vmas`` import here
(``pip install -e '.[bench]'``), else in a worker process of the interpreter given by ``--python``,
e.g. a venv that reuses this one's packages (torch included) and adds only theirs::

    python -m venv /tmp/benchvenv
    echo "import site; site.addsitedir('$(python -c 'import site; print(site.getsitepackages()[0])')')" \
        > /tmp/benchvenv/lib/python3.11/site-packages/zz_parent.pth
    /tmp/benchvenv/bin/pip install mpe2 vmas      # check that it keeps torch: pip install --dry-run

One module per section (``env``, ``nldmpf``, ``student``, ``shield``, ``vector`` with ``scale``, ``compare``,
``sweep``), the
MPE2/VMAS runner apart (``others``), the shared registry, timing and output in ``common``, the command line in
``cli``. Each section is a function ``(args) -> dict`` registered in :data:`~.common.SECTIONS`; its
result is printed as a table and merged into ``<out>/benchmark.json`` under the section's name (other
sections already in the file are kept; written atomically through :mod:`experiments.io`). Timings use
``time.perf_counter``; every figure is the
median over ``--repeats`` repeats. Add a section by writing a module
with a function registered by :func:`~.common.section` and importing it here.
"""

from experiments.benchmark import compare, env, nldmpf, shield, student, sweep, vector  # noqa: F401 - registers them
from experiments.benchmark.cli import main, parse_args
from experiments.benchmark.common import SECTIONS, format_table, timed_rate
from experiments.benchmark.compare import bench_compare
from experiments.benchmark.env import bench_env
from experiments.benchmark.nldmpf import bench_nldmpf
from experiments.benchmark.others import OtherSimulators, mpe2_simple_spread
from experiments.benchmark.shield import bench_shield
from experiments.benchmark.student import bench_student
from experiments.benchmark.sweep import bench_sweep
from experiments.benchmark.vector import bench_scale, bench_vector, fit_exponent

__all__ = ["SECTIONS", "OtherSimulators", "bench_compare", "bench_env", "bench_nldmpf", "bench_scale", "bench_shield",
           "bench_student", "bench_sweep", "bench_vector",
           "fit_exponent", "format_table", "main", "mpe2_simple_spread", "parse_args", "timed_rate"]
