"""experiments/benchmark: its sections run on tiny settings, its worker protocol, MPE2's module lookup."""

import os
import sys
import types

import numpy as np
import pytest

from experiments import benchmark


def test_benchmark_vector_and_scale_sections_run(tmp_path):
    args = benchmark.parse_args(["vector", "--batch-sizes", "1", "3", "--robots-per-swarm", "4", "--repeats", "1",
                                 "--min-time", "0.01", "--scale-sizes", "8", "70", "--out", str(tmp_path)])
    vector = benchmark.bench_vector(args)
    assert [r["n_envs"] for r in vector["rows"]] == [1, 3] and vector["best"]["agent_steps_per_s"] > 0
    scale = benchmark.bench_scale(args)
    assert [r["neighbour_search"] for r in scale["rows"]] == ["dense", "grid"]
    assert "a_last_two" in scale["fits"]["batched"] and "N log N" in scale["table"]
    assert benchmark.fit_exponent([10, 100, 1000], [1.0, 10.0, 100.0]) == pytest.approx(1.0)


def test_benchmark_worker_protocol():
    real = os.path.realpath(sys.executable)
    if real == os.path.abspath(sys.executable):
        pytest.skip("no second path to this interpreter")
    other = benchmark.OtherSimulators(real)  # another path: served by a worker process
    try:
        assert other.proc is not None
        versions = other("versions")
        assert versions["numpy"] == np.__version__
        with pytest.raises(RuntimeError, match="benchmark worker"):
            other("mpe2", n_agents=0, min_time=0.0) if versions["mpe2"] else other("no_such_fn")
    finally:
        other.close()


def test_mpe2_simple_spread_takes_the_newest_version(monkeypatch):
    import importlib
    import pkgutil

    fake = types.ModuleType("mpe2")
    fake.__path__ = []
    monkeypatch.setitem(sys.modules, "mpe2", fake)
    names = ["simple_spread_v3", "simple_spread_v10", "simple_tag_v4", "simple_spread_v4"]
    monkeypatch.setattr(pkgutil, "iter_modules", lambda path: [types.SimpleNamespace(name=n) for n in names])
    monkeypatch.setattr(importlib, "import_module", lambda name: name)
    assert benchmark.mpe2_simple_spread() == "mpe2.simple_spread_v10"
    names[:] = ["simple_tag_v4"]
    with pytest.raises(ImportError, match="simple_spread"):
        benchmark.mpe2_simple_spread()


def test_benchmark_sweep_section_runs_and_agrees(tmp_path):
    pytest.importorskip("ray")
    from experiments.benchmark.sweep import bench_sweep

    args = benchmark.parse_args(["sweep", "--sweep-seeds", "2", "--sweep-duration", "0.6", "--sweep-policies",
                                 "olfati-saber", "--repeats", "1", "--out", str(tmp_path)])
    result = bench_sweep(args)
    assert [r["workers"] for r in result["rows"]] == [1, 2]
    assert all(r["same_summary"] and r["runs"] == 2 for r in result["rows"])


def test_benchmark_nldmpf_sections_time_both_qp_backends(tmp_path):
    """The nldmpf sections run both QP backends side by side and report each one's ratio to Clarabel."""
    from experiments.benchmark import nldmpf

    args = benchmark.parse_args(["nldmpf", "--solver", "exact", "--n-sqp", "1", "--nldmpf-steps", "4",
                                 "--nldmpf-sizes", "6", "--nldmpf-scale-steps", "2", "--nldmpf-workers", "1",
                                 "--out", str(tmp_path)])
    rows = nldmpf.bench_nldmpf(args)["rows"]
    assert [r["qp_solver"] for r in rows] == ["clarabel", "batched"]
    assert np.isnan(rows[0]["mean_ms_per_agent_step_vs_clarabel"]) and rows[1]["mean_ms_per_agent_step_vs_clarabel"] > 0
    assert all(r["qp_failures"] == 0 for r in rows)
    scale = nldmpf.bench_nldmpf_scale(args)
    assert [(r["n_agents"], r["qp_solver"], r["steps"]) for r in scale["rows"]] == [(6, "clarabel", 2),
                                                                                    (6, "batched", 2)]
    assert scale["rows"][1]["x_real_time"] > 0 and "x real time" in scale["table"]
    with pytest.raises(SystemExit):
        benchmark.parse_args(["nldmpf", "--nldmpf-steps", "-1"])


def test_the_worker_of_the_other_simulators_needs_no_flockenv():
    """``benchmark compare --python PY``: PY has MPE2 and VMAS, not flockenv's dependencies (numba, cvxpy, ...)."""
    import subprocess

    missing = ("numba", "flockenv", "policies", "scipy", "cvxpy", "pettingzoo")
    code = (f"import sys\nfor m in {missing!r}: sys.modules[m] = None  # as if not installed\n"
            "from experiments.benchmark.cli import main\nfrom experiments.benchmark.others import worker_loop\n")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)
