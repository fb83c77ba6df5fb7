"""Dynamics of eq. 30 (heading typo fixed: psi+ = psi + T omega) and the double integrator."""

import math

import numpy as np
import pytest

from flockenv.dynamics import DoubleIntegrator, Unicycle, make_dynamics, rollout


def central_jacobians(model, x, u, h=1e-6):
    """df/dx and df/du of one (x, u) by central finite differences."""
    n, m = len(x), len(u)
    A, B = np.zeros((n, n)), np.zeros((n, m))
    for k in range(n):
        e = np.zeros(n)
        e[k] = h
        A[:, k] = (model.step(x + e, u) - model.step(x - e, u)) / (2 * h)
    for k in range(m):
        e = np.zeros(m)
        e[k] = h
        B[:, k] = (model.step(x, u + e) - model.step(x, u - e)) / (2 * h)
    return A, B


def test_unicycle_step_by_hand():
    # T = 0.3, M = 1, I_z = 0.25; x = [1, 2, pi/3, 2, 0.5], u = [0.5, -0.25]:
    #   qx+    = 1 + 0.3 cos(pi/3) 2       = 1 + 0.3 * 0.5 * 2          = 1.3
    #   qy+    = 2 + 0.3 sin(pi/3) 2       = 2 + 0.6 * 0.8660254037844386 = 2.519615242270663
    #   psi+   = pi/3 + 0.3 * 0.5          = 1.0471975511965976 + 0.15   = 1.1971975511965976
    #            (eq. 30 as printed, psi + T psi, would give 1.3613568165555769)
    #   v+     = 2 + 0.3 * 0.5 / 1         = 2.15
    #   omega+ = 0.5 + 0.3 * (-0.25) / 0.25 = 0.5 - 0.3                  = 0.2
    model = Unicycle(dt=0.3, mass=1.0, inertia=0.25)
    x = np.array([1.0, 2.0, math.pi / 3, 2.0, 0.5])
    out = model.step(x, np.array([0.5, -0.25]))
    np.testing.assert_allclose(out, [1.3, 2.519615242270663, 1.1971975511965976, 2.15, 0.2], rtol=0, atol=1e-12)
    assert abs(out[2] - 1.3613568165555769) > 0.1


