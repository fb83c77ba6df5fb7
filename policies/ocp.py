"""The NLDMPF nonlinear programs (Problems 2-4) of a batch of agents: evaluation and linearisation.

Each agent's NLP (Problem 4; Problems 2 and 3 are the cases without obstacles and
without reference) is

    min_Z  ||U||_R^2 + ||s-||^2_{Q-} + ||s+||^2_{Q+} + sum_j ||X - Xhat_j||^2_{Qx}   (15)
           + ||X - X^r||^2_{Qgamma}                                                 (20)
           + ||s_b||^2_{Qbeta}                                                      (29)
    s.t.   x_{l+1} = f(x_l, u_l)                                                    (28.a)
           -Delta(X, Xhat) <= s-,  Delta(X, Xhat) <= s+,  -Delta^beta(X, X^o) <= s_b  (28.b-d)
           s-, s+, s_b >= 0,  |u| <= u_max                                          (28.e-g)

in Z = (U, X, s-, s+, s_b) (eq. 27). Agents are stacked in a batch, padded to the
largest neighbour count V and obstacle count W (valid entries first, then padding), so
that evaluation and linearisation (a :class:`Linearisation`) are vectorised over agents.
:class:`NLDMPFProblem` only evaluates; :mod:`policies.sqp` solves it (the SQP of Sec. 2.4,
its merit function, line search and BFGS) with a QP backend of :mod:`policies.qp_backends`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flockenv.dynamics import Dynamics, Unicycle, rollout
from flockenv.geometry import sigma_map, sigma_map_gradient, sigma_map_hessian, sigma_map_scalar
from flockenv.validation import real, real_sequence
from policies.compiled_nlp import (
    evaluate_unicycle,
    evaluate_unicycle_threaded,
    linearise_unicycle,
    linearise_unicycle_threaded,
)
from policies.qp import QPData


@dataclass(frozen=True)
class CostWeights:
    """Diagonal weights of Problems 2-4 (Sec. 4.1 / 4.2 values as defaults)."""

    input_weight: tuple[float, ...] = (0.2, 0.1)
    """diag of R per step, R = I_Hp kron diag(0.2, 0.1) (eq. 15)."""
    q_rep: float = 1.0
    """Q_alpha^-: repulsive slack weight (eq. 15)."""
    q_attr: float = 1.0
    """Q_alpha^+: attractive slack weight (eq. 15); 0.1 in the obstacle scenario."""
    q_obs: float = 1.2
    """Q_beta: obstacle slack weight (eq. 29)."""
    align_weight: tuple[float, ...] = (0.0, 0.0, 0.0, 0.002, 0.002)
    """diag of Q_x per step (eq. 15): alignment of v and omega."""
    ref_weight: tuple[float, ...] = (0.1, 0.1, 0.0, 0.002, 0.001)
    """diag of Q_gamma per step (eq. 20): position, heading, v, omega."""

    def __post_init__(self) -> None:
        for name in ("q_rep", "q_attr", "q_obs"):
            object.__setattr__(self, name, real(name, getattr(self, name), positive=True))  # Q_alpha^-, ^+, Q_beta > 0
        for name, bounds in (("input_weight", {"positive": True}), ("align_weight", {"nonnegative": True}),
                             ("ref_weight", {"nonnegative": True})):
            object.__setattr__(self, name, real_sequence(name, getattr(self, name), **bounds))  # floats, a tuple


@dataclass
class LocalProblems:
    """A batch of per-agent NLPs, padded. B agents, V neighbours, W obstacles, H steps."""

    x0: np.ndarray
    """(B, n) current states x_{i,k}."""
    nb_pred: np.ndarray
    """(B, V, H, n) predicted neighbour states Xhat_j(k+1..k+H) (eq. 5)."""
    nb_mask: np.ndarray
    """(B, V) valid neighbours (valid entries first)."""
    beta: np.ndarray
    """(B, W, 2) beta-agent positions, constant over the horizon (eq. 23)."""
    beta_mask: np.ndarray
    """(B, W) detected obstacles (eq. 21) (valid entries first)."""
    x_ref: np.ndarray
    """(B, n) reference state x^r (eq. 17-18): look-ahead position, zero velocities."""
    has_ref: np.ndarray
    """(B,) whether the agent has a gamma-agent (Problem 3/4) or not (Problem 2)."""
    cache: dict = field(default_factory=dict, repr=False, compare=False)
    """Values derived from the data (state weights), filled on first use."""

    @property
    def n_neighbours(self) -> np.ndarray:
        return self.nb_mask.sum(axis=1)

    @property
    def n_obstacles(self) -> np.ndarray:
        return self.beta_mask.sum(axis=1)

    def subset(self, rows: np.ndarray) -> LocalProblems:
        return LocalProblems(*(getattr(self, f)[rows] for f in
                               ("x0", "nb_pred", "nb_mask", "beta", "beta_mask", "x_ref", "has_ref")))


@dataclass
class Iterate:
    """Z = (U, X, s-, s+, s_b) of eq. 27 for a batch, padded as :class:`LocalProblems`."""

    U: np.ndarray  # (B, H, m)
    X: np.ndarray  # (B, H, n)
    s_minus: np.ndarray  # (B, H, V)
    s_plus: np.ndarray  # (B, H, V)
    s_beta: np.ndarray  # (B, H, W)

    def arrays(self) -> tuple[np.ndarray, ...]:
        return self.U, self.X, self.s_minus, self.s_plus, self.s_beta

    def axpy(self, alpha: np.ndarray, step: Iterate) -> Iterate:
        """self + alpha * step, alpha per agent (B,)."""
        a = alpha.reshape(-1, 1, 1)
        return Iterate(*(x + a * p for x, p in zip(self.arrays(), step.arrays(), strict=True)))

    def copy(self) -> Iterate:
        return Iterate(*(x.copy() for x in self.arrays()))


@dataclass
class Linearisation:
    """The dynamics (28.a) and the distance constraints (28.b-d) linearised at an iterate, batched and padded as
    :class:`LocalProblems` (the data of every agent's QP, :mod:`policies.qp`)."""

    A: np.ndarray
    """(B, H, n, n) df/dx at (x_{l-1}, u_l); A[:, 0] is unused (x_0 is data)."""
    B: np.ndarray
    """(B, H, n, m) df/du."""
    c: np.ndarray
    """(B, H, n) affine terms: x_l = A_l x_{l-1} + B_l u_l + c_l (c_0 includes A_0 x_0)."""
    G: np.ndarray
    """(B, H, V, 2) d Delta / d q_l (eq. 9)."""
    e: np.ndarray
    """(B, H, V) offsets: the linearised Delta = G . q_l + e."""
    Gb: np.ndarray
    """(B, H, W, 2) d Delta^beta / d q_l (eq. 24)."""
    eb: np.ndarray
    """(B, H, W) offsets of the linearised Delta^beta."""
    x_target: np.ndarray
    """(B, H, n) the target of the quadratic state cost (eqs. 15, 20)."""
    x_hessian: np.ndarray | None = None
    """(B, H, n, n) the convexified Lagrangian Hessian blocks of the states (``hessian="lagrangian"``), else None."""
    x_linear: np.ndarray | None = None
    """(B, H, n) the matching linear term of the states."""

class NLDMPFProblem:
    """Evaluates and linearises the NLPs of Problems 2-4 for batches of agents (solved by
    :class:`policies.sqp.SQPSolver`).

    ``compiled``: linearise and evaluate the unicycle with the compiled twins of :mod:`policies.compiled_nlp`
    (the batched QP backend's path; the NumPy path otherwise, bit for bit as before), on ``workers`` threads.
    """

    def __init__(self, model: Dynamics, horizon: int, epsilon: float, d: float, d_beta: float,
                 weights: CostWeights, compiled: bool = False, workers: int = 1) -> None:
        self.workers = int(workers)
        """Threads of the compiled kernels (every agent's arithmetic the same on any thread)."""
        self.model = model
        self.H = int(horizon)
        if self.H < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.eps = float(epsilon)
        self.sigma_d = float(sigma_map_scalar(d, epsilon))  # sigma_eps(d) in eq. 9
        self.sigma_d_beta = float(sigma_map_scalar(d_beta, epsilon))  # eq. 24
        n, m = model.state_dim, model.input_dim
        self.R = np.asarray(weights.input_weight, dtype=float)
        self.Qx = np.asarray(weights.align_weight, dtype=float)
        self.Qg = np.asarray(weights.ref_weight, dtype=float)
        if self.R.shape != (m,) or self.Qx.shape != (n,) or self.Qg.shape != (n,):
            raise ValueError(f"weights do not fit the model: input_weight needs {m} entries, align_weight and "
                             f"ref_weight {n} (state {model.state_labels})")
        if np.any(self.R <= 0) or np.any(self.Qx < 0) or np.any(self.Qg < 0):
            raise ValueError("R must be positive definite and Q_x, Q_gamma positive semidefinite")
        for name in ("q_rep", "q_attr", "q_obs"):
            if not getattr(weights, name) > 0:
                raise ValueError(f"{name} must be positive (Q_alpha^-, Q_alpha^+, Q_beta > 0)")
        self.weights = weights
        self.u_max = np.asarray(model.u_max, dtype=float)
        self._pattern_A, self._pattern_B = _jacobian_pattern(model)
        self.compiled = bool(compiled) and isinstance(model, Unicycle)
        """Linearise and evaluate with the compiled twins of :mod:`policies.compiled_nlp` (the unicycle only)."""


    # ------------------------------------------------------------------ evaluation

    def state_weights(self, probs: LocalProblems) -> tuple[np.ndarray, np.ndarray]:
        """The state cost's weight w_state = nu Q_x + Q_gamma (B, n) and target x^t (B, H, n) (cached per batch):
        eq. 15's sum_j ||X - Xhat_j||^2_{Q_x} plus eq. 20's ||X - X^r||^2_{Q_gamma} is
        ||X - x^t||^2_{w_state} + const (nu neighbours)."""
        if "state_weights" not in probs.cache:
            probs.cache["state_weights"] = self._state_weights(probs)
        return probs.cache["state_weights"]

    def _state_weights(self, probs: LocalProblems) -> tuple[np.ndarray, np.ndarray]:
        nu = probs.n_neighbours[:, None].astype(float)
        Qg = probs.has_ref[:, None] * self.Qg
        w_state = nu * self.Qx + Qg
        nb_sum = np.sum(probs.nb_pred * probs.nb_mask[:, :, None, None], axis=1)  # (B, H, n)
        num = self.Qx * nb_sum + (Qg * probs.x_ref)[:, None, :]
        x_target = np.divide(num, w_state[:, None, :], out=np.zeros_like(num), where=w_state[:, None, :] > 0)
        return w_state, x_target

    def cost(self, probs: LocalProblems, it: Iterate) -> np.ndarray:
        """Objective (28) per agent, up to a constant that does not depend on Z."""
        w_state, xt = self.state_weights(probs)
        w = self.weights
        return (np.sum(self.R * it.U**2, axis=(1, 2)) + np.sum(w_state[:, None] * (it.X - xt) ** 2, axis=(1, 2))
                + w.q_rep * np.sum(it.s_minus**2, axis=(1, 2)) + w.q_attr * np.sum(it.s_plus**2, axis=(1, 2))
                + w.q_obs * np.sum(it.s_beta**2, axis=(1, 2)))

    def cost_directional_derivative(self, probs: LocalProblems, it: Iterate, step: Iterate) -> np.ndarray:
        w_state, xt = self.state_weights(probs)
        w = self.weights
        return 2.0 * (np.sum(self.R * it.U * step.U, axis=(1, 2))
                      + np.sum(w_state[:, None] * (it.X - xt) * step.X, axis=(1, 2))
                      + w.q_rep * np.sum(it.s_minus * step.s_minus, axis=(1, 2))
                      + w.q_attr * np.sum(it.s_plus * step.s_plus, axis=(1, 2))
                      + w.q_obs * np.sum(it.s_beta * step.s_beta, axis=(1, 2)))

    def cost_gradient(self, probs: LocalProblems, it: Iterate) -> Iterate:
        """Gradient of the objective (28) with respect to Z = (U, X, s-, s+, s_b), per agent."""
        w_state, xt = self.state_weights(probs)
        w = self.weights
        return Iterate(2.0 * self.R * it.U, 2.0 * w_state[:, None] * (it.X - xt), 2.0 * w.q_rep * it.s_minus,
                       2.0 * w.q_attr * it.s_plus, 2.0 * w.q_obs * it.s_beta)

    def lagrangian_gradient(self, probs: LocalProblems, it: Iterate, lin: Linearisation,
                            duals: dict[str, np.ndarray]) -> Iterate:
        """grad_Z of L = J + sum lam c over the nonlinear rows (28.a-d), at ``it`` linearised as ``lin``.

        ``duals`` are the QP's multipliers in Clarabel's sign (L = J + lam'(A z - b)): "dyn" of
        x_l - f(x_{l-1}, u_l) = 0, "plus" of Delta - s+ <= 0, "minus" of -Delta - s- <= 0 and
        "beta" of -Delta^beta - s_b <= 0. The box and slack bounds are linear and left out.
        """
        g = self.cost_gradient(probs, it)
        lam = duals["dyn"]
        gU = g.U - np.einsum("bhij,bhi->bhj", lin.B, lam)  # row l: -df/du_l
        gX = g.X + lam  # row l: +x_l
        gX[:, :-1] -= np.einsum("bhij,bhi->bhj", lin.A[:, 1:], lam[:, 1:])  # row l: -df/dx_{l-1}
        nb, bm = probs.nb_mask[:, None], probs.beta_mask[:, None]
        gX[..., :2] += np.einsum("bhv,bhvk->bhk", (duals["plus"] - duals["minus"]) * nb, lin.G)
        gX[..., :2] -= np.einsum("bhw,bhwk->bhk", duals["beta"] * bm, lin.Gb)
        return Iterate(gU, gX, g.s_minus - duals["minus"] * nb, g.s_plus - duals["plus"] * nb,
                       g.s_beta - duals["beta"] * bm)

    def deviations(self, probs: LocalProblems, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Delta (B, H, V) of eq. 10 and Delta^beta (B, H, W) of eq. 25, zero where padded."""
        q = X[..., :2]
        z = np.swapaxes(probs.nb_pred[..., :2], 1, 2) - q[:, :, None]  # q_ij = q_j - q_i (eq. 7)
        delta = (sigma_map(z, self.eps) - self.sigma_d) * probs.nb_mask[:, None]  # eq. 9
        zb = probs.beta[:, None] - q[:, :, None]  # q_io
        delta_b = (sigma_map(zb, self.eps) - self.sigma_d_beta) * probs.beta_mask[:, None]  # eq. 24
        return delta, delta_b

    def constraint_residuals(self, probs: LocalProblems, it: Iterate) -> tuple[np.ndarray, np.ndarray]:
        """Dynamics residual h (B, H, n) of (28.a) and inequality values g (B, H, 2V+W) of (28.b-d)."""
        prev = np.concatenate([probs.x0[:, None], it.X[:, :-1]], axis=1)
        h = it.X - self.model.step(prev, it.U)
        delta, delta_b = self.deviations(probs, it.X)
        g = np.concatenate([-delta - it.s_minus, delta - it.s_plus, -delta_b - it.s_beta], axis=2)
        return h, g

    def violation(self, probs: LocalProblems, it: Iterate) -> tuple[np.ndarray, np.ndarray]:
        """(l1 norm, max norm) of the nonlinear constraint violation per agent."""
        return _violation_norms(*self.constraint_residuals(probs, it))

    def minimal_slacks(self, probs: LocalProblems, X: np.ndarray) -> tuple[np.ndarray, ...]:
        """Smallest feasible slacks for given X: s- = max(0, -Delta), s+ = max(0, Delta), s_b = max(0, -Delta^b)."""
        delta, delta_b = self.deviations(probs, X)
        return np.maximum(-delta, 0.0), np.maximum(delta, 0.0), np.maximum(-delta_b, 0.0)

    def warm_start(self, probs: LocalProblems, U: np.ndarray, slack_start: str = "minimal") -> Iterate:
        """X by simulating U from x0 (eq. 2); slacks at their smallest feasible values ("minimal") or 0."""
        U = np.clip(U, -self.u_max, self.u_max)
        X = rollout(self.model, probs.x0, U)
        slacks = self.minimal_slacks(probs, X)
        if slack_start == "zero":
            slacks = tuple(np.zeros_like(sl) for sl in slacks)
        return Iterate(U, X, *slacks)

    # ------------------------------------------------------------------ linearisation

    def linearise(self, probs: LocalProblems, it: Iterate, duals: dict[str, np.ndarray] | None = None,
                  derivatives: str = "exact") -> Linearisation:
        """Jacobians of (28.a) and of Delta, Delta^beta at the iterate, batched.

        ``derivatives`` "exact" (analytic) or "forward" (forward differences, as fmincon computes
        them when no gradients are supplied: :func:`forward_difference_step`). With ``duals``
        (multipliers of the dynamics, "+", "-" and beta rows) it also returns the convexified
        Lagrangian Hessian blocks of the states and the matching linear term.
        """
        if self.compiled and duals is None and derivatives == "exact":
            return self._linearise_compiled(probs, it)
        prev = np.concatenate([probs.x0[:, None], it.X[:, :-1]], axis=1)  # (B, H, n)
        f = self.model.step(prev, it.U)
        if derivatives == "forward":
            A, B = _forward_jacobians(self.model.step, prev, it.U, f)
        else:
            A, B = self.model.jacobians(prev, it.U)
        c = f - np.einsum("bhij,bhj->bhi", A, prev) - np.einsum("bhij,bhj->bhi", B, it.U)
        c[:, 0] += np.einsum("bij,bj->bi", A[:, 0], probs.x0)  # x_0 is data, not a variable
        q = it.X[..., :2]
        z = np.swapaxes(probs.nb_pred[..., :2], 1, 2) - q[:, :, None]
        delta = sigma_map(z, self.eps) - self.sigma_d
        zb = probs.beta[:, None] - q[:, :, None]
        delta_b = sigma_map(zb, self.eps) - self.sigma_d_beta
        if derivatives == "forward":  # d delta / d q_i by moving q_i (q_ij = q_j - q_i)
            h = forward_difference_step(q)[:, :, None]  # (B, H, 1, 2)

            def moved(rel: np.ndarray, sigma_ref: float, base: np.ndarray) -> np.ndarray:
                return np.stack([(sigma_map(rel - h[..., k:k + 1] * np.eye(2)[k], self.eps) - sigma_ref - base)
                                 / h[..., k] for k in range(2)], axis=-1)

            G, Gb = moved(z, self.sigma_d, delta), moved(zb, self.sigma_d_beta, delta_b)
        else:
            G = -sigma_map_gradient(z, self.eps)  # d delta / d q_i  (q_ij = q_j - q_i)
            Gb = -sigma_map_gradient(zb, self.eps)
        e = delta - np.sum(G * q[:, :, None], axis=-1)
        eb = delta_b - np.sum(Gb * q[:, :, None], axis=-1)
        w_state, x_target = self.state_weights(probs)
        lin = Linearisation(A, B, c, G, e, Gb, eb, x_target)
        if duals is not None:
            n = self.model.state_dim
            M = np.zeros(it.X.shape + (n,))
            M[..., np.arange(n), np.arange(n)] = 2.0 * w_state[:, None, :]  # exact cost Hessian (Remark 1)
            # dynamics row l: x_l - f(x_{l-1}, u_l) = 0 puts -lam * d2f on x_{l-1}
            M[:, :-1] -= self.model.curvature(it.X[:, :-1], it.U[:, 1:], duals["dyn"][:, 1:])
            # distance rows: +-lam * d2 sigma(q_j - q_l) on q_l (eqs. 8-9, 24)
            w_pm = (duals["plus"] - duals["minus"]) * probs.nb_mask[:, None]
            M[..., :2, :2] += np.einsum("bhv,bhvij->bhij", w_pm, sigma_map_hessian(z, self.eps))
            w_b = duals["beta"] * probs.beta_mask[:, None]
            M[..., :2, :2] -= np.einsum("bhw,bhwij->bhij", w_b, sigma_map_hessian(zb, self.eps))
            vals, vecs = np.linalg.eigh(M)
            M = np.einsum("...ik,...k,...jk->...ij", vecs, np.maximum(vals, 0.0), vecs)  # PSD projection
            grad = 2.0 * w_state[:, None, :] * (it.X - x_target)
            lin.x_hessian = M
            lin.x_linear = grad - np.einsum("bhij,bhj->bhi", M, it.X)
        return lin

    def _model_constants(self) -> tuple[float, float, float, float, float, float]:
        m = self.model
        return self.eps, self.sigma_d, self.sigma_d_beta, float(m.dt), float(m.mass), float(m.inertia)

    def _linearise_compiled(self, probs: LocalProblems, it: Iterate) -> Linearisation:
        """:meth:`linearise` (exact derivatives, no duals) by :func:`policies.compiled_nlp.linearise_unicycle`."""
        kernel = linearise_unicycle if self.workers == 1 else linearise_unicycle_threaded
        A, B, c, G, e, Gb, eb = kernel(probs.x0, it.X, it.U, probs.nb_pred, probs.n_neighbours, probs.beta,
                                       probs.n_obstacles, *self._model_constants())
        return Linearisation(A, B, c, G, e, Gb, eb, self.state_weights(probs)[1])

    def evaluate_rows(self, probs: LocalProblems, it: Iterate, rows: np.ndarray,
                           alpha: np.ndarray | None = None, step: Iterate | None = None) -> np.ndarray:
        """:meth:`evaluate` (no penalties) of agents ``rows`` at ``it + alpha step`` (at ``it`` without a step)
        by :func:`policies.compiled_nlp.evaluate_unicycle`: (3, len(rows))."""
        w_state, xt = self.state_weights(probs)
        w = self.weights
        if step is None:
            alpha, step = np.zeros(len(probs.x0)), it
        kernel = evaluate_unicycle if self.workers == 1 else evaluate_unicycle_threaded
        return kernel(rows, alpha, probs.x0, *it.arrays(), *step.arrays(), probs.nb_pred, probs.n_neighbours,
                      probs.beta, probs.n_obstacles, w_state, xt, self.R, float(w.q_rep), float(w.q_attr),
                      float(w.q_obs), *self._model_constants())

    def qp_data(self, lin: Linearisation, b: int, n_nb: int, n_obs: int) -> QPData:
        """The unpadded QP data of agent b."""
        hess = lin.x_hessian
        return QPData(A=lin.A[b], B=lin.B[b], c=lin.c[b], G=lin.G[b, :, :n_nb], e=lin.e[b, :, :n_nb],
                      Gb=lin.Gb[b, :, :n_obs], eb=lin.eb[b, :, :n_obs], x_target=lin.x_target[b],
                      x_hessian=None if hess is None else hess[b],
                      x_linear=None if hess is None else lin.x_linear[b])

    def evaluate(self, probs: LocalProblems, it: Iterate, penalties: dict[str, np.ndarray] | None = None
                 ) -> np.ndarray:
        """(3, B): cost J, l1 and max norm of the constraint violation, per agent; with ``penalties``
        a fourth row, the Han-Powell weighted violation (:meth:`weighted_violation`)."""
        if self.compiled and penalties is None:
            return self.evaluate_rows(probs, it, np.arange(len(probs.x0)))
        h, g = self.constraint_residuals(probs, it)
        rows = [self.cost(probs, it), *_violation_norms(h, g)]
        if penalties is not None:
            rows.append(weighted_violation_of(h, g, penalties, probs.nb_mask.shape[1]))
        return np.stack(rows)

    def weighted_violation(self, probs: LocalProblems, it: Iterate, penalties: dict[str, np.ndarray]) -> np.ndarray:
        """sum_i r_i |h_i| + sum_i r_i max(0, g_i) over the rows (28.a-d), per agent (Han-Powell merit)."""
        return weighted_violation_of(*self.constraint_residuals(probs, it), penalties, probs.nb_mask.shape[1])


def flat_variables(it: Iterate, b: int, n_nb: int, n_obs: int) -> np.ndarray:
    """Agent b's unpadded Z = (U, X, s-, s+, s_b) as one vector, in the QP's order (eq. 27)."""
    return np.concatenate([it.U[b].ravel(), it.X[b].ravel(), it.s_minus[b, :, :n_nb].ravel(),
                           it.s_plus[b, :, :n_nb].ravel(), it.s_beta[b, :, :n_obs].ravel()])


def _violation_norms(h: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(l1, max) norms per agent of the violation of h = 0 and g <= 0."""
    gp = np.maximum(g, 0.0)
    l1 = np.abs(h).sum(axis=(1, 2)) + gp.sum(axis=(1, 2))
    linf = np.maximum(np.abs(h).max(axis=(1, 2)), gp.max(axis=(1, 2), initial=0.0))
    return l1, linf


def weighted_violation_of(h: np.ndarray, g: np.ndarray, penalties: dict[str, np.ndarray], V: int) -> np.ndarray:
    """sum r|h| + sum r max(0, g) per agent; g = (-Delta - s-, Delta - s+, -Delta_b - s_b) along its last axis."""
    g = np.maximum(g, 0.0)
    return (np.sum(penalties["dyn"] * np.abs(h), axis=(1, 2)) + np.sum(penalties["minus"] * g[..., :V], axis=(1, 2))
            + np.sum(penalties["plus"] * g[..., V:2 * V], axis=(1, 2))
            + np.sum(penalties["beta"] * g[..., 2 * V:], axis=(1, 2)))


def forward_difference_step(x: np.ndarray) -> np.ndarray:
    """fmincon's forward-difference step: sqrt(eps) * sign(x) * max(|x|, 1) (TypicalX = 1, sign(0) = 1)."""
    return np.sqrt(np.finfo(float).eps) * np.where(x >= 0, 1.0, -1.0) * np.maximum(np.abs(x), 1.0)


def _forward_jacobians(f, x: np.ndarray, u: np.ndarray, fx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """df/dx (..., n, n) and df/du (..., n, m) by forward differences of f(x, u) (fx = f(x, u))."""
    n, m = x.shape[-1], u.shape[-1]
    hx, hu = forward_difference_step(x), forward_difference_step(u)
    A = np.stack([(f(x + hx[..., j, None] * np.eye(n)[j], u) - fx) / hx[..., j, None] for j in range(n)], axis=-1)
    B = np.stack([(f(x, u + hu[..., j, None] * np.eye(m)[j]) - fx) / hu[..., j, None] for j in range(m)], axis=-1)
    return A, B


def _jacobian_pattern(model: Dynamics) -> tuple[np.ndarray, np.ndarray]:
    """Structural nonzeros of df/dx and df/du, from the Jacobians at random points."""
    rng = np.random.default_rng(12345)
    x = rng.normal(size=(16, model.state_dim))
    u = rng.normal(size=(16, model.input_dim))
    A, B = model.jacobians(x, u)
    return np.any(A != 0, axis=0), np.any(B != 0, axis=0)
