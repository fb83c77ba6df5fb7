"""Olfati-Saber (2006) flocking with alpha-, beta- and gamma-agents: the baseline of Sec. 4.2.

The non-predictive row of Table 1 is Olfati-Saber's Algorithm 3 (flocking with obstacle
avoidance and a static gamma-agent) applied to the *handle point*
``h = q + L_h [cos psi, sin psi]`` of each robot of eq. 30. The handle point of a
unicycle is feedback-linearisable (Lawton et al. 2003): its acceleration is an affine
function of (F, tau) with an invertible decoupling matrix, so the flocking input u_i,
a desired handle acceleration, is mapped to (F, tau) and then clipped to the input box
(paper Sec. 4.2, "saturation is added after feedback linearization").

Equation numbers "OS (n)" refer to R. Olfati-Saber, "Flocking for multi-agent dynamic
systems: algorithms and theory", IEEE TAC 51(3), 2006 (sigma-norm (8), its gradient (9),
bump (10), adjacency (11), action function (15)); the beta-agent construction (Lemma 3),
phi_beta, b_ik and the three-term protocol are cited as "OS Lemma 3" and "OS Algorithm 3".
"eq. n" refers to the paper (Hastedt and Werner, "Nonlinear Distributed Model Predictive
Flocking with Obstacle Avoidance") and "README" to the facts about the original runs
(reference data README, section "Olfati-Saber baseline").

Per agent i, with handle positions h and handle velocities p = dh/dt (README: all
alpha, beta and gamma terms act on handle points; the neighbour set N_i is the env's,
centre distance < r_c)::

    u_i = c1_alpha sum_{j in N_i} phi_alpha(||h_j - h_i||_sigma) n_ij          (OS Alg. 3, gradient term)
        + c2_alpha sum_{j in N_i} a_ij(h) (p_j - p_i)                           (consensus term)
        + c1_beta  sum_{k in N_i^beta} phi_beta(||hb_ik - h_i||_sigma) nb_ik    (obstacle repulsion)
        + c2_beta  sum_{k in N_i^beta} b_ik(h) (pb_ik - p_i)                    (c2_beta = 0 here)
        - c1_gamma (h_i - q_r) / sqrt(1 + |h_i - q_r|^2) - c2_gamma (p_i - 0)   (navigational feedback)

Only the agent's local observation is read (own state, neighbour states, beta-points of
the detected obstacles, target). One boundary point does not determine an obstacle's
curvature, so the exact sphere beta-agent of the handle point (OS Lemma 3) needs the
obstacle's centre and radius: with ``beta_geometry="circle"`` (default) they are taken
from the scenario's static obstacle map, identified by the observed beta-point; with
``"tangent"`` only the observation is used and the obstacle is replaced by its tangent
line at the observed beta-point (OS's hyperplane beta-agent).

Reproduction (300 s, paper initial states, dt = 0.02 s, forward-Euler plant): min d_a
(t >= 5 s) 5.842 (paper 5.85), min d_o 3.876 from the centres (paper 3.81; 3.805 from the
handle points), d_a_final 6.37 (6.01), t_o 168.6 s (123.9 s). The last two are decided after
~60 s, where the closed loop is chaotic: 1e-5 m changes of the initial positions spread t_o
over 128-192 s and d_a_final over 5.82-6.68 while leaving min d_a and min d_o unchanged
(tests/policies/test_olfati_saber.py::test_table1_non_predictive_row).
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, fields
from importlib import resources
from typing import Any

import numpy as np

from flockenv.geometry import beta_agents
from flockenv.validation import boolean, optional_real, real, reals
from policies.base import FlockingPolicy, check_startup, neighbours_known
from policies.network import Message, Network

BETA_GEOMETRIES = ("circle", "tangent")

# keys of controller_configs.json["olfati_saber_obstacle"] -> OlfatiSaberConfig fields
_PAPER_KEYS = {
    "d": "d", "do": "d_beta", "u_max": "u_max", "mass": "mass", "inertia": "inertia",
    "handleLength": "handle_length", "isSaturated": "saturate", "ha": "h_alpha", "hb": "h_beta",
    "epsilon_sigma": "epsilon_sigma", "c1a": "c1_alpha", "c2a": "c2_alpha", "c1b": "c1_beta",
    "c2b": "c2_beta", "c1g": "c1_gamma", "c2g": "c2_gamma", "pot_a": "phi_a", "pot_b": "phi_b",
}
_PAPER_IGNORED = {"m"}  # input dimension (2), implied by the model


@dataclass(frozen=True)
class OlfatiSaberConfig:
    """Settings of the Olfati-Saber baseline; defaults are the paper's (Sec. 4.2, README)."""

    dt: float = 0.02
    """Sampling time T [s] the baseline runs at (README: 0.02 s, not NLDMPF's 0.3 s)."""
    epsilon_sigma: float = 0.1
    """sigma-norm parameter eps [1/m] of OS (8), eps (not eps^2) under the root (README)."""
    h_alpha: float = 0.2
    """Bump-function parameter h of OS (10) in the adjacency a_ij and in phi_alpha, in (0, 1)."""
    h_beta: float = 0.9
    """Bump-function parameter h of OS (10) in b_ik and in phi_beta, in (0, 1)."""
    phi_a: float = 2.0
    """Action function parameter a of OS (15), 0 < a <= b (JSON "pot_a")."""
    phi_b: float = 3.0
    """Action function parameter b of OS (15) (JSON "pot_b")."""
    c1_alpha: float = 0.6
    """Gain of the alpha gradient term, OS Algorithm 3."""
    c2_alpha: float = 2.0 * np.sqrt(0.6)
    """Gain of the alpha consensus (velocity) term, OS Algorithm 3 (2 sqrt(c1_alpha))."""
    c1_beta: float = 0.55
    """Gain of the beta (obstacle) gradient term, OS Algorithm 3."""
    c2_beta: float = 0.0
    """Gain of the beta velocity term, OS Algorithm 3 (0 in the paper's run)."""
    c1_gamma: float = 0.32
    """Gain of the gamma position term -c1 sigma_1(h - q_r) (sigma-gradient with eps = 1, README)."""
    c2_gamma: float = 0.17
    """Gain of the gamma velocity term -c2 (p - p_r), p_r = 0 (README)."""
    d: float = 7.0
    """Desired inter-agent distance d [m] (alpha-lattice, OS (5); paper Sec. 4.1); d_alpha = ||d||_sigma."""
    r_c: float = 8.4
    """Interaction range r [m] of OS (11); r_alpha = ||r_c||_sigma (paper Sec. 4.1)."""
    d_beta: float = 6.0
    """Desired obstacle distance d' [m] (JSON "do"; paper Sec. 4.2); d_b = ||d_beta||_sigma in phi_beta."""
    handle_length: float = 0.5
    """Handle-point offset L_h [m] ahead of the centre of mass (paper Sec. 4.2, Fig. 1)."""
    saturate: bool = True
    """Clip (F, tau) to the box |u| <= u_max after the linearisation (README; JSON "isSaturated")."""
    u_max: tuple[float, float] | None = None
    """Box bounds (F_max [N], tau_max [N m]) (or accelerations [m/s^2]); None = the env model's."""
    mass: float | None = None
    """Mass M [kg] used by the linearisation; None = the env model's (eq. 30; paper 1)."""
    inertia: float | None = None
    """Inertia I_z [kg m^2] used by the linearisation; None = the env model's (eq. 30; paper 0.25)."""
    beta_geometry: str = "circle"
    """How the beta-agent of the handle point is built from the observed beta-point:
    "circle" = exact projection onto the obstacle circle (OS Lemma 3, sphere; centre and
    radius from the scenario's obstacle map), "tangent" = projection onto the tangent line
    at the observed point (OS Lemma 3, hyperplane; observation only)."""
    startup: str = "algorithm"
    """First control step: "algorithm" (neighbours known at k = 0) or "original" (no neighbours at
    k = 0, as the authors' simulation ran; :data:`policies.base.STARTUPS`)."""

    def __post_init__(self) -> None:
        check_startup(self.startup)
        positive = ("dt", "epsilon_sigma", "phi_a", "phi_b", "d", "r_c", "d_beta", "handle_length")
        checked: dict[str, Any] = {}
        for name in positive:
            checked[name] = real(name, getattr(self, name), positive=True)
        for name in ("h_alpha", "h_beta"):
            checked[name] = real(name, getattr(self, name), low=0.0, high=1.0, open_low=True, open_high=True)
        for name in ("c1_alpha", "c2_alpha", "c1_beta", "c2_beta", "c1_gamma", "c2_gamma"):
            checked[name] = real(name, getattr(self, name), nonnegative=True)
        checked["saturate"] = boolean("saturate", self.saturate)
        if self.u_max is not None:
            checked["u_max"] = reals("u_max", self.u_max, 2, positive=True)
        for name in ("mass", "inertia"):
            checked[name] = optional_real(name, getattr(self, name), positive=True)
        for name, value in checked.items():  # floats, a tuple (an int such as 10**30 is no numpy number)
            object.__setattr__(self, name, value)
        if self.phi_a > self.phi_b:
            raise ValueError(f"phi_a must not exceed phi_b (OS (15) needs 0 < a <= b), got phi_a={self.phi_a}, "
                             f"phi_b={self.phi_b}")
        if self.d >= self.r_c:
            raise ValueError(f"d={self.d} must be smaller than r_c={self.r_c}")
        if self.beta_geometry not in BETA_GEOMETRIES:
            raise ValueError(f"beta_geometry must be one of {BETA_GEOMETRIES}, got {self.beta_geometry!r}")

    # derived values (sigma-norms of the distances, OS (8))
    @property
    def r_alpha(self) -> float:
        """r_alpha = ||r_c||_sigma, OS (11)."""
        return float(sigma_norm_of_length(self.r_c, self.epsilon_sigma))

    @property
    def d_alpha(self) -> float:
        """d_alpha = ||d||_sigma, OS (15)."""
        return float(sigma_norm_of_length(self.d, self.epsilon_sigma))

    @property
    def d_b(self) -> float:
        """d_beta in the sigma-norm, ||d_beta||_sigma, in phi_beta and b_ik (OS Algorithm 3)."""
        return float(sigma_norm_of_length(self.d_beta, self.epsilon_sigma))

    @classmethod
    def from_paper(cls, **overrides: Any) -> OlfatiSaberConfig:
        """The original run's settings: ``policies/data/controller_configs.json["olfati_saber_obstacle"]``,
        with the original simulation's start-up (no neighbours at k = 0, ``startup="original"``), a
        departure from the controller as printed that the paper's Table 1 row comes from."""
        text = resources.files("policies").joinpath("data", "controller_configs.json").read_text()
        raw = json.loads(text)["olfati_saber_obstacle"]
        unknown = sorted(set(raw) - set(_PAPER_KEYS) - _PAPER_IGNORED)
        if unknown:
            raise KeyError(f"unmapped key(s) {unknown} in controller_configs.json['olfati_saber_obstacle']")
        values: dict[str, Any] = {}
        for key, name in _PAPER_KEYS.items():
            if key in raw:
                values[name] = raw[key]
        values["u_max"] = tuple(float(u) for u in values["u_max"])
        values["saturate"] = bool(values["saturate"])
        for name in values:
            if name not in ("u_max", "saturate"):
                values[name] = float(values[name])
        values["startup"] = "original"  # the paper's numbers come from the original start-up (STARTUPS)
        values.update(overrides)
        names = {f.name for f in fields(cls)}
        bad = sorted(set(values) - names)
        if bad:
            raise TypeError(f"unknown OlfatiSaberConfig field(s) {bad}")
        return cls(**values)


