"""Olfati-Saber baseline (paper Sec. 4.2): OS functions, handle-point linearisation, closed loops, Table 1."""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np
import pytest

import flockenv
from flockenv import metrics
from policies.olfati_saber import (
    OlfatiSaber,
    OlfatiSaberConfig,
    action_function,
    bump,
    handle_point,
    handle_velocity,
    linearising_input,
    phi_alpha,
    phi_beta,
    sigma_gradient,
    sigma_norm,
    sigma_norm_of_length,
)

EPS = 0.1
CFG = OlfatiSaberConfig()


def _sn(r: float, eps: float = EPS) -> float:
    """||z||_sigma of a vector of length r, written out (OS (8))."""
    return (math.sqrt(1.0 + eps * r * r) - 1.0) / eps


def _s1(z: float) -> float:
    return z / math.sqrt(1.0 + z * z)


# ---------------------------------------------------------------- Olfati-Saber's functions


def test_sigma_norm_hand_values():
    # ||(3, 4)||_sigma = (sqrt(1 + 0.1 * 25) - 1) / 0.1 = (sqrt(3.5) - 1) * 10
    assert sigma_norm(np.array([3.0, 4.0]), EPS) == pytest.approx((math.sqrt(3.5) - 1.0) * 10.0, rel=1e-14)
    assert sigma_norm(np.zeros(2), EPS) == 0.0
    # d_alpha = ||7||_sigma = (sqrt(5.9) - 1) * 10, r_alpha = ||8.4||_sigma = (sqrt(8.056) - 1) * 10,
    # d_b = ||6||_sigma = (sqrt(4.6) - 1) * 10 -- plain eps (not eps^2) under the root
    assert CFG.d_alpha == pytest.approx((math.sqrt(5.9) - 1.0) * 10.0, rel=1e-14)
    assert CFG.r_alpha == pytest.approx((math.sqrt(8.056) - 1.0) * 10.0, rel=1e-14)
    assert CFG.d_b == pytest.approx((math.sqrt(4.6) - 1.0) * 10.0, rel=1e-14)
    assert CFG.d_alpha == pytest.approx(14.28992, abs=1e-5)
    # the gradient: z / sqrt(1 + eps |z|^2) = (3, 4) / sqrt(3.5)
    np.testing.assert_allclose(sigma_gradient(np.array([3.0, 4.0]), EPS), np.array([3.0, 4.0]) / math.sqrt(3.5))
    # it is the gradient of the sigma-norm (central differences)
    z, h = np.array([2.3, -1.7]), 1e-6
    num = [(sigma_norm(z + h * e, EPS) - sigma_norm(z - h * e, EPS)) / (2 * h) for e in np.eye(2)]
    np.testing.assert_allclose(sigma_gradient(z, EPS), num, rtol=1e-8)
    np.testing.assert_allclose(sigma_norm_of_length(5.0, EPS), sigma_norm(np.array([3.0, 4.0]), EPS))


def test_bump_hand_values():
    # rho_h: 1 on [0, h), (1 + cos(pi (z - h) / (1 - h))) / 2 on [h, 1], 0 beyond
    z = np.array([0.0, 0.1, 0.2, 0.6, 1.0, 1.5])
    np.testing.assert_allclose(bump(z, 0.2), [1.0, 1.0, 1.0, 0.5, 0.0, 0.0], atol=1e-15)
    assert bump(0.95, 0.9) == pytest.approx(0.5)
    assert bump(0.4, 0.2) == pytest.approx(0.5 * (1.0 + math.cos(math.pi * 0.25)))


def test_action_function_zero_at_origin():
    # c = |a - b| / sqrt(4ab) = 1/sqrt(24) makes sigma_1(c) = 1/5 and phi(0) = (5/5 - 1)/2 = 0 (OS (15))
    assert action_function(0.0, 2.0, 3.0) == pytest.approx(0.0, abs=1e-15)
    assert action_function(1e6, 2.0, 3.0) == pytest.approx(2.0, rel=1e-6)  # -> a (attraction)
    assert action_function(-1e6, 2.0, 3.0) == pytest.approx(-3.0, rel=1e-6)  # -> -b (repulsion)