def test_unicycle_step_by_hand_at_rest_heading():
    # psi = 0, v = 1, omega = 0, u = [1, 1]: q+ = (0.3, 0), psi+ = 0, v+ = 1.3, omega+ = 0 + 0.3 / 0.25 = 1.2
    out = Unicycle().step(np.array([0.0, 0.0, 0.0, 1.0, 0.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(out, [0.3, 0.0, 0.0, 1.3, 1.2], rtol=0, atol=1e-12)


def test_unicycle_other_parameters():
    # T = 0.1, M = 2, I_z = 0.5; x = [0, 0, pi/2, 1, 2], u = [1, 1]:
    #   q+ = (0.1 cos(pi/2), 0.1 sin(pi/2)) = (~0, 0.1); psi+ = pi/2 + 0.1 * 2 = pi/2 + 0.2
    #   v+ = 1 + 0.1 / 2 = 1.05; omega+ = 2 + 0.1 / 0.5 = 2.2
    model = Unicycle(dt=0.1, mass=2.0, inertia=0.5)
    out = model.step(np.array([0.0, 0.0, math.pi / 2, 1.0, 2.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(out, [0.0, 0.1, math.pi / 2 + 0.2, 1.05, 2.2], rtol=0, atol=1e-12)


def test_double_integrator_step_by_hand():
    # T = 0.3; x = [1, 2, 3, -1], u = [0.5, -1]:
    #   q+ = (1 + 0.3 * 3, 2 + 0.3 * (-1)) = (1.9, 1.7); p+ = (3 + 0.15, -1 - 0.3) = (3.15, -1.3)
    out = DoubleIntegrator(dt=0.3).step(np.array([1.0, 2.0, 3.0, -1.0]), np.array([0.5, -1.0]))
    np.testing.assert_allclose(out, [1.9, 1.7, 3.15, -1.3], rtol=0, atol=1e-12)


@pytest.mark.parametrize("model", [Unicycle(dt=0.3), Unicycle(dt=0.1, mass=2.0, inertia=0.5), DoubleIntegrator(0.3)],
                         ids=["unicycle", "unicycle-params", "double-integrator"])
def test_jacobians_match_central_differences(model):
    rng = np.random.default_rng(0)
    for _ in range(5):
        x = rng.normal(size=model.state_dim) * 2
        u = rng.uniform(-1, 1, size=model.input_dim)
        A, B = model.jacobians(x, u)
        A_fd, B_fd = central_jacobians(model, x, u)
        np.testing.assert_allclose(A, A_fd, atol=1e-7)
        np.testing.assert_allclose(B, B_fd, atol=1e-7)


@pytest.mark.parametrize("model", [Unicycle(), DoubleIntegrator()], ids=["unicycle", "double-integrator"])
def test_batched_shapes_match_rowwise(model):
    rng = np.random.default_rng(1)
    n, m = model.state_dim, model.input_dim
    for batch in [(7,), (3, 7)]:  # (N, n) and (B, N, n)
        x = rng.normal(size=batch + (n,))
        u = rng.uniform(-1, 1, size=batch + (m,))
        out = model.step(x, u)
        A, B = model.jacobians(x, u)
        assert out.shape == batch + (n,)
        assert A.shape == batch + (n, n) and B.shape == batch + (n, m)
        flat_x, flat_u = x.reshape(-1, n), u.reshape(-1, m)
        for k in range(len(flat_x)):
            np.testing.assert_array_equal(out.reshape(-1, n)[k], model.step(flat_x[k], flat_u[k]))
            Ak, Bk = model.jacobians(flat_x[k], flat_u[k])
            np.testing.assert_array_equal(A.reshape(-1, n, n)[k], Ak)
            np.testing.assert_array_equal(B.reshape(-1, n, m)[k], Bk)


def test_step_broadcasts_one_state_over_inputs():
    out = Unicycle().step(np.zeros(5), np.ones((4, 2)))
    assert out.shape == (4, 5)
    np.testing.assert_allclose(out[:, 3], 0.3)


def test_rollout_repeats_step():
    model = Unicycle()
    rng = np.random.default_rng(2)
    x0 = rng.normal(size=(3, 5))
    U = rng.uniform(-1, 1, size=(3, 4, 2))
    X = rollout(model, x0, U)
    assert X.shape == (3, 4, 5)
    x = x0
    for ell in range(4):
        x = model.step(x, U[:, ell])
        np.testing.assert_array_equal(X[:, ell], x)


def test_accessors():
    x = np.array([[1.0, 2.0, math.pi / 2, 2.0, 0.3]])
    model = Unicycle()
    np.testing.assert_array_equal(model.position(x), [[1.0, 2.0]])
    np.testing.assert_allclose(model.velocity(x), [[0.0, 2.0]], atol=1e-15)
    np.testing.assert_array_equal(model.heading(x), [math.pi / 2])
    np.testing.assert_array_equal(model.body_features(x), [[2.0, 0.3]])
    di = DoubleIntegrator()
    xd = np.array([[1.0, 2.0, 3.0, 4.0]])
    np.testing.assert_array_equal(di.velocity(xd), [[3.0, 4.0]])
    np.testing.assert_array_equal(di.heading(xd), [0.0])


def test_make_dynamics_and_validation():
    assert isinstance(make_dynamics("unicycle", 0.3), Unicycle)
    assert isinstance(make_dynamics("double_integrator", 0.3), DoubleIntegrator)
    with pytest.raises(ValueError, match="bicycle"):
        make_dynamics("bicycle", 0.3)
    with pytest.raises(ValueError, match="dt"):
        Unicycle(dt=0.0)
    with pytest.raises(ValueError, match="inertia"):
        Unicycle(inertia=-1.0)
    with pytest.raises(ValueError, match="u_max"):
        Unicycle(u_max=(1.0, 0.0))


def test_unicycle_next_components_are_eq30_in_numpy_and_torch():
    torch = pytest.importorskip("torch")
    model = Unicycle(dt=0.3, mass=1.3, inertia=0.27)
    rng = np.random.default_rng(7)
    x, u = rng.normal(0.0, 3.0, (4, 6, 5)), rng.uniform(-1.0, 1.0, (4, 6, 2))
    want = model.step(x, u)
    np.testing.assert_array_equal(np.stack(model.next_components(x, u), axis=-1), want)  # step's own arithmetic
    rows = model.step_rows(x.reshape(-1, 5), u.reshape(-1, 2))  # the compiled twin, written apart
    np.testing.assert_array_equal(want, rows.reshape(x.shape))
    for dtype, tol in ((torch.float64, 1e-15), (torch.float32, 1e-6)):
        xt = torch.tensor(x, dtype=dtype, requires_grad=True)
        got = torch.stack(model.next_components(xt, torch.tensor(u, dtype=dtype)), dim=-1)
        assert got.dtype == dtype
        np.testing.assert_allclose(got.detach().numpy(), want, rtol=tol, atol=tol * 10)
        got[..., 0].sum().backward()  # d qx+ / d psi = -T sin(psi) v (the Jacobian's entry)
        np.testing.assert_allclose(xt.grad[..., 2].numpy(), model.jacobians(x, u)[0][..., 0, 2], rtol=tol, atol=tol)