# ---------------------------------------------------------------- Olfati-Saber's functions


def sigma_norm(z: np.ndarray, epsilon: float) -> np.ndarray:
    """||z||_sigma = (sqrt(1 + eps |z|^2) - 1) / eps over the last axis, OS (8)."""
    z = np.asarray(z, dtype=float)
    return (np.sqrt(1.0 + epsilon * np.sum(z * z, axis=-1)) - 1.0) / epsilon


def sigma_norm_of_length(r: float | np.ndarray, epsilon: float) -> np.ndarray:
    """||z||_sigma of a vector of length r, OS (8)."""
    r = np.asarray(r, dtype=float)
    return (np.sqrt(1.0 + epsilon * r * r) - 1.0) / epsilon


def sigma_gradient(z: np.ndarray, epsilon: float) -> np.ndarray:
    """sigma_eps(z) = z / sqrt(1 + eps |z|^2) = grad ||z||_sigma, OS (9); n_ij = sigma_eps(q_j - q_i)."""
    z = np.asarray(z, dtype=float)
    return z / np.sqrt(1.0 + epsilon * np.sum(z * z, axis=-1, keepdims=True))


def bump(z: np.ndarray, h: float) -> np.ndarray:
    """rho_h(z), OS (10): 1 on [0, h), (1 + cos(pi (z - h) / (1 - h))) / 2 on [h, 1], 0 otherwise."""
    z = np.asarray(z, dtype=float)
    mid = 0.5 * (1.0 + np.cos(np.pi * (z - h) / (1.0 - h)))
    return np.where(z < h, np.where(z >= 0.0, 1.0, 0.0), np.where(z <= 1.0, mid, 0.0))


