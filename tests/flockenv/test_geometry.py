"""sigma-map (eq. 8), beta-agents (eqs. 21-22), look-ahead (eq. 17), body frame: flockenv.geometry."""

import math

import numpy as np
import pytest

from flockenv.geometry import (
    beta_agents,
    lookahead_reference,
    rotate_to_body,
    sigma_map,
    sigma_map_gradient,
    sigma_map_scalar,
)


def test_sigma_map_hand_values():
    # eps = 10: sigma(z) = (sqrt(1 + 100 |z|^2) - 1) / 10
    #   z = (3, 4): (sqrt(2501) - 1) / 10 = (50.00999900019995 - 1) / 10 = 4.900999900019995
    #   |z| = 7:    (sqrt(4901) - 1) / 10 = (70.00714249274856 - 1) / 10 = 6.900714249274856
    # eps = 1, z = (3, 4): sqrt(26) - 1 = 4.0990195135927845
    assert sigma_map(np.array([3.0, 4.0]), 10.0) == pytest.approx(4.900999900019995, abs=1e-12)
    assert sigma_map(np.zeros(2), 10.0) == 0.0
    assert sigma_map_scalar(7.0, 10.0) == pytest.approx(6.900714249274856, abs=1e-12)
    assert sigma_map(np.array([3.0, 4.0]), 1.0) == pytest.approx(4.0990195135927845, abs=1e-12)
    # sigma_eps(|z|) is sigma_eps(z); it tends to the norm as eps grows
    assert sigma_map_scalar(5.0, 10.0) == pytest.approx(4.900999900019995, abs=1e-12)
    assert sigma_map(np.array([3.0, 4.0]), 1e6) == pytest.approx(5.0, abs=1e-5)


def test_sigma_map_batched():
    z = np.random.default_rng(0).normal(size=(4, 3, 2))
    out = sigma_map(z, 10.0)
    assert out.shape == (4, 3)
    np.testing.assert_allclose(out, sigma_map_scalar(np.linalg.norm(z, axis=-1), 10.0))


@pytest.mark.parametrize("eps", [0.1, 1.0, 10.0])
def test_sigma_map_gradient_matches_central_differences(eps):
    rng = np.random.default_rng(1)
    h = 1e-6
    for z in [rng.normal(size=2) * 3 for _ in range(5)] + [np.zeros(2)]:
        fd = np.array([(sigma_map(z + h * e, eps) - sigma_map(z - h * e, eps)) / (2 * h) for e in np.eye(2)])
        np.testing.assert_allclose(sigma_map_gradient(z, eps), fd, atol=1e-6)
    assert sigma_map_gradient(rng.normal(size=(5, 2)), eps).shape == (5, 2)


