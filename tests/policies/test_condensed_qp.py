"""The batched QP backend (policies.condensed_qp, policies.compiled_nlp) against Clarabel, cvxpy and NumPy.

Every QP here is also solved by an independent solver: Clarabel on the QP in z = (U, X, s-, s+, s_b) as
:class:`policies.qp.ClarabelQP` writes it, and cvxpy's definition (:func:`policies.qp.build_cvxpy_qp`), both
to 1e-11. The condensed kernel stops at an exact KKT point (semi-smooth Newton + exact active set), so the
differences left are the interior-point solvers' accuracy (~1e-10 on these well scaled QPs), far below the
tolerances asserted.
"""

from __future__ import annotations

import numpy as np
import pytest

import flockenv
from flockenv.dynamics import Unicycle, rollout
from policies import NLDMPF, NLDMPFConfig
from policies.condensed_qp import MAX_NEWTON, SOLVED, STATUS, solve_condensed_qps
from policies.ocp import CostWeights, Iterate, Linearisation, LocalProblems, NLDMPFProblem
from policies.qp import ClarabelQP, QPLayout, build_cvxpy_qp, default_settings, set_cvxpy_parameters
from policies.sqp import SQPSettings, SQPSolver
from tests.policies.test_nldmpf import H, make_instance, random_iterate, solver_of

SHAPES = [(3, 2, True), (0, 0, False), (4, 0, False), (0, 1, True), (6, 3, True), (6, 3, False)]
OUTPUTS = ("U", "X", "s_minus", "s_plus", "s_beta", "y_dyn", "y_plus", "y_minus", "y_beta", "biggest", "status",
           "newton")


# ---------------------------------------------------------------- helpers


def condensed(problem: NLDMPFProblem, probs: LocalProblems, lin: Linearisation, U_start: np.ndarray,
              max_newton: int | None = None, **override) -> dict:
    """solve_condensed_qps on a batch's linearisation, its outputs by name; ``override`` replaces inputs.

    The inputs are passed as fresh, writable C arrays, as :meth:`policies.qp_backends.BatchedBackend.solve` passes
    them (another signature would compile again). With ``max_newton`` the kernel's Python body runs instead
    (its per-agent solver is the compiled one, with the same signature), for the same reason."""
    W, _ = problem.state_weights(probs)
    w = problem.weights
    args = {"A": lin.A, "Bu": lin.B, "c": lin.c, "G": lin.G, "e": lin.e, "Gb": lin.Gb,
            "eb": lin.eb, "x_target": lin.x_target, "w_state": W, "n_nb": probs.n_neighbours,
            "n_obs": probs.n_obstacles, "U_start": U_start}
    args.update(override)
    args = {k: np.array(v, order="C") for k, v in args.items()}
    kernel = solve_condensed_qps if max_newton is None else solve_condensed_qps.py_func
    extra = () if max_newton is None else (int(max_newton),)
    out = kernel(*args.values(), problem.R, float(w.q_rep), float(w.q_attr), float(w.q_obs), problem.u_max,
                 *extra)
    return dict(zip(OUTPUTS, out, strict=True))


_TIGHT: dict = {}  # id(problem) -> (problem, {shape: ClarabelQP}); holding the problem keeps its id unique


def tight_clarabel(problem: NLDMPFProblem, lin: Linearisation, b: int, nv: int, nw: int, ref: bool) -> dict:
    """Agent b's QP by Clarabel to 1e-11 (as test_fast_qp_matches_cvxpy): primal and duals, unpadded, by name."""
    base = solver_of(problem).qp_for(nv, nw, ref)
    solvers = _TIGHT.setdefault(id(problem), (problem, {}))[1]
    if (nv, nw, ref) not in solvers:
        solvers[nv, nw, ref] = ClarabelQP(base.layout, base.weights, problem.u_max, problem._pattern_A,
                                          problem._pattern_B, tight_settings())
    qp = solvers[nv, nw, ref]
    status, z, dual = qp.solve(problem.qp_data(lin, b, nv, nw))
    assert status == "Solved"
    lay = qp.layout
    U, X, sm, sp, sb = lay.split(z)
    h = lay.H
    ne, hv, hw = lay.n_eq, h * nv, h * nw
    return {"U": U, "X": X, "s_minus": sm, "s_plus": sp, "s_beta": sb,
            "y_dyn": dual[:ne].reshape(h, -1), "y_plus": dual[ne:ne + hv].reshape(h, nv),
            "y_minus": dual[ne + hv:ne + 2 * hv].reshape(h, nv),
            "y_beta": dual[ne + 2 * hv:ne + 2 * hv + hw].reshape(h, nw),
            "biggest": float(np.max(np.abs(dual[:ne + 2 * hv + hw]), initial=0.0))}


def tight_settings():
    settings = default_settings()
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-11
    return settings


def agent(out: dict, b: int, nv: int, nw: int) -> dict:
    """Agent b's unpadded outputs of :func:`condensed`."""
    r = {k: out[k][b] for k in ("U", "X", "y_dyn", "biggest")}
    for k in ("s_minus", "s_plus", "y_plus", "y_minus"):
        r[k] = out[k][b, :, :nv]
    for k in ("s_beta", "y_beta"):
        r[k] = out[k][b, :, :nw]
    return r


