"""Regression tests of the paper's headline numbers (Table 1, Fig. 2), run as the scripts run them.

Each test runs the full scenario from the paper's initial states with the original start-up
(no neighbours at k = 0). The tolerances against the paper are the targets of issue 12; the
exact-solver rows, which the paper does not report as such, are pinned to their measured
values so that a change that moves a headline number fails.
"""

from __future__ import annotations

import pytest

from experiments import compare, sqp_iterations

pytestmark = pytest.mark.slow

PAPER_NLDMPF = compare.PAPER_TABLE_1["nldmpf"]


def _row(spec: str, duration: float | None = None, qp_solver: str = "clarabel") -> dict:
    [(name, record, _)] = compare.run_policies([spec], "obstacles", "paper", duration, 5.0, 0, False,
                                               nldmpf={"qp_solver": qp_solver})
    assert name == spec and record.policy_stats.get("fallbacks", 0) == 0
    return record.summary


def test_table1_nldmpf_original_solver_row():
    """The original's solver emulated (quasi-Newton SQP from the identity), obstacle run (~2.5 min).

    Measured over 300 s: 6.623 / 6.201 / 4.991 / 93.9 s against the paper's 6.48 / 6.14 / 5 / 90.9 s;
    on another CPU (AMD EPYC) the same 150 s run gives min(d_a) 6.044, min(d_o) 4.988, t_o 85.8 s. The
    emulated quasi-Newton SQP amplifies the last bit of a float (one ulp of the start moves the states by
    1e-5 m after 5 steps, ``tests/test_reference_rollouts.py``), so only what is stable across machines
    is pinned: min(d_a) and min(d_o) within the targets (0.15) of the paper, min(d_o) to 0.02 m, min(d_a)
    within the spread of 1e-3 m perturbed starts (5.90-6.13, README) and the unperturbed 6.20, t_o within
    that of the perturbed starts and the emulation variants (79.5-134.4 s). The run stops at 120 s: the
    last robot leaves the obstacles by 110 s and min(d_a) is an event at 65 s (a t_o beyond 120 s would show
    as about 120 s: the 120 s run checks t_o's lower bound and only part of its upper one).
    """
    s = _row("nldmpf-original", duration=120.0)
    assert s["min_d_a"] == pytest.approx(PAPER_NLDMPF["min_d_a"], abs=0.15)
    assert s["min_d_o"] == pytest.approx(PAPER_NLDMPF["min_d_o"], abs=0.15)
    assert 5.88 <= s["min_d_a"] <= 6.22 and s["min_d_o"] == pytest.approx(4.99, abs=0.02)
    assert 79.5 <= s["t_o"] <= 134.4


def test_table1_nldmpf_exact_solver_row():
    """This project's exact-Hessian SQP on the same run. Measured: 6.605 / 6.028 / 4.967 / 90.6 s."""
    s = _row("nldmpf")
    assert s["d_a_final"] == pytest.approx(6.605, abs=0.02)
    assert s["min_d_a"] == pytest.approx(6.028, abs=0.02)
    assert s["min_d_o"] == pytest.approx(4.967, abs=0.02)
    assert s["t_o"] == pytest.approx(90.6, abs=1.0)
    assert s["min_d_o"] == pytest.approx(PAPER_NLDMPF["min_d_o"], abs=0.15)
    assert s["t_o"] == pytest.approx(PAPER_NLDMPF["t_o"], abs=3.0)


def test_table1_nldmpf_batched_qp_row():
    """The exact SQP with its QPs condensed and solved in one compiled call (``qp_solver="batched"``, ~10 s).

    Measured: 6.545 / 6.016 / 4.955 / 90.6 s. Clarabel solves the same QPs to ~1e-8 (its default tolerances),
    the batched backend exactly; Clarabel at 1e-11 gives 6.505 / 6.016 / 4.954 / 90.6 s (measured), so the
    events min(d_a), min(d_o), t_o agree with Clarabel's row within 0.05 m and 5 s (issue 24), while the final
    lattice's d_a moves by 0.1 m with Clarabel's own tolerance: it is pinned to the tight-Clarabel value.
    """
    s = _row("nldmpf", qp_solver="batched")
    assert s["min_d_a"] == pytest.approx(6.028, abs=0.05)  # the Clarabel row (test above)
    assert s["min_d_o"] == pytest.approx(4.967, abs=0.05)
    assert s["t_o"] == pytest.approx(90.6, abs=5.0)
    assert s["d_a_final"] == pytest.approx(6.505, abs=0.05)  # Clarabel to 1e-11
    assert s["min_d_o"] == pytest.approx(PAPER_NLDMPF["min_d_o"], abs=0.15)


@pytest.mark.parametrize("solver,qp_solver", [("exact", "clarabel"), ("exact", "batched"), ("original", "clarabel")])
def test_fig2_final_irregularity_per_n_sqp(solver, qp_solver):
    """Fig. 2, free flocking 50 s: J_q,final per N_SQP.

    The original solver reproduces the plateaus (0.244 and 0.180 within 0.05 for N_SQP = 1 and 3,
    below 0.01 for 10 and 100); the exact solver reaches a regular lattice at every N_SQP (< 0.01), with
    either QP backend.
    """
    # the original solver's four runs take minutes: on two local Ray workers, the longest (N_SQP = 100) first
    slow = solver == "original"
    rows = sqp_iterations.run([100, 10, 3, 1] if slow else [1, 3, 10, 100], 50.0, progress=False, solvers=(solver,),
                               workers=2 if slow else 1, nldmpf={"qp_solver": qp_solver})
    final = {r["n_sqp"]: r["J_q_final"] for r in rows}
    assert all(r["qp_failures"] == 0 for r in rows)
    if solver == "original":
        assert final[1] == pytest.approx(0.244, abs=0.05)
        assert final[3] == pytest.approx(0.180, abs=0.05)
        assert final[10] < 0.01 and final[100] < 0.01
    else:
        assert all(value < 0.01 for value in final.values()), final
