"""The SQP of NLDMPF (Algorithm 1, lines 5-10; Sec. 2.4) over the problems of :mod:`policies.ocp`.

The SQP linearises the constraints with exact Jacobians, keeps the exact, constant cost Hessian
(Remark 1), and globalises with an Armijo backtracking line search on the l1 merit function
(Nocedal and Wright 2006, Alg. 18.3). Each iteration's QPs go to a QP backend
(:mod:`policies.qp_backends`: Clarabel agent by agent, or all agents condensed in one compiled call).
The original implementation's solver (MATLAB's fmincon 'sqp': a BFGS Hessian restarted from the
identity at every call) is emulated by ``SQPSettings.original()`` (``hessian="bfgs"``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np

from flockenv.validation import boolean, integer, optional_real, real
from policies.ocp import Iterate, Linearisation, LocalProblems, NLDMPFProblem, flat_variables
from policies.qp import ClarabelQP
from policies.qp_backends import (  # noqa: F401 - QP_SOLVERS, check_workers: re-exported for callers of this module
    QP_SOLVERS,
    ClarabelBackend,
    check_qp_solver,
    check_workers,
    make_qp_backend,
)

HESSIANS = ("cost", "lagrangian", "bfgs")

SQP_PHASES = ("linearise", "qps", "line_search")
"""The phases of an SQP iteration that :attr:`SQPSolver.seconds` times: the linearisation (and, with BFGS, its
update), the QPs of the backend, and the step (line search on the merit function, or the full step)."""


@dataclass(frozen=True)
class SQPSettings:
    """How the SQP of Algorithm 1, lines 5-9, is run."""

    n_sqp: int = 10
    """N_SQP: maximum number of SQP iterations per control step (Algorithm 1)."""
    tol: float | None = 1e-4
    """Stop early once the max-norm of the step in (U, X) and the constraint violation are below this;
    None = always N_SQP iterations. 1e-4 is MATLAB's relative step tolerance 1e-6 (the original's
    general SQP) at the scale of the paper's coordinates (|z| ~ 100 m); on the obstacle run it gives
    the same min_d_a and min_d_o as running to 1e-8 (see the README)."""
    line_search: bool = True
    """Armijo backtracking on the l1 merit function (False: full steps)."""
    armijo_eta: float = 1e-4
    """Sufficient-decrease constant of the Armijo condition."""
    backtrack: float = 0.5
    """Step-length reduction factor per backtrack."""
    max_backtracks: int = 12
    """Backtracks before the shortest step is taken anyway."""
    hessian: str = "cost"
    """QP Hessian: "cost" = the exact, constant cost Hessian (Remark 1); "lagrangian" = plus the
    constraints' curvature weighted with the last QP's multipliers, projected blockwise onto
    the PSD cone (faster local convergence); "bfgs" = a quasi-Newton approximation of the
    Lagrangian Hessian over all of Z, started from the identity at every call and updated by BFGS
    (``bfgs_update``), as the original's general SQP (MATLAB fmincon, algorithm 'sqp') did: see
    :meth:`original`."""
    bfgs_update: str = "damped"
    """How ``hessian="bfgs"`` keeps its matrix positive definite: "damped" = Powell's damping
    (:func:`damped_bfgs_update`), "halving" = MATLAB's modification (:func:`halving_bfgs_update`)."""
    merit: str = "l1"
    """Merit function of the line search: "l1" = J + mu ||c||_1 with one penalty mu >= max |lambda|
    (Nocedal and Wright 2006, eq. 18.27); "powell" = J + sum_i r_i |c_i| with one weight per constraint,
    r_i = max(|lambda_i|, (r_i + |lambda_i|) / 2), started at ||grad J|| / ||grad c_i|| (Han and
    Powell, as MATLAB's SQP)."""
    derivatives: str = "exact"
    """Constraint Jacobians: "exact" (analytic) or "forward" (forward differences, fmincon's
    default when no gradients are supplied; the cost gradient stays analytic)."""
    slack_start: str = "minimal"
    """Slacks of the warm start: "minimal" = their smallest feasible values max(0, +-Delta);
    "zero" = 0, as the original code started them."""

    @classmethod
    def original(cls, n_sqp: int = 10, **overrides) -> SQPSettings:
        """The original implementation's solver (MATLAB fmincon, algorithm 'sqp'), emulated as its
        documentation describes it: QPs with a BFGS matrix restarted from the identity at every
        control step (``hessian="bfgs"``) kept positive definite by MATLAB's halving modification
        (``bfgs_update="halving"``), a line search on the Han-Powell merit with one penalty per
        constraint (``merit="powell"``), slacks started at 0 and at most ``n_sqp`` iterations. Its
        plans are far from converged at small N_SQP, which is what the paper's Fig. 2 shows for
        N_SQP = 1 and 3. It stops early on the same tolerance as the exact mode (1e-4: fmincon's
        relative 1e-6 at the paper's coordinate scale)."""
        return cls(**{"n_sqp": n_sqp, "hessian": "bfgs", "bfgs_update": "halving", "merit": "powell",
                      "slack_start": "zero", **overrides})

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_sqp", integer("n_sqp", self.n_sqp, 1))  # 10.0 -> 10
        object.__setattr__(self, "tol", optional_real("tol", self.tol, positive=True))
        object.__setattr__(self, "line_search", boolean("line_search", self.line_search))
        for name in ("armijo_eta", "backtrack"):
            object.__setattr__(self, name, real(name, getattr(self, name), low=0.0, high=1.0, open_low=True,
                                                open_high=True))
        object.__setattr__(self, "max_backtracks", integer("max_backtracks", self.max_backtracks, 0))
        if self.hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {self.hessian!r}")
        if self.bfgs_update not in ("damped", "halving"):
            raise ValueError(f"bfgs_update must be 'damped' or 'halving', got {self.bfgs_update!r}")
        if self.merit not in ("l1", "powell"):
            raise ValueError(f"merit must be 'l1' or 'powell', got {self.merit!r}")
        if self.derivatives not in ("exact", "forward"):
            raise ValueError(f"derivatives must be 'exact' or 'forward', got {self.derivatives!r}")
        if self.slack_start not in ("minimal", "zero"):
            raise ValueError(f"slack_start must be 'minimal' or 'zero', got {self.slack_start!r}")


