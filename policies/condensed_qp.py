"""The batched QP backend: every agent's SQP subproblem condensed to its inputs, all solved in one compiled call.

The QP of one SQP iteration with the exact cost Hessian (Remark 1; :mod:`policies.qp` writes it in
cvxpy and solves it with Clarabel) is, for one agent,

    min  sum_l u_l' R u_l + ||x_l - x_l^t||_W^2 + q_rep |s-|^2 + q_attr |s+|^2 + q_obs |s_b|^2    (15), (20), (29)
    s.t. x_l = A_l x_{l-1} + B_l u_l + c_l                                 (linearised 14.a / 28.a)
         Delta_lj <= s+_lj,  -Delta_lj <= s-_lj,  -Delta^b_lo <= sb_lo    (linearised 14.b-c, 28.d)
         |u_l| <= u_max                                                   (16)

with Delta_lj = G_lj . q_l + e_lj and Delta^b_lo = Gb_lo . q_l + eb_lo. It condenses exactly:

* the linearised dynamics give X as an affine function of U, ``x_l = S_l U + r_l`` (x_0 is data);
* every slack has a positive weight, so at the optimum it sits at its bound: ``s+ = max(0, Delta)``,
  ``s- = max(0, -Delta)``, ``s_b = max(0, -Delta^b)``.

What is left is a problem in the H m = 10 inputs alone,

    min_U  f(U) = 1/2 U' H0 U + g0' U + sum_i phi_i(a_i' U + b_i)   s.t.  |U| <= u_max,

with ``phi_i(t) = w+_i t^2`` for t > 0 and ``w-_i t^2`` otherwise (w+ = q_attr, w- = q_rep for a neighbour
row; w+ = 0, w- = q_obs for an obstacle row): strictly convex, once continuously differentiable and
piecewise quadratic. It is solved by a semi-smooth Newton method: at the current U the rows' pattern
(which side of zero each residual is on) fixes a quadratic model with the same value and gradient; the
model's box-constrained minimiser (an exact primal active-set method on the 10 inputs, Nocedal and
Wright 2006, Alg. 16.3) gives the direction, an exact line search on the piecewise quadratic f the step.
When a full step keeps the pattern, the point is an exact KKT point of the QP (the model and f have
the same gradient there), so the method stops with the QP's solution, not an approximation of it.
Warm started from the SQP iterate it needs one or two Newton steps.

The multipliers the SQP needs (the l1 merit's penalty, the Han-Powell weights) follow from the
solution in Clarabel's sign convention (L = J + lambda'(A z - b)): a slack row's is its slack's
gradient, ``2 q s``, and the dynamics rows' come from a backward recursion over the horizon
(stationarity in x_l). :func:`solve_condensed_qps` does all of this for a whole batch of agents in one
call of machine code (numba); ``tests/policies/test_condensed_qp.py`` pins it to Clarabel and cvxpy.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
_jit_threads = numba.njit(cache=True, nogil=True, parallel=True)  # the same loops over agents, on several threads

SOLVED = 0
"""Status of a QP solved to its exact KKT point."""
STATUS = {0: "Solved", 1: "MaxIterations", 2: "NumericalError", 3: "NonFiniteData"}
"""Status codes of :func:`solve_condensed_qps` (``"Solved"`` is also what :data:`policies.qp.SOLVED` accepts)."""

MAX_NEWTON = 50
"""Semi-smooth Newton iterations before a QP is reported unsolved (warm started, 1-3 are typical)."""


@_jit
def _cholesky_solve(M: np.ndarray, rhs: np.ndarray, idx: np.ndarray, k: int, L: np.ndarray,
                    out: np.ndarray) -> bool:
    """Solve M[idx, idx] y = rhs[:k] by Cholesky (in ``L``, ``out``); False if M[idx, idx] is not positive definite."""
    for i in range(k):
        for j in range(i + 1):
            s = M[idx[i], idx[j]]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for i in range(k):  # forward substitution L w = rhs
        s = rhs[i]
        for p in range(i):
            s -= L[i, p] * out[p]
        out[i] = s / L[i, i]
    for i in range(k - 1, -1, -1):  # back substitution L' y = w
        s = out[i]
        for p in range(i + 1, k):
            s -= L[p, i] * out[p]
        out[i] = s / L[i, i]
    return True


@_jit
def _box_qp(Hm: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, U: np.ndarray) -> bool:
    """min 1/2 U'Hm U + g'U over lo <= U <= hi, from the feasible ``U`` (overwritten with the minimiser).

    Primal active-set method on the bounds (Nocedal and Wright 2006, Alg. 16.3): the working set starts as
    the bounds U sits on; each iteration minimises over the free variables; a blocking bound joins the
    working set, a bound whose multiplier has the wrong sign leaves it. False if it does not terminate.
    """
    nu = U.shape[0]
    ws = np.zeros(nu, dtype=np.int64)  # 0 free, +1 at the upper, -1 at the lower bound
    for i in range(nu):
        if U[i] >= hi[i]:
            U[i] = hi[i]
            ws[i] = 1
        elif U[i] <= lo[i]:
            U[i] = lo[i]
            ws[i] = -1
    free = np.empty(nu, dtype=np.int64)
    rhs = np.empty(nu)
    y = np.empty(nu)
    L = np.empty((nu, nu))
    grad = np.empty(nu)
    scale = 1.0
    for i in range(nu):
        scale = max(scale, abs(g[i]))
    for _ in range(8 * nu + 8):
        k = 0
        for i in range(nu):
            if ws[i] == 0:
                free[k] = i
                k += 1
        for a in range(k):  # minimiser over the free variables, the others fixed at their bounds
            i = free[a]
            s = -g[i]
            for j in range(nu):
                if ws[j] != 0:
                    s -= Hm[i, j] * U[j]
            rhs[a] = s
        if k and not _cholesky_solve(Hm, rhs, free, k, L, y):
            return False
        alpha = 1.0
        block, side = -1, 0
        for a in range(k):
            i = free[a]
            p = y[a] - U[i]
            if p > 0.0 and y[a] > hi[i]:
                t = (hi[i] - U[i]) / p
                if t < alpha:
                    alpha, block, side = t, i, 1
            elif p < 0.0 and y[a] < lo[i]:
                t = (lo[i] - U[i]) / p
                if t < alpha:
                    alpha, block, side = t, i, -1
        if block >= 0:  # step to the blocking bound, which joins the working set
            for a in range(k):
                i = free[a]
                U[i] = min(max(U[i] + alpha * (y[a] - U[i]), lo[i]), hi[i])
            U[block] = hi[block] if side > 0 else lo[block]
            ws[block] = side
            continue
        for a in range(k):
            U[free[a]] = y[a]
        for i in range(nu):
            s = g[i]
            for j in range(nu):
                s += Hm[i, j] * U[j]
            grad[i] = s
        worst, release = 1e-13 * scale, -1  # KKT: grad <= 0 at an upper bound, >= 0 at a lower one
        for i in range(nu):
            v = grad[i] * ws[i]
            if v > worst:
                worst, release = v, i
        if release < 0:
            return True
        ws[release] = 0
    return False


@_jit
def _slope(t: float, dq0: float, dHd: float, res: np.ndarray, dres: np.ndarray, wp: np.ndarray, wn: np.ndarray,
           K: int) -> float:
    """d/dt f(U + t d) for the convex piecewise quadratic f (residuals res + t dres of the rows)."""
    s = dq0 + t * dHd
    for i in range(K):
        r = res[i] + t * dres[i]
        s += 2.0 * (wp[i] if r > 0.0 else wn[i]) * r * dres[i]
    return s


@_jit
def _exact_line_search(dq0: float, dHd: float, res: np.ndarray, dres: np.ndarray, wp: np.ndarray, wn: np.ndarray,
                       K: int) -> float:
    """argmin over t in [0, 1] of f(U + t d): the root of its slope, monotone and piecewise linear in t.

    Up to the first kink f is the model whose box minimiser U + d is, so without a kink in (0, 1) the
    answer is t = 1 (exactly, whatever the rounding of the slope there)."""
    kinks = np.empty(K)
    nk = 0
    for i in range(K):  # where a row changes side, the slope changes its rate
        if dres[i] != 0.0 and wp[i] != wn[i]:
            t = -res[i] / dres[i]
            if 0.0 < t < 1.0:
                kinks[nk] = t
                nk += 1
    if nk == 0 or _slope(1.0, dq0, dHd, res, dres, wp, wn, K) <= 0.0:
        return 1.0
    lo, s_lo = 0.0, _slope(0.0, dq0, dHd, res, dres, wp, wn, K)
    if s_lo >= 0.0:
        return 0.0
    kinks = np.sort(kinks[:nk])
    hi, s_hi = 1.0, _slope(1.0, dq0, dHd, res, dres, wp, wn, K)
    for a in range(nk):
        s = _slope(kinks[a], dq0, dHd, res, dres, wp, wn, K)
        if s > 0.0:
            hi, s_hi = kinks[a], s
            break
        lo, s_lo = kinks[a], s
    return lo + (hi - lo) * (-s_lo) / (s_hi - s_lo)  # the slope is linear between two kinks


@_jit
def _condense(A, Bu, c, b, H, n, m, S, r):
    """x_l = S_l U + r_l from the linearised dynamics x_l = A_l x_{l-1} + B_l u_l + c_l (c_0 holds A_0 x_0)."""
    nu = H * m
    for l in range(H):
        for i in range(n):
            if l == 0:
                r[0, i] = c[b, 0, i]
                for j in range(nu):
                    S[0, i, j] = 0.0
            else:
                s = c[b, l, i]
                for k in range(n):
                    s += A[b, l, i, k] * r[l - 1, k]
                r[l, i] = s
                for j in range(nu):
                    s = 0.0
                    for k in range(n):
                        s += A[b, l, i, k] * S[l - 1, k, j]
                    S[l, i, j] = s
            for j in range(m):
                S[l, i, l * m + j] += Bu[b, l, i, j]


@_jit
def _solve_one(b, A, Bu, c, G, e, Gb, eb, x_target, w_state, nv, nw, U_start, R, q_rep, q_attr, q_obs, u_max,
               max_newton, U_out) -> tuple[int, int]:
    """Agent b's condensed QP: its solution into ``U_out[b]``; returns (status, Newton iterations)."""
    H, n = c.shape[1], c.shape[2]
    m = Bu.shape[3]
    nu = H * m
    S = np.empty((H, n, nu))
    r = np.empty((H, n))
    _condense(A, Bu, c, b, H, n, m, S, r)
    H0 = np.zeros((nu, nu))  # 2 (R + S'WS): the cost's Hessian in U
    g0 = np.zeros(nu)  # its gradient at U = 0
    for l in range(H):
        for j in range(m):
            H0[l * m + j, l * m + j] += 2.0 * R[j]
        for i in range(n):
            w = w_state[b, i]
            if w == 0.0:
                continue
            dev = r[l, i] - x_target[b, l, i]
            for p in range(nu):
                sp = S[l, i, p]
                if sp == 0.0:
                    continue
                g0[p] += 2.0 * w * dev * sp
                for q in range(nu):
                    H0[p, q] += 2.0 * w * sp * S[l, i, q]
    K = H * (nv + nw)
    arow = np.empty((K, nu))  # the rows' residuals a_i'U + b_i: Delta (14.b-c) and Delta^beta (28.d)
    brow = np.empty(K)
    wp = np.empty(K)
    wn = np.empty(K)
    k = 0
    for l in range(H):
        for j in range(nv + nw):
            if j < nv:
                gx, gy, off, wp[k], wn[k] = G[b, l, j, 0], G[b, l, j, 1], e[b, l, j], q_attr, q_rep
            else:
                o = j - nv
                gx, gy, off, wp[k], wn[k] = Gb[b, l, o, 0], Gb[b, l, o, 1], eb[b, l, o], 0.0, q_obs
            for p in range(nu):
                arow[k, p] = gx * S[l, 0, p] + gy * S[l, 1, p]
            brow[k] = gx * r[l, 0] + gy * r[l, 1] + off
            k += 1
    lo = np.empty(nu)
    hi = np.empty(nu)
    U = np.empty(nu)
    for l in range(H):
        for j in range(m):
            lo[l * m + j], hi[l * m + j] = -u_max[j], u_max[j]
            U[l * m + j] = min(max(U_start[b, l, j], -u_max[j]), u_max[j])
    res = np.empty(K)
    dres = np.empty(K)
    side = np.empty(K, dtype=np.bool_)
    Hm = np.empty((nu, nu))
    gm = np.empty(nu)
    V = np.empty(nu)
    d = np.empty(nu)
    status = 1
    it = 0
    for it in range(1, max_newton + 1):
        for i in range(K):
            s = brow[i]
            for p in range(nu):
                s += arow[i, p] * U[p]
            res[i] = s
            side[i] = s > 0.0
        for p in range(nu):  # the quadratic model of f on the current pattern
            gm[p] = g0[p]
            for q in range(nu):
                Hm[p, q] = H0[p, q]
        for i in range(K):
            w = wp[i] if side[i] else wn[i]
            if w == 0.0:
                continue
            for p in range(nu):
                api = arow[i, p]
                if api == 0.0:
                    continue
                gm[p] += 2.0 * w * brow[i] * api
                for q in range(nu):
                    Hm[p, q] += 2.0 * w * api * arow[i, q]
        for p in range(nu):
            V[p] = U[p]
        if not _box_qp(Hm, gm, lo, hi, V):
            return 2, it
        step = 0.0
        for p in range(nu):
            d[p] = V[p] - U[p]
            step = max(step, abs(d[p]))
        if step == 0.0:
            status = SOLVED
            break
        dq0 = 0.0  # slope and curvature of the smooth part along d
        dHd = 0.0
        for p in range(nu):
            hu = g0[p]
            hd = 0.0
            for q in range(nu):
                hu += H0[p, q] * U[q]
                hd += H0[p, q] * d[q]
            dq0 += hu * d[p]
            dHd += hd * d[p]
        for i in range(K):
            s = 0.0
            for p in range(nu):
                s += arow[i, p] * d[p]
            dres[i] = s
        t = _exact_line_search(dq0, dHd, res, dres, wp, wn, K)
        if t == 1.0:
            for p in range(nu):
                U[p] = V[p]
        else:
            for p in range(nu):
                U[p] = min(max(U[p] + t * d[p], lo[p]), hi[p])
        if t == 1.0:  # the same pattern at the model's minimiser: an exact KKT point of the QP
            same = True
            for i in range(K):
                if ((res[i] + dres[i]) > 0.0) != side[i] and wp[i] != wn[i]:
                    same = False
                    break
            if same:
                status = SOLVED
                break
        elif t == 0.0:  # no decrease along d: the gradient is zero to rounding
            status = SOLVED
            break
    for l in range(H):
        for j in range(m):
            U_out[b, l, j] = U[l * m + j]
    return status, it


