"""NLDMPF: linearisation, the QP (cvxpy vs fast path), the SQP against IPOPT, the policy."""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

import flockenv
from flockenv.dynamics import Unicycle, rollout
from policies import NLDMPF, NLDMPFConfig
from policies.ocp import CostWeights, Iterate, LocalProblems, NLDMPFProblem
from policies.qp import ClarabelQP, QPLayout, build_cvxpy_qp, default_settings, set_cvxpy_parameters
from policies.sqp import SQPSettings, SQPSolver

H = 5


def make_instance(seed: int = 0, n_nb: int = 3, n_obs: int = 2, ref: bool = True):
    """One agent of Problem 4 with neighbours near the desired distance, obstacles and a reference."""
    rng = np.random.default_rng(seed)
    model = Unicycle(dt=0.3)
    x0 = np.array([1.0, 2.0, 0.4, 0.5, 0.1])
    angles = rng.uniform(0, 2 * np.pi, n_nb)
    nb0 = np.column_stack([x0[0] + 6.0 * np.cos(angles), x0[1] + 6.0 * np.sin(angles),
                           rng.uniform(-np.pi, np.pi, n_nb), rng.uniform(-1, 1, n_nb), np.zeros(n_nb)])
    nb_pred = rollout(model, nb0, rng.uniform(-0.5, 0.5, (n_nb, H, 2)))
    beta = x0[:2] + rng.uniform(3.0, 6.5, (n_obs, 1)) * np.column_stack(
        [np.cos(a := rng.uniform(0, 2 * np.pi, n_obs)), np.sin(a)])
    x_ref = np.zeros(5)
    x_ref[:2] = x0[:2] + np.array([1.2, 1.6])
    probs = LocalProblems(x0[None], nb_pred[None], np.ones((1, n_nb), bool), beta[None],
                          np.ones((1, n_obs), bool), x_ref[None], np.array([ref]))
    weights = CostWeights(q_attr=0.1)
    problem = NLDMPFProblem(model, H, 10.0, 7.0, 6.0, weights)
    return model, problem, probs


@functools.cache
def solver_of(problem: NLDMPFProblem) -> SQPSolver:
    """The Clarabel SQP of ``problem``, one per problem (its persistent QPs cached with it)."""
    return SQPSolver(problem)


def random_iterate(problem, probs, rng):
    U = rng.uniform(-0.8, 0.8, (1, H, 2))
    it = problem.warm_start(probs, U)
    it.X = it.X + rng.normal(scale=0.05, size=it.X.shape)  # off the dynamics manifold
    it.s_plus = it.s_plus + 0.1
    return it


def test_linearisation_matches_finite_differences():
    model, problem, probs = make_instance()
    rng = np.random.default_rng(1)
    it = random_iterate(problem, probs, rng)
    lin = problem.linearise(probs, it)
    delta, delta_b = problem.deviations(probs, it.X)
    # distances: linearised delta = G . q + e must match delta at q and its derivative
    assert np.allclose(np.sum(lin.G[0] * it.X[0, :, None, :2], axis=-1) + lin.e[0], delta[0])
    assert np.allclose(np.sum(lin.Gb[0] * it.X[0, :, None, :2], axis=-1) + lin.eb[0], delta_b[0])
    h = 1e-6
    for axis in (0, 1):
        Xp, Xm = it.X.copy(), it.X.copy()
        Xp[..., axis] += h
        Xm[..., axis] -= h
        dp, dbp = problem.deviations(probs, Xp)
        dm, dbm = problem.deviations(probs, Xm)
        assert np.allclose((dp - dm) / (2 * h), lin.G[..., axis], atol=1e-7)
        assert np.allclose((dbp - dbm) / (2 * h), lin.Gb[..., axis], atol=1e-7)
    # dynamics: the affine model reproduces f at the linearisation point
    prev = np.concatenate([probs.x0[:, None], it.X[:, :-1]], axis=1)
    f = model.step(prev, it.U)
    affine = np.einsum("bhij,bhj->bhi", lin.A, prev) + np.einsum("bhij,bhj->bhi", lin.B, it.U) + lin.c
    affine[:, 0] -= lin.A[:, 0] @ probs.x0[0]
    assert np.allclose(affine, f)


