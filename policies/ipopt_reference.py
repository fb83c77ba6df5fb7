"""An independent solver for the same per-agent NLP (Problem 4): CasADi + IPOPT.

Used to check the SQP (tests) and as the speed reference of the benchmark. The NLP is
written from the paper's equations directly in CasADi symbols, sharing nothing with the
SQP but the problem data, and compiled once per shape (neighbour and obstacle counts)
with the data as parameters. Requires ``casadi`` (a test extra).
"""

from __future__ import annotations

import numpy as np

from policies.ocp import Iterate, LocalProblems, NLDMPFProblem


class IpoptNLP:
    """Problem 4 of one agent with V neighbours and W obstacles, solved by IPOPT."""

    def __init__(self, problem: NLDMPFProblem, n_neighbours: int, n_obstacles: int, tol: float = 1e-10) -> None:
        import casadi as ca

        model, H = problem.model, problem.H
        if model.state_dim != 5:
            raise ValueError("the IPOPT reference is written for the unicycle of eq. 30")
        V, W = int(n_neighbours), int(n_obstacles)
        self.V, self.W, self.H = V, W, H
        U = ca.SX.sym("U", H, 2)
        X = ca.SX.sym("X", H, 5)
        sm, sp, sb = ca.SX.sym("sm", H, V), ca.SX.sym("sp", H, V), ca.SX.sym("sb", H, W)
        x0 = ca.SX.sym("x0", 5)
        nb = [ca.SX.sym(f"nb{j}", H, 2) for j in range(V)]  # predicted neighbour positions (eq. 5)
        nb_v = ca.SX.sym("nb_v", H, 5)  # sum over neighbours of the predicted states (alignment)
        beta = ca.SX.sym("beta", W, 2)
        x_ref = ca.SX.sym("x_ref", 5)
        has_ref = ca.SX.sym("has_ref")
        eps, w = problem.eps, problem.weights
        R, Qx, Qg = problem.R, problem.Qx, problem.Qg

        def sigma(z):  # eq. 8
            return (ca.sqrt(1 + eps**2 * ca.sumsqr(z)) - 1) / eps

        cost, g, lbg, ubg = 0, [], [], []
        x = x0
        dt, M, Iz = model.dt, model.mass, model.inertia
        for ell in range(H):
            u = U[ell, :].T
            x_next = ca.vertcat(x[0] + dt * ca.cos(x[2]) * x[3], x[1] + dt * ca.sin(x[2]) * x[3],
                                x[2] + dt * x[4], x[3] + dt * u[0] / M, x[4] + dt * u[1] / Iz)  # eq. 30
            xl = X[ell, :].T
            g.append(xl - x_next)  # (28.a)
            lbg += [0.0] * 5
            ubg += [0.0] * 5
            x = xl
            cost += ca.dot(ca.DM(R), u**2)  # ||U||_R^2 (15)
            # sum_j ||x - xhat_j||^2_Qx (15), expanded: V x'Qx x - 2 x'Qx sum_j xhat_j (+ const)
            cost += V * ca.dot(ca.DM(Qx), xl**2) - 2 * ca.dot(ca.DM(Qx) * nb_v[ell, :].T, xl)
            cost += has_ref * ca.dot(ca.DM(Qg), (xl - x_ref) ** 2)  # (20)
            for j in range(V):
                delta = sigma(nb[j][ell, :].T - xl[:2]) - problem.sigma_d  # (9)
                g += [-delta - sm[ell, j], delta - sp[ell, j]]  # (28.b-c)
                lbg += [-np.inf, -np.inf]
                ubg += [0.0, 0.0]
            for o in range(W):
                delta_b = sigma(beta[o, :].T - xl[:2]) - problem.sigma_d_beta  # (24)
                g.append(-delta_b - sb[ell, o])  # (28.d)
                lbg.append(-np.inf)
                ubg.append(0.0)
        cost += w.q_rep * ca.sumsqr(sm) + w.q_attr * ca.sumsqr(sp) + w.q_obs * ca.sumsqr(sb)  # (15), (29)
        z = ca.vertcat(ca.vec(U), ca.vec(X), ca.vec(sm), ca.vec(sp), ca.vec(sb))
        p = ca.vertcat(x0, *[ca.vec(n) for n in nb], ca.vec(nb_v), ca.vec(beta), x_ref, has_ref)
        nlp = {"x": z, "p": p, "f": cost, "g": ca.vertcat(*g)}
        opts = {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": tol, "acceptable_tol": tol}}
        self.solver = ca.nlpsol("nldmpf_ipopt", "ipopt", nlp, opts)
        self.lbx, self.ubx = _variable_bounds(problem.u_max, H, V, W)
        self.lbg, self.ubg = np.array(lbg), np.array(ubg)

    def solve(self, probs: LocalProblems, row: int, start: Iterate) -> tuple[np.ndarray, np.ndarray, dict]:
        """(U (H, 2), X (H, 5), stats) for agent ``row`` of ``probs``, from the iterate ``start``."""
        V, W, H = self.V, self.W, self.H
        nb = probs.nb_pred[row, :V]
        p = np.concatenate([probs.x0[row], *[n[:, :2].ravel(order="F") for n in nb],
                            nb.sum(axis=0).ravel(order="F") if V else np.zeros(H * 5),
                            probs.beta[row, :W].ravel(order="F"), probs.x_ref[row], [float(probs.has_ref[row])]])
        z0 = np.concatenate([start.U[row].ravel(order="F"), start.X[row].ravel(order="F"),
                             start.s_minus[row, :, :V].ravel(order="F"), start.s_plus[row, :, :V].ravel(order="F"),
                             start.s_beta[row, :, :W].ravel(order="F")])
        sol = self.solver(x0=z0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        z = np.asarray(sol["x"]).ravel()
        U = z[:2 * H].reshape(H, 2, order="F")
        X = z[2 * H:7 * H].reshape(H, 5, order="F")
        return U, X, self.solver.stats()


def _variable_bounds(u_max: np.ndarray, H: int, V: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of z = (vec U, vec X, slacks), column-major as ``ca.vec``: |u| <= u_max (16), free states,
    slacks >= 0 (28.e-g)."""
    n_s = H * (2 * V + W)
    lbx = np.concatenate([np.tile(-u_max, (H, 1)).ravel(order="F"), np.full(H * 5, -np.inf), np.zeros(n_s)])
    ubx = np.concatenate([np.tile(u_max, (H, 1)).ravel(order="F"), np.full(H * 5, np.inf), np.full(n_s, np.inf)])
    return lbx, ubx
