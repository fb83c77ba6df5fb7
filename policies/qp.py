"""The quadratic subproblem of one SQP iteration of Problems 2-4, for one agent.

At the current iterate the dynamics (14.a)/(28.a) and the distance constraints
(14.b-c)/(28.b-d) are linearised (Sec. 2.4); the cost (15)+(20)+(29) is already
quadratic (Remark 1), so the QP is

    min  sum_l u_l' R u_l + sum_l ||x_l - x_l^t||_W^2 + q_rep |s-|^2 + q_attr |s+|^2 + q_obs |s_b|^2
    s.t. x_1 = B_0 u_0 + c_0,  x_l = A_l x_{l-1} + B_l u_l + c_l      (linearised 14.a)
         G_lj . q_l + e_lj <= s+_lj,  -(G_lj . q_l + e_lj) <= s-_lj  (linearised 14.b-c)
         -(Gb_lo . q_l + eb_lo) <= sb_lo                             (linearised 28.d)
         -u_max <= u_l <= u_max,  s-, s+, sb >= 0                    (16), (14.d), (28.e-f)

in the decision vector z = (U, X, s-, s+, s_b) of eq. 27, where q_l are the first two
entries of x_l, ``w_state = nu Q_x + Q_gamma`` and ``x^t`` the weighted mean of the neighbours'
predicted states (alignment, eq. 15) and the reference (eq. 20). Optionally the state
part of the objective carries the constraints' curvature (a Lagrangian Hessian,
convexified), ``sum_l 1/2 x_l' M_l x_l + m_l' x_l`` in place of ``||x_l - x_l^t||_W^2``;
or the whole objective is ``1/2 z' P z + p' z`` with a dense positive definite P (the
quasi-Newton QP of the original solver: P a BFGS matrix, p = grad J(z_k) - P z_k), where
the slack bounds are kept as rows because P couples the slacks with everything else.

The problem is written once, readably, in cvxpy (:func:`build_cvxpy_qp`, DPP with
Parameters). The hot path (:class:`ClarabelQP`) builds the very same matrices directly
and keeps one persistent ``clarabel.DefaultSolver`` per problem shape, updated in place
with ``solver.update``; a test checks that both give the same solution.
"""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
from scipy import sparse


@dataclass
class QPData:
    """Linearisation of one agent's NLP at the current iterate (one QP's data).

    Shapes: H = horizon, n = state dim, m = input dim, V = neighbours, W = obstacles.
    """

    A: np.ndarray
    """(H, n, n) state Jacobians df/dx at (x_{l-1}, u_{l-1}); A[0] is unused (x_0 is fixed)."""
    B: np.ndarray
    """(H, n, m) input Jacobians df/du."""
    c: np.ndarray
    """(H, n) affine terms: x_l = A_l x_{l-1} + B_l u_l + c_l (c_0 includes A_0 x_0)."""
    G: np.ndarray
    """(H, V, 2) gradient of delta_eps (eq. 9) w.r.t. the own position q_l."""
    e: np.ndarray
    """(H, V) offsets: linearised delta_eps = G . q_l + e."""
    Gb: np.ndarray
    """(H, W, 2) gradient of delta_eps^beta (eq. 24) w.r.t. q_l."""
    eb: np.ndarray
    """(H, W) offsets of the linearised delta_eps^beta."""
    x_target: np.ndarray
    """(H, n) target of the quadratic state cost (w_state-weighted mean of references)."""
    x_hessian: np.ndarray | None = None
    """(H, n, n) Hessian blocks M_l of the state part of the QP objective (1/2 x' M x); None = 2 diag(w_state)."""
    x_linear: np.ndarray | None = None
    """(H, n) linear term of the state part; None = -2 w_state x_target (used with ``x_hessian``)."""
    hessian: np.ndarray | None = None
    """(n_var, n_var) dense P of the whole objective 1/2 z' P z + p' z (QPs built with ``full_hessian``)."""
    linear: np.ndarray | None = None
    """(n_var,) its linear term p (used with ``hessian``)."""