@_jit
def _primal_and_duals(b, A, Bu, c, G, e, Gb, eb, x_target, w_state, nv, nw, q_rep, q_attr, q_obs, U, X, s_minus,
                      s_plus, s_beta, y_dyn, y_plus, y_minus, y_beta) -> float:
    """X by the linearised dynamics, the slacks at their optimum and every multiplier of the nonlinear rows
    (Clarabel's signs); returns the largest multiplier magnitude."""
    H, n = c.shape[1], c.shape[2]
    m = Bu.shape[3]
    for l in range(H):
        for i in range(n):
            s = c[b, l, i]
            if l > 0:
                for k in range(n):
                    s += A[b, l, i, k] * X[b, l - 1, k]
            for j in range(m):
                s += Bu[b, l, i, j] * U[b, l, j]
            X[b, l, i] = s
    biggest = 0.0
    for l in range(H):
        qx, qy = X[b, l, 0], X[b, l, 1]
        for j in range(nv):
            delta = G[b, l, j, 0] * qx + G[b, l, j, 1] * qy + e[b, l, j]
            s_plus[b, l, j] = max(0.0, delta)
            s_minus[b, l, j] = max(0.0, -delta)
            y_plus[b, l, j] = 2.0 * q_attr * s_plus[b, l, j]  # stationarity in s+: 2 q s+ - y+ = 0
            y_minus[b, l, j] = 2.0 * q_rep * s_minus[b, l, j]
            biggest = max(biggest, y_plus[b, l, j], y_minus[b, l, j])
        for o in range(nw):
            delta = Gb[b, l, o, 0] * qx + Gb[b, l, o, 1] * qy + eb[b, l, o]
            s_beta[b, l, o] = max(0.0, -delta)
            y_beta[b, l, o] = 2.0 * q_obs * s_beta[b, l, o]
            biggest = max(biggest, y_beta[b, l, o])
    # stationarity in x_l: 2 W (x_l - x^t_l) + y_l - A_{l+1}' y_{l+1} + [G'(y+ - y-) - Gb' y_b] on q_l = 0
    for l in range(H - 1, -1, -1):
        for i in range(n):
            s = -2.0 * w_state[b, i] * (X[b, l, i] - x_target[b, l, i])
            if l < H - 1:
                for k in range(n):
                    s += A[b, l + 1, k, i] * y_dyn[b, l + 1, k]
            if i < 2:
                for j in range(nv):
                    s -= G[b, l, j, i] * (y_plus[b, l, j] - y_minus[b, l, j])
                for o in range(nw):
                    s += Gb[b, l, o, i] * y_beta[b, l, o]
            y_dyn[b, l, i] = s
            biggest = max(biggest, abs(s))
    return biggest