def assert_minimal_slacks(ours: dict, lin: Linearisation, nv: int, nw: int, b: int = 0) -> None:
    """The slacks are s- = max(0, -Delta), s+ = max(0, Delta), s_b = max(0, -Delta^b) at the solution's X."""
    q = ours["X"][:, None, :2]
    delta = np.sum(lin.G[b, :, :nv] * q, axis=-1) + lin.e[b, :, :nv]
    delta_b = np.sum(lin.Gb[b, :, :nw] * q, axis=-1) + lin.eb[b, :, :nw]
    assert max_diff(ours["s_minus"], np.maximum(-delta, 0.0)) < 1e-12
    assert max_diff(ours["s_plus"], np.maximum(delta, 0.0)) < 1e-12
    assert max_diff(ours["s_beta"], np.maximum(-delta_b, 0.0)) < 1e-12


def kkt_violation(problem: NLDMPFProblem, lin: Linearisation, b: int, nv: int, nw: int, ref: bool, ours: dict) -> float:
    """How far (z, y) of the kernel is from a KKT point of the QP in z as :class:`ClarabelQP` builds it (its own
    matrices, not the condensation): stationarity P z + q + A'y = 0 with the box multipliers of the right sign
    (the rest of the U-gradient), primal feasibility, y >= 0 and complementarity on the inequality rows;
    relative to the size of the data and the multipliers."""
    qp = solver_of(problem).qp_for(nv, nw, ref)
    a, q, rhs = qp.matrices(problem.qp_data(lin, b, nv, nw))
    A = qp.sparse_A(a).toarray()
    P = qp.P.toarray()  # diagonal
    lay = qp.layout
    n_nl, nu = lay.n_eq + lay.n_nonlinear_ineq, lay.n_u
    z = np.concatenate([ours[k].ravel() for k in PRIMAL])
    y = np.concatenate([ours[k].ravel() for k in ("y_dyn", "y_plus", "y_minus", "y_beta")])
    grad = P @ z + q + A[:n_nl].T @ y  # = box multipliers' share on U, 0 on X and the slacks
    u, u_max = z[:nu], np.tile(problem.u_max, lay.H)
    hi, lo = u >= u_max, u <= -u_max
    stationarity = max(np.abs(grad[nu:]).max(), np.abs(grad[:nu][~hi & ~lo]).max(initial=0.0),
                       np.max(grad[:nu][hi], initial=0.0), np.max(-grad[:nu][lo], initial=0.0))
    slack = rhs - A @ z  # in the cones: 0 on the dynamics rows, >= 0 on the others
    ineq = slack[lay.n_eq:n_nl]
    y_ineq = y[lay.n_eq:]
    violation = max(np.abs(slack[:lay.n_eq]).max(), np.max(-slack[lay.n_eq:], initial=0.0),
                    np.max(-y_ineq, initial=0.0), np.max(np.abs(ineq * y_ineq), initial=0.0))
    scale = max(1.0, np.abs(q).max(), np.abs(rhs).max(), np.abs(y).max(initial=0.0))
    return max(stationarity, violation) / scale


def max_diff(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)), initial=0.0))


def assert_matches(ours: dict, ref: dict, keys, tol: float) -> None:
    for k in keys:
        assert max_diff(ours[k], ref[k]) < tol, (k, max_diff(ours[k], ref[k]))


PRIMAL = ("U", "X", "s_minus", "s_plus", "s_beta")
DUAL = ("y_dyn", "y_plus", "y_minus", "y_beta", "biggest")


def instance(seed: int, nv: int, nw: int, ref: bool):
    """make_instance with a random (off-manifold) iterate and its linearisation."""
    model, problem, probs = make_instance(seed=seed, n_nb=nv, n_obs=nw, ref=ref)
    it = random_iterate(problem, probs, np.random.default_rng(100 + seed))
    return model, problem, probs, it, problem.linearise(probs, it)


def stack_problems(parts: list[LocalProblems]) -> LocalProblems:
    """One padded batch of single-agent problems (valid entries first, zeros after)."""
    B, V, W = len(parts), max(p.nb_mask.shape[1] for p in parts), max(p.beta_mask.shape[1] for p in parts)
    n = parts[0].x0.shape[1]
    nb_pred, nb_mask = np.zeros((B, V, H, n)), np.zeros((B, V), bool)
    beta, beta_mask = np.zeros((B, W, 2)), np.zeros((B, W), bool)
    for b, p in enumerate(parts):
        v, w = p.nb_mask.shape[1], p.beta_mask.shape[1]
        nb_pred[b, :v], nb_mask[b, :v] = p.nb_pred[0], True
        beta[b, :w], beta_mask[b, :w] = p.beta[0], True
    return LocalProblems(np.concatenate([p.x0 for p in parts]), nb_pred, nb_mask, beta, beta_mask,
                         np.concatenate([p.x_ref for p in parts]), np.concatenate([p.has_ref for p in parts]))


def pad_iterate(parts: list[Iterate], V: int, W: int) -> Iterate:
    def pad(a, width):
        return np.pad(a, ((0, 0), (0, 0), (0, width - a.shape[2])))

    return Iterate(np.concatenate([p.U for p in parts]), np.concatenate([p.X for p in parts]),
                   np.concatenate([pad(p.s_minus, V) for p in parts]),
                   np.concatenate([pad(p.s_plus, V) for p in parts]),
                   np.concatenate([pad(p.s_beta, W) for p in parts]))