def test_beta_agents_projection():
    # agent (10, 0), obstacle centre (0, 0) r = 2: beta-agent (2, 0), centre-to-boundary 10 - 2 = 8
    # agent (3, 4), obstacle (0, 0) r = 1: beta-agent (0.6, 0.8), distance 5 - 1 = 4
    # agent (3, 4), obstacle (6, 8) r = 2.5: direction (-0.6, -0.8), beta-agent (4.5, 6), distance 5 - 2.5 = 2.5
    q = np.array([[10.0, 0.0], [3.0, 4.0]])
    obstacles = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [6.0, 8.0, 2.5]])
    points, dist = beta_agents(q, obstacles)
    assert points.shape == (2, 3, 2) and dist.shape == (2, 3)
    np.testing.assert_allclose(points[0, 0], [2.0, 0.0])
    np.testing.assert_allclose(points[1, 1], [0.6, 0.8])
    np.testing.assert_allclose(points[1, 2], [4.5, 6.0])
    np.testing.assert_allclose(dist, [[8.0, 9.0, math.hypot(4, 8) - 2.5], [3.0, 4.0, 2.5]])
    # inside an obstacle: negative distance, beta-agent still on the boundary
    p, dd = beta_agents(np.array([[0.5, 0.0]]), np.array([[0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(p[0, 0], [2.0, 0.0])
    assert dd[0, 0] == pytest.approx(-1.5)
    # at the centre: a finite boundary point
    p, dd = beta_agents(np.zeros((1, 2)), np.array([[0.0, 0.0, 2.0]]))
    assert np.all(np.isfinite(p)) and np.linalg.norm(p[0, 0]) == pytest.approx(2.0) and dd[0, 0] == -2.0


def test_beta_agents_random_points_lie_on_boundary_closest():
    rng = np.random.default_rng(3)
    q = rng.uniform(-20, 20, size=(30, 2))
    obstacles = np.array([[1.0, 2.0, 3.0], [-5.0, 4.0, 1.5]])
    points, dist = beta_agents(q, obstacles)
    for o, (cx, cy, r) in enumerate(obstacles):
        np.testing.assert_allclose(np.linalg.norm(points[:, o] - [cx, cy], axis=-1), r)
        np.testing.assert_allclose(np.linalg.norm(points[:, o] - q, axis=-1), np.abs(dist[:, o]), atol=1e-12)
        # closest boundary point: no other boundary sample is nearer
        angles = np.linspace(0, 2 * np.pi, 721)
        ring = np.column_stack([cx + r * np.cos(angles), cy + r * np.sin(angles)])
        closest = np.linalg.norm(q[:, None] - ring[None], axis=-1).min(axis=1)
        assert np.all(np.linalg.norm(points[:, o] - q, axis=-1) <= closest + 1e-12)


def test_lookahead_reference_eq_17():
    # far (|q_ir| = 5 > d_l = 2): q + 2 (3, 4) / 5 = (1.2, 1.6); near (|q_ir| = sqrt 2 <= 2): q^r itself;
    # exactly d_l away: q^r (the first case of eq. 17 is "<=")
    q = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [10.0, 10.0]])
    ref = lookahead_reference(q, np.array([3.0, 4.0]), 2.0)
    np.testing.assert_allclose(ref[0], [1.2, 1.6])
    np.testing.assert_allclose(ref[3], [10.0 - 2 * 7 / math.hypot(7, 6), 10.0 - 2 * 6 / math.hypot(7, 6)])
    np.testing.assert_array_equal(lookahead_reference(np.zeros((1, 2)), np.array([1.0, 1.0]), 2.0), [[1.0, 1.0]])
    np.testing.assert_array_equal(lookahead_reference(np.zeros((1, 2)), np.array([2.0, 0.0]), 2.0), [[2.0, 0.0]])
    np.testing.assert_array_equal(lookahead_reference(np.array([[3.0, 4.0]]), np.array([3.0, 4.0]), 2.0), [[3.0, 4.0]])
    rng = np.random.default_rng(4)
    qs = rng.uniform(-50, 50, size=(100, 2))
    ref = lookahead_reference(qs, np.array([85.0, 85.0]), 2.0)
    step = np.linalg.norm(ref - qs, axis=-1)
    assert np.all(step <= 2.0 + 1e-12)


def test_rotate_to_body():
    # heading pi/2: the world y axis is the body x axis
    np.testing.assert_allclose(rotate_to_body(np.array([0.0, 1.0]), math.pi / 2), [1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rotate_to_body(np.array([1.0, 0.0]), math.pi / 2), [0.0, -1.0], atol=1e-15)
    v = np.random.default_rng(5).normal(size=(6, 2))
    h = np.linspace(0, 3, 6)
    np.testing.assert_allclose(np.linalg.norm(rotate_to_body(v, h), axis=-1), np.linalg.norm(v, axis=-1))


def test_beta_agents_and_lookahead_match_their_formulas():
    q = np.random.default_rng(3).uniform(-19, 19, (30, 2))
    obstacles = np.array([[3.0, 1.0, 2.0], [-6.0, 4.0, 1.5]])
    points, dist = beta_agents(q, obstacles)
    for o, (cx, cy, r) in enumerate(obstacles):
        rel = q - [cx, cy]
        norm = np.linalg.norm(rel, axis=1)
        np.testing.assert_allclose(points[:, o], [cx, cy] + r * rel / norm[:, None], rtol=1e-14)
        np.testing.assert_allclose(dist[:, o], norm - r, rtol=1e-14)
    at_centre, _ = beta_agents(np.array([[3.0, 1.0]]), obstacles)
    np.testing.assert_allclose(at_centre[0, 0], [5.0, 1.0])  # the +x boundary point
    target = np.array([4.0, -2.0])
    ref, tdist = lookahead_reference(q, target, 10.0, return_distance=True)
    np.testing.assert_allclose(tdist, np.linalg.norm(target - q, axis=1), rtol=1e-14)
    near = tdist <= 10.0
    assert near.any() and (~near).any()
    np.testing.assert_array_equal(ref[near], np.broadcast_to(target, q.shape)[near])  # eq. 17
    np.testing.assert_allclose(np.linalg.norm(ref[~near] - q[~near], axis=1), 10.0)