@_jit
def _allocate(B, H, n, m, V, W):
    """The outputs of :func:`solve_condensed_qps` for B agents, zero (the padding stays zero)."""
    return (np.zeros((B, H, m)), np.zeros((B, H, n)), np.zeros((B, H, V)), np.zeros((B, H, V)), np.zeros((B, H, W)),
            np.zeros((B, H, n)), np.zeros((B, H, V)), np.zeros((B, H, V)), np.zeros((B, H, W)), np.zeros(B),
            np.zeros(B, dtype=np.int64), np.zeros(B, dtype=np.int64))


@_jit
def _solve_agent(b, A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs, U_start, R, q_rep, q_attr, q_obs, u_max,
                 max_newton, U, X, s_minus, s_plus, s_beta, y_dyn, y_plus, y_minus, y_beta, biggest, status, newton):
    """Agent b's QP, its outputs written into row b (rows are independent: agents may run on any thread)."""
    nv, nw = n_nb[b], n_obs[b]
    if not (np.all(np.isfinite(A[b])) and np.all(np.isfinite(Bu[b])) and np.all(np.isfinite(c[b]))
            and np.all(np.isfinite(G[b, :, :nv])) and np.all(np.isfinite(e[b, :, :nv]))
            and np.all(np.isfinite(Gb[b, :, :nw])) and np.all(np.isfinite(eb[b, :, :nw]))
            and np.all(np.isfinite(x_target[b])) and np.all(np.isfinite(w_state[b]))
            and np.all(np.isfinite(U_start[b]))):
        status[b] = 3
        return
    status[b], newton[b] = _solve_one(b, A, Bu, c, G, e, Gb, eb, x_target, w_state, nv, nw, U_start, R, q_rep,
                                      q_attr, q_obs, u_max, max_newton, U)
    if status[b] == SOLVED:
        biggest[b] = _primal_and_duals(b, A, Bu, c, G, e, Gb, eb, x_target, w_state, nv, nw, q_rep, q_attr, q_obs,
                                       U, X, s_minus, s_plus, s_beta, y_dyn, y_plus, y_minus, y_beta)


