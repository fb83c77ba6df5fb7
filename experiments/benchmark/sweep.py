"""The ``sweep`` section: a Monte Carlo sweep of compare with ``--workers 1`` and on a local Ray of W workers."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from experiments.benchmark.common import format_table, load_average, section


def _time_sweep(workers: int, args: argparse.Namespace, out: Path) -> tuple[float, list[dict[str, Any]]]:
    from experiments.compare import expand_specs, monte_carlo

    specs = expand_specs(args.sweep_policies, "exact")
    t0 = time.perf_counter()
    rows = monte_carlo(specs, "obstacles", args.sweep_seeds, args.sweep_duration, 5.0, out, progress=False,
                       workers=workers)
    return time.perf_counter() - t0, rows


@section("sweep")
def bench_sweep(args: argparse.Namespace) -> dict[str, Any]:
    """Runs per second of ``compare --seeds S`` in this process and on a local Ray of each ``--sweep-workers``,
    alternating; the summaries must be the same (wall times aside; NaN of an empty metric compared as JSON's
    null)."""
    from experiments.io import jsonable  # (here: the other simulators' worker imports this package without flockenv)

    load_before = load_average()
    timings: dict[int, list[float]] = {w: [] for w in (1, *args.sweep_workers)}
    summaries: dict[int, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            for w in timings:
                seconds, rows = _time_sweep(w, args, Path(tmp) / f"w{w}_r{r}")
                timings[w].append(seconds)
                summaries[w] = json.dumps(jsonable([row for row in rows if row["metric"] != "wall_time_s"]))
                print(f"  workers={w}: {seconds:.1f} s", file=sys.stderr, flush=True)
    n_runs = args.sweep_seeds * len(args.sweep_policies)
    base = min(timings[1])
    rows = [{"workers": w, "runs": n_runs, "best_s": min(t), "runs_per_s": n_runs / min(t),
             "speedup": base / min(t), "same_summary": summaries[w] == summaries[1], "all_s": t}
            for w, t in timings.items()]
    table = format_table(rows, [("workers", "workers", "d"), ("runs", "runs", "d"), ("best_s", "best s", ".1f"),
                                ("runs_per_s", "runs/s", ".3f"), ("speedup", "speed-up", ".2f"),
                                ("same_summary", "same summary", "")])
    table += (f"\ncompare --seeds {args.sweep_seeds} --duration {args.sweep_duration:g} --policies "
              f"{' '.join(args.sweep_policies)} (obstacles), best of {args.repeats}; {os.cpu_count()} CPUs; "
              f"load average before {load_before}, after {load_average()}")
    return {"rows": rows, "table": table, "seeds": args.sweep_seeds, "duration_s": args.sweep_duration,
            "policies": args.sweep_policies}