def test_phi_alpha_hand_values():
    r_a, d_a, c = CFG.r_alpha, CFG.d_alpha, 1.0 / math.sqrt(24.0)
    f = lambda z: phi_alpha(z, r_a, d_a, 0.2, 2.0, 3.0)  # noqa: E731
    assert f(d_a) == pytest.approx(0.0, abs=1e-14)  # equilibrium at |q_ij| = d
    assert f(r_a) == 0.0 and f(1.1 * r_a) == 0.0  # cut off at r_alpha
    # z = 0: rho = 1, phi(-d_alpha) = (5 sigma_1(c - d_alpha) - 1) / 2
    assert f(0.0) == pytest.approx(0.5 * (5.0 * _s1(c - d_a) - 1.0), rel=1e-13)
    assert f(0.0) == pytest.approx(-2.9937, abs=1e-4)
    # z = 0.6 r_alpha: rho_0.2(0.6) = 1/2
    z = 0.6 * r_a
    assert f(z) == pytest.approx(0.5 * 0.5 * (5.0 * _s1(z - d_a + c) - 1.0), rel=1e-13)
    assert f(z) == pytest.approx(-1.43801, abs=1e-5)


def test_phi_beta_hand_values():
    d_b = CFG.d_b
    f = lambda z: phi_beta(z, d_b, 0.9)  # noqa: E731
    assert f(0.0) == pytest.approx(_s1(-d_b) - 1.0, rel=1e-14)
    assert f(0.0) == pytest.approx(-1.99621, abs=1e-5)
    assert f(0.95 * d_b) == pytest.approx(0.5 * (_s1(-0.05 * d_b) - 1.0), rel=1e-13)  # rho_0.9(0.95) = 1/2
    assert f(d_b) == 0.0 and f(2 * d_b) == 0.0  # no force beyond d_beta
    assert np.all(phi_beta(np.linspace(0, 2 * d_b, 101), d_b, 0.9) <= 0.0)  # repulsive only


def test_from_paper_matches_json():
    raw = json.loads(resources.files("policies").joinpath("data", "controller_configs.json").read_text())
    raw = raw["olfati_saber_obstacle"]
    cfg = OlfatiSaberConfig.from_paper()
    assert (cfg.c1_alpha, cfg.c2_alpha, cfg.c1_beta, cfg.c2_beta, cfg.c1_gamma, cfg.c2_gamma) == (
        raw["c1a"], raw["c2a"], raw["c1b"], raw["c2b"], raw["c1g"], raw["c2g"])
    assert cfg.c2_alpha == pytest.approx(2 * math.sqrt(0.6))
    assert (cfg.h_alpha, cfg.h_beta, cfg.epsilon_sigma, cfg.phi_a, cfg.phi_b) == (0.2, 0.9, 0.1, 2.0, 3.0)
    assert (cfg.d, cfg.d_beta, cfg.handle_length, cfg.saturate, cfg.u_max) == (7.0, 6.0, 0.5, True, (1.0, 1.0))
    assert (cfg.mass, cfg.inertia, cfg.dt) == (1.0, 0.25, 0.02)
    assert OlfatiSaber.from_paper().dt == 0.02
    # the defaults are the paper's values too
    default = OlfatiSaberConfig()
    for name in ("c1_alpha", "c2_alpha", "c1_beta", "c2_beta", "c1_gamma", "c2_gamma", "d", "d_beta",
                 "h_alpha", "h_beta", "epsilon_sigma", "handle_length", "dt"):
        assert getattr(default, name) == pytest.approx(getattr(cfg, name)), name
    with pytest.raises(ValueError):
        OlfatiSaberConfig(h_alpha=1.2)
    with pytest.raises(ValueError):
        OlfatiSaberConfig(beta_geometry="square")


# ---------------------------------------------------------------- feedback linearisation


def _f(x, u, M=1.0, Iz=0.25):
    """Continuous-time eq. 30: q' = v e, psi' = omega, v' = F/M, omega' = tau/I_z."""
    return np.array([x[3] * math.cos(x[2]), x[3] * math.sin(x[2]), x[4], u[0] / M, u[1] / Iz])