@_jit
def solve_condensed_qps(A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs, U_start, R, q_rep, q_attr, q_obs,
                        u_max, max_newton=MAX_NEWTON):
    """The QPs of a batch of agents (rows b), each condensed to its inputs and solved exactly.

    Shapes (padded, valid neighbours and obstacles first): A (B, H, n, n), Bu (B, H, n, m), c (B, H, n),
    G (B, H, V, 2), e (B, H, V), Gb (B, H, W, 2), eb (B, H, W), x_target (B, H, n), w_state (B, n)
    (W = nu Q_x + Q_gamma), n_nb, n_obs (B,) valid counts, U_start (B, H, m) the warm start (the SQP
    iterate). Returns U, X, s-, s+, s_b, the multipliers of the dynamics, "+", "-" and beta rows (padded
    like their inputs, zero where padded), the largest multiplier magnitude per agent, the status
    (:data:`STATUS`) and the Newton iterations.
    """
    return solve_condensed_qps_of(np.arange(c.shape[0]), A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs,
                                  U_start, R, q_rep, q_attr, q_obs, u_max, max_newton)


@_jit
def solve_condensed_qps_of(rows, A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs, U_start, R, q_rep, q_attr,
                           q_obs, u_max, max_newton=MAX_NEWTON):
    """:func:`solve_condensed_qps` of the agents ``rows`` only (the SQP's agents still iterating), read from and
    written to the rows of full-size arrays (the other rows' outputs stay zero, status 0): no copies."""
    out = _allocate(c.shape[0], c.shape[1], c.shape[2], Bu.shape[3], G.shape[2], Gb.shape[2])
    for r in range(len(rows)):
        _solve_agent(rows[r], A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs, U_start, R, q_rep, q_attr,
                     q_obs, u_max, max_newton, *out)
    return out


@_jit_threads
def solve_condensed_qps_threaded(rows, A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs, U_start, R, q_rep,
                                 q_attr, q_obs, u_max, max_newton=MAX_NEWTON):
    """:func:`solve_condensed_qps_of` with the agents spread over numba's threads (``numba.set_num_threads``):
    the same arithmetic per agent, so the same bits."""
    out = _allocate(c.shape[0], c.shape[1], c.shape[2], Bu.shape[3], G.shape[2], Gb.shape[2])
    for r in numba.prange(len(rows)):
        _solve_agent(rows[r], A, Bu, c, G, e, Gb, eb, x_target, w_state, n_nb, n_obs, U_start, R, q_rep, q_attr,
                     q_obs, u_max, max_newton, *out)
    return out