# ---------------------------------------------------------------- 1-2: random instances


@pytest.mark.parametrize("nv,nw,ref", SHAPES)
def test_condensed_qp_matches_clarabel_and_cvxpy(nv, nw, ref):
    cp = pytest.importorskip("cvxpy")
    for seed in range(3):
        model, problem, probs, it, lin = instance(seed, nv, nw, ref)
        out = condensed(problem, probs, lin, it.U)
        assert out["status"][0] == SOLVED and STATUS[0] == "Solved"
        ours = agent(out, 0, nv, nw)
        clar = tight_clarabel(problem, lin, 0, nv, nw, ref)
        # Clarabel at 1e-11 reproduces the exact KKT point to ~1e-10 here (slacks included: without
        # bounds rows an inactive slack sits at the interior minimum 0 of its penalty)
        assert_matches(ours, clar, PRIMAL, 1e-7)
        layout = QPLayout(H, 5, 2, nv, nw)
        qp_problem, var, par = build_cvxpy_qp(layout, solver_of(problem).qp_for(nv, nw, ref).weights, model.u_max)
        set_cvxpy_parameters(par, problem.qp_data(lin, 0, nv, nw))
        qp_problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
        assert qp_problem.status == "optimal"
        assert max_diff(ours["U"], var["U"].value) < 1e-7
        assert max_diff(ours["X"], var["X"].value) < 1e-7
        # cvxpy keeps the bounds s >= 0 as rows: an inactive slack is then degenerate (bound and
        # linearised row both at 0) and the interior point places it only to ~sqrt(1e-11), as
        # test_fast_qp_matches_cvxpy notes; the active (large) slacks are pinned to 1e-7
        for name, w in (("s_minus", nv), ("s_plus", nv), ("s_beta", nw)):
            if w:
                theirs = var[name].value
                assert max_diff(ours[name], theirs) < 1e-5, name
                big = ours[name] > 1e-3
                assert max_diff(ours[name][big], theirs[big]) < 1e-7, name
        # the slacks of the condensed solution are exactly their minimal values at X (the condensation)
        assert_minimal_slacks(ours, lin, nv, nw)
        assert kkt_violation(problem, lin, 0, nv, nw, ref, ours) < 1e-12  # exact to rounding (measured ~1e-14)
        assert np.all(np.abs(ours["U"]) <= 1.0)


@pytest.mark.parametrize("nv,nw,ref", SHAPES)
def test_condensed_multipliers_match_clarabel_duals(nv, nw, ref):
    for seed in range(3):
        _, problem, probs, it, lin = instance(seed, nv, nw, ref)
        out = condensed(problem, probs, lin, it.U)
        assert out["status"][0] == SOLVED
        # the multipliers are O(10-30) (the dynamics rows'); Clarabel's duals at 1e-11 agree to ~1e-9
        assert_matches(agent(out, 0, nv, nw), tight_clarabel(problem, lin, 0, nv, nw, ref), DUAL, 1e-6)


# ---------------------------------------------------------------- 3: hard cases


def test_large_slacks_far_inside_the_desired_distances():
    """Neighbours and obstacles at ~1 m (d = 7, d_beta = 6): every neighbour's s- and every s_b is large."""
    nv, nw = 6, 3
    model, problem, probs = make_instance(seed=7, n_nb=nv, n_obs=nw)
    q0 = probs.x0[0, :2]
    probs.nb_pred[..., :2] = q0 + (probs.nb_pred[..., :2] - q0) / 6.0  # started 6 m away, now ~1 m
    angles = np.linspace(0.0, 2 * np.pi, nw, endpoint=False)
    probs.beta[0] = q0 + np.column_stack([np.cos(angles), np.sin(angles)])
    for seed in range(3):
        it = random_iterate(problem, probs, np.random.default_rng(seed))
        lin = problem.linearise(probs, it)
        out = condensed(problem, probs, lin, it.U)
        assert out["status"][0] == SOLVED
        ours = agent(out, 0, nv, nw)
        assert ours["s_minus"].min() > 1e-2 and ours["s_beta"].min() > 1e-2  # all repulsive rows violated
        assert np.all(ours["s_plus"] == 0)
        clar = tight_clarabel(problem, lin, 0, nv, nw, True)
        # slacks and multipliers are O(1-10) here: Clarabel's 1e-11 gap gives ~1e-9 absolute
        assert_matches(ours, clar, PRIMAL, 1e-7)
        assert_matches(ours, clar, DUAL, 1e-6)