def _rk4(x, u, dt):
    k1 = _f(x, u)
    k2 = _f(x + dt / 2 * k1, u)
    k3 = _f(x + dt / 2 * k2, u)
    k4 = _f(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@pytest.mark.parametrize("seed", range(5))
def test_linearisation_gives_the_desired_handle_acceleration(seed):
    rng = np.random.default_rng(seed)
    L, dt = 0.5, 1e-4
    x = np.array([*rng.uniform(-10, 10, 2), rng.uniform(-np.pi, np.pi), rng.uniform(-2, 2), rng.uniform(-2, 2)])
    accel = rng.uniform(-3, 3, 2)
    u = linearising_input(x, accel, L, 1.0, 0.25)  # unclipped (F, tau)
    h0 = handle_point(x, L)
    h_plus, h_minus = handle_point(_rk4(x, u, dt), L), handle_point(_rk4(x, u, -dt), L)
    np.testing.assert_allclose((h_plus - 2 * h0 + h_minus) / dt**2, accel, atol=1e-5)  # h'' = u
    np.testing.assert_allclose((h_plus - h_minus) / (2 * dt), handle_velocity(x, L), atol=1e-7)  # h'


def test_linearising_input_is_batched_and_clipped_to_the_box():
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                dt=0.02, initial_states="paper")
    env.reset()
    policy = OlfatiSaber.from_paper()
    policy.reset(env)
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(-5, 5, (50, 2)), rng.uniform(-np.pi, np.pi, 50), rng.uniform(-2, 2, (50, 2))])
    accel = rng.uniform(-4, 4, (50, 2))
    raw = linearising_input(x, accel, 0.5, 1.0, 0.25)
    np.testing.assert_allclose(raw[7], linearising_input(x[7], accel[7], 0.5, 1.0, 0.25))
    u = policy.input_from_acceleration(x, accel)
    assert np.all(np.abs(u) <= 1.0)
    assert np.any(np.abs(raw) > 1.0)  # the box is active for some of them
    inside = np.abs(raw) <= 1.0
    np.testing.assert_array_equal(u[inside], raw[inside])
    np.testing.assert_array_equal(u[~inside], np.sign(raw[~inside]))


# ---------------------------------------------------------------- the policy against a per-agent loop


def _reference_input(obs, cfg: OlfatiSaberConfig, obstacles: np.ndarray) -> np.ndarray:
    """OS Algorithm 3 on handle points, agent by agent and neighbour by neighbour, in plain math."""
    L, eps = cfg.handle_length, cfg.epsilon_sigma
    r_a, d_a, d_b = _sn(cfg.r_c), _sn(cfg.d), _sn(cfg.d_beta)
    c = abs(cfg.phi_a - cfg.phi_b) / math.sqrt(4 * cfg.phi_a * cfg.phi_b)

    def rho(z, h):
        return 1.0 if z < h else (0.5 * (1 + math.cos(math.pi * (z - h) / (1 - h))) if z <= 1 else 0.0)

    def hp(x):
        return (np.array([x[0] + L * math.cos(x[2]), x[1] + L * math.sin(x[2])]),
                np.array([x[3] * math.cos(x[2]) - L * x[4] * math.sin(x[2]),
                          x[3] * math.sin(x[2]) + L * x[4] * math.cos(x[2])]))

    x = obs["state"]
    h, p = hp(x)
    u = np.zeros(2)
    for xj, m in zip(obs["neighbour_states"], obs["neighbour_mask"], strict=True):
        if not m:
            continue
        hj, pj = hp(xj)
        z = hj - h
        zs = _sn(float(np.linalg.norm(z)), eps)
        n_ij = z / math.sqrt(1 + eps * z @ z)
        phi = 0.5 * ((cfg.phi_a + cfg.phi_b) * _s1(zs - d_a + c) + (cfg.phi_a - cfg.phi_b))
        a_ij = rho(zs / r_a, cfg.h_alpha)
        u += cfg.c1_alpha * a_ij * phi * n_ij + cfg.c2_alpha * a_ij * (pj - p)
    for b, m in zip(obs["beta_points"], obs["beta_mask"], strict=True):
        if not m:
            continue
        (ox, oy, r), = [o for o in obstacles if abs(math.hypot(b[0] - o[0], b[1] - o[1]) - o[2]) < 1e-9]
        y = np.array([ox, oy])
        mu = r / np.linalg.norm(h - y)
        hat_q = mu * h + (1 - mu) * y  # the handle's beta-agent on the circle
        z = hat_q - h
        zs = _sn(float(np.linalg.norm(z)), eps)
        u += cfg.c1_beta * rho(zs / d_b, cfg.h_beta) * (_s1(zs - d_b) - 1) * z / math.sqrt(1 + eps * z @ z)
    e = h - obs["target"]
    u += -cfg.c1_gamma * e / math.sqrt(1 + e @ e) - cfg.c2_gamma * p
    force = cfg.mass * (math.cos(x[2]) * u[0] + math.sin(x[2]) * u[1] + L * x[4] ** 2)
    torque = cfg.inertia * (-math.sin(x[2]) * u[0] + math.cos(x[2]) * u[1] - x[3] * x[4]) / L
    return np.clip([force, torque], -1.0, 1.0)