@dataclass
class SQPResult:
    """Outcome of one control step's SQP for a batch."""

    iterate: Iterate
    iterations: np.ndarray  # (B,) SQP iterations performed
    converged: np.ndarray  # (B,) bool: stopped on the tolerance
    failed: np.ndarray  # (B,) bool: a QP failed (the caller falls back)
    qp_failures: np.ndarray  # (B,) failed QP solves
    step_norms: list[np.ndarray] = field(default_factory=list)  # per iteration (B,) max-norm of the step


class SQPSolver:
    """Solves the NLPs of an :class:`~policies.ocp.NLDMPFProblem` by SQP, each iteration's QPs with one QP
    backend (:data:`QP_SOLVERS`: "clarabel" agent by agent, "batched" every agent's in one compiled call,
    on ``workers`` threads)."""

    def __init__(self, problem: NLDMPFProblem, qp_solver: str = "clarabel", workers: int = 1) -> None:
        self.problem = problem
        self.backend = make_qp_backend(qp_solver, workers)
        """The QP backend (:mod:`policies.qp_backends`) of every SQP iteration."""
        self._clarabel = self.backend if isinstance(self.backend, ClarabelBackend) else ClarabelBackend()
        self.workers = int(workers)
        self.qp_solver = self.backend.name
        """:data:`QP_SOLVERS`: Clarabel agent by agent, or every agent's condensed QP in one compiled call."""
        self.seconds = dict.fromkeys(SQP_PHASES, 0.0)
        """Wall time spent so far in each phase of :meth:`solve` (:data:`SQP_PHASES`), summed over calls."""

    def qp_for(self, n_nb: int, n_obs: int, has_ref: bool, hessian: str = "cost") -> ClarabelQP:
        """The persistent Clarabel QP of one problem shape and Hessian kind (:data:`HESSIANS`, cached)."""
        return self._clarabel.qp_for(self.problem, n_nb, n_obs, has_ref, hessian)

    # ------------------------------------------------------------------ SQP

    def solve(self, probs: LocalProblems, start: Iterate, settings: SQPSettings) -> SQPResult:
        """Algorithm 1, lines 5-10: up to N_SQP SQP iterations from ``start``."""
        check_qp_solver(self.qp_solver, settings.hessian)
        if self.workers > 1:
            numba.set_num_threads(self.workers)  # this thread's parallel kernels (numba's setting is per thread)
        B = len(probs.x0)
        it = start.copy()
        active = np.ones(B, dtype=bool)
        iterations = np.zeros(B, dtype=np.int64)
        converged = np.zeros(B, dtype=bool)
        failed = np.zeros(B, dtype=bool)
        qp_failures = np.zeros(B, dtype=np.int64)
        mu = np.zeros(B)
        norms = []
        lagrangian = settings.hessian == "lagrangian"
        bfgs = settings.hessian == "bfgs"
        current = self.problem.evaluate(probs, it)  # J, |violation|_1, |violation|_inf at the iterate
        max_neighbours, max_obstacles = probs.nb_mask.shape[1], probs.beta_mask.shape[1]  # padded widths V, W
        H = self.problem.H
        duals = {"dyn": np.zeros_like(it.X), "plus": np.zeros((B, H, max_neighbours)),
                 "minus": np.zeros((B, H, max_neighbours)), "beta": np.zeros((B, H, max_obstacles))
                 } if lagrangian or bfgs or settings.merit == "powell" else None
        hessians: dict[int, np.ndarray] = {}  # BFGS matrices, identity at the first iteration of every call
        penalties: dict[str, np.ndarray] | None = None  # Han-Powell merit weights, one per constraint
        previous: tuple[Iterate, Linearisation] | None = None
        update = damped_bfgs_update if settings.bfgs_update == "damped" else halving_bfgs_update
        for _ in range(settings.n_sqp):
            if not active.any():
                break
            t0 = time.perf_counter()
            lin = self.problem.linearise(probs, it, duals if lagrangian else None, settings.derivatives)
            if bfgs:
                if previous is not None:
                    self._update_hessians(hessians, probs, previous, (it, lin), duals, active, update)
                grad_f = self.problem.cost_gradient(probs, it)
                previous = (it, lin)
            step = Iterate(*(np.zeros_like(x) for x in it.arrays()))
            lam = np.zeros(B)
            rows = np.flatnonzero(active)
            t1 = time.perf_counter()
            ok = self.backend.solve(self.problem, probs, lin, it, rows, step, lam, duals, settings.hessian,
                                    (hessians, grad_f) if bfgs else None)
            t2 = time.perf_counter()
            iterations[rows] += 1
            bad = rows[~ok]
            qp_failures[bad] += 1
            failed[bad] = True
            active[bad] = False
            # step size on (U, X): the slacks follow from X (s = max(0, +-Delta)) and an inactive
            # slack is only determined to about sqrt(QP tolerance), a floor of ~1e-6
            norm = np.maximum(np.abs(step.U).max(axis=(1, 2)), np.abs(step.X).max(axis=(1, 2)))
            norms.append(norm)
            it, current, mu, penalties = self._take_step(probs, it, step, lin, active, settings, current, lam,
                                                         mu, penalties, duals)
            seconds = self.seconds
            seconds["linearise"] += t1 - t0
            seconds["qps"] += t2 - t1
            seconds["line_search"] += time.perf_counter() - t2
            if settings.tol is not None:
                done = active & (norm <= settings.tol) & (current[2] <= settings.tol)
                converged |= done
                active &= ~done
        return SQPResult(it, iterations, converged, failed, qp_failures, norms)

    def _take_step(self, probs: LocalProblems, it: Iterate, step: Iterate, lin: Linearisation,
                   active: np.ndarray, settings: SQPSettings, current: tuple, lam: np.ndarray, mu: np.ndarray,
                   penalties: dict[str, np.ndarray] | None, duals: dict[str, np.ndarray] | None):
        """The next iterate of the active agents: with the line search, an Armijo step on the merit function
        (l1 with weight mu >= 1.1 max|lambda|, or Han-Powell's per-constraint weights), else the full step.
        Returns it, its (J, |violation|_1, |violation|_inf), mu and the penalties."""
        if not (settings.line_search and active.any()):
            it = it.axpy(active.astype(float), step)
            return it, self.problem.evaluate(probs, it), mu, penalties
        if settings.merit == "powell":  # Han-Powell weights r_i = max(|l_i|, (r_i + |l_i|) / 2)
            penalties = {k: np.maximum(np.abs(duals[k]), 0.5 * (r + np.abs(duals[k]))) for k, r in
                         (self.initial_penalties(probs, it, lin) if penalties is None else penalties).items()}
        else:
            mu = np.maximum(mu, 1.1 * lam + 1e-6)
        alpha, current = self._armijo(probs, it, step, active, settings, current, mu, penalties)
        return it.axpy(alpha, step), current, mu, penalties

    def _update_hessians(self, hessians: dict[int, np.ndarray], probs: LocalProblems,
                         previous: tuple[Iterate, dict], current: tuple[Iterate, dict], duals: dict[str, np.ndarray],
                         active: np.ndarray, update) -> None:
        """One quasi-Newton update per active agent: s = z_{k+1} - z_k, y = grad L(z_{k+1}, lam) - grad L(z_k, lam)
        with the multipliers lam of the last QP (Nocedal and Wright 2006, eq. 18.13)."""
        g_new = self.problem.lagrangian_gradient(probs, *current, duals)
        g_old = self.problem.lagrangian_gradient(probs, *previous, duals)
        nv, nw = probs.n_neighbours, probs.n_obstacles
        for b in np.flatnonzero(active):
            s_b = flat_variables(current[0], b, nv[b], nw[b]) - flat_variables(previous[0], b, nv[b], nw[b])
            y_b = flat_variables(g_new, b, nv[b], nw[b]) - flat_variables(g_old, b, nv[b], nw[b])
            hessians[b] = update(hessians[b], s_b, y_b)

    def initial_penalties(self, probs: LocalProblems, it: Iterate, lin: Linearisation) -> dict[str, np.ndarray]:
        """Han-Powell merit weights at the start, r_i = ||grad J|| / ||grad c_i|| (as MATLAB's SQP starts them)."""
        g = self.problem.cost_gradient(probs, it)
        grad_norm = np.sqrt(sum(np.sum(x ** 2, axis=(1, 2)) for x in g.arrays()))[:, None, None]
        # rows x_l - f(x_{l-1}, u_l): [I, -df/dx, -df/du]; distance rows: [+-G, -1]; beta rows: [-Gb, -1]
        dyn = np.sqrt(1.0 + np.sum(lin.A ** 2, axis=-1) * (np.arange(self.problem.H) > 0)[None, :, None]
                      + np.sum(lin.B ** 2, axis=-1))
        dist = np.sqrt(1.0 + np.sum(lin.G ** 2, axis=-1))
        obs = np.sqrt(1.0 + np.sum(lin.Gb ** 2, axis=-1))
        return {"dyn": grad_norm / dyn, "plus": grad_norm / dist * probs.nb_mask[:, None],
                "minus": grad_norm / dist * probs.nb_mask[:, None], "beta": grad_norm / obs * probs.beta_mask[:, None]}

    def _armijo(self, probs: LocalProblems, it: Iterate, step: Iterate, active: np.ndarray, settings: SQPSettings,
                current: np.ndarray, mu: np.ndarray | None = None, penalties: dict[str, np.ndarray] | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """Backtracking on a merit function (N&W Alg. 18.3): the l1 merit J + mu ||c||_1 or, with
        ``penalties``, the Han-Powell merit J + sum_i r_i |c_i|. ``current`` is :meth:`evaluate` at
        ``it``; returns alpha and (J, l1, max) at the new point."""
        if penalties is not None:  # the weights changed since ``current`` was evaluated
            current = self.problem.evaluate(probs, it, penalties)

        def merit(values: np.ndarray) -> np.ndarray:
            return values[0] + mu * values[1] if penalties is None else values[0] + values[3]

        phi0 = merit(current)
        violation = mu * current[1] if penalties is None else current[3]
        slope = self.problem.cost_directional_derivative(probs, it, step) - violation  # D(phi; p), N&W (18.29)
        alpha = np.where(active, 1.0, 0.0)
        values = current.copy()
        pending = active.copy()
        compiled = self.problem.compiled and penalties is None
        for k in range(settings.max_backtracks + 1):
            if compiled:  # the batched backend: only the agents still backtracking, at it + alpha step
                rows = np.flatnonzero(pending)
                trial = self.problem.evaluate_rows(probs, it, rows, alpha, step)
                values[:, rows] = trial
                ok = (trial[0] + mu[rows] * trial[1] <= phi0[rows] + settings.armijo_eta * alpha[rows]
                      * np.minimum(slope[rows], 0.0) + 1e-12 * np.abs(phi0[rows]))
                pending[rows[ok]] = False
            else:
                trial = self.problem.evaluate(probs, it.axpy(alpha, step), penalties)
                values[:, pending] = trial[:, pending]
                ok = merit(trial) <= phi0 + settings.armijo_eta * alpha * np.minimum(slope, 0.0) + 1e-12 * np.abs(phi0)
                pending &= ~ok
            if not pending.any() or k == settings.max_backtracks:
                break  # agents still pending take the shortest step
            alpha[pending] *= settings.backtrack
        return alpha, values[:3]


def _bfgs(B: np.ndarray, Bs: np.ndarray, sBs: float, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The BFGS formula B - B s s' B / s'Bs + y y' / s'y (Nocedal and Wright 2006, eq. 6.19)."""
    return B - np.outer(Bs, Bs) / sBs + np.outer(y, y) / float(s @ y)


def damped_bfgs_update(B: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Powell's damped BFGS update of a Hessian approximation (Nocedal and Wright 2006, Procedure 18.2).

    Where the curvature condition s'y >= 0.2 s'Bs fails, y is replaced by r = theta y + (1 - theta) B s
    with theta = 0.8 s'Bs / (s'Bs - s'y), so that B stays positive definite. A zero step leaves B.
    """
    Bs = B @ s
    sBs = float(s @ Bs)
    if not sBs > 1e-300:
        return B
    sy = float(s @ y)
    theta = 1.0 if sy >= 0.2 * sBs else 0.8 * sBs / (sBs - sy)
    return _bfgs(B, Bs, sBs, s, theta * y + (1.0 - theta) * Bs)


def halving_bfgs_update(B: np.ndarray, s: np.ndarray, y: np.ndarray, max_halvings: int = 2000) -> np.ndarray:
    """The BFGS update with MATLAB's documented modification (fmincon's SQP, "Updating the Hessian Matrix").

    Plain BFGS while s'y > 0; otherwise the most negative element of y .* s is halved until
    s'y >= 0, and the update is skipped where s'y is still not positive (MATLAB then adds a
    multiple of a constraint-gradient vector instead; skipping keeps B as it is).
    """
    y = np.array(y, dtype=float)
    sy = float(s @ y)
    for _ in range(max_halvings):
        if sy > 0:
            break
        i = int(np.argmin(y * s))
        if y[i] * s[i] >= 0:
            break
        y[i] *= 0.5
        sy = float(s @ y)
    if not sy > 1e-300:
        return B
    Bs = B @ s
    sBs = float(s @ Bs)
    if not sBs > 1e-300:
        return B
    return _bfgs(B, Bs, sBs, s, y)