@pytest.mark.parametrize("n_nb,n_obs,ref", [(3, 2, True), (0, 0, False), (4, 0, False), (0, 1, True)])
def test_fast_qp_matches_cvxpy(n_nb, n_obs, ref):
    cp = pytest.importorskip("cvxpy")
    model, problem, probs = make_instance(seed=2, n_nb=n_nb, n_obs=n_obs, ref=ref)
    it = random_iterate(problem, probs, np.random.default_rng(3))
    lin = problem.linearise(probs, it)
    data = problem.qp_data(lin, 0, n_nb, n_obs)
    default = solver_of(problem).qp_for(n_nb, n_obs, ref)
    status, z_default, _ = default.solve(data)
    assert status == "Solved"
    tight = default_settings()
    tight.tol_gap_abs = tight.tol_gap_rel = tight.tol_feas = 1e-11
    fast = ClarabelQP(default.layout, default.weights, model.u_max, problem._pattern_A, problem._pattern_B, tight)
    status, z, _ = fast.solve(data)
    assert status == "Solved"
    assert np.max(np.abs(z - z_default)) < 1e-5  # the hot path's default tolerances
    layout = QPLayout(H, 5, 2, n_nb, n_obs)
    qp_problem, var, par = build_cvxpy_qp(layout, fast.weights, model.u_max)
    assert qp_problem.is_dcp(dpp=True)
    set_cvxpy_parameters(par, data)
    qp_problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert qp_problem.status == "optimal"
    U, X, sm, sp, sb = layout.split(z)
    assert np.max(np.abs(U - var["U"].value)) < 1e-7
    assert np.max(np.abs(X - var["X"].value)) < 1e-7
    # an inactive slack sits where its quadratic penalty is flat (q_attr = 0.1): the
    # interior-point solvers place it at 0 only to about sqrt(tolerance)
    if n_nb:
        assert np.max(np.abs(sm - var["s_minus"].value)) < 1e-5
        assert np.max(np.abs(sp - var["s_plus"].value)) < 1e-5
    if n_obs:
        assert np.max(np.abs(sb - var["s_beta"].value)) < 1e-5
    # the fast form drops the slack bounds; they hold at its optimum anyway
    assert min(sm.min(initial=0), sp.min(initial=0), sb.min(initial=0)) > -1e-8


@pytest.mark.parametrize("seed,hessian", [(0, "cost"), (1, "cost"), (2, "cost"), (0, "lagrangian"),
                                          (2, "lagrangian")])
def test_sqp_matches_ipopt(seed, hessian):
    """The SQP run to convergence and IPOPT (CasADi, written separately) agree on Problem 4."""
    pytest.importorskip("casadi")
    from policies.ipopt_reference import IpoptNLP

    model, problem, probs = make_instance(seed=seed)
    start = problem.warm_start(probs, np.zeros((1, H, 2)))
    result = solver_of(problem).solve(probs, start, SQPSettings(n_sqp=400, tol=1e-9, hessian=hessian))
    assert result.converged[0] and not result.failed[0]
    it = result.iterate
    U_ip, X_ip, stats = IpoptNLP(problem, 3, 2, tol=1e-12).solve(probs, 0, start)
    assert stats["success"]
    assert np.max(np.abs(it.U[0] - U_ip)) < 1e-5
    assert np.max(np.abs(it.X[0] - X_ip)) < 1e-5
    # same objective (28): IPOPT's solution, with its smallest feasible slacks, costs the same
    ip = Iterate(U_ip[None], X_ip[None], *problem.minimal_slacks(probs, X_ip[None]))
    cost_sqp, cost_ip = problem.cost(probs, it)[0], problem.cost(probs, ip)[0]
    assert abs(cost_sqp - cost_ip) < 1e-8 * max(1.0, abs(cost_ip))
    # constraint residuals of the converged iterate
    h, g = problem.constraint_residuals(probs, it)
    assert np.max(np.abs(h)) < 1e-9
    assert np.max(g) < 1e-9
    assert np.all(np.abs(it.U) <= 1 + 1e-9)


