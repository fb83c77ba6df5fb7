"""What every benchmark section shares: the section registry, adaptive timing, tables, the results file."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

SECTIONS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {}
"""Benchmark sections by name; ``all`` runs every one of them."""


def section(name: str) -> Callable:
    """Register a benchmark section under ``name``."""

    def register(fn: Callable[[argparse.Namespace], dict[str, Any]]) -> Callable:
        SECTIONS[name] = fn
        return fn

    return register


#
# Rates are measured adaptively: each repeat steps until it has run ``--min-time`` seconds and at
# least 3 steps, after a warm-up; the figure is the median over ``--repeats`` repeats. Where two
# simulators are compared, their repeats alternate (ours, theirs, ours, ...) so that both see the
# same load on this shared machine, and the ratio is the ratio of the medians.


def load_average() -> list[float] | None:
    return [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None


def timed_rate(step: Callable[[int], Any], min_time: float, min_steps: int = 3, warmup: int = 2,
               cpu: list[float] | None = None) -> float:
    """Steps per second of ``step(k)`` (k = 0, 1, ...): at least ``min_steps`` steps and ``min_time`` seconds.

    The rate is wall-clock (``time.perf_counter``); with ``cpu`` given, the rate in this process's CPU time
    (``time.process_time``, less sensitive to other jobs on a shared machine) is appended to it.
    """
    for k in range(warmup):
        step(k)
    count = 0
    c0 = time.process_time()
    t0 = time.perf_counter()
    while True:
        step(count)
        count += 1
        elapsed = time.perf_counter() - t0
        if count >= min_steps and elapsed >= min_time:
            if cpu is not None:
                cpu.append(count / max(time.process_time() - c0, 1e-9))
            return count / elapsed


def format_table(rows: list[dict[str, Any]], columns: list[tuple[str, str, str]]) -> str:
    """A plain-text table: ``columns`` are (key, header, format spec)."""
    cells = [[format(row[key], spec) for key, _, spec in columns] for row in rows]
    heads = [head for _, head, _ in columns]
    widths = [max(len(h), *(len(c[i]) for c in cells)) for i, h in enumerate(heads)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(heads, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) for c, w in zip(cell, widths, strict=True)) for cell in cells]
    return "\n".join(lines)


def machine_info() -> dict[str, Any]:
    return {"python": platform.python_version(), "numpy": np.__version__, "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds")}


def write_results(out_dir: Path, results: dict[str, dict[str, Any]]) -> Path:
    """Merge ``results`` (by section) into ``out_dir/benchmark.json`` (atomically); returns its path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "benchmark.json"
    data: dict[str, Any] = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            print(f"warning: {path} is not valid JSON; overwriting it", file=sys.stderr)
    data.update(results)
    from experiments.io import write_json  # (here: the other simulators' worker imports this module without flockenv)

    return write_json(path, data)
