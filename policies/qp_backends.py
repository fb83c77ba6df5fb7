"""The QP backends of the SQP: how one SQP iteration's QPs (one per agent still iterating) are solved.

A backend is a small object with one method, :meth:`QPBackend.solve`: given the problem, the batch's
:class:`~policies.ocp.Linearisation` at the iterate and the rows of the agents still iterating, it writes
each solved agent's step (U, X and slacks, from the iterate) and its largest multiplier of the nonlinear
rows (the l1 merit's penalty) into the caller's arrays, and, when the SQP keeps them, the multipliers
themselves (Clarabel's signs: L = J + lambda'(A z - b)). It returns which rows were solved; the SQP
counts the others as QP failures and falls back.

* :class:`ClarabelBackend` (``qp_solver="clarabel"``, the default): the QP as written in cvxpy
  (:func:`policies.qp.build_cvxpy_qp`), solved agent by agent by one persistent Clarabel solver per
  problem shape (:class:`policies.qp.ClarabelQP`); every Hessian kind, the quasi-Newton QPs of the
  original solver included.
* :class:`BatchedBackend` (``qp_solver="batched"``): every agent's QP condensed to its inputs and solved
  exactly in one compiled call (:mod:`policies.condensed_qp`), on ``workers`` threads; the exact cost
  Hessian only (Remark 1).
"""

from __future__ import annotations

import numba
import numpy as np

from flockenv.validation import integer
from policies.condensed_qp import SOLVED as CONDENSED_SOLVED
from policies.condensed_qp import solve_condensed_qps_of, solve_condensed_qps_threaded
from policies.ocp import Iterate, Linearisation, LocalProblems, NLDMPFProblem, flat_variables
from policies.qp import SOLVED, ClarabelQP, QPLayout, QPWeights

QP_SOLVERS = ("clarabel", "batched")
"""How each SQP iteration's QPs are solved: "clarabel" = one persistent Clarabel solver per problem shape,
agent by agent (:class:`policies.qp.ClarabelQP`, the QP as written in cvxpy by :func:`policies.qp.build_cvxpy_qp`);
"batched" = the QPs of all agents condensed to their inputs and solved exactly in one compiled call
(:func:`policies.condensed_qp.solve_condensed_qps`; cost Hessian only, ``hessian="cost"``)."""


def check_workers(workers: int, qp_solver: str) -> None:
    """Raise a ValueError naming the problem if ``workers`` is not a thread count the backend can use."""
    try:
        integer("workers", workers, 1)
    except ValueError:
        raise ValueError(f"workers must be a positive integer, got {workers!r}") from None
    if workers > 1 and qp_solver != "batched":
        raise ValueError(f"workers={workers} spreads the compiled kernels of qp_solver='batched' over threads; "
                         f"qp_solver={qp_solver!r} runs in one thread (use qp_solver='batched' or workers=1)")
    if workers > numba.config.NUMBA_NUM_THREADS:
        raise ValueError(f"workers={workers} is more than numba's {numba.config.NUMBA_NUM_THREADS} threads "
                         "(NUMBA_NUM_THREADS)")


def check_qp_solver(qp_solver: str, hessian: str) -> None:
    """Raise a ValueError naming the problem if ``qp_solver`` is unknown or cannot take ``hessian``'s QPs."""
    if qp_solver not in QP_SOLVERS:
        raise ValueError(f"qp_solver must be one of {QP_SOLVERS}, got {qp_solver!r}")
    if qp_solver == "batched" and hessian != "cost":
        raise ValueError(f"qp_solver='batched' solves the QPs with the exact cost Hessian (hessian='cost', "
                         f"solver='exact'); hessian={hessian!r} (the original solver's BFGS or the Lagrangian "
                         f"Hessian) needs qp_solver='clarabel'")


class QPBackend:
    """Solves the QPs of one SQP iteration for the agents ``rows`` (see the module docstring)."""

    name = "backend"

    def solve(self, problem: NLDMPFProblem, probs: LocalProblems, lin: Linearisation, it: Iterate, rows: np.ndarray,
              step: Iterate, lam: np.ndarray, duals: dict[str, np.ndarray] | None, hessian: str,
              bfgs: tuple[dict[int, np.ndarray], Iterate] | None = None) -> np.ndarray:
        """Steps into ``step``, the largest multipliers into ``lam``, the multipliers into ``duals`` (when kept);
        ``bfgs`` = (the agents' BFGS matrices, grad J at the iterate) for the quasi-Newton QPs. Returns which of
        ``rows`` were solved."""
        raise NotImplementedError