def test_state_weights_reproduce_alignment_and_reference_cost():
    """||X - x_t||_W^2 differs from sum_j ||X - Xhat_j||_Qx^2 + ||X - X^r||_Qg^2 by a constant (eqs. 15, 20)."""
    model, problem, probs = make_instance(seed=4)
    rng = np.random.default_rng(5)
    W, xt = problem.state_weights(probs)

    def direct(X):
        align = sum(np.sum(problem.Qx * (X - probs.nb_pred[0, j]) ** 2) for j in range(probs.nb_mask.shape[1]))
        return align + np.sum(problem.Qg * (X - probs.x_ref[0]) ** 2)

    X1, X2 = rng.normal(size=(2, H, 5))
    f1 = np.sum(W[0] * (X1 - xt[0]) ** 2)
    f2 = np.sum(W[0] * (X2 - xt[0]) ** 2)
    assert np.isclose(f1 - f2, direct(X1) - direct(X2))


def test_from_paper_loads_original_settings():
    free = NLDMPFConfig.from_paper("free_flocking", n_sqp=3)
    obst = NLDMPFConfig.from_paper("obstacles")
    assert free.weights.q_attr == 1.0 and obst.weights.q_attr == 0.1
    assert free.sqp.n_sqp == 3 and obst.sqp.n_sqp == 10
    assert obst.weights.ref_weight == (0.1, 0.1, 0.0, 0.002, 0.001)
    assert obst.weights.align_weight == (0.0, 0.0, 0.0, 0.002, 0.002)
    assert obst.weights.input_weight == (0.2, 0.1)
    assert obst.horizon == 5 and obst.epsilon == 10 and obst.d == 7 and obst.d_beta == 6
    with pytest.raises(ValueError, match="scenario"):
        NLDMPFConfig.from_paper("nowhere")
    with pytest.raises(ValueError, match="n_sqp"):
        NLDMPFConfig.from_paper("free_flocking", n_sqp=7)


def test_policy_errors():
    env = flockenv.parallel_env(scenario="free_flocking", obs_mode="flat")
    with pytest.raises(ValueError, match="obs_mode"):
        NLDMPF.from_paper("free_flocking").reset(env)
    env = flockenv.parallel_env(scenario="free_flocking", obs_mode="local", dtype="float64", dt=0.1)
    with pytest.raises(ValueError, match="dt"):
        NLDMPF.from_paper("free_flocking").reset(env)
    with pytest.raises(RuntimeError, match="reset"):
        NLDMPF().act({})
    with pytest.raises(ValueError, match="align_weight"):
        env = flockenv.parallel_env(scenario="free_flocking", obs_mode="local", dtype="float64",
                                    dynamics="double_integrator")
        NLDMPF().reset(env)


def run(env, policy, steps):
    obs, infos = env.reset(seed=0)
    policy.reset(env)
    for _ in range(steps):
        actions = policy.act(obs)
        for a in actions.values():
            assert np.all(np.abs(a) <= 1 + 1e-9)
        obs, _, _, _, infos = env.step(actions)
    return infos


def test_short_free_flocking_reduces_irregularity():
    env = flockenv.parallel_env(scenario="free_flocking", obs_mode="local", dtype="float64")
    obs, infos = env.reset(seed=0)
    j0 = infos["robot_0"]["J_q"]
    policy = NLDMPF.from_paper("free_flocking", n_sqp=3)
    infos = run(env, policy, 17)  # 5 s
    assert infos["robot_0"]["J_q"] < 0.2 * j0
    stats = policy.stats()
    assert stats["qp_failures"] == 0 and stats["agent_steps"] == 170
    assert all(set(i) >= {"sqp_iterations", "qp_failures", "fallback"} for i in policy.info.values())


def test_single_agent_without_neighbours_or_obstacles_goes_to_target():
    env = flockenv.parallel_env(scenario="obstacles", n_agents=1, obstacles=(), target=(5.0, 0.0),
                                initial_states=np.array([[0.0, 0.0, 0.0, 0.0, 0.0]]), obs_mode="local", dtype="float64")
    infos = run(env, NLDMPF.from_paper("obstacles"), 100)
    assert infos["robot_0"]["centroid_to_target"] < 0.5


def test_qp_failure_falls_back_and_is_counted(monkeypatch):
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64")
    policy = NLDMPF.from_paper("obstacles")
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    obs, *_ = env.step(policy.act(obs))
    previous = policy.plans.copy()
    from policies import qp as qp_module

    monkeypatch.setattr(qp_module.ClarabelQP, "solve",
                        lambda self, data: ("NumericalError", np.full(self.layout.n_var, np.nan), np.zeros(1)))
    actions = policy.act(obs)
    shifted = np.zeros_like(previous)
    shifted[:, :-1] = previous[:, 1:]
    for i, agent in enumerate(policy.agents):
        assert np.allclose(actions[agent], np.clip(shifted[i, 0], -1, 1))
        assert policy.info[agent]["fallback"] and policy.info[agent]["qp_failures"] == 1
    assert policy.stats()["fallbacks"] == 20