@dataclass(frozen=True)
class QPWeights:
    """Diagonal weights of the cost (15), (20), (29) for one problem shape."""

    R: np.ndarray
    """(m,) input weight per step (R = I_Hp kron diag(R))."""
    w_state: np.ndarray
    """(n,) state weight per step: nu * Q_x + Q_gamma (eqs. 15, 20)."""
    q_rep: float
    """Q_alpha^-: weight of the repulsive slacks s-."""
    q_attr: float
    """Q_alpha^+: weight of the attractive slacks s+."""
    q_obs: float
    """Q_beta: weight of the obstacle slacks s_b."""


@dataclass(frozen=True)
class QPLayout:
    """Index layout of z = (U, X, s-, s+, s_b) (eq. 27) and of the constraint rows."""

    H: int
    n: int
    m: int
    V: int
    W: int

    @property
    def n_u(self) -> int:
        return self.H * self.m

    @property
    def n_x(self) -> int:
        return self.H * self.n

    @property
    def n_var(self) -> int:
        return self.n_u + self.n_x + self.H * (2 * self.V + self.W)

    @property
    def x0(self) -> int:
        return self.n_u

    @property
    def sm0(self) -> int:
        return self.n_u + self.n_x

    @property
    def sp0(self) -> int:
        return self.sm0 + self.H * self.V

    @property
    def sb0(self) -> int:
        return self.sp0 + self.H * self.V

    @property
    def n_eq(self) -> int:
        return self.H * self.n

    @property
    def n_nonlinear_ineq(self) -> int:
        return self.H * (2 * self.V + self.W)

    def split(self, z: np.ndarray) -> tuple[np.ndarray, ...]:
        """(U (H, m), X (H, n), s- (H, V), s+ (H, V), s_b (H, W)) views of z."""
        H = self.H
        return (z[:self.n_u].reshape(H, self.m), z[self.x0:self.sm0].reshape(H, self.n),
                z[self.sm0:self.sp0].reshape(H, self.V), z[self.sp0:self.sb0].reshape(H, self.V),
                z[self.sb0:].reshape(H, self.W))


