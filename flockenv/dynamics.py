"""Agent dynamics: pure, batched functions of arrays shaped (..., n) and (..., m).

The environment (plant), the NLDMPF prediction model (eqs. 2, 5, 14.a) and the
batched env all call these classes, so plant and prediction model cannot drift apart.

Two models are shipped:

* :class:`Unicycle` -- the paper's nonholonomic wheeled robot, eq. 30, state
  ``[qx, qy, psi, v, omega]``, input ``[F, tau]``, forward Euler.
* :class:`DoubleIntegrator` -- the textbook flocking agent of Olfati-Saber (2006),
  state ``[qx, qy, vx, vy]``, input ``[ax, ay]``, forward Euler.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from flockenv import _kernels


class Dynamics(Protocol):
    """What a controller and the environment need from a model."""

    dt: float
    u_max: tuple[float, ...]

    @property
    def state_dim(self) -> int: ...

    @property
    def input_dim(self) -> int: ...

    @property
    def state_labels(self) -> tuple[str, ...]: ...

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Next state ``x_{k+1} = f(x_k, u_k)`` (eq. 1), batched over leading axes."""
        ...

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(df/dx, df/du)`` shaped (..., n, n) and (..., n, m)."""
        ...

    def position(self, x: np.ndarray) -> np.ndarray:
        """Position ``q`` (..., 2)."""
        ...

    def velocity(self, x: np.ndarray) -> np.ndarray:
        """World-frame velocity ``p`` (..., 2)."""
        ...

    def heading(self, x: np.ndarray) -> np.ndarray:
        """Angle of the body frame (...,); 0 for agents without orientation."""
        ...

    def body_features(self, x: np.ndarray) -> np.ndarray:
        """Egocentric own-state features for observations (..., 2)."""
        ...

    def curvature(self, x: np.ndarray, u: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """sum_a lam_a d^2 f_a / dx^2 (..., n, n): the dynamics' share of a Lagrangian Hessian.

        (Both shipped models are linear in u, so the u-blocks of the Hessian vanish.)
        """
        ...


@dataclass(frozen=True)
class Unicycle:
    """Nonholonomic wheeled robot of the paper, eq. 30, forward Euler.

    ``x = [qx, qy, psi, v, omega]``, ``u = [F, tau]``::

        q+     = q + T [cos(psi) v, sin(psi) v]
        psi+   = psi + T omega      (eq. 30 prints T*psi: a typo, see reference README)
        v+     = v + T F / M
        omega+ = omega + T tau / I_z
    """

    dt: float = 0.3
    """Sampling time T [s] (Sec. 4.1)."""
    mass: float = 1.0
    """Mass M [kg]."""
    inertia: float = 0.25
    """Inertia about the z-axis I_z [kg m^2]."""
    u_max: tuple[float, ...] = (1.0, 1.0)
    """Input bounds (F_max [N], tau_max [N m]) of eq. 16."""

    def __post_init__(self) -> None:
        _check_positive(dt=self.dt, mass=self.mass, inertia=self.inertia)
        if len(self.u_max) != 2 or min(self.u_max) <= 0:
            raise ValueError(f"u_max must be two positive bounds (F_max, tau_max), got {self.u_max}")

    state_dim = 5
    input_dim = 2
    state_labels = ("qx", "qy", "psi", "v", "omega")

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        out = np.empty(x.shape if x.shape[:-1] == u.shape[:-1] else np.broadcast_shapes(x.shape, u.shape[:-1] + (5,)))
        for c, value in enumerate(self.next_components(x, u)):  # eq. 30
            out[..., c] = value
        return out

    def next_components(self, x: Any, u: Any) -> tuple[Any, Any, Any, Any, Any]:
        """Eq. 30, forward Euler, written once for numpy arrays and torch tensors alike: the components
        (qx+, qy+, psi+, v+, omega+), each (...,), of the next state of ``x`` (..., 5) under ``u`` (..., 2), by
        indexing, arithmetic and the array library's own cos and sin only. :meth:`step` writes them into one
        numpy array; :func:`policies.learning.distillation.predicted_intrusion` stacks them as tensors."""
        cos, sin = _cos_sin(x)
        psi, v, omega = x[..., 2], x[..., 3], x[..., 4]
        dt = self.dt
        return (x[..., 0] + dt * cos(psi) * v, x[..., 1] + dt * sin(psi) * v, psi + dt * omega,
                v + dt * u[..., 0] / self.mass, omega + dt * u[..., 1] / self.inertia)

    def step_rows(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`step` of float rows ``x`` (M, 5), ``u`` (M, 2), compiled (the same values, bit for bit):
        the environment's step of a whole swarm."""
        return _kernels.unicycle_step(x, u, float(self.dt), float(self.mass), float(self.inertia))

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        batch = np.broadcast_shapes(x.shape[:-1], np.shape(u)[:-1])
        psi, v = x[..., 2], x[..., 3]
        c, s = np.cos(psi), np.sin(psi)
        A = np.broadcast_to(np.eye(5), batch + (5, 5)).copy()
        A[..., 0, 2] = -self.dt * s * v  # d qx+ / d psi
        A[..., 0, 3] = self.dt * c  # d qx+ / d v
        A[..., 1, 2] = self.dt * c * v
        A[..., 1, 3] = self.dt * s
        A[..., 2, 4] = self.dt
        B = np.zeros(batch + (5, 2))
        B[..., 3, 0] = self.dt / self.mass
        B[..., 4, 1] = self.dt / self.inertia
        return A, B

    def position(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 0:2]

    def velocity(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        out = np.empty(x.shape[:-1] + (2,))  # v [cos(psi), sin(psi)]
        np.cos(x[..., 2], out=out[..., 0])
        np.sin(x[..., 2], out=out[..., 1])
        out *= x[..., 3:4]
        return out

    def heading(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 2]

    def frame_rows(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``velocity(x)``, ``cos(heading(x))`` and ``sin(heading(x))`` of float rows ``x`` (M, 5), compiled (the
        same values, bit for bit): what the environment's flat observation needs of each robot's own state."""
        frame = _kernels.unicycle_frame(x)
        return frame[:, :2], frame[:, 2], frame[:, 3]

    def body_features(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 3:5]

    def curvature(self, x: np.ndarray, u: np.ndarray, lam: np.ndarray) -> np.ndarray:
        # second derivatives of eq. 30: only qx+ = qx + T cos(psi) v and qy+ = qy + T sin(psi) v are nonlinear
        x, lam = np.asarray(x, dtype=float), np.asarray(lam, dtype=float)
        psi, v = x[..., 2], x[..., 3]
        c, s = np.cos(psi), np.sin(psi)
        C = np.zeros(np.broadcast_shapes(x.shape, lam.shape) + (5,))
        C[..., 2, 2] = -self.dt * v * (lam[..., 0] * c + lam[..., 1] * s)
        C[..., 2, 3] = C[..., 3, 2] = self.dt * (lam[..., 1] * c - lam[..., 0] * s)
        return C


@dataclass(frozen=True)
class DoubleIntegrator:
    """Point mass ``x = [qx, qy, vx, vy]``, ``u = [ax, ay]``, forward Euler.

    ``q+ = q + T p``, ``p+ = p + T u`` (Olfati-Saber 2006, discretised).
    """

    dt: float = 0.3
    """Sampling time T [s]."""
    u_max: tuple[float, ...] = (1.0, 1.0)
    """Acceleration bounds per axis [m/s^2]."""

    def __post_init__(self) -> None:
        _check_positive(dt=self.dt)
        if len(self.u_max) != 2 or min(self.u_max) <= 0:
            raise ValueError(f"u_max must be two positive bounds, got {self.u_max}")

    state_dim = 4
    input_dim = 2
    state_labels = ("qx", "qy", "vx", "vy")

    def step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (4,)))
        out[..., 0:2] = x[..., 0:2] + self.dt * x[..., 2:4]
        out[..., 2:4] = x[..., 2:4] + self.dt * u
        return out

    def step_rows(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """:meth:`step` of float rows ``x`` (M, 4), ``u`` (M, 2), compiled (the same values, bit for bit)."""
        return _kernels.double_integrator_step(x, u, float(self.dt))

    def jacobians(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        batch = np.broadcast_shapes(np.shape(x)[:-1], np.shape(u)[:-1])
        A = np.broadcast_to(np.eye(4), batch + (4, 4)).copy()
        A[..., 0, 2] = A[..., 1, 3] = self.dt
        B = np.zeros(batch + (4, 2))
        B[..., 2, 0] = B[..., 3, 1] = self.dt
        return A, B

    def position(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 0:2]

    def velocity(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 2:4]

    def heading(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(np.shape(x)[:-1])

    def body_features(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., 2:4]

    def curvature(self, x: np.ndarray, u: np.ndarray, lam: np.ndarray) -> np.ndarray:
        x, lam = np.asarray(x, dtype=float), np.asarray(lam, dtype=float)
        return np.zeros(np.broadcast_shapes(x.shape, lam.shape) + (4,))  # linear dynamics


def rollout(model: Dynamics, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Simulate eq. 2: states ``x_1..x_H`` (..., H, n) from ``x0`` (..., n) and ``U`` (..., H, m)."""
    X = np.empty(U.shape[:-1] + (model.state_dim,))
    x = np.asarray(x0, dtype=float)
    for ell in range(U.shape[-2]):
        x = model.step(x, U[..., ell, :])
        X[..., ell, :] = x
    return X


def make_dynamics(name: str, dt: float, mass: float = 1.0, inertia: float = 0.25,
                  u_max: tuple[float, ...] = (1.0, 1.0)) -> Dynamics:
    """Model by name: ``"unicycle"`` (eq. 30) or ``"double_integrator"``."""
    if name == "unicycle":
        return Unicycle(dt=dt, mass=mass, inertia=inertia, u_max=tuple(u_max))
    if name == "double_integrator":
        return DoubleIntegrator(dt=dt, u_max=tuple(u_max))
    raise ValueError(f"unknown dynamics {name!r}; choose 'unicycle' or 'double_integrator'")


def dynamics_name(model: Dynamics) -> str:
    """The :func:`make_dynamics` name of a model ("unicycle", "double_integrator"; else its class name)."""
    return {Unicycle: "unicycle", DoubleIntegrator: "double_integrator"}.get(type(model), type(model).__name__)


def _cos_sin(x: Any) -> tuple[Callable[[Any], Any], Callable[[Any], Any]]:
    """numpy's cos and sin for a numpy array, torch's for a torch tensor (torch, which flockenv does not need, is
    imported only when a tensor came, so it is loaded already)."""
    if isinstance(x, np.ndarray):
        return np.cos, np.sin
    import torch

    return torch.cos, torch.sin


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name} must be a positive finite number, got {value}")