def sigma_1(z: np.ndarray) -> np.ndarray:
    """sigma_1(z) = z / sqrt(1 + z^2), the scalar sigmoid of OS (15)."""
    z = np.asarray(z, dtype=float)
    return z / np.sqrt(1.0 + z * z)


def action_function(z: np.ndarray, a: float, b: float) -> np.ndarray:
    """phi(z) = ((a + b) sigma_1(z + c) + (a - b)) / 2 with c = |a - b| / sqrt(4 a b), OS (15)."""
    c = abs(a - b) / np.sqrt(4.0 * a * b)
    return 0.5 * ((a + b) * sigma_1(np.asarray(z, dtype=float) + c) + (a - b))


def phi_alpha(z: np.ndarray, r_alpha: float, d_alpha: float, h: float, a: float, b: float) -> np.ndarray:
    """phi_alpha(z) = rho_h(z / r_alpha) phi(z - d_alpha), OS (15); z is a sigma-norm."""
    z = np.asarray(z, dtype=float)
    return bump(z / r_alpha, h) * action_function(z - d_alpha, a, b)


def phi_beta(z: np.ndarray, d_b: float, h: float) -> np.ndarray:
    """phi_beta(z) = rho_h(z / d_b) (sigma_1(z - d_b) - 1) <= 0 (repulsive only), OS Algorithm 3; z a sigma-norm."""
    z = np.asarray(z, dtype=float)
    return bump(z / d_b, h) * (sigma_1(z - d_b) - 1.0)