def test_full_steps_option_runs():
    env = flockenv.parallel_env(scenario="free_flocking", obs_mode="local", dtype="float64")
    policy = NLDMPF(replace(NLDMPFConfig.from_paper("free_flocking"), sqp=SQPSettings(n_sqp=2, line_search=False)))
    infos = run(env, policy, 5)
    assert np.isfinite(infos["robot_0"]["J_q"])


def test_curvature_terms_match_finite_differences():
    """The second derivatives used by the Lagrangian-Hessian SQP variant (eqs. 8, 30)."""
    from flockenv.geometry import sigma_map_gradient, sigma_map_hessian

    rng = np.random.default_rng(7)
    model = Unicycle(dt=0.3)
    x, u, lam = rng.normal(size=5), rng.normal(size=2), rng.normal(size=5)
    C = model.curvature(x, u, lam)
    h = 1e-6
    for j in range(5):
        e = np.zeros(5)
        e[j] = h
        grad_p = lam @ model.jacobians(x + e, u)[0]
        grad_m = lam @ model.jacobians(x - e, u)[0]
        assert np.allclose((grad_p - grad_m) / (2 * h), C[:, j], atol=1e-7)
    z = rng.normal(size=2) * 3
    Hs = sigma_map_hessian(z, 10.0)
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (sigma_map_gradient(z + e, 10.0) - sigma_map_gradient(z - e, 10.0)) / (2 * h)
        assert np.allclose(fd, Hs[:, j], atol=1e-6)


def _tight_fast_and_cvxpy(cp, model, problem, base, data, kind: str):
    """The fast QP of ``base``'s shape with a Hessian ``kind`` and its cvxpy definition, both solved to 1e-11."""
    tight = default_settings()
    tight.tol_gap_abs = tight.tol_gap_rel = tight.tol_feas = 1e-11
    dense = {"dense_state_hessian": True} if kind == "state_hessian" else {"full_hessian": True}
    fast = ClarabelQP(base.layout, base.weights, model.u_max, problem._pattern_A, problem._pattern_B, tight, **dense)
    status, z, _ = fast.solve(data)
    assert status == "Solved"
    qp_problem, var, par = build_cvxpy_qp(base.layout, base.weights, model.u_max, **{kind: True})
    assert qp_problem.is_dcp(dpp=True)
    set_cvxpy_parameters(par, data)
    qp_problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    assert qp_problem.status == "optimal"
    return z, var


def test_fast_qp_matches_cvxpy_with_lagrangian_hessian():
    cp = pytest.importorskip("cvxpy")
    model, problem, probs = make_instance(seed=5, n_nb=3, n_obs=2)
    rng = np.random.default_rng(6)
    it = random_iterate(problem, probs, rng)
    duals = {"dyn": rng.normal(size=(1, H, 5)), "plus": rng.uniform(0, 1, (1, H, 3)),
             "minus": rng.uniform(0, 1, (1, H, 3)), "beta": rng.uniform(0, 1, (1, H, 2))}
    lin = problem.linearise(probs, it, duals)
    data = problem.qp_data(lin, 0, 3, 2)
    assert np.all(np.linalg.eigvalsh(data.x_hessian) >= -1e-12)  # convexified blocks
    base = solver_of(problem).qp_for(3, 2, True, hessian="lagrangian")
    z, var = _tight_fast_and_cvxpy(cp, model, problem, base, data, "state_hessian")
    U, X, *_ = base.layout.split(z)
    assert np.max(np.abs(U - var["U"].value)) < 1e-6
    assert np.max(np.abs(X - var["X"].value)) < 1e-6


# ---------------------------------------------------------------- the original solver and start-up


def random_duals(rng, n_nb=3, n_obs=2):
    return {"dyn": rng.normal(size=(1, H, 5)), "plus": rng.uniform(0, 1, (1, H, n_nb)),
            "minus": rng.uniform(0, 1, (1, H, n_nb)), "beta": rng.uniform(0, 1, (1, H, n_obs))}