@pytest.mark.parametrize("sign_v,sign_w", [(1, 1), (-1, 1), (1, -1)])
def test_every_input_bound_active(sign_v, sign_w):
    """A speed and turn-rate reference out of reach (10 m/s, 10 rad/s): all H m = 10 inputs on their bounds."""
    nv, nw = 3, 2
    model, base, probs = make_instance(seed=3, n_nb=nv, n_obs=nw)
    problem = NLDMPFProblem(model, H, 10.0, 7.0, 6.0, CostWeights(q_attr=0.1, ref_weight=(0.1, 0.1, 0.0, 0.5, 0.5)))
    probs.x_ref[0, 3:] = 10.0 * sign_v, 10.0 * sign_w
    it = random_iterate(problem, probs, np.random.default_rng(4))
    lin = problem.linearise(probs, it)
    expected = np.broadcast_to(np.array([sign_v, sign_w], dtype=float), (H, 2))
    clar = tight_clarabel(problem, lin, 0, nv, nw, True)
    assert max_diff(clar["U"], expected) < 1e-7  # the independent solver agrees that the box binds everywhere
    for U_start in (it.U, -5.0 * expected, np.zeros_like(it.U)):  # incl. a warm start outside the box
        out = condensed(problem, probs, lin, np.broadcast_to(U_start, it.U.shape))
        assert out["status"][0] == SOLVED
        ours = agent(out, 0, nv, nw)
        assert np.array_equal(ours["U"], expected)  # exactly on the bounds (the active set fixes them)
        # Clarabel's interior point stops ~1e-12 inside the active bounds; its slacks and multipliers
        # (O(50) here) carry its relative gap 1e-11 times the larger cost, ~1e-8 (a heavier weight makes
        # Clarabel's own slacks drift from max(0, -Delta) at its X: that is its accuracy, not ours)
        assert_matches(ours, clar, PRIMAL, 1e-7)
        assert_matches(ours, clar, DUAL, 1e-6)
        assert_minimal_slacks(ours, lin, nv, nw)


@pytest.mark.parametrize("nv,nw,ref", [(3, 2, True), (6, 3, False), (0, 1, True)])
def test_warm_start_does_not_change_the_solution(nv, nw, ref):
    """Strictly convex QP: random starts, starts outside the box and box corners all give the same solution."""
    _, problem, probs, it, lin = instance(5, nv, nw, ref)
    reference = agent(condensed(problem, probs, lin, it.U), 0, nv, nw)
    rng = np.random.default_rng(6)
    starts = [rng.uniform(-3.0, 3.0, it.U.shape) for _ in range(4)]  # partly outside the box
    starts += [np.ones_like(it.U), -np.ones_like(it.U)]
    starts += [rng.choice([-1.0, 1.0], it.U.shape) for _ in range(4)]  # random corners
    for U_start in starts:
        out = condensed(problem, probs, lin, U_start)
        assert out["status"][0] == SOLVED
        # another active-set path to the same exact KKT point: equal up to rounding in the solves
        assert_matches(agent(out, 0, nv, nw), reference, PRIMAL + DUAL, 1e-9)


def random_qp(rng: np.random.Generator):
    """A QP far from the paper's: random horizon, model, weights over decades (Q_alpha^+ > Q_alpha^- too),
    neighbours and obstacles from 1 cm to 30 m, an iterate off the dynamics and a warm start partly outside
    the box."""
    def log_uniform(lo, hi, size=None):
        return np.exp(rng.uniform(np.log(lo), np.log(hi), size))

    horizon = int(rng.choice([1, 2, 5, 10]))
    nv, nw, ref = int(rng.integers(0, 9)), int(rng.integers(0, 5)), bool(rng.integers(2))
    model = Unicycle(dt=rng.uniform(0.05, 1.0), mass=log_uniform(0.1, 10), inertia=log_uniform(0.01, 10),
                     u_max=tuple(log_uniform(0.1, 10, 2)))
    weights = CostWeights(input_weight=tuple(log_uniform(1e-3, 1e2, 2)), q_rep=log_uniform(1e-2, 1e2),
                          q_attr=log_uniform(1e-2, 1e2), q_obs=log_uniform(1e-2, 1e2),
                          align_weight=(0.0, 0.0, 0.0, *log_uniform(1e-4, 1, 2)),
                          ref_weight=tuple(log_uniform(1e-4, 10, 5)))
    problem = NLDMPFProblem(model, horizon, log_uniform(0.5, 30), 7.0, 6.0, weights)
    x0 = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi), rng.uniform(-5, 5), rng.uniform(-3, 3)])

    def around(count):
        angle, radius = rng.uniform(0, 2 * np.pi, count), log_uniform(0.01, 30, count)
        return np.column_stack([radius * np.cos(angle), radius * np.sin(angle)])

    nb0 = np.column_stack([around(nv), rng.uniform(-np.pi, np.pi, nv), rng.uniform(-2, 2, (nv, 2))])
    nb_pred = rollout(model, nb0, rng.uniform(-1, 1, (nv, horizon, 2)))
    x_ref = np.zeros(5)
    x_ref[:2] = rng.normal(scale=10, size=2)
    probs = LocalProblems(x0[None], nb_pred[None], np.ones((1, nv), bool), around(nw)[None], np.ones((1, nw), bool),
                          x_ref[None], np.array([ref]))
    it = problem.warm_start(probs, rng.uniform(-1.5, 1.5, (1, horizon, 2)) * problem.u_max)
    it.X = it.X + rng.normal(scale=0.5, size=it.X.shape)
    U_start = rng.uniform(-2, 2, (1, horizon, 2)) * problem.u_max
    return problem, probs, problem.linearise(probs, it), U_start, (nv, nw, ref)