class ClarabelBackend(QPBackend):
    """Each agent's QP by a persistent Clarabel solver of its shape, agent by agent (every Hessian kind)."""

    name = "clarabel"

    def __init__(self) -> None:
        self._qps: dict[tuple[int, int, bool, str], ClarabelQP] = {}

    def qp_for(self, problem: NLDMPFProblem, n_nb: int, n_obs: int, has_ref: bool, hessian: str = "cost"
               ) -> ClarabelQP:
        """The persistent QP solver of one problem shape and Hessian kind (``policies.sqp.HESSIANS``, cached)."""
        key = (int(n_nb), int(n_obs), bool(has_ref), str(hessian))
        qp = self._qps.get(key)
        if qp is None:
            layout = QPLayout(problem.H, problem.model.state_dim, problem.model.input_dim, key[0], key[1])
            w_state = n_nb * problem.Qx + (problem.Qg if has_ref else 0.0)  # nu Q_x + Q_gamma (eqs. 15, 20)
            w = problem.weights
            weights = QPWeights(problem.R, w_state, w.q_rep, w.q_attr, w.q_obs)
            qp = ClarabelQP(layout, weights, problem.u_max, problem._pattern_A, problem._pattern_B,
                            dense_state_hessian=hessian == "lagrangian", full_hessian=hessian == "bfgs")
            self._qps[key] = qp
        return qp

    def solve(self, problem: NLDMPFProblem, probs: LocalProblems, lin: Linearisation, it: Iterate, rows: np.ndarray,
              step: Iterate, lam: np.ndarray, duals: dict[str, np.ndarray] | None, hessian: str,
              bfgs: tuple[dict[int, np.ndarray], Iterate] | None = None) -> np.ndarray:
        nv, nw = probs.n_neighbours, probs.n_obstacles
        ok = np.zeros(len(rows), dtype=bool)
        for r, b in enumerate(rows):
            qp = self.qp_for(problem, nv[b], nw[b], probs.has_ref[b], hessian)
            data = problem.qp_data(lin, b, nv[b], nw[b])
            if bfgs is not None:  # min 1/2 (z - z_k)' B (z - z_k) + grad J(z_k)' z over the linearised constraints
                hessians, grad_f = bfgs
                P = hessians.setdefault(b, np.eye(qp.layout.n_var))
                data.hessian = P
                data.linear = flat_variables(grad_f, b, nv[b], nw[b]) - P @ flat_variables(it, b, nv[b], nw[b])
            status, z, dual = qp.solve(data)
            if status in SOLVED and np.all(np.isfinite(z)):
                ok[r] = True
                lam[b] = _record_qp_solution(b, qp.layout, z, dual, it, step, duals)
        return ok


def _record_qp_solution(b: int, lay: QPLayout, z: np.ndarray, dual: np.ndarray, it: Iterate, step: Iterate,
                        duals: dict[str, np.ndarray] | None) -> float:
    """Agent ``b``'s QP solution ``z`` as the step from ``it`` (into ``step``), its multipliers of the
    dynamics and the nonlinear inequalities (into ``duals``, when kept); returns their largest magnitude."""
    U, X, sm, sp, sb = lay.split(z)
    nv, nw = lay.V, lay.W
    step.U[b] = U - it.U[b]
    step.X[b] = X - it.X[b]
    step.s_minus[b, :, :nv] = sm - it.s_minus[b, :, :nv]
    step.s_plus[b, :, :nv] = sp - it.s_plus[b, :, :nv]
    step.s_beta[b, :, :nw] = sb - it.s_beta[b, :, :nw]
    n_nl = lay.n_eq + lay.n_nonlinear_ineq
    if duals is not None:
        hv = lay.H * nv
        duals["dyn"][b] = dual[:lay.n_eq].reshape(lay.H, -1)
        duals["plus"][b, :, :nv] = dual[lay.n_eq:lay.n_eq + hv].reshape(lay.H, nv)
        duals["minus"][b, :, :nv] = dual[lay.n_eq + hv:lay.n_eq + 2 * hv].reshape(lay.H, nv)
        duals["beta"][b, :, :nw] = dual[lay.n_eq + 2 * hv:n_nl].reshape(lay.H, nw)
    return float(np.max(np.abs(dual[:n_nl]), initial=0.0))


class BatchedBackend(QPBackend):
    """Every agent's QP condensed and solved in one compiled call (:func:`policies.condensed_qp.solve_condensed_qps`),
    on ``workers`` threads; the exact cost Hessian only."""

    name = "batched"

    def __init__(self, workers: int = 1) -> None:
        check_workers(workers, "batched")
        self.workers = int(workers)

    def solve(self, problem: NLDMPFProblem, probs: LocalProblems, lin: Linearisation, it: Iterate, rows: np.ndarray,
              step: Iterate, lam: np.ndarray, duals: dict[str, np.ndarray] | None, hessian: str,
              bfgs: tuple[dict[int, np.ndarray], Iterate] | None = None) -> np.ndarray:
        check_qp_solver("batched", hessian)
        w_state, _ = problem.state_weights(probs)
        w = problem.weights
        kernel = solve_condensed_qps_of if self.workers == 1 else solve_condensed_qps_threaded
        U, X, sm, sp, sb, y_dyn, y_plus, y_minus, y_beta, biggest, status, _ = kernel(
            rows, lin.A, lin.B, lin.c, lin.G, lin.e, lin.Gb, lin.eb, lin.x_target, w_state, probs.n_neighbours,
            probs.n_obstacles, it.U, problem.R, float(w.q_rep), float(w.q_attr), float(w.q_obs), problem.u_max)
        ok = status[rows] == CONDENSED_SOLVED
        done = rows[ok]
        for name, new in (("U", U), ("X", X), ("s_minus", sm), ("s_plus", sp), ("s_beta", sb)):
            getattr(step, name)[done] = new[done] - getattr(it, name)[done]  # padded entries stay 0
        lam[done] = biggest[done]
        if duals is not None:
            for name, new in (("dyn", y_dyn), ("plus", y_plus), ("minus", y_minus), ("beta", y_beta)):
                duals[name][done] = new[done]
        return ok


def make_qp_backend(qp_solver: str, workers: int = 1) -> QPBackend:
    """The backend of ``qp_solver`` (:data:`QP_SOLVERS`)."""
    check_qp_solver(qp_solver, "cost")
    check_workers(workers, qp_solver)
    return ClarabelBackend() if qp_solver == "clarabel" else BatchedBackend(workers)