def test_lagrangian_gradient_matches_finite_differences():
    """grad of L = J + lam' c (28.a-d) against central differences of J and the constraint residuals."""
    model, problem, probs = make_instance(seed=8)
    rng = np.random.default_rng(9)
    it = random_iterate(problem, probs, rng)
    duals = random_duals(rng)

    def lagrangian(z):
        h, g = problem.constraint_residuals(probs, z)  # g = (-Delta - s-, Delta - s+, -Delta_b - s_b)
        V = probs.nb_mask.shape[1]
        return (problem.cost(probs, z)[0] + np.sum(duals["dyn"] * h) + np.sum(duals["minus"] * g[..., :V])
                + np.sum(duals["plus"] * g[..., V:2 * V]) + np.sum(duals["beta"] * g[..., 2 * V:]))

    grad = problem.lagrangian_gradient(probs, it, problem.linearise(probs, it), duals)
    step = 1e-6
    for name in ("U", "X", "s_minus", "s_plus", "s_beta"):
        values = getattr(it, name)
        for index in np.ndindex(values.shape):
            plus, minus = it.copy(), it.copy()
            getattr(plus, name)[index] += step
            getattr(minus, name)[index] -= step
            fd = (lagrangian(plus) - lagrangian(minus)) / (2 * step)
            assert fd == pytest.approx(getattr(grad, name)[index], abs=1e-6), (name, index)


def test_damped_bfgs_update_keeps_secant_and_positive_definiteness():
    from policies.sqp import damped_bfgs_update

    rng = np.random.default_rng(10)
    B = np.eye(6)
    s = rng.normal(size=6)
    Q = rng.normal(size=(6, 6))
    y = (Q @ Q.T + np.eye(6)) @ s  # curvature condition holds: the plain BFGS update, B+ s = y
    B1 = damped_bfgs_update(B, s, y)
    assert np.allclose(B1 @ s, y) and np.allclose(B1, B1.T)
    assert np.all(np.linalg.eigvalsh(B1) > 0)
    y_bad = -s  # negative curvature: damped so that B+ s = theta y + (1 - theta) B s, still positive definite
    B2 = damped_bfgs_update(B1, s, y_bad)
    sBs, sy = s @ B1 @ s, s @ y_bad
    theta = 0.8 * sBs / (sBs - sy)
    assert np.allclose(B2 @ s, theta * y_bad + (1 - theta) * B1 @ s)
    assert np.all(np.linalg.eigvalsh(B2) > 0)
    assert damped_bfgs_update(B1, np.zeros(6), y) is B1  # no step, no update


def test_halving_bfgs_update_is_matlabs_modification():
    from policies.sqp import halving_bfgs_update

    B = np.eye(2)
    s, y = np.array([1.0, 1.0]), np.array([1.0, 3.0])
    B1 = halving_bfgs_update(B, s, y)
    assert np.allclose(B1 @ s, y)  # s'y > 0: the plain BFGS update, B+ s = y
    y_neg = np.array([1.0, -2.0])  # s'y = -1: y[1] is halved twice, to -0.5 (s'y = 0.5)
    assert np.allclose(halving_bfgs_update(B, s, y_neg) @ s, [1.0, -0.5])
    assert halving_bfgs_update(B, s, -s) is B  # every product negative: halving cannot help, no update
    assert np.all(np.linalg.eigvalsh(halving_bfgs_update(B, s, y_neg)) > 0)


def test_han_powell_penalties_start_at_gradient_ratios():
    """r_i = ||grad J|| / ||grad c_i|| at the start (MATLAB's rule), zero on padded rows."""
    model, problem, probs = make_instance(seed=15, n_nb=2, n_obs=1)
    it = random_iterate(problem, probs, np.random.default_rng(16))
    lin = problem.linearise(probs, it)
    r = solver_of(problem).initial_penalties(probs, it, lin)
    g = problem.cost_gradient(probs, it)
    norm_f = np.sqrt(sum(np.sum(x ** 2) for x in g.arrays()))
    l, j = 2, 1  # the "+" row of neighbour j at step l: grad (Delta - s+) = (G on q_l, -1 on s+_lj)
    assert r["plus"][0, l, j] == pytest.approx(norm_f / np.sqrt(1 + np.sum(lin.G[0, l, j] ** 2)))
    a = 3  # the dynamics row x_l[a] - f_a(x_{l-1}, u_l): (1, -df_a/dx, -df_a/du)
    assert r["dyn"][0, l, a] == pytest.approx(
        norm_f / np.sqrt(1 + np.sum(lin.A[0, l, a] ** 2) + np.sum(lin.B[0, l, a] ** 2)))
    assert r["dyn"][0, 0, a] == pytest.approx(norm_f / np.sqrt(1 + np.sum(lin.B[0, 0, a] ** 2)))  # x_0 is data
    # the weighted violation is sum r_i max(0, c_i): with all weights 1 it is the l1 violation
    ones = {k: np.ones_like(v) for k, v in r.items()}
    assert problem.weighted_violation(probs, it, ones)[0] == pytest.approx(problem.violation(probs, it)[0][0])