def test_random_qps_far_from_the_paper_are_solved_exactly():
    """300 random QPs (about 1 s): every one solved, at a KKT point of the uncondensed QP to rounding."""
    rng = np.random.default_rng(50)
    most_newton = 0
    for trial in range(300):
        problem, probs, lin, U_start, (nv, nw, ref) = random_qp(rng)
        out = condensed(problem, probs, lin, U_start)
        assert out["status"][0] == SOLVED, trial
        most_newton = max(most_newton, out["newton"][0])
        ours = agent(out, 0, nv, nw)
        assert_minimal_slacks(ours, lin, nv, nw)
        # relative to the data and multipliers: measured < 1e-9 over 3000 such QPs, 2e-16 in the median
        # (H = 10 with input weights 1e-3 and state weights 10 condenses to ill-conditioned Hessians)
        assert kkt_violation(problem, lin, 0, nv, nw, ref, ours) < 1e-7, trial
        if trial % 10 == 0:  # and, on some, the same solution as Clarabel: it is the less accurate one on the
            # ill-conditioned QPs (measured up to 9e-6 of u_max over 300 of them, 2e-11 in the median)
            clar = tight_clarabel(problem, lin, 0, nv, nw, ref)
            assert max_diff(ours["U"], clar["U"]) < 1e-4 * max(1.0, problem.u_max.max()), trial
    assert most_newton <= 15  # measured 12 at most over 3000 (1.8 on average), from starts outside the box


def test_newton_iteration_limit_reports_max_iterations():
    _, problem, probs, it, lin = instance(0, 3, 2, True)
    full = condensed(problem, probs, lin, it.U)
    assert full["status"][0] == SOLVED and full["newton"][0] >= 2
    body = condensed(problem, probs, lin, it.U, max_newton=MAX_NEWTON)  # the Python body, the default limit
    for k in OUTPUTS:
        assert np.array_equal(body[k], full[k]), k
    limited = condensed(problem, probs, lin, it.U, max_newton=full["newton"][0] - 1)
    assert limited["status"][0] == 1 and STATUS[1] == "MaxIterations"
    assert limited["newton"][0] == full["newton"][0] - 1 and limited["biggest"][0] == 0.0
    assert np.all(np.abs(limited["U"]) <= 1.0)


# ---------------------------------------------------------------- 4 and 8: the paper's runs


@pytest.fixture(scope="module")
def obstacle_run():
    """The paper's obstacle run, default (Clarabel) backend, 12 steps: every SQP linearisation and the actions."""
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=12,
                                dtype="float64")
    policy = NLDMPF.from_paper("obstacles")
    obs, _ = env.reset()
    policy.reset(env)
    calls, actions = [], []
    original = policy.problem.linearise

    def capture(probs, it, *args, **kwargs):
        lin = original(probs, it, *args, **kwargs)
        calls.append((probs, it.copy(), lin))
        return lin

    policy.problem.linearise = capture
    for _ in range(12):
        act = policy.act(obs)
        actions.append(act)
        obs, *_ = env.step(act)
    assert policy.stats()["fallbacks"] == 0
    return policy.problem, calls, actions


def test_captured_qps_of_the_obstacle_run(obstacle_run):
    problem, calls, _ = obstacle_run
    assert len(calls) > 50
    newton, checked, shapes = [], 0, set()
    for c, (probs, it, lin) in enumerate(calls):
        out = condensed(problem, probs, lin, it.U)  # the whole batch (padded by the run: G, e garbage there)
        assert np.all(out["status"] == SOLVED), c
        newton.append(out["newton"])
        if c % 5:  # a subsample against Clarabel (about 24 batches x 4 agents), to keep the test short
            continue
        nv, nw = probs.n_neighbours, probs.n_obstacles
        for b in range(c % 4, len(probs.x0), 5):
            clar = tight_clarabel(problem, lin, b, nv[b], nw[b], probs.has_ref[b])
            ours = agent(out, b, nv[b], nw[b])
            assert max_diff(ours["U"], clar["U"]) < 1e-7, (c, b)
            assert max_diff(ours["X"], clar["X"]) < 1e-7, (c, b)
            assert_matches(ours, clar, DUAL, 1e-6)
            checked += 1
            shapes.add((nv[b], nw[b]))
    assert checked >= 80 and len(shapes) >= 4  # neighbours and obstacles of several counts were seen
    assert np.mean(np.concatenate(newton)) <= 3  # warm started from the SQP iterate: one or two steps


def closed_loop(scenario: str, qp_solver: str, steps: int, **overrides) -> tuple[NLDMPF, list[dict]]:
    """The paper's run of ``scenario`` for ``steps`` steps: the policy and the actions applied at every step."""
    env = flockenv.parallel_env(scenario=scenario, obs_mode="local", initial_states="paper", dtype="float64")
    policy = NLDMPF.from_paper(scenario, qp_solver=qp_solver, **overrides)
    obs, _ = env.reset()
    policy.reset(env)
    actions = []
    for _ in range(steps):
        actions.append(policy.act(obs))
        obs, *_ = env.step(actions[-1])
    assert policy.stats()["fallbacks"] == 0
    return policy, actions


