"""Compiled twins of the SQP's per-iteration NumPy work on the unicycle (eq. 30), for the batched backend.

With the QPs solved in one compiled call (:mod:`policies.condensed_qp`), what is left of an SQP iteration
is many small NumPy calls over agents: the linearisation (:meth:`policies.ocp.NLDMPFProblem.linearise`)
and the merit function's values at each line-search trial (:meth:`~policies.ocp.NLDMPFProblem.evaluate`).
For 20 agents these cost their calls' overhead, not their arithmetic. These kernels compute the same
formulas as plain loops over agents, for the model of the paper, :class:`flockenv.dynamics.Unicycle`
(eq. 30, forward Euler); ``tests/policies/test_condensed_qp.py`` pins them to the NumPy methods (they
agree to rounding, not bit for bit: the sums run in another order). They are used only with
``qp_solver="batched"``; the Clarabel backend keeps the NumPy path unchanged.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
_jit_threads = numba.njit(cache=True, nogil=True, parallel=True)  # the same loops over agents, on several threads


@_jit
def _unicycle_step(x, u, dt, mass, inertia, out):
    """x+ = f(x, u) of eq. 30 (heading psi+ = psi + T omega, see the reference notes)."""
    psi, v, omega = x[2], x[3], x[4]
    out[0] = x[0] + dt * np.cos(psi) * v
    out[1] = x[1] + dt * np.sin(psi) * v
    out[2] = psi + dt * omega
    out[3] = v + dt * u[0] / mass
    out[4] = omega + dt * u[1] / inertia


@_jit
def _linearise_agent(b, x0, X, U, nb_pred, n_nb, beta, n_obs, epsilon, sigma_d, sigma_d_beta, dt, mass, inertia,
                     A, Bu, c, G, e, Gb, eb):
    """Row b of :func:`linearise_unicycle`."""
    H, n = X.shape[1], X.shape[2]
    f = np.empty(n)
    eps2 = epsilon * epsilon
    for l in range(H):
        prev = x0[b] if l == 0 else X[b, l - 1]
        _unicycle_step(prev, U[b, l], dt, mass, inertia, f)
        cs, sn, v = np.cos(prev[2]), np.sin(prev[2]), prev[3]
        for i in range(n):
            A[b, l, i, i] = 1.0
        A[b, l, 0, 2] = -dt * sn * v  # eq. 30 differentiated
        A[b, l, 0, 3] = dt * cs
        A[b, l, 1, 2] = dt * cs * v
        A[b, l, 1, 3] = dt * sn
        A[b, l, 2, 4] = dt
        Bu[b, l, 3, 0] = dt / mass
        Bu[b, l, 4, 1] = dt / inertia
        for i in range(n):  # c_l = f - A_l x_{l-1} - B_l u_l, plus A_0 x_0 at l = 0 (x_0 is data)
            s = f[i] - Bu[b, l, i, 0] * U[b, l, 0] - Bu[b, l, i, 1] * U[b, l, 1]
            if l > 0:
                for k in range(n):
                    s -= A[b, l, i, k] * prev[k]
            c[b, l, i] = s
        qx, qy = X[b, l, 0], X[b, l, 1]
        for j in range(n_nb[b]):  # eq. 9: Delta = sigma(q_j - q_i) - sigma(d), d/dq_i = -grad sigma
            zx, zy = nb_pred[b, j, l, 0] - qx, nb_pred[b, j, l, 1] - qy
            root = np.sqrt(1.0 + eps2 * (zx * zx + zy * zy))
            gx, gy = -epsilon * zx / root, -epsilon * zy / root
            G[b, l, j, 0], G[b, l, j, 1] = gx, gy
            e[b, l, j] = (root - 1.0) / epsilon - sigma_d - (gx * qx + gy * qy)
        for o in range(n_obs[b]):  # eq. 24 with the beta-agent's position
            zx, zy = beta[b, o, 0] - qx, beta[b, o, 1] - qy
            root = np.sqrt(1.0 + eps2 * (zx * zx + zy * zy))
            gx, gy = -epsilon * zx / root, -epsilon * zy / root
            Gb[b, l, o, 0], Gb[b, l, o, 1] = gx, gy
            eb[b, l, o] = (root - 1.0) / epsilon - sigma_d_beta - (gx * qx + gy * qy)


@_jit
def _linearisation_arrays(X, U, nb_pred, beta):
    B, H, n = X.shape
    m, V, W = U.shape[2], nb_pred.shape[1], beta.shape[1]
    return (np.zeros((B, H, n, n)), np.zeros((B, H, n, m)), np.zeros((B, H, n)), np.zeros((B, H, V, 2)),
            np.zeros((B, H, V)), np.zeros((B, H, W, 2)), np.zeros((B, H, W)))


@_jit
def linearise_unicycle(x0, X, U, nb_pred, n_nb, beta, n_obs, epsilon, sigma_d, sigma_d_beta, dt, mass, inertia):
    """The linearisation of (28.a-d) at (U, X) of a batch (the dict of ``NLDMPFProblem.linearise``, padded).

    Returns A (B, H, 5, 5), Bu (B, H, 5, 2), c (B, H, 5) of x_l = A_l x_{l-1} + B_l u_l + c_l (c_0 holds
    A_0 x_0), G (B, H, V, 2), e (B, H, V) of the linearised Delta = G . q_l + e (eq. 9) and Gb, eb of
    Delta^beta (eq. 24); zero where padded.
    """
    out = _linearisation_arrays(X, U, nb_pred, beta)
    for b in range(X.shape[0]):
        _linearise_agent(b, x0, X, U, nb_pred, n_nb, beta, n_obs, epsilon, sigma_d, sigma_d_beta, dt, mass, inertia,
                         *out)
    return out


@_jit_threads
def linearise_unicycle_threaded(x0, X, U, nb_pred, n_nb, beta, n_obs, epsilon, sigma_d, sigma_d_beta, dt, mass,
                                inertia):
    """:func:`linearise_unicycle` with the agents spread over numba's threads (the same bits)."""
    out = _linearisation_arrays(X, U, nb_pred, beta)
    for b in numba.prange(X.shape[0]):
        _linearise_agent(b, x0, X, U, nb_pred, n_nb, beta, n_obs, epsilon, sigma_d, sigma_d_beta, dt, mass, inertia,
                         *out)
    return out