def test_fast_qp_matches_cvxpy_with_full_hessian():
    """The quasi-Newton QP (dense P over all of Z, slack bounds as rows) against its cvxpy definition."""
    cp = pytest.importorskip("cvxpy")
    model, problem, probs = make_instance(seed=11, n_nb=3, n_obs=2)
    rng = np.random.default_rng(12)
    it = random_iterate(problem, probs, rng)
    data = problem.qp_data(problem.linearise(probs, it), 0, 3, 2)
    base = solver_of(problem).qp_for(3, 2, True, hessian="bfgs")
    n = base.layout.n_var
    Q = rng.normal(size=(n, n)) / np.sqrt(n)
    data.hessian = Q @ Q.T + 0.1 * np.eye(n)
    data.linear = rng.normal(size=n)
    z, var = _tight_fast_and_cvxpy(cp, model, problem, base, data, "full_hessian")
    U, X, sm, sp, sb = base.layout.split(z)
    for ours, theirs in ((U, "U"), (X, "X"), (sm, "s_minus"), (sp, "s_plus"), (sb, "s_beta")):
        assert np.max(np.abs(ours - var[theirs].value)) < 1e-6, theirs
    assert min(sm.min(), sp.min(), sb.min()) > -1e-9  # the slack bounds are rows here
    with pytest.raises(ValueError, match="full_hessian"):
        solver_of(problem).qp_for(3, 2, True).solve(data)
    data.hessian = None
    with pytest.raises(ValueError, match="dense Hessian"):
        base.solve(data)


def test_bfgs_sqp_converges_to_the_ipopt_solution():
    """Run long enough, the original solver's quasi-Newton SQP solves the same NLP as IPOPT."""
    pytest.importorskip("casadi")
    from policies.ipopt_reference import IpoptNLP

    model, problem, probs = make_instance(seed=0)
    settings = SQPSettings.original(n_sqp=300, tol=1e-7)  # steps stall at ~2e-7, the QP accuracy floor
    start = problem.warm_start(probs, np.zeros((1, H, 2)), settings.slack_start)
    assert np.all(start.s_plus == 0) and np.all(start.s_beta == 0)  # the original's slack start
    result = solver_of(problem).solve(probs, start, settings)
    assert result.converged[0] and not result.failed[0]
    U_ip, X_ip, stats = IpoptNLP(problem, 3, 2, tol=1e-12).solve(probs, 0, start)
    assert stats["success"]
    assert np.max(np.abs(result.iterate.U[0] - U_ip)) < 1e-5
    assert np.max(np.abs(result.iterate.X[0] - X_ip)) < 1e-5


def test_original_solver_is_not_converged_after_one_iteration():
    """One identity-Hessian iteration (the paper's N_SQP = 1) stays far from the NLP's optimum."""
    model, problem, probs = make_instance(seed=0)
    solver = solver_of(problem)
    exact = solver.solve(probs, problem.warm_start(probs, np.zeros((1, H, 2))), SQPSettings(n_sqp=300, tol=1e-9))
    one = solver.solve(probs, problem.warm_start(probs, np.zeros((1, H, 2)), "zero"), SQPSettings.original(1))
    assert one.iterations[0] == 1 and not one.converged[0]
    assert np.max(np.abs(one.iterate.U[0] - exact.iterate.U[0])) > 1e-2