# ---------------------------------------------------------------- handle point (Lawton et al. 2003)


def handle_point(x: np.ndarray, length: float) -> np.ndarray:
    """h = q + L_h [cos psi, sin psi] of unicycle states x (..., 5) (paper Sec. 4.2, Fig. 1)."""
    x = np.asarray(x, dtype=float)
    psi = x[..., 2]
    return x[..., 0:2] + length * np.stack([np.cos(psi), np.sin(psi)], axis=-1)


def handle_velocity(x: np.ndarray, length: float) -> np.ndarray:
    """dh/dt = v [cos psi, sin psi] + L_h omega [-sin psi, cos psi] (derivative of h under eq. 30, continuous time)."""
    x = np.asarray(x, dtype=float)
    psi, v, omega = x[..., 2], x[..., 3], x[..., 4]
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([v * c - length * omega * s, v * s + length * omega * c], axis=-1)


def linearising_input(x: np.ndarray, accel: np.ndarray, length: float, mass: float, inertia: float) -> np.ndarray:
    """(F, tau) that give the handle point the acceleration ``accel`` (Lawton et al. 2003), unclipped.

    With e = [cos psi, sin psi], n = [-sin psi, cos psi] and the dynamics of eq. 30 in
    continuous time (q' = v e, psi' = omega, v' = F/M, omega' = tau/I_z)::

        h''  = (F/M - L omega^2) e + (v omega + L tau/I_z) n
             = [[cos, -L sin], [sin, L cos]] [F/M, tau/I_z] + drift

    so, removing the drift and inverting the decoupling matrix (det = L > 0)::

        F   = M (e . u + L omega^2)
        tau = I_z (n . u - v omega) / L
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(accel, dtype=float)
    psi, v, omega = x[..., 2], x[..., 3], x[..., 4]
    c, s = np.cos(psi), np.sin(psi)
    force = mass * (c * u[..., 0] + s * u[..., 1] + length * omega**2)
    torque = inertia * (-s * u[..., 0] + c * u[..., 1] - v * omega) / length
    return np.stack([force, torque], axis=-1)


# ---------------------------------------------------------------- the policy


class OlfatiSaber(FlockingPolicy):
    """Olfati-Saber's Algorithm 3 on feedback-linearised handle points (paper Sec. 4.2).

    >>> import flockenv
    >>> env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dt=0.02, initial_states="paper",
    ...                             dtype="float64")
    >>> policy = OlfatiSaber.from_paper()
    >>> observations, _ = env.reset()
    >>> policy.reset(env)
    >>> actions = policy.act(observations)
    """

    obs_mode = "local"
    env_kwargs = {"dtype": "float64"}  # the reference runs' precision
    name = "olfati-saber"

    def __init__(self, config: OlfatiSaberConfig | None = None, network: Network | None = None,
                 seed: int = 0) -> None:
        super().__init__()
        self.config = config if config is not None else OlfatiSaberConfig()
        self.network = network
        """None: neighbour states are measured (the paper). A Network: they are received as messages,
        so lost packets are missing neighbours and delayed ones are stale states."""
        self.seed = int(seed)
        self.last_terms: dict[str, np.ndarray] = {}
        """The alpha, beta, gamma accelerations (N, 2) and the unclipped input of the last ``act``."""

    @classmethod
    def from_paper(cls, network: Network | None = None, seed: int = 0, **overrides: Any) -> OlfatiSaber:
        """The baseline with the original run's settings (see :meth:`OlfatiSaberConfig.from_paper`)."""
        return cls(OlfatiSaberConfig.from_paper(**overrides), network, seed)

    @property
    def dt(self) -> float:
        return self.config.dt

    def reset(self, env: Any) -> None:
        super().reset(env)
        cfg, model, sc = self.config, self.model, self.scenario
        self._unicycle = model.state_dim == 5
        if not self._unicycle and model.state_dim != 4:
            raise ValueError(f"OlfatiSaber supports the unicycle (5 states) and the double integrator (4 states), "
                             f"got a model with {model.state_dim} states")
        self._mass = cfg.mass if cfg.mass is not None else float(getattr(model, "mass", 1.0))
        self._inertia = cfg.inertia if cfg.inertia is not None else float(getattr(model, "inertia", 1.0))
        self._u_max = np.asarray(cfg.u_max if cfg.u_max is not None else model.u_max, dtype=float)
        for name in ("d", "r_c", "d_beta"):
            if not np.isclose(getattr(sc, name), getattr(cfg, name)):
                warnings.warn(f"OlfatiSaber uses {name}={getattr(cfg, name)}, the scenario has "
                              f"{name}={getattr(sc, name)}", stacklevel=2)
        self._obstacles = sc.obstacle_array
        self._r_alpha, self._d_alpha, self._d_b = cfg.r_alpha, cfg.d_alpha, cfg.d_b
        self.last_terms = {}
        self.k = 0
        if self.network is not None:
            self.network.reset(sc.r_c, np.random.default_rng(self.seed))

    def _received_states(self, names: list[str], obs: dict[str, np.ndarray], x: np.ndarray, nb_x: np.ndarray,
                         nb_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Neighbour states as delivered by the network this step: lost ones are dropped, late ones stale."""
        messages = [Message(self.index[a], self.k, x[r].copy()) for r, a in enumerate(names)]
        inboxes = self.network.exchange(messages, x[:, :2], self.k)
        ids = np.asarray(obs["neighbour_ids"])
        nb_x, nb_mask = nb_x.copy(), nb_mask.copy()
        for r, c in zip(*np.nonzero(nb_mask), strict=True):
            msg = inboxes[r].get(int(ids[r, c]))
            if msg is None:
                nb_mask[r, c] = False
            else:
                nb_x[r, c] = msg.state
        return nb_x, nb_mask

    # -- the agents' "position" and "velocity": handle point or centre
    def _pos_vel(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._unicycle:
            L = self.config.handle_length
            return handle_point(x, L), handle_velocity(x, L)
        return x[..., 0:2], x[..., 2:4]

    def act_batch(self, observations: dict[str, np.ndarray], agents: list[str] | None = None) -> np.ndarray:
        """The saturated inputs (N, m) of the agents ``agents`` from their local observations as columns."""
        self._check_bound()
        obs = observations
        names = self._rows(agents, len(obs["state"]))
        x = np.asarray(obs["state"])  # (N, n)
        nb_x = np.asarray(obs["neighbour_states"])  # (N, K, n)
        nb_mask = np.asarray(obs["neighbour_mask"]).astype(bool)  # (N, K)
        beta_pts = np.asarray(obs["beta_points"])  # (N, K_o, 2)
        beta_mask = np.asarray(obs["beta_mask"]).astype(bool)  # (N, K_o)
        target = np.asarray(obs["target"])  # (N, 2)
        has_target = np.asarray(obs["target_mask"]).reshape(len(x), -1)[:, 0].astype(bool)
        if self.network is not None:
            nb_x, nb_mask = self._received_states(names, obs, x, nb_x, nb_mask)
        if not neighbours_known(self.config.startup, self.k):  # the original start-up: no messages yet
            nb_mask = np.zeros_like(nb_mask)
        self.k += 1
        accel = self.flocking_acceleration(x, nb_x, nb_mask, beta_pts, beta_mask, target, has_target)
        return self.input_from_acceleration(x, accel)

    def flocking_acceleration(self, x: np.ndarray, nb_x: np.ndarray, nb_mask: np.ndarray, beta_pts: np.ndarray,
                              beta_mask: np.ndarray, target: np.ndarray, has_target: np.ndarray) -> np.ndarray:
        """u_i of OS Algorithm 3 (alpha + beta + gamma) on handle points, shaped (N, 2)."""
        cfg = self.config
        eps = cfg.epsilon_sigma
        h, p = self._pos_vel(x)  # (N, 2)
        nb_h, nb_p = self._pos_vel(nb_x)  # (N, K, 2)

        # alpha-agents: neighbour set from the env (centre distance < r_c), terms on handles
        z = nb_h - h[:, None, :]
        z_sigma = sigma_norm(z, eps)
        grad = phi_alpha(z_sigma, self._r_alpha, self._d_alpha, cfg.h_alpha, cfg.phi_a, cfg.phi_b)[..., None] \
            * sigma_gradient(z, eps)  # phi_alpha(||q_j - q_i||_sigma) n_ij, OS Alg. 1/3
        adj = bump(z_sigma / self._r_alpha, cfg.h_alpha)  # a_ij, OS (11)
        cons = adj[..., None] * (nb_p - p[:, None, :])
        m = nb_mask[..., None]
        u_alpha = cfg.c1_alpha * np.where(m, grad, 0.0).sum(axis=1) + cfg.c2_alpha * np.where(m, cons, 0.0).sum(axis=1)

        # beta-agents on the detected obstacles (OS Lemma 3), repulsive only
        u_beta = np.zeros_like(h)
        if beta_pts.shape[1]:
            hat_q, hat_p = self._beta_agents(x, h, p, beta_pts, beta_mask)
            zb = hat_q - h[:, None, :]
            zb_sigma = sigma_norm(zb, eps)
            rep = phi_beta(zb_sigma, self._d_b, cfg.h_beta)[..., None] * sigma_gradient(zb, eps)
            b_ik = bump(zb_sigma / self._d_b, cfg.h_beta)  # b_ik = rho_h(||hat q - q||_sigma / d_b), OS Algorithm 3
            damp = b_ik[..., None] * (hat_p - p[:, None, :])
            mb = beta_mask[..., None]
            u_beta = cfg.c1_beta * np.where(mb, rep, 0.0).sum(axis=1) \
                + cfg.c2_beta * np.where(mb, damp, 0.0).sum(axis=1)

        # gamma-agent: static target q_r, p_r = 0 (README: sigma-gradient with eps = 1)
        e = h - target
        u_gamma = -cfg.c1_gamma * e / np.sqrt(1.0 + np.sum(e * e, axis=-1, keepdims=True)) - cfg.c2_gamma * p
        u_gamma = np.where(has_target[:, None], u_gamma, 0.0)

        self.last_terms = {"alpha": u_alpha, "beta": u_beta, "gamma": u_gamma}
        return u_alpha + u_beta + u_gamma

    def _beta_agents(self, x: np.ndarray, h: np.ndarray, p: np.ndarray, beta_pts: np.ndarray,
                     beta_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity (N, K_o, 2) of the beta-agents the handle points induce (OS Lemma 3)."""
        q = x[:, 0:2]
        if self.config.beta_geometry == "tangent":
            # hyperplane through the observed beta-point b with outward normal a = (q - b)/|q - b|:
            # hat q = P h + (I - P) b, hat p = P p, P = I - a a^T. (For the double integrator h = q,
            # so hat q = b is exact; only hat p lacks the factor mu.)
            rel = q[:, None, :] - beta_pts
            a = rel / np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-12)
            dh = h[:, None, :] - beta_pts
            hat_q = h[:, None, :] - np.sum(dh * a, axis=-1, keepdims=True) * a
            pp = p[:, None, :]
            hat_p = pp - np.sum(pp * a, axis=-1, keepdims=True) * a
            return hat_q, hat_p
        centre, radius = self._identify_obstacles(q, beta_pts, beta_mask)
        # sphere: mu = R/|h - y|, a = (h - y)/|h - y|, P = I - a a^T, hat q = mu h + (1 - mu) y, hat p = mu P p
        rel = h[:, None, :] - centre
        dist = np.maximum(np.linalg.norm(rel, axis=-1, keepdims=True), 1e-12)
        a = rel / dist
        mu = radius[..., None] / dist
        hat_q = mu * h[:, None, :] + (1.0 - mu) * centre
        pp = p[:, None, :]
        hat_p = mu * (pp - np.sum(pp * a, axis=-1, keepdims=True) * a)
        return hat_q, hat_p

    def _identify_obstacles(self, q: np.ndarray, beta_pts: np.ndarray,
                            beta_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre (N, K_o, 2) and radius (N, K_o) of the mapped obstacle each observed beta-point lies on."""
        obstacles = self._obstacles
        n, ko = beta_mask.shape
        if len(obstacles) == 0:
            if beta_mask.any():
                raise ValueError("beta-points observed but the scenario has no obstacle map; "
                                 "use beta_geometry='tangent'")
            return np.zeros((n, ko, 2)), np.ones((n, ko))
        own_points, _ = beta_agents(q, obstacles)  # (N, O, 2): the beta-point of q on each mapped obstacle
        gap = np.linalg.norm(beta_pts[:, :, None, :] - own_points[:, None, :, :], axis=-1)  # (N, K_o, O)
        which = np.argmin(gap, axis=-1)
        best = np.take_along_axis(gap, which[..., None], axis=-1)[..., 0]
        if np.any(beta_mask & (best > 1e-6 * (1.0 + np.abs(beta_pts).max()))):
            raise ValueError("an observed beta-point lies on no obstacle of the scenario's map; "
                             "use beta_geometry='tangent'")
        which = np.where(beta_mask, which, 0)
        return obstacles[which, :2], obstacles[which, 2]

    def input_from_acceleration(self, x: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """(F, tau) from the handle acceleration (linearisation, then saturation); accel itself for the DI."""
        cfg = self.config
        if self._unicycle:
            u = linearising_input(x, accel, cfg.handle_length, self._mass, self._inertia)
        else:
            u = np.asarray(accel, dtype=float)
        self.last_terms["unclipped"] = u
        if cfg.saturate:
            u = np.clip(u, -self._u_max, self._u_max)  # saturation after the linearisation (README)
        return u