def test_vectorised_act_matches_a_per_agent_loop():
    rng = np.random.default_rng(7)
    n = 12
    # robots among the obstacles around (35, 35) and (30, 60) so that beta-agents are active
    q = np.column_stack([rng.uniform(22, 48, n), rng.uniform(28, 62, n)])
    x0 = np.column_stack([q, rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n), rng.uniform(-0.5, 0.5, n)])
    env = flockenv.parallel_env(scenario="obstacles", n_agents=n, obs_mode="local", dtype="float64",
                                dt=0.02, initial_states=x0)
    observations, _ = env.reset()
    policy = OlfatiSaber.from_paper(startup="algorithm")  # neighbours at this first step
    policy.reset(env)
    actions = policy.act(observations)
    assert sum(int(o["beta_mask"].sum()) for o in observations.values()) >= n // 2
    assert np.abs(policy.last_terms["beta"]).max() > 0.1
    cfg = OlfatiSaberConfig.from_paper()
    for agent, obs in observations.items():
        np.testing.assert_allclose(actions[agent], _reference_input(obs, cfg, env.scenario.obstacle_array),
                                   rtol=1e-10, atol=1e-12, err_msg=agent)


def test_tangent_beta_geometry_is_close_to_the_circle_far_from_small_obstacles():
    n = 1
    x0 = np.array([[35.0, 44.0, 0.3, 0.5, 0.0]])  # 3 m above the boundary of obstacle (35, 35, 6)
    env = flockenv.parallel_env(scenario="obstacles", n_agents=n, obs_mode="local", dtype="float64",
                                dt=0.02, initial_states=x0)
    observations, _ = env.reset()
    terms = {}
    for geometry in ("circle", "tangent"):
        policy = OlfatiSaber.from_paper(beta_geometry=geometry)
        policy.reset(env)
        policy.act(observations)
        terms[geometry] = policy.last_terms["beta"][0]
    assert terms["circle"][1] > 0.5  # pushed away (upwards)
    assert terms["tangent"][0] == pytest.approx(0.0, abs=1e-12)  # along the normal at the observed point
    # the handle sits 0.15 m beside the normal: the circle tilts the force by ~0.05 rad, same magnitude
    np.testing.assert_allclose(terms["tangent"], terms["circle"], atol=0.15)
    assert np.linalg.norm(terms["tangent"]) == pytest.approx(np.linalg.norm(terms["circle"]), rel=0.01)


# ---------------------------------------------------------------- closed loops


def _run(env, policy, seed=None):
    observations, _ = env.reset(seed=seed)
    policy.reset(env)
    while env.agents:
        observations, *_ = env.step(policy.act(observations))
    return env.trajectory()


def test_double_integrator_perturbed_lattice_converges_to_an_alpha_lattice():
    # 7 agents at rest near a hexagonal alpha-lattice (centre + hexagon, spacing d), positions
    # perturbed uniformly by +-0.5 m, velocities by +-0.2 m/s (seeded). Measured: J_q ~ 1e-14 at 60 s
    # and ~1e-9 at 30 s for seeds 0-7, the graph stays connected.
    angles = np.arange(6) * np.pi / 3
    hexagon = np.vstack([[0.0, 0.0], 7.0 * np.column_stack([np.cos(angles), np.sin(angles)])])
    for seed in range(2):
        rng = np.random.default_rng(seed)
        x0 = np.column_stack([hexagon + rng.uniform(-0.5, 0.5, (7, 2)), rng.uniform(-0.2, 0.2, (7, 2))])
        env = flockenv.parallel_env(scenario="free_flocking", n_agents=7, obs_mode="local", dtype="float64", dt=0.02,
                                    dynamics="double_integrator", initial_states=x0, max_steps=1500)
        t, X, U = _run(env, OlfatiSaber.from_paper())
        J_q = metrics.lattice_irregularity_series(X, 7.0, 8.4)
        assert J_q[0] > 0.05
        assert J_q[-1] < 1e-6, J_q[-1]
        assert metrics.is_connected(X[-1], 8.4)
        assert np.all(np.abs(U) <= 1.0)


def test_double_integrator_random_box_forms_alpha_lattices():
    # Random states in a 12 m x 12 m box, at rest (seeded). Pure alpha-flocking (no gamma-agent) is
    # Olfati-Saber's Algorithm 1, which he shows leads *generically* to regular fragmentation: the
    # swarm splits, but every remaining edge converges to |q_ij| = d. Measured (seed 0): J_q = 1e-18
    # at 60 s and < 1e-9 at 40 s; with these gains even the perturbed lattice above fragments once the
    # perturbation is >= 1.5 m.
    env = flockenv.parallel_env(scenario="free_flocking", n_agents=7, obs_mode="local", dtype="float64", dt=0.02,
                                dynamics="double_integrator", initial_states="random", max_steps=2000,
                                init_low=(0.0, 0.0), init_high=(12.0, 12.0), init_speed=0.0)
    t, X, U = _run(env, OlfatiSaber.from_paper(), seed=0)
    J_q = metrics.lattice_irregularity_series(X, 7.0, 8.4)
    assert J_q[0] > 1.0
    assert np.isfinite(J_q[-1]) and J_q[-1] < 1e-6, J_q[-1]  # edges exist and all sit at d
    assert np.all(np.abs(metrics.edge_distances(X[-1], 8.4) - 7.0) < 1e-3)