class ClarabelQP:
    """Persistent Clarabel solver for one problem shape; matrices built directly in numpy.

    The sparsity pattern of A is fixed by the shape (and by the structural pattern of
    the model's Jacobians); each solve only writes new values with ``solver.update``.
    The slack bounds (14.d), (28.e-f) are left out of this form: with the slacks
    penalised quadratically, ``min q s^2 s.t. s >= a`` has the solution max(a, 0) >= 0,
    so the bounds hold at the optimum anyway (the cvxpy definition keeps them and a test
    checks that both give the same solution). With ``full_hessian`` (a dense P over all of
    z, the quasi-Newton QP) that argument fails, and the bounds are rows -s <= 0.
    """

    def __init__(self, layout: QPLayout, weights: QPWeights, u_max: np.ndarray,
                 pattern_A: np.ndarray, pattern_B: np.ndarray, settings: clarabel.DefaultSettings | None = None,
                 dense_state_hessian: bool = False, full_hessian: bool = False):
        self.layout = L = layout
        self.weights = weights
        self.u_max = np.asarray(u_max, dtype=float)
        self._pa = tuple(np.argwhere(pattern_A).T)  # structural nonzeros of df/dx
        self._pb = tuple(np.argwhere(pattern_B).T)
        self.full_hessian = bool(full_hessian)
        self._compile_constraints(*self._constraint_entries())
        self._w_x = np.tile(weights.w_state, L.H)
        self._hessian_pattern(dense_state_hessian)
        self.cones = [clarabel.ZeroConeT(L.n_eq), clarabel.NonnegativeConeT(self.n_rows - L.n_eq)]
        self.settings = settings if settings is not None else default_settings()
        self._solver: clarabel.DefaultSolver | None = None

    def _constraint_entries(self) -> tuple[list, list, list, dict[str, np.ndarray]]:
        """The entries of A block by block: rows, columns and template values of each block, and each block's
        positions in their concatenation; sets ``n_rows``."""
        L = self.layout
        H, n, m, V, W = L.H, L.n, L.m, L.V, L.W
        rows, cols, vals, blocks = [], [], [], {}

        def add(name, r, c, v):
            start = sum(len(x) for x in rows)
            rows.append(np.asarray(r))
            cols.append(np.asarray(c))
            vals.append(np.broadcast_to(np.asarray(v, dtype=float), np.shape(r)).copy())
            blocks[name] = np.arange(start, start + len(rows[-1]))

        ell = np.arange(H)
        # dynamics rows l*n + a: x_l[a] - A_l[a, b] x_{l-1}[b] - B_l[a, b] u_l[b] = c_l[a]   (linearised 14.a)
        add("I", (ell[:, None] * n + np.arange(n)).ravel(), (L.x0 + ell[:, None] * n + np.arange(n)).ravel(), 1.0)
        if H > 1:
            e1 = ell[1:, None]
            add("A", (e1 * n + self._pa[0]).ravel(), (L.x0 + (e1 - 1) * n + self._pa[1]).ravel(), 0.0)
        add("B", (ell[:, None] * n + self._pb[0]).ravel(), (ell[:, None] * m + self._pb[1]).ravel(), 0.0)
        r0 = L.n_eq
        lv = np.arange(H * V)
        xv = L.x0 + (lv // V) * n if V else lv
        # "+" rows:  G q + e <= s+   ->  G q - s+ <= -e                                  (linearised 14.c)
        add("Gx+", r0 + lv, xv, 0.0)
        add("Gy+", r0 + lv, xv + 1, 0.0)
        add("s+", r0 + lv, L.sp0 + lv, -1.0)
        r0 += H * V
        # "-" rows: -(G q + e) <= s-  -> -G q - s- <= e                                 (linearised 14.b)
        add("Gx-", r0 + lv, xv, 0.0)
        add("Gy-", r0 + lv, xv + 1, 0.0)
        add("s-", r0 + lv, L.sm0 + lv, -1.0)
        r0 += H * V
        lw = np.arange(H * W)
        xw = L.x0 + (lw // W) * n if W else lw
        # beta rows: -(Gb q + eb) <= s_b -> -Gb q - s_b <= eb                           (linearised 28.d)
        add("Gbx", r0 + lw, xw, 0.0)
        add("Gby", r0 + lw, xw + 1, 0.0)
        add("sb", r0 + lw, L.sb0 + lw, -1.0)
        r0 += H * W
        nu = L.n_u
        add("box+", r0 + np.arange(nu), np.arange(nu), 1.0)  # u <= u_max        (16)
        add("box-", r0 + nu + np.arange(nu), np.arange(nu), -1.0)  # -u <= u_max
        r0 += 2 * nu
        if self.full_hessian:  # -s <= 0                                            (14.d), (28.e-f)
            n_slack = L.n_var - L.sm0
            add("slack", r0 + np.arange(n_slack), L.sm0 + np.arange(n_slack), -1.0)
            r0 += n_slack
        self.n_rows = r0
        return rows, cols, vals, blocks

    def _compile_constraints(self, rows: list, cols: list, vals: list, blocks: dict[str, np.ndarray]) -> None:
        """A's CSC structure and template values, each block's CSC positions and the template of b."""
        L = self.layout
        rows_a, cols_a, vals_a = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        order = np.lexsort((rows_a, cols_a))  # CSC order: by column, then row
        csc_pos = np.empty(len(order), dtype=np.int64)
        csc_pos[order] = np.arange(len(order))
        A0 = sparse.csc_matrix((vals_a[order], (rows_a[order], cols_a[order])), shape=(self.n_rows, L.n_var))
        if A0.nnz != len(rows_a):
            raise RuntimeError("duplicate entries in the QP constraint pattern")
        self._indptr, self._indices = A0.indptr, A0.indices
        self._a_template = vals_a[order]
        self._pos = {name: csc_pos[idx] for name, idx in blocks.items()}
        n_slack = L.n_var - L.sm0
        self._b_template = np.concatenate([np.zeros(L.n_eq + L.n_nonlinear_ineq), np.tile(self.u_max, 2 * L.H),
                                           np.zeros(n_slack if self.full_hessian else 0)])

    def _hessian_pattern(self, dense_state_hessian: bool) -> None:
        """P's structure: the whole upper triangle (``full_hessian``) or the cost's; with ``dense_state_hessian``
        the CSC positions of the upper triangles of the H state blocks."""
        L = self.layout
        n = L.n
        if self.full_hessian:  # the whole upper triangle, in CSC order (column by column, rows 0..column)
            cols, rows = np.tril_indices(L.n_var)
            self._full = (rows, cols)
            self.P = sparse.csc_matrix((np.eye(L.n_var)[rows, cols], (rows, cols)), shape=(L.n_var, L.n_var))
        else:
            self.P = self._hessian(dense_state_hessian)
        if dense_state_hessian:  # CSC positions of the upper triangles of the H state blocks
            iu, ju = np.triu_indices(n)
            csc = self.P
            csc.sort_indices()
            pos = {(csc.indices[k], col): k for col in range(csc.shape[1])
                   for k in range(csc.indptr[col], csc.indptr[col + 1])}
            self._p_pos = np.array([[pos[(L.x0 + ell * n + a, L.x0 + ell * n + b)] for a, b in zip(iu, ju, strict=True)]
                                    for ell in range(L.H)])
            self._triu = (iu, ju)

    def _hessian(self, dense_state_hessian: bool = False) -> sparse.csc_matrix:
        """P of 1/2 z' P z + q' z (upper triangle): twice the diagonal cost weights (cost is x' M x, Sec. 2.1).

        With ``dense_state_hessian`` the pattern holds full upper-triangular n x n blocks for
        every x_l (explicit zeros), so that a Lagrangian Hessian can be written in place.
        """
        L, w = self.layout, self.weights
        diag = 2.0 * np.concatenate([np.tile(w.R, L.H), np.tile(w.w_state, L.H), np.full(L.H * L.V, w.q_rep),
                                     np.full(L.H * L.V, w.q_attr), np.full(L.H * L.W, w.q_obs)])
        if not dense_state_hessian:
            return sparse.diags(diag, format="csc")
        iu, ju = np.triu_indices(L.n, k=1)
        rows = [np.arange(L.n_var)] + [L.x0 + ell * L.n + iu for ell in range(L.H)]
        cols = [np.arange(L.n_var)] + [L.x0 + ell * L.n + ju for ell in range(L.H)]
        vals = [diag] + [np.zeros(len(iu))] * L.H
        return sparse.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                                 shape=(L.n_var, L.n_var))

    def matrices(self, data: QPData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A values in CSC order, q, b) of the conic form A z + s = b, s in cones."""
        L, pos = self.layout, self._pos
        a = self._a_template.copy()
        if L.H > 1:
            a[pos["A"]] = -data.A[1:, self._pa[0], self._pa[1]].ravel()
        a[pos["B"]] = -data.B[:, self._pb[0], self._pb[1]].ravel()
        Gx, Gy = data.G[..., 0].ravel(), data.G[..., 1].ravel()
        a[pos["Gx+"]], a[pos["Gy+"]], a[pos["Gx-"]], a[pos["Gy-"]] = Gx, Gy, -Gx, -Gy
        a[pos["Gbx"]], a[pos["Gby"]] = -data.Gb[..., 0].ravel(), -data.Gb[..., 1].ravel()
        b = self._b_template.copy()
        ne, hv, hw = L.n_eq, L.H * L.V, L.H * L.W
        e = data.e.ravel()
        b[:ne] = data.c.ravel()
        b[ne:ne + hv] = -e
        b[ne + hv:ne + 2 * hv] = e
        b[ne + 2 * hv:ne + 2 * hv + hw] = data.eb.ravel()
        q = np.zeros(L.n_var)
        if data.linear is not None:
            q[:] = data.linear
        elif data.x_linear is not None:
            q[L.x0:L.sm0] = data.x_linear.ravel()
        else:
            q[L.x0:L.sm0] = -2.0 * self._w_x * data.x_target.ravel()
        return a, q, b

    def hessian_data(self, data: QPData) -> np.ndarray | None:
        """Values of P in CSC order when ``data`` carries a Hessian (state blocks or full), else None."""
        if data.hessian is not None:
            if not self.full_hessian:
                raise ValueError("this QP was built without full_hessian; it cannot take a dense Hessian")
            return data.hessian[self._full]
        if self.full_hessian:
            raise ValueError("this QP was built with full_hessian; its data must carry the dense Hessian (hessian=)")
        if data.x_hessian is None:
            return None
        if not hasattr(self, "_p_pos"):
            raise ValueError("this QP was built without dense_state_hessian; it cannot take Hessian blocks")
        p = self.P.data.copy()
        p[self._p_pos] = data.x_hessian[:, self._triu[0], self._triu[1]]
        return p

    def sparse_A(self, a_data: np.ndarray) -> sparse.csc_matrix:
        return sparse.csc_matrix((a_data, self._indices, self._indptr), shape=(self.n_rows, self.layout.n_var))

    def solve(self, data: QPData) -> tuple[str, np.ndarray, np.ndarray]:
        """Solve the QP: (status, primal z, duals of all rows)."""
        a_data, q, b = self.matrices(data)
        p_data = self.hessian_data(data)
        if self._solver is None:
            P = self.P if p_data is None else sparse.csc_matrix((p_data, self.P.indices, self.P.indptr),
                                                                shape=self.P.shape)
            self._solver = clarabel.DefaultSolver(P, q, self.sparse_A(a_data), b, self.cones, self.settings)
        elif p_data is None:
            self._solver.update(q=q, A=a_data, b=b)
        else:
            self._solver.update(P=p_data, q=q, A=a_data, b=b)
        sol = self._solver.solve()
        return str(sol.status), np.asarray(sol.x), np.asarray(sol.z)


def default_settings() -> clarabel.DefaultSettings:
    """Clarabel settings of the hot path.

    Presolve off and structural zeros kept are required for in-place data updates.
    Iterative refinement off and two equilibration passes cut the solve time by about 40%
    on this problem (measured with the QP of a 5-neighbour agent; solutions differ by
    < 1e-7); the SQP's coordinates are centred on the agent, so these QPs are well scaled.
    """
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.presolve_enable = False
    settings.input_sparse_dropzeros = False
    settings.iterative_refinement_enable = False
    settings.equilibrate_max_iter = 2
    return settings


SOLVED = ("Solved", "AlmostSolved")


def build_cvxpy_qp(layout: QPLayout, weights: QPWeights, u_max: np.ndarray, state_hessian: bool = False,
                   full_hessian: bool = False):
    """The same QP written in cvxpy with Parameters (DPP): the readable definition.

    Returns ``(problem, variables, parameters)``; set ``parameters[name].value`` from a
    :class:`QPData` with :func:`set_cvxpy_parameters`, then ``problem.solve(solver="CLARABEL")``.
    With ``state_hessian`` the state cost is the general ``sum_l ||F_l x_l||^2 + m_l' x_l``
    with ``F_l' F_l = M_l / 2`` (the Lagrangian-Hessian variant of the SQP); with
    ``full_hessian`` the whole objective is ``||F z||^2 + p' z`` with ``F' F = P / 2`` (the
    quasi-Newton QP of the original solver).
    """
    import cvxpy as cp

    H, n, m, V, W = layout.H, layout.n, layout.m, layout.V, layout.W
    U = cp.Variable((H, m), name="U")
    X = cp.Variable((H, n), name="X")
    sm = cp.Variable((H, V), nonneg=True, name="s_minus") if V else None  # (14.d)
    sp = cp.Variable((H, V), nonneg=True, name="s_plus") if V else None
    sb = cp.Variable((H, W), nonneg=True, name="s_beta") if W else None  # (28.f)
    par: dict = {"x_target": cp.Parameter((H, n), name="x_target")}
    cons = _cvxpy_constraints(layout, u_max, U, X, sm, sp, sb, par)
    w = weights
    if full_hessian:  # 1/2 z' P z + p' z over z = (U, X, s-, s+, s_b) of eq. 27, P from BFGS
        parts = [U, X] + [v for v in (sm, sp, sb) if v is not None]
        z = cp.hstack([cp.reshape(v, (v.size,), order="C") for v in parts])
        par["F_full"] = cp.Parameter((layout.n_var, layout.n_var), name="F_full")
        par["p"] = cp.Parameter(layout.n_var, name="p")
        problem = cp.Problem(cp.Minimize(cp.sum_squares(par["F_full"] @ z) + par["p"] @ z), cons)
        return problem, {"U": U, "X": X, "s_minus": sm, "s_plus": sp, "s_beta": sb}, par
    cost = cp.sum(cp.multiply(np.broadcast_to(w.R, (H, m)), cp.square(U)))  # ||U||_R^2, eq. 15
    if state_hessian:
        par["F"] = [cp.Parameter((n, n), name=f"F{ell}") for ell in range(H)]
        par["m"] = cp.Parameter((H, n), name="m")
        cost += sum(cp.sum_squares(par["F"][ell] @ X[ell]) for ell in range(H)) + cp.sum(cp.multiply(par["m"], X))
    else:
        # sum_j ||X - Xhat_j||^2_Qx + ||X - X^r||^2_Qgamma = ||X - x_target||^2_W + const (eqs. 15, 20)
        cost += cp.sum(cp.multiply(np.broadcast_to(w.w_state, (H, n)), cp.square(X - par["x_target"])))
    if V:
        cost += w.q_rep * cp.sum_squares(sm) + w.q_attr * cp.sum_squares(sp)  # eq. 15
    if W:
        cost += w.q_obs * cp.sum_squares(sb)  # eq. 29
    problem = cp.Problem(cp.Minimize(cost), cons)
    variables = {"U": U, "X": X, "s_minus": sm, "s_plus": sp, "s_beta": sb}
    return problem, variables, par


def _cvxpy_constraints(layout: QPLayout, u_max: np.ndarray, U, X, sm, sp, sb, par: dict) -> list:
    """The QP's constraints in cvxpy: the input box (16), the linearised dynamics (14.a) and the linearised
    neighbour (14.b-c) and beta-agent (28.d) constraints on the slacks; their Parameters go into ``par``."""
    import cvxpy as cp

    H, n, m, V, W = layout.H, layout.n, layout.m, layout.V, layout.W
    par["A"] = [cp.Parameter((n, n), name=f"A{ell}") for ell in range(H)]
    par["B"] = [cp.Parameter((n, m), name=f"B{ell}") for ell in range(H)]
    par["c"] = cp.Parameter((H, n), name="c")
    cons = [cp.abs(U) <= np.broadcast_to(u_max, (H, m))]  # (16)
    for ell in range(H):  # linearised (14.a)
        prev = par["A"][ell] @ X[ell - 1] if ell > 0 else 0
        cons.append(X[ell] == prev + par["B"][ell] @ U[ell] + par["c"][ell])
    if V:
        par["Gx"], par["Gy"], par["e"] = (cp.Parameter((H, V), name=nm) for nm in ("Gx", "Gy", "e"))
        for ell in range(H):
            delta = cp.multiply(par["Gx"][ell], X[ell, 0]) + cp.multiply(par["Gy"][ell], X[ell, 1]) + par["e"][ell]
            cons += [delta <= sp[ell], -delta <= sm[ell]]  # linearised (14.b-c)
    if W:
        par["Gbx"], par["Gby"], par["eb"] = (cp.Parameter((H, W), name=nm) for nm in ("Gbx", "Gby", "eb"))
        for ell in range(H):
            delta_b = (cp.multiply(par["Gbx"][ell], X[ell, 0]) + cp.multiply(par["Gby"][ell], X[ell, 1])
                       + par["eb"][ell])
            cons.append(-delta_b <= sb[ell])  # linearised (28.d)
    return cons


def set_cvxpy_parameters(par: dict, data: QPData) -> None:
    """Write a :class:`QPData` into the Parameters of :func:`build_cvxpy_qp`."""
    for ell, (A, B) in enumerate(zip(data.A, data.B, strict=True)):
        par["A"][ell].value = A
        par["B"][ell].value = B
    par["c"].value = data.c
    par["x_target"].value = data.x_target
    if "F_full" in par:
        vals, vecs = np.linalg.eigh(0.5 * (data.hessian + data.hessian.T) / 2.0)
        par["F_full"].value = (vecs * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T
        par["p"].value = data.linear
    if "F" in par:
        for ell, M in enumerate(data.x_hessian):
            vals, vecs = np.linalg.eigh(0.5 * (M + M.T) / 2.0)
            par["F"][ell].value = (vecs * np.sqrt(np.maximum(vals, 0.0))) @ vecs.T
        par["m"].value = data.x_linear
    if "Gx" in par:
        par["Gx"].value, par["Gy"].value, par["e"].value = data.G[..., 0], data.G[..., 1], data.e
    if "Gbx" in par:
        par["Gbx"].value, par["Gby"].value, par["eb"].value = data.Gb[..., 0], data.Gb[..., 1], data.eb