def largest_difference(ours: list[dict], theirs: list[dict]) -> list[float]:
    """Per step, the largest difference of any agent's applied input."""
    return [max(max_diff(u, ref[a]) for a, u in mine.items()) for mine, ref in zip(ours, theirs, strict=False)]


def tight_clarabel_run(monkeypatch, scenario: str, steps: int, **overrides) -> list[dict]:
    """The Clarabel backend with every QP solved to 1e-11 instead of the hot path's default tolerances."""
    from policies import qp as qp_module

    with monkeypatch.context() as m:
        m.setattr(qp_module, "default_settings", tight_settings)
        return closed_loop(scenario, "clarabel", steps, **overrides)[1]


# The requirement: the first inputs (k = 0) within 1e-5 of the default backend. Later steps start
# from states the two runs reached differently: the hot path's Clarabel solves each QP only to ~1e-6 and the
# SQP stops at a step of 1e-4, so the default runs drift apart by up to ~1e-4 (measured 3e-5 to 1e-4 at
# k = 1-3). Against Clarabel solved to 1e-11 the batched run agrees to ~1e-8 at every step (measured
# 7e-9 obstacles, 4e-8 free flocking: the SQPs take the same iterations and stop at the same ones).


def test_closed_loop_obstacles_batched_matches_clarabel(obstacle_run, monkeypatch):
    _, _, reference = obstacle_run
    policy, actions = closed_loop("obstacles", "batched", 3)
    assert policy.solver.qp_solver == "batched" and policy.problem.compiled
    diff = largest_difference(actions, reference)
    assert diff[0] < 1e-5
    assert max(diff) < 5e-4
    assert max(largest_difference(actions, tight_clarabel_run(monkeypatch, "obstacles", 3))) < 1e-6


@pytest.mark.parametrize("startup", ["original", "algorithm"])
def test_closed_loop_free_flocking_batched_matches_clarabel(startup, monkeypatch):
    """Free flocking (Q_alpha^+ = 1); with the paper's start-up k = 0 has no neighbours (U = 0), so also
    Algorithm 1's start-up, where the first QPs have neighbours."""
    _, reference = closed_loop("free_flocking", "clarabel", 3, startup=startup)
    policy, actions = closed_loop("free_flocking", "batched", 3, startup=startup)
    diff = largest_difference(actions, reference)
    assert diff[0] < 1e-5
    assert max(diff) < 5e-4
    assert max(np.abs(u).max() for u in actions[1].values()) > 0.5  # the inputs do move (up to the bounds)
    if startup == "algorithm":
        assert max(np.abs(u).max() for u in actions[0].values()) > 0.5
    tight = tight_clarabel_run(monkeypatch, "free_flocking", 3, startup=startup)
    assert max(largest_difference(actions, tight)) < 1e-6


# ---------------------------------------------------------------- 5-6: batches


def padded_batch(seed: int = 20):
    """Agents of different shapes in one padded batch, with their single-agent linearisations."""
    shapes = [(3, 2, True), (0, 0, False), (6, 3, True), (4, 0, False), (0, 1, True), (2, 3, False)]
    singles = [instance(seed + i, *s) for i, s in enumerate(shapes)]
    problem = singles[0][1]
    probs = stack_problems([s[2] for s in singles])
    V, W = probs.nb_mask.shape[1], probs.beta_mask.shape[1]
    parts = {}
    for key in ("A", "B", "c", "x_target"):
        parts[key] = np.concatenate([getattr(s[4], key) for s in singles])
    for key, width in (("G", V), ("e", V), ("Gb", W), ("eb", W)):
        parts[key] = np.concatenate([np.pad(a, ((0, 0), (0, 0), (0, width - a.shape[2]), (0, 0))[:a.ndim])
                                     for a in (getattr(s[4], key) for s in singles)])
    lin = Linearisation(**parts)
    U_start = np.concatenate([s[3].U for s in singles])
    return problem, probs, lin, U_start, shapes, singles


def test_padded_batch_equals_agents_solved_alone():
    problem, probs, lin, U_start, shapes, singles = padded_batch()
    rng = np.random.default_rng(21)
    nv, nw = probs.n_neighbours, probs.n_obstacles
    for key, counts in (("G", nv), ("e", nv), ("Gb", nw), ("eb", nw)):  # garbage where padded
        for b, k in enumerate(counts):
            getattr(lin, key)[b, :, k:] = rng.normal(scale=1e3, size=getattr(lin, key)[b, :, k:].shape)
    lin.e[1, :, :] = np.nan  # agent 1 has no neighbours: a NaN in its padding is never read
    lin.Gb[3, :, :] = np.inf
    batch = condensed(problem, probs, lin, U_start)
    assert np.all(batch["status"] == SOLVED)
    for b, (v, w, _) in enumerate(shapes):
        _, prob_b, probs_b, it_b, lin_b = singles[b]
        alone = condensed(prob_b, probs_b, lin_b, it_b.U)
        assert alone["status"][0] == SOLVED
        # the same arithmetic on the same numbers: equal to rounding (the kernel loops over valid rows only)
        assert_matches(agent(batch, b, v, w), agent(alone, 0, v, w), PRIMAL + DUAL, 1e-12)
        assert batch["newton"][b] == alone["newton"][0]
        for k in ("s_minus", "s_plus", "y_plus", "y_minus"):
            assert np.all(batch[k][b, :, v:] == 0), (b, k)  # padded outputs are zero
        for k in ("s_beta", "y_beta"):
            assert np.all(batch[k][b, :, w:] == 0), (b, k)
    clar = tight_clarabel(problem, lin, 2, 6, 3, True)  # and the batch still solves the QPs
    assert_matches(agent(batch, 2, 6, 3), clar, PRIMAL, 1e-7)