@_jit
def _evaluate_agent(b, alpha, x0, U, X, s_minus, s_plus, s_beta, dU, dX, ds_minus, ds_plus, ds_beta, nb_pred, n_nb,
                    beta, n_obs, w_state, x_target, R, q_rep, q_attr, q_obs, epsilon, sigma_d, sigma_d_beta, dt, mass,
                    inertia):
    """(cost, l1, max violation) of agent b at Z + alpha dZ (the line search's trial point; alpha = 0: at Z)."""
    H, n = X.shape[1], X.shape[2]
    m = U.shape[2]
    f = np.empty(n)
    x = np.empty((H, n))  # the trial point, as Iterate.axpy computes it
    u = np.empty((H, m))
    for l in range(H):
        for i in range(n):
            x[l, i] = X[b, l, i] + alpha * dX[b, l, i] if alpha != 0.0 else X[b, l, i]
        for j in range(m):
            u[l, j] = U[b, l, j] + alpha * dU[b, l, j] if alpha != 0.0 else U[b, l, j]
    eps2 = epsilon * epsilon
    cost, l1, linf = 0.0, 0.0, 0.0
    for l in range(H):
        prev = x0[b] if l == 0 else x[l - 1]
        _unicycle_step(prev, u[l], dt, mass, inertia, f)
        for j in range(m):
            cost += R[j] * u[l, j] * u[l, j]
        for i in range(n):
            dev = x[l, i] - x_target[b, l, i]
            cost += w_state[b, i] * dev * dev
            h = abs(x[l, i] - f[i])  # (28.a)
            l1 += h
            linf = max(linf, h)
        qx, qy = x[l, 0], x[l, 1]
        for j in range(n_nb[b]):
            zx, zy = nb_pred[b, j, l, 0] - qx, nb_pred[b, j, l, 1] - qy
            delta = (np.sqrt(1.0 + eps2 * (zx * zx + zy * zy)) - 1.0) / epsilon - sigma_d  # eq. 9
            sm = s_minus[b, l, j] + alpha * ds_minus[b, l, j] if alpha != 0.0 else s_minus[b, l, j]
            sp = s_plus[b, l, j] + alpha * ds_plus[b, l, j] if alpha != 0.0 else s_plus[b, l, j]
            cost += q_rep * sm * sm + q_attr * sp * sp
            for g in (-delta - sm, delta - sp):  # (28.b-c)
                if g > 0.0:
                    l1 += g
                    linf = max(linf, g)
        for o in range(n_obs[b]):
            zx, zy = beta[b, o, 0] - qx, beta[b, o, 1] - qy
            delta = (np.sqrt(1.0 + eps2 * (zx * zx + zy * zy)) - 1.0) / epsilon - sigma_d_beta  # eq. 24
            sb = s_beta[b, l, o] + alpha * ds_beta[b, l, o] if alpha != 0.0 else s_beta[b, l, o]
            cost += q_obs * sb * sb
            g = -delta - sb  # (28.d)
            if g > 0.0:
                l1 += g
                linf = max(linf, g)
    return cost, l1, linf


@_jit
def evaluate_unicycle(rows, alpha, x0, U, X, s_minus, s_plus, s_beta, dU, dX, ds_minus, ds_plus, ds_beta, nb_pred,
                      n_nb, beta, n_obs, w_state, x_target, R, q_rep, q_attr, q_obs, epsilon, sigma_d, sigma_d_beta,
                      dt, mass, inertia):
    """(3, len(rows)): at Z + alpha dZ of the agents ``rows`` (alpha per agent, (B,)), the cost (28) (up to its
    constant), the l1 and the max norm of the violation of (28.a-d)."""
    out = np.zeros((3, len(rows)))
    for r in range(len(rows)):
        b = rows[r]
        out[0, r], out[1, r], out[2, r] = _evaluate_agent(
            b, alpha[b], x0, U, X, s_minus, s_plus, s_beta, dU, dX, ds_minus, ds_plus, ds_beta, nb_pred, n_nb, beta,
            n_obs, w_state, x_target, R, q_rep, q_attr, q_obs, epsilon, sigma_d, sigma_d_beta, dt, mass, inertia)
    return out


@_jit_threads
def evaluate_unicycle_threaded(rows, alpha, x0, U, X, s_minus, s_plus, s_beta, dU, dX, ds_minus, ds_plus, ds_beta,
                               nb_pred, n_nb, beta, n_obs, w_state, x_target, R, q_rep, q_attr, q_obs, epsilon,
                               sigma_d, sigma_d_beta, dt, mass, inertia):
    """:func:`evaluate_unicycle` with the agents spread over numba's threads (the same bits)."""
    out = np.zeros((3, len(rows)))
    for r in numba.prange(len(rows)):
        b = rows[r]
        out[0, r], out[1, r], out[2, r] = _evaluate_agent(
            b, alpha[b], x0, U, X, s_minus, s_plus, s_beta, dU, dX, ds_minus, ds_plus, ds_beta, nb_pred, n_nb, beta,
            n_obs, w_state, x_target, R, q_rep, q_attr, q_obs, epsilon, sigma_d, sigma_d_beta, dt, mass, inertia)
    return out