def test_short_obstacle_run_is_finite_and_in_the_box():
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                dt=0.02, initial_states="paper",
                                max_steps=1000)  # 20 s
    t, X, U = _run(env, OlfatiSaber.from_paper())
    assert X.shape == (1001, 20, 5) and np.all(np.isfinite(X)) and np.all(np.isfinite(U))
    assert np.all(np.abs(U) <= 1.0)
    # the swarm has gathered into a lattice and moves towards (85, 85)
    assert metrics.lattice_irregularity(X[-1], 7.0, 8.4) < 0.2
    assert np.linalg.norm(X[-1, :, :2].mean(0) - 85.0) < np.linalg.norm(X[0, :, :2].mean(0) - 85.0) - 20.0


def test_requires_local_observations():
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="flat", dt=0.02)
    with pytest.raises(ValueError, match="obs_mode"):
        OlfatiSaber.from_paper().reset(env)


# ---------------------------------------------------------------- Table 1, non-predictive row


PAPER = {"d_a_final": 6.01, "min_d_a": 5.85, "min_d_o": 3.81, "t_o": 123.9}


@pytest.mark.parametrize("network", [None, "ideal", "delayed"])
def test_original_startup_has_no_neighbours_at_k0(network):
    """startup="original": the first input is the one without neighbours; from k = 1 on the neighbours act."""
    from policies.network import DelayedNetwork, IdealNetwork

    make_net = {None: lambda: None, "ideal": IdealNetwork, "delayed": lambda: DelayedNetwork(1)}[network]
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                dt=0.02, initial_states="paper")
    obs, _ = env.reset()
    original = OlfatiSaber.from_paper(network=make_net())
    assert original.config.startup == "original"
    alone = OlfatiSaber.from_paper(startup="algorithm", network=make_net())
    for policy in (original, alone):
        policy.reset(env)
    blind = {a: {**o, "neighbour_mask": np.zeros_like(o["neighbour_mask"])} for a, o in obs.items()}
    first = original.act(obs)
    expected = alone.act(blind)
    assert all(np.array_equal(first[a], expected[a]) for a in obs)
    assert np.any(original.last_terms["gamma"] != 0) and np.all(original.last_terms["alpha"] == 0)
    obs, *_ = env.step(first)
    original.act(obs)
    if network != "delayed":  # a one-step delay: the k = 0 messages arrive at k = 1
        assert np.any(original.last_terms["alpha"] != 0)
    with pytest.raises(ValueError, match="startup"):
        OlfatiSaberConfig(startup="never")


@pytest.mark.slow
def test_table1_non_predictive_row():
    """The full 300 s run from the paper's initial states with the original start-up (about 20 s).

    Measured: d_a_final 6.012, min_d_a 5.847 (t >= 5 s), min_d_o 3.807, t_o 123.86 s (paper 6.01 / 5.85 /
    3.81 / 123.9 s). With Algorithm 1's start-up (neighbours at k = 0) the same run gives 6.366 / 5.842 /
    3.876 / 168.58 s: the closed loop is sensitive after ~60 s (1e-5 m perturbations spread t_o over
    128-192 s), so the first control step decides the later rows.
    """
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                dt=0.02, initial_states="paper")
    t, X, U = _run(env, OlfatiSaber.from_paper())
    s = env.episode_summary()
    assert t[-1] == pytest.approx(300.0)
    assert s.transient_skip == 5.0
    assert s.d_a_final == pytest.approx(PAPER["d_a_final"], abs=0.05)
    assert s.min_d_a == pytest.approx(PAPER["min_d_a"], abs=0.05)
    assert s.min_d_o == pytest.approx(PAPER["min_d_o"], abs=0.05)
    assert s.t_o == pytest.approx(PAPER["t_o"], abs=1.0)
    assert s.J_q_final < 0.2
    assert np.linalg.norm(X[-1, :, :2].mean(0) - 85.0) < 1.0  # the lattice sits at the target