@pytest.mark.parametrize("where", ["A", "e", "c", "x_target", "U_start"])
def test_non_finite_data_fails_only_that_agent(where):
    problem, probs, lin, U_start, shapes, _ = padded_batch(seed=30)
    clean = condensed(problem, probs, lin, U_start)
    assert np.all(clean["status"] == SOLVED)
    bad = 2  # 6 neighbours, 3 obstacles
    if where == "U_start":
        U_start = U_start.copy()
        U_start[bad, 1, 0] = np.nan
    else:
        lin = Linearisation(**{k: v.copy() for k, v in vars(lin).items() if v is not None})
        index = {"A": (bad, 2, 0, 2), "e": (bad, 3, 5), "c": (bad, 0, 3), "x_target": (bad, 4, 1)}[where]
        getattr(lin, where)[index] = np.nan if where != "c" else np.inf
    out = condensed(problem, probs, lin, U_start)
    assert out["status"][bad] == 3 and STATUS[3] == "NonFiniteData"
    assert out["newton"][bad] == 0 and out["biggest"][bad] == 0.0
    for k in ("U", "X", "y_dyn", "s_minus", "y_beta"):
        assert np.all(out[k][bad] == 0), k  # nothing of the failed agent leaks out
    others = np.arange(len(shapes)) != bad
    assert np.all(out["status"][others] == SOLVED)
    for k in PRIMAL + DUAL:
        assert np.array_equal(out[k][others], clean[k][others]), k


@pytest.mark.parametrize("merit", ["l1", "powell"])
def test_sqp_with_batched_qps_follows_the_sqp_with_tight_clarabel(merit, monkeypatch):
    """The whole SQP (multipliers in the l1 penalty or the Han-Powell weights) on a padded batch: the same
    iterates with either backend, once Clarabel solves its QPs to 1e-11."""
    from policies import qp as qp_module

    monkeypatch.setattr(qp_module, "default_settings", tight_settings)
    problem, _, _, U_start, _, singles = padded_batch()
    settings = SQPSettings(n_sqp=6, tol=None, merit=merit)
    results = {}
    for qp_solver in ("clarabel", "batched"):
        nlps = NLDMPFProblem(problem.model, H, 10.0, 7.0, 6.0, problem.weights, compiled=qp_solver == "batched")
        probs = stack_problems([s[2] for s in singles])
        results[qp_solver] = SQPSolver(nlps, qp_solver).solve(probs, nlps.warm_start(probs, U_start), settings)
    ref, ours = results["clarabel"], results["batched"]
    assert not ours.failed.any() and not ref.failed.any()
    assert np.array_equal(ours.iterations, ref.iterations)
    for name in ("U", "X", "s_minus", "s_plus", "s_beta"):  # measured 3e-10 (U, X), 1e-8 (the flat s+)
        assert max_diff(getattr(ours.iterate, name), getattr(ref.iterate, name)) < 1e-7, name


# ---------------------------------------------------------------- 7: compiled linearise / evaluate


def test_compiled_linearise_and_evaluate_match_numpy():
    model = Unicycle(dt=0.3)
    weights = CostWeights(q_attr=0.1)
    numpy_problem = NLDMPFProblem(model, H, 10.0, 7.0, 6.0, weights)
    compiled = NLDMPFProblem(model, H, 10.0, 7.0, 6.0, weights, compiled=True)
    assert compiled.compiled and not numpy_problem.compiled
    shapes = [(3, 2, True), (0, 0, False), (6, 3, True), (4, 0, False), (0, 1, True)]
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        parts, iterates = [], []
        for i, (v, w, ref) in enumerate(shapes):
            _, p, probs = make_instance(seed=10 * seed + i, n_nb=v, n_obs=w, ref=ref)
            parts.append(probs)
            iterates.append(random_iterate(p, probs, rng))
        probs = stack_problems(parts)
        V, W = probs.nb_mask.shape[1], probs.beta_mask.shape[1]
        it = pad_iterate(iterates, V, W)  # padded slacks 0, as the SQP keeps them
        nb, bm = probs.nb_mask[:, None], probs.beta_mask[:, None]
        ref_lin, ours = numpy_problem.linearise(probs, it), compiled.linearise(probs, it)
        for key in ("A", "B", "c", "x_target"):
            assert max_diff(getattr(ours, key), getattr(ref_lin, key)) < 1e-12, key  # O(1-10), rounding ~1e-15
        for key, mask in (("G", nb[..., None]), ("e", nb), ("Gb", bm[..., None]), ("eb", bm)):
            mine, theirs = getattr(ours, key), getattr(ref_lin, key)
            assert max_diff(mine * mask, theirs * mask) < 1e-12, key
            assert np.all(mine[~np.broadcast_to(mask, mine.shape)] == 0), key  # zero where padded
        # the NumPy path fills the padding (with the padded, zero predictions): the compiled one did run
        assert np.any(ref_lin.G[~np.broadcast_to(nb[..., None], ref_lin.G.shape)] != 0)
        for trial in (it, it.axpy(np.full(len(probs.x0), 0.5), it)):
            a, b = numpy_problem.evaluate(probs, trial), compiled.evaluate(probs, trial)
            assert a.shape == b.shape == (3, len(probs.x0))
            assert np.allclose(b, a, rtol=1e-12, atol=1e-12)  # cost O(10-100): relative rounding
        # a feasible iterate (on the dynamics, minimal slacks): no violation in either
        feasible = numpy_problem.warm_start(probs, it.U)
        a, b = numpy_problem.evaluate(probs, feasible), compiled.evaluate(probs, feasible)
        assert np.allclose(b, a, rtol=1e-12, atol=1e-12) and np.all(b[1:] < 1e-12)