def test_settings_and_solver_are_validated():
    with pytest.raises(ValueError, match="hessian"):
        SQPSettings(hessian="newton")
    with pytest.raises(ValueError, match="slack_start"):
        SQPSettings(slack_start="random")
    with pytest.raises(ValueError, match="merit"):
        SQPSettings(merit="augmented")
    with pytest.raises(ValueError, match="bfgs_update"):
        SQPSettings(bfgs_update="sr1")
    with pytest.raises(ValueError, match="solver"):
        NLDMPFConfig.from_paper("obstacles", solver="fmincon")
    with pytest.raises(ValueError, match="startup"):
        NLDMPFConfig(startup="late")
    original = NLDMPFConfig.from_paper("free_flocking", n_sqp=3, solver="original")
    assert original.sqp.hessian == "bfgs" and original.sqp.n_sqp == 3 and original.sqp.slack_start == "zero"
    assert original.startup == "original" and NLDMPFConfig.from_paper("obstacles").startup == "original"
    assert NLDMPFConfig().startup == "algorithm"  # Algorithm 1 as printed is the plain default


@pytest.mark.parametrize("solver", ["exact", "original"])
def test_original_startup_gives_no_neighbours_and_zero_input_at_k0(solver):
    """Free flocking has no target, so without neighbours the first NLP's optimum is U = 0 (the stored runs)."""
    env = flockenv.parallel_env(scenario="free_flocking", obs_mode="local", dtype="float64", initial_states="paper")
    obs, _ = env.reset()
    policy = NLDMPF.from_paper("free_flocking", n_sqp=3, solver=solver)
    policy.reset(env)
    first = policy.act(obs)
    assert all(np.allclose(u, 0.0, atol=1e-6) for u in first.values())
    obs, *_ = env.step(first)
    second = policy.act(obs)
    assert max(np.abs(u).max() for u in second.values()) > 1e-2  # neighbours from k = 1 on
    algorithm = NLDMPF.from_paper("free_flocking", n_sqp=3, solver=solver, startup="algorithm")
    obs, _ = env.reset()
    algorithm.reset(env)
    assert max(np.abs(u).max() for u in algorithm.act(obs).values()) > 1e-2


@pytest.mark.parametrize("network", ["ideal", "lossy", "delayed"])
def test_original_startup_works_with_every_network(network):
    from policies.network import BernoulliLossNetwork, DelayedNetwork, IdealNetwork

    net = {"ideal": IdealNetwork(), "lossy": BernoulliLossNetwork(0.3), "delayed": DelayedNetwork(1)}[network]
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64", initial_states="paper")
    obs, _ = env.reset()
    policy = NLDMPF.from_paper("obstacles", n_sqp=2, network=net)
    policy.reset(env)
    for _ in range(4):
        actions = policy.act(obs)
        assert all(np.all(np.isfinite(u)) and np.all(np.abs(u) <= 1) for u in actions.values())
        obs, *_ = env.step(actions)
    assert policy.stats()["fallbacks"] == 0 and net.sent > 0


def test_forward_difference_linearisation_is_close_to_the_exact_one():
    from policies.ocp import forward_difference_step

    model, problem, probs = make_instance(seed=13)
    it = random_iterate(problem, probs, np.random.default_rng(14))
    exact, forward = problem.linearise(probs, it), problem.linearise(probs, it, derivatives="forward")
    for key in ("A", "B", "c", "G", "e", "Gb", "eb"):
        assert np.allclose(getattr(forward, key), getattr(exact, key), atol=1e-6), key
    assert not np.array_equal(forward.G, exact.G) and not np.array_equal(forward.B, exact.B)
    assert np.allclose(forward_difference_step(np.array([0.0, -3.0, 0.5])), np.sqrt(2.0 ** -52) * np.array([1, -3, 1]))
    with pytest.raises(ValueError, match="derivatives"):
        SQPSettings(derivatives="central")


@pytest.mark.parametrize("qp_solver", ["clarabel", "batched"])
def test_stats_split_the_wall_time_into_the_phases(qp_solver):
    from policies.nldmpf import PHASES

    policy = NLDMPF.from_paper("obstacles", qp_solver=qp_solver)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=4,
                                **policy.env_kwargs)
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    assert policy.stats()["time_qps_s"] == 0.0
    while env.agents:
        obs, *_ = env.step(policy.act(obs))
    s = policy.stats()
    times = [s[f"time_{phase}_s"] for phase in PHASES]
    assert all(t >= 0 for t in times) and s["time_qps_s"] > 0 and s["time_linearise_s"] > 0
    assert sum(times) == pytest.approx(s["wall_time_s"], rel=1e-9)