# ---------------------------------------------------------------- 9-10: configuration and fallback


def test_qp_solver_is_validated():
    with pytest.raises(ValueError, match="qp_solver"):
        NLDMPFConfig.from_paper("obstacles", solver="original", qp_solver="batched")
    with pytest.raises(ValueError, match="qp_solver"):
        NLDMPFConfig.from_paper("obstacles", qp_solver="foo")
    with pytest.raises(ValueError, match="qp_solver"):
        SQPSolver(NLDMPFProblem(Unicycle(), H, 10.0, 7.0, 6.0, CostWeights()), qp_solver="foo")
    assert NLDMPFConfig.from_paper("obstacles", qp_solver="batched").qp_solver == "batched"
    assert NLDMPFConfig.from_paper("obstacles").qp_solver == "clarabel"


def test_batched_qp_failure_falls_back_and_is_counted(monkeypatch):
    """As test_qp_failure_falls_back_and_is_counted, with every batched QP reported unsolved."""
    from policies import qp_backends as sqp_module

    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64")
    policy = NLDMPF.from_paper("obstacles", qp_solver="batched")
    obs, _ = env.reset(seed=0)
    policy.reset(env)
    obs, *_ = env.step(policy.act(obs))
    previous = policy.plans.copy()
    real = sqp_module.solve_condensed_qps_of
    calls = []

    def failing(*args, **kwargs):
        out = list(real(*args, **kwargs))
        out[10] = np.ones_like(out[10])  # status 1 (MaxIterations) for every agent
        calls.append(len(out[10]))
        return tuple(out)

    monkeypatch.setattr(sqp_module, "solve_condensed_qps_of", failing)
    actions = policy.act(obs)
    assert calls == [20]  # one call for the whole batch, then nobody is active
    shifted = np.zeros_like(previous)
    shifted[:, :-1] = previous[:, 1:]
    for i, a in enumerate(policy.agents):
        assert np.allclose(actions[a], np.clip(shifted[i, 0], -1, 1))
        assert policy.info[a]["fallback"] and policy.info[a]["qp_failures"] == 1
    assert policy.stats()["fallbacks"] == 20 and policy.stats()["qp_failures"] == 20


def test_workers_give_the_same_trajectory_bit_for_bit():
    """``workers=2`` spreads the compiled kernels' agents over two threads: every input the same, bit for bit."""
    from experiments.benchmark.nldmpf import scaled_swarm_options

    actions = {}
    for workers in (1, 2):
        policy = NLDMPF.from_paper("obstacles", qp_solver="batched", workers=workers)
        env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="random", max_steps=6,
                                    dtype="float64", **scaled_swarm_options(60))
        obs, _ = env.reset(seed=1)
        policy.reset(env)
        steps = []
        while env.agents:
            act = policy.act(obs)
            steps.append(np.stack(list(act.values())))
            obs, *_ = env.step(act)
        actions[workers] = np.array(steps)
        assert policy.stats()["qp_failures"] == 0
    np.testing.assert_array_equal(actions[1], actions[2])


@pytest.mark.parametrize("options,match", [({"workers": 0}, "positive integer"), ({"workers": 2}, "qp_solver"),
                                           ({"workers": 1.5}, "positive integer"),
                                           ({"workers": 10**6, "qp_solver": "batched"}, "NUMBA_NUM_THREADS")])
def test_workers_are_validated(options, match):
    with pytest.raises(ValueError, match=match):
        NLDMPFConfig.from_paper("obstacles", **options)


def test_script_options_pick_the_backend_of_the_exact_rows_only():
    from experiments import compare
    from policies.nldmpf import backend_for

    assert backend_for("original", {"qp_solver": "batched", "workers": 2}) == {}
    args = compare.parse_args(["--qp-solver", "batched", "--nldmpf-workers", "2"])
    policies = [compare.make_policy(spec, "obstacles", compare.nldmpf_options(args))
                for spec in ("nldmpf", "nldmpf-original")]
    assert [(p.config.qp_solver, p.config.workers) for p in policies] == [("batched", 2), ("clarabel", 1)]
    with pytest.raises(SystemExit):
        compare.parse_args(["--nldmpf-workers", "2"])  # threads need the batched backend
    with pytest.raises(ValueError, match="unknown NLDMPF backend option"):
        backend_for("exact", {"qp_solvers": "batched"})
