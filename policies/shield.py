"""A safety shield for any flocking policy: a discrete-time barrier certificate of the braking robot.

:class:`SafetyShield` wraps a :class:`~policies.base.FlockingPolicy` (a learned student, Olfati-Saber, NLDMPF, a
zero or random policy) and replaces each robot's input by the one closest to it that keeps a control barrier
function of every sensed neighbour and obstacle nonnegative, under the input bounds; :class:`ShieldedEnv` applies
the same filter to the actions proposed to a PettingZoo env (e.g. PPO trained inside the shield) and reports the
proposal and the correction in the infos; :class:`ShieldedVecEnv` does it to every swarm of a
:class:`~flockenv.vector.BatchedFlockingEnv` (SB3's ``VecEnv``, what ``train_rl --shield`` trains in). The
construction, its guarantee and what it does not cover are in ``docs/safety.md``; equation numbers "(S n)" are that
page's, "eq. 30" the paper's (the plant, forward Euler).

The barrier is built from a backup controller, maximal braking, whose every future position is bounded in closed
form (the braking-distance idea of Wang, Ames and Egerstedt, "Safety barrier certificates for collisions-free
multirobot systems", IEEE T-RO 33(3), 2017, Sec. IV; the backup set of Gurriet et al., "Towards a framework for
realizable safety critical control through active set invariance", ICCPS 2018), and enforced in sampled time by the
discrete-time exponential CBF condition h(x_{k+1}) >= (1 - gamma) h(x_k) (Agrawal and Sreenath, "Discrete control
barrier functions for safety-critical control of discrete systems with application to bipedal robot navigation",
RSS 2017). Per robot i with speed v_i, heading psi_i, braking deceleration a = braking F_max / M, step T:

* S(w) = T sum_{n >= 0} max(0, w - n T a): the path length of robot i from now on if it brakes maximally from
  speed w = |v| (S1); its centre never leaves the disc of radius S(|v_i|) about q_i, whatever it steers;
* h_ij = |q_i - q_j| - D - S(|v_i|) - S(|v_j|) (S4): two such discs D apart;
  h_io = n_io . (q_i - b_io) - D_o - S(|v_i|) for the sensed beta-point b_io (S4), n_io its outward normal;
* the centre's next position q_{i,k+1} = q_i + T v_i e(psi_i) does not depend on the input (eq. 30), and
  v_{i,k+1} = v_i + T F_i / M only on the force: h_{k+1} >= (1 - gamma) h_k for every barrier is a bound
  S(|v_{i,k+1}|) <= beta_i (S6) (a pair's condition split in equal shares between its two robots, Wang et al.'s
  decentralised split), i.e. |v_i + T F_i / M| <= S^{-1}(beta_i) (S2): two linear constraints on F_i per barrier;
* the QP min |u - u_nom|^2 over those constraints and the input box separates (S7): its exact solution clips F to
  an interval and tau to the box, in closed form, batched over robots;
* maximal braking satisfies every constraint whenever every barrier is nonnegative (the recursive feasibility of
  docs/safety.md); where a constraint cannot be met (a start outside the safe set) the relaxation is maximal
  braking (S8), the limit of a slack with an unbounded weight, counted in ``info`` and in ``stats()``.

The barrier is on the centres the collision count measures, not on a handle point: no offset margin is needed. A
robot reads only its own local observation (own state, neighbour states within r_c, beta-points within r_beta).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, NamedTuple

import numba
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from flockenv.dynamics import Unicycle, dynamics_name
from flockenv.geometry import beta_agents
from flockenv.metrics import SAFETY_RADIUS
from flockenv.neighbours import neighbour_pairs
from flockenv.settings import SwarmSettings
from flockenv.validation import real, reals
from policies.base import FlockingPolicy

_jit = numba.njit(cache=True, nogil=True)
FLAT_LAYOUT_KEYS = ("max_neighbours", "max_obstacles")
"""Env kwargs that fix a flat policy's observation layout; the shield's own (local) env keeps its defaults."""
POLICY_INFO_KEYS = ("shield_active", "shield_infeasible", "shield_correction_force")
"""The shield's entries of a robot's ``info`` (:attr:`SafetyShield.info`): whether it changed the input, whether the
barrier constraints could not be met (maximal braking instead, (S8)), and F_safe - F_proposed [N]."""
ENV_INFO_KEYS = ("shield_active", "shield_infeasible", "shield_proposed_force", "shield_proposed_torque",
                 "shield_correction_force", "shield_correction_torque")
"""What :class:`ShieldedEnv` adds to every agent's info (at reset too, zeros): the action proposed and the
correction the shield added to it (applied = proposed + correction), as numbers."""
_ZERO_INFO = {"shield_active": False, "shield_infeasible": False, "shield_proposed_force": 0.0,
              "shield_proposed_torque": 0.0, "shield_correction_force": 0.0, "shield_correction_torque": 0.0}
"""The :data:`ENV_INFO_KEYS` entries at a reset (nothing proposed, nothing changed)."""
PENALTY_INFO_KEY = "shield_penalty"
"""With a ``correction_penalty`` w > 0, each agent's info also holds the penalty subtracted from its reward this step,
w |applied - proposed|^2 (:class:`ShieldedEnv`, :class:`ShieldedVecEnv`)."""


@dataclass(frozen=True)
class ShieldConfig:
    """Settings of :class:`SafetyShield` (docs/safety.md)."""

    safety_distance: float = SAFETY_RADIUS
    """D [m]: the centre distance two robots keep, (S4); the collision radius of the metrics by default."""
    obstacle_clearance: float = 0.0
    """D_o [m]: the distance a centre keeps from an obstacle's boundary, (S4) (0: outside the obstacle)."""
    margin: float = 0.05
    """[m] added to D and D_o: what rounding (float32 observations) and the tolerance below may eat."""
    decay_rate: float = 2.0
    """lambda [1/s] of the class-K function: a barrier may shrink at most by the factor exp(-lambda T) per step,
    gamma = 1 - exp(-lambda T) in (S5) (the sampled exponential CBF dh/dt >= -lambda h); inf: gamma = 1. Any value
    keeps the guarantee; larger ones let robots approach the boundary faster and brake later and harder (2: chosen
    on validation starts, where it changed the student's inputs half as often as 1 and about as rarely as 4 or inf,
    docs/safety.md)."""
    braking: float = 1.0
    """Fraction of F_max the backup controller brakes with, a = braking F_max / M in (S1); below 1 leaves force in
    reserve (e.g. for actuator noise), at the price of longer stopping distances."""
    feasibility_tol: float = 1e-6
    """[m] by which a stopping-distance bound may fall short of the least reachable one before the step counts as
    infeasible (rounding of the two robots' equal shares); maximal braking is applied either way."""

    def __post_init__(self) -> None:
        checked = {
            "safety_distance": real("safety_distance", self.safety_distance, positive=True),
            "obstacle_clearance": real("obstacle_clearance", self.obstacle_clearance, nonnegative=True),
            "margin": real("margin", self.margin, nonnegative=True),
            "decay_rate": real("decay_rate", self.decay_rate, positive=True, finite=False),
            "braking": real("braking", self.braking, low=0.0, high=1.0, open_low=True),
            "feasibility_tol": real("feasibility_tol", self.feasibility_tol, nonnegative=True),
        }
        for name, value in checked.items():  # floats (frozen: set once, here)
            object.__setattr__(self, name, value)

    def gamma(self, dt: float) -> float:
        """gamma = 1 - exp(-lambda T) of (S5), in (0, 1]."""
        return 1.0 if math.isinf(self.decay_rate) else -math.expm1(-self.decay_rate * dt)


# ---------------------------------------------------------------- the braking backup, (S1)-(S2)


def stopping_distance(speed: np.ndarray, dt: float, decel: float) -> np.ndarray:
    """S(w) = T sum_{n>=0} max(0, w - n T a) = T N w - T^2 a N (N - 1) / 2, N = ceil(w / (T a)) (S1): the path
    length of a robot of eq. 30 from speed w >= 0 on when it brakes at a = ``decel`` [m/s^2] every step (the last
    step stops it exactly), the speed held over each step of T = ``dt`` [s] (forward Euler)."""
    w = np.maximum(np.asarray(speed, dtype=float), 0.0)
    n = np.ceil(w / (dt * decel))
    return dt * n * w - dt * dt * decel * n * (n - 1.0) / 2.0


def braking_speed(distance: np.ndarray, dt: float, decel: float) -> np.ndarray:
    """S^{-1}(s) (S2): the largest speed whose stopping distance (S1) is at most s (0 for s <= 0). S is piecewise
    linear, T^2 a N (N + 1) / 2 at w = N T a, so N = ceil((sqrt(1 + 8 s / (T^2 a)) - 1) / 2) and
    w = (s + T^2 a N (N - 1) / 2) / (T N)."""
    s = np.maximum(np.asarray(distance, dtype=float), 0.0)
    c = dt * dt * decel
    n = np.maximum(np.ceil((np.sqrt(1.0 + 8.0 * s / c) - 1.0) / 2.0), 1.0)
    return (s + c * n * (n - 1.0) / 2.0) / (dt * n)


def next_positions(x: np.ndarray, dt: float) -> np.ndarray:
    """q_{k+1} = q_k + T v_k [cos psi_k, sin psi_k] of states x (..., 5) (eq. 30, first two rows): the centre's next
    position, the same for every input of this step."""
    x = np.asarray(x, dtype=float)
    psi, v = x[..., 2], x[..., 3]
    return x[..., 0:2] + dt * v[..., None] * np.stack([np.cos(psi), np.sin(psi)], axis=-1)


# ---------------------------------------------------------------- the filter, (S4)-(S8)


class ShieldResult(NamedTuple):
    """What :func:`filter_inputs` gives for N robots."""

    u: np.ndarray
    """(N, 2) the safe inputs [F, tau]."""
    active: np.ndarray
    """(N,) bool: the input differs from the proposal clipped to the box."""
    infeasible: np.ndarray
    """(N,) bool: some bound (S6) fell short of what braking reaches by more than the tolerance: maximal braking."""
    barrier: np.ndarray
    """(N,) the smallest barrier value (S4) of each robot this step (pairs, obstacles, its reach) [m]."""
    speed_bound: np.ndarray
    """(N,) S^{-1}(beta_i) (S2): the largest |v_{k+1}| the constraints allow [m/s] (before braking wins)."""
    force_interval: np.ndarray
    """(N, 2) [F_lo, F_hi]: the forces the constraints and the box allow (F_lo > F_hi where infeasible)."""


@dataclass(frozen=True)
class ShieldModel:
    """The constants of the filter: the plant's step, mass and input box (eq. 30) and the sensing ranges."""

    dt: float
    """Sampling time T [s] of the plant (eq. 30, forward Euler)."""
    mass: float
    """Mass M [kg] (eq. 30)."""
    u_max: tuple[float, float]
    """Input bounds (F_max [N], tau_max [N m]) (eq. 16)."""
    r_c: float
    """Neighbour sensing range [m] (centre distance < r_c)."""
    r_beta: float
    """Obstacle sensing range [m] (distance to the boundary <= r_beta, eq. 21)."""

    def __post_init__(self) -> None:
        for name in ("dt", "mass", "r_c", "r_beta"):
            object.__setattr__(self, name, real(name, getattr(self, name), positive=True))
        object.__setattr__(self, "u_max", reals("u_max", self.u_max, 2, positive=True))

    @classmethod
    def of(cls, settings: SwarmSettings) -> ShieldModel:
        """The constants of an env's settings; ``ValueError`` unless its robots are unicycles (eq. 30)."""
        model = settings.model
        if not isinstance(model, Unicycle):
            raise ValueError(f"the safety shield is built for the unicycle of eq. 30, the env has "
                             f"dynamics={dynamics_name(model)!r}")
        sc = settings.scenario
        return cls(float(model.dt), float(model.mass), (float(model.u_max[0]), float(model.u_max[1])),
                   float(sc.r_c), float(sc.r_beta))

    def reach(self, config: ShieldConfig) -> float:
        """R = min((r_c - D) / 2, r_beta - D_o) (S6): the bound on T |v_k| + S(|v_{k+1}|) that keeps every robot and
        obstacle out of sensing range safe until it is sensed; ``ValueError`` if the ranges leave none."""
        D, D_o = config.safety_distance + config.margin, config.obstacle_clearance + config.margin
        reach = min((self.r_c - D) / 2.0, self.r_beta - D_o)
        if not reach > 0:
            raise ValueError(f"the sensing ranges r_c={self.r_c}, r_beta={self.r_beta} leave no room for the safety "
                             f"distance {D} m and obstacle clearance {D_o} m (docs/safety.md, (S6))")
        return reach


class Bounds(NamedTuple):
    """Each barrier's value (S4) and its bound beta on S(|v_{k+1}|) (S6), for N robots."""

    reach: np.ndarray
    """(N,) beta of the reach, R - T |v_k|."""
    reach_barrier: np.ndarray
    """(N,) R - S(|v_k|)."""
    pairs: np.ndarray
    """(N, K) beta of each neighbour slot (inf where unsensed)."""
    pair_barrier: np.ndarray
    """(N, K) h_ij (inf where unsensed)."""
    obstacles: np.ndarray
    """(N, K_o) beta of each beta-point slot (inf where unsensed)."""
    obstacle_barrier: np.ndarray
    """(N, K_o) h_io (inf where unsensed)."""


def barrier_bounds(x: np.ndarray, nb_x: np.ndarray, nb_mask: np.ndarray, beta_points: np.ndarray,
                   beta_mask: np.ndarray, plant: ShieldModel, config: ShieldConfig) -> Bounds:
    """The barriers (S4) of N robots and the bounds (S6) their condition (S5) puts on S(|v_{k+1}|), from what each
    robot senses (arguments as :func:`filter_inputs`)."""
    T, M = plant.dt, plant.mass
    a = config.braking * plant.u_max[0] / M
    keep = 1.0 - config.gamma(T)  # (1 - gamma) of (S5)
    D = config.safety_distance + config.margin
    D_o = config.obstacle_clearance + config.margin

    speed = np.abs(x[:, 3])
    s_now = stopping_distance(speed, T, a)  # S(|v_k|), (S1)
    s_brake = stopping_distance(np.maximum(speed - T * a, 0.0), T, a)  # S(|v_{k+1}|) under braking
    q, q1 = x[:, 0:2], next_positions(x, T)

    reach = plant.reach(config)  # (S6): T |v_k| + S(|v_{k+1}|) <= R

    # pairs (S4), (S6): equal shares of S_i(k+1) + S_j(k+1) <= c_ij
    nb_speed = np.abs(nb_x[..., 3])
    nb_s_now = stopping_distance(nb_speed, T, a)
    nb_s_brake = stopping_distance(np.maximum(nb_speed - T * a, 0.0), T, a)
    h = np.linalg.norm(q[:, None, :] - nb_x[..., 0:2], axis=-1) - D - s_now[:, None] - nb_s_now
    c = np.linalg.norm(q1[:, None, :] - next_positions(nb_x, T), axis=-1) - D - keep * h
    share = s_brake[:, None] + 0.5 * (c - s_brake[:, None] - nb_s_brake)

    # obstacles (S4), (S6): the tangent half-plane at the sensed beta-point bounds the obstacle's distance
    rel = q[:, None, :] - beta_points
    dist = np.linalg.norm(rel, axis=-1)
    normal = rel / np.where(dist > 0, dist, 1.0)[..., None]
    h_o = dist - D_o - s_now[:, None]
    ahead = np.sum((q1[:, None, :] - beta_points) * normal, axis=-1)  # n . (q_{k+1} - b)
    inf = np.inf
    return Bounds(reach - T * speed, reach - s_now, np.where(nb_mask, share, inf), np.where(nb_mask, h, inf),
                  np.where(beta_mask, ahead - D_o - keep * h_o, inf), np.where(beta_mask, h_o, inf))


BACKENDS = ("compiled", "numpy")
"""How :func:`filter_inputs` computes: one compiled loop over robots and slots (numba, the default) or numpy
array operations (the reference, which :func:`barrier_bounds` and :func:`constraint_rows` share)."""


def filter_inputs(x: np.ndarray, nb_x: np.ndarray, nb_mask: np.ndarray, beta_points: np.ndarray,
                  beta_mask: np.ndarray, u_nominal: np.ndarray, plant: ShieldModel,
                  config: ShieldConfig, backend: str = "compiled") -> ShieldResult:
    """The safe inputs (S7)-(S8) of N robots from what each senses, batched.

    :param x: (N, 5) own states [qx, qy, psi, v, omega].
    :param nb_x: (N, K, 5) sensed neighbour states; ``nb_mask`` (N, K) which slots hold one.
    :param beta_points: (N, K_o, 2) sensed beta-points (eqs. 21-22); ``beta_mask`` (N, K_o) which are sensed.
    :param u_nominal: (N, 2) the proposed inputs [F, tau].
    :param backend: one of :data:`BACKENDS` (the same numbers to rounding).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    u_nominal = np.asarray(u_nominal, dtype=float)
    if u_nominal.ndim != 2 or u_nominal.shape[1] != 2 or not np.all(np.isfinite(u_nominal)):
        raise ValueError(f"u_nominal must be finite proposed inputs (N, 2), got shape {u_nominal.shape}")
    if backend == "compiled":
        return _filter_compiled(x, nb_x, nb_mask, beta_points, beta_mask, u_nominal, plant, config)
    x, nb_x, nb_mask, beta_points, beta_mask = _checked(x, nb_x, nb_mask, beta_points, beta_mask)
    if u_nominal.shape != (len(x), 2):
        raise ValueError(f"u_nominal must have shape ({len(x)}, 2), got {u_nominal.shape}")
    T, M = plant.dt, plant.mass
    f_max, tau_max = plant.u_max
    a = config.braking * f_max / M
    bounds = barrier_bounds(x, nb_x, nb_mask, beta_points, beta_mask, plant, config)
    bound = np.minimum(bounds.reach, np.minimum(bounds.pairs.min(axis=1, initial=np.inf),
                                                bounds.obstacles.min(axis=1, initial=np.inf)))
    barrier = np.minimum(bounds.reach_barrier, np.minimum(bounds.pair_barrier.min(axis=1, initial=np.inf),
                                                          bounds.obstacle_barrier.min(axis=1, initial=np.inf)))
    # (S7): |v + T F / M| <= w; (S8): below the slowest reachable speed, maximal braking
    v = x[:, 3]
    slowest = np.maximum(np.abs(v) - T * f_max / M, 0.0)
    infeasible = bound < stopping_distance(slowest, T, a) - config.feasibility_tol
    w_bound = braking_speed(bound, T, a)
    w = np.maximum(w_bound, slowest)
    lo = np.maximum(M * (-w - v) / T, -f_max)
    hi = np.minimum(M * (w - v) / T, f_max)
    f_box = np.clip(u_nominal[:, 0], -f_max, f_max)
    force = np.clip(np.minimum(np.maximum(f_box, lo), hi), -f_max, f_max)  # (the box exactly, past rounding)
    u = np.column_stack([force, np.clip(u_nominal[:, 1], -tau_max, tau_max)])
    interval = np.column_stack([np.maximum(M * (-w_bound - v) / T, -f_max), np.minimum(M * (w_bound - v) / T, f_max)])
    return ShieldResult(u, force != f_box, infeasible, barrier, w_bound, interval)


def _filter_compiled(x: Any, nb_x: Any, nb_mask: Any, beta_points: Any, beta_mask: Any, u_nominal: np.ndarray,
                     plant: ShieldModel, config: ShieldConfig) -> ShieldResult:
    """:func:`filter_inputs` by :func:`_filter_kernel`: the shapes checked here, the sensed values in the loop."""
    x, nb_x, beta_points = (np.ascontiguousarray(a, dtype=np.float64) for a in (x, nb_x, beta_points))
    nb_mask = np.ascontiguousarray(nb_mask, dtype=np.bool_)
    beta_mask = np.ascontiguousarray(beta_mask, dtype=np.bool_)
    n = len(x)
    if x.shape != (n, 5) or nb_x.ndim != 3 or nb_x.shape[::2] != (n, 5) or nb_mask.shape != nb_x.shape[:2] \
            or beta_points.ndim != 3 or beta_points.shape[::2] != (n, 2) or beta_mask.shape != beta_points.shape[:2] \
            or u_nominal.shape != (n, 2):
        _checked(x, nb_x, nb_mask, beta_points, beta_mask)  # names the array
        raise ValueError(f"u_nominal must have shape ({n}, 2), got {u_nominal.shape}")
    T, M = plant.dt, plant.mass
    f_max, tau_max = plant.u_max
    u = np.empty((n, 2))
    active, infeasible = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    barrier, w_bound, interval = np.empty(n), np.empty(n), np.empty((n, 2))
    ok = _filter_kernel(x, nb_x, nb_mask, beta_points, beta_mask, np.ascontiguousarray(u_nominal), T, M, f_max,
                        tau_max, config.braking * f_max / M, 1.0 - config.gamma(T),
                        config.safety_distance + config.margin, config.obstacle_clearance + config.margin,
                        plant.reach(config), config.feasibility_tol, u, active, infeasible, barrier, w_bound, interval)
    if not ok:
        raise ValueError("the shield needs finite sensed states and beta-points")
    return ShieldResult(u, active, infeasible, barrier, w_bound, interval)


@_jit
def _stop(w: float, T: float, a: float) -> float:
    """S(w) (S1), w >= 0."""
    n = math.ceil(w / (T * a))
    return T * n * w - T * T * a * n * (n - 1.0) / 2.0


@_jit
def _speed(s: float, T: float, a: float) -> float:
    """S^{-1}(s) (S2)."""
    s = max(s, 0.0)
    c = T * T * a
    n = max(math.ceil((math.sqrt(1.0 + 8.0 * s / c) - 1.0) / 2.0), 1.0)
    return (s + c * n * (n - 1.0) / 2.0) / (T * n)


@_jit
def _filter_kernel(x, nb_x, nb_mask, beta_points, beta_mask, u_nom, T, M, f_max, tau_max, a, keep, D, D_o, reach,
                   tol, u, active, infeasible, barrier, w_bound, interval) -> bool:
    """(S4)-(S8) per robot and sensed slot, the numbers of the numpy backend; False for a non-finite value."""
    n, k_nb, k_ob = x.shape[0], nb_x.shape[1], beta_points.shape[1]
    for i in range(n):
        for c in range(5):
            if not math.isfinite(x[i, c]):
                return False
        v = x[i, 3]
        speed = abs(v)
        s_now = _stop(speed, T, a)
        s_brake = _stop(max(speed - T * a, 0.0), T, a)
        qx, qy = x[i, 0], x[i, 1]
        q1x, q1y = qx + T * v * math.cos(x[i, 2]), qy + T * v * math.sin(x[i, 2])  # eq. 30
        bound = reach - T * speed  # (S6), reach
        h_min = reach - s_now
        for j in range(k_nb):
            if not nb_mask[i, j]:
                continue
            for c in range(5):
                if not math.isfinite(nb_x[i, j, c]):
                    return False
            vj = nb_x[i, j, 3]
            sj_now = _stop(abs(vj), T, a)
            sj_brake = _stop(max(abs(vj) - T * a, 0.0), T, a)
            h = math.hypot(qx - nb_x[i, j, 0], qy - nb_x[i, j, 1]) - D - s_now - sj_now  # (S4)
            dx = q1x - (nb_x[i, j, 0] + T * vj * math.cos(nb_x[i, j, 2]))
            dy = q1y - (nb_x[i, j, 1] + T * vj * math.sin(nb_x[i, j, 2]))
            share = s_brake + 0.5 * (math.hypot(dx, dy) - D - keep * h - s_brake - sj_brake)  # (S6)
            bound = min(bound, share)
            h_min = min(h_min, h)
        for o in range(k_ob):
            if not beta_mask[i, o]:
                continue
            bx, by = beta_points[i, o, 0], beta_points[i, o, 1]
            if not (math.isfinite(bx) and math.isfinite(by)):
                return False
            rx, ry = qx - bx, qy - by
            dist = math.hypot(rx, ry)
            scale = dist if dist > 0 else 1.0
            h = dist - D_o - s_now  # (S4)
            ahead = ((q1x - bx) * rx + (q1y - by) * ry) / scale
            bound = min(bound, ahead - D_o - keep * h)  # (S6)
            h_min = min(h_min, h)
        slowest = max(speed - T * f_max / M, 0.0)
        infeasible[i] = bound < _stop(slowest, T, a) - tol
        wb = _speed(bound, T, a)
        w = max(wb, slowest)
        f_box = min(max(u_nom[i, 0], -f_max), f_max)
        force = min(max(f_box, max(M * (-w - v) / T, -f_max)), min(M * (w - v) / T, f_max))  # (S7), (S8)
        force = min(max(force, -f_max), f_max)
        u[i, 0] = force
        u[i, 1] = min(max(u_nom[i, 1], -tau_max), tau_max)
        active[i] = force != f_box
        barrier[i] = h_min
        w_bound[i] = wb
        interval[i, 0] = max(M * (-wb - v) / T, -f_max)
        interval[i, 1] = min(M * (wb - v) / T, f_max)
    return True


def constraint_rows(x: np.ndarray, nb_x: np.ndarray, nb_mask: np.ndarray, beta_points: np.ndarray,
                    beta_mask: np.ndarray, plant: ShieldModel, config: ShieldConfig
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The QP's constraints A u <= b of each robot written out, A (N, R, 2), b (N, R) (R = 2 (1 + K + K_o) + 4; an
    unsensed slot's rows are 0 <= inf): per barrier (S6) the two rows +-(T/M) F <= w -+ v of |v + T F / M| <= w,
    w = S^{-1}(beta) (S2) (a negative beta: w = -1, no input meets it), then the box |F| <= F_max,
    |tau| <= tau_max. :func:`filter_inputs` solves the QP over their intersection in closed form; these rows are its
    input for a general QP solver (the tests' Clarabel check)."""
    x, nb_x, nb_mask, beta_points, beta_mask = _checked(x, nb_x, nb_mask, beta_points, beta_mask)
    n = len(x)
    T, M = plant.dt, plant.mass
    f_max, tau_max = plant.u_max
    a = config.braking * f_max / M
    bounds = barrier_bounds(x, nb_x, nb_mask, beta_points, beta_mask, plant, config)
    beta = np.column_stack([bounds.reach[:, None], bounds.pairs, bounds.obstacles])  # (N, 1 + K + K_o)
    sensed = np.isfinite(beta)
    w = np.where(beta < 0, -1.0, braking_speed(np.where(sensed, beta, 0.0), T, a))
    v = x[:, 3:4]
    rows_f = np.concatenate([np.full(beta.shape, T / M), np.full(beta.shape, -T / M)], axis=1)
    rhs = np.concatenate([w - v, w + v], axis=1)
    sensed2 = np.concatenate([sensed, sensed], axis=1)
    A = np.zeros((n, rows_f.shape[1] + 4, 2))
    A[:, :rows_f.shape[1], 0] = np.where(sensed2, rows_f, 0.0)
    A[:, rows_f.shape[1]:] = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    b = np.concatenate([np.where(sensed2, rhs, np.inf), np.tile([f_max, f_max, tau_max, tau_max], (n, 1))], axis=1)
    return A, b


def _checked(x: Any, nb_x: Any, nb_mask: Any, beta_points: Any, beta_mask: Any
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sensed arrays as float / bool arrays; ``ValueError`` for a wrong shape or a non-finite value."""
    x, nb_x, beta_points = (np.asarray(a, dtype=float) for a in (x, nb_x, beta_points))
    nb_mask, beta_mask = np.asarray(nb_mask).astype(bool), np.asarray(beta_mask).astype(bool)
    n = len(x) if x.ndim == 2 else -1
    for name, arr, shape in (("x", x, (n, 5)), ("nb_x", nb_x, (n, nb_x.shape[1] if nb_x.ndim == 3 else -1, 5)),
                             ("nb_mask", nb_mask, nb_x.shape[:2]),
                             ("beta_points", beta_points, (n, beta_points.shape[1] if beta_points.ndim == 3 else -1,
                                                           2)),
                             ("beta_mask", beta_mask, beta_points.shape[:2])):
        if arr.shape != shape or -1 in shape:
            raise ValueError(f"{name} must have shape {tuple('?' if s == -1 else s for s in shape)} for N robots of 5 "
                             f"states (K neighbour, K_o obstacle slots), got {arr.shape}")
    if not np.all(np.isfinite(x)) or not np.all(np.isfinite(np.where(nb_mask[..., None], nb_x, 0.0))) \
            or not np.all(np.isfinite(np.where(beta_mask[..., None], beta_points, 0.0))):
        raise ValueError("the shield needs finite sensed states and beta-points")
    return x, nb_x, nb_mask, beta_points, beta_mask


# ---------------------------------------------------------------- sensing from the true state


def sensed_columns(states: np.ndarray, settings: SwarmSettings) -> dict[str, np.ndarray]:
    """What each robot senses by the env's rule, from the true states (N, 5): every robot with centre distance
    < r_c (all of them, nearest first: no slot limit) and the beta-point (eqs. 21-22) of every obstacle with
    boundary distance <= r_beta; the keys of the local observation the filter reads (``state``,
    ``neighbour_states``, ``neighbour_mask``, ``beta_points``, ``beta_mask``). Noise-free: what
    :class:`ShieldedEnv` filters with, whatever the wrapped env's observation mode."""
    x = np.asarray(states, dtype=float)
    n = len(x)
    q = x[:, 0:2]
    i, j, dist = neighbour_pairs(q, settings.scenario.r_c, return_distance=True)  # sorted by (i, j)
    degree = np.bincount(i, minlength=n)
    k = max(int(degree.max(initial=0)), 1)
    order = np.lexsort((j, dist, i))  # per robot, nearest first (ties by index)
    i, j = i[order], j[order]
    slot = np.arange(len(i)) - np.repeat(np.cumsum(degree) - degree, degree)
    nb_x = np.zeros((n, k, x.shape[1]))
    nb_mask = np.zeros((n, k), dtype=bool)
    nb_x[i, slot] = x[j]
    nb_mask[i, slot] = True
    obstacles = settings.scenario.obstacle_array
    if len(obstacles):
        points, beta_dist = beta_agents(q, obstacles)
        beta_mask = beta_dist <= settings.scenario.r_beta
        points = np.where(beta_mask[..., None], points, 0.0)
    else:
        points, beta_mask = np.zeros((n, 1, 2)), np.zeros((n, 1), dtype=bool)
    return {"state": x, "neighbour_states": nb_x, "neighbour_mask": nb_mask, "beta_points": points,
            "beta_mask": beta_mask}


class ShieldStats:
    """Counters of a shield since its reset (:meth:`SafetyShield.stats`, :meth:`ShieldedEnv.stats`)."""

    def __init__(self) -> None:
        self.steps = 0
        self.agent_steps = 0
        self.active = 0
        self.infeasible = 0
        self.max_correction = 0.0
        self.min_barrier = math.inf
        self.seconds = 0.0

    def add(self, result: ShieldResult, proposed: np.ndarray, seconds: float) -> None:
        self.steps += 1
        self.agent_steps += len(result.u)
        self.active += int(result.active.sum())
        self.infeasible += int(result.infeasible.sum())
        if len(result.u):
            self.max_correction = max(self.max_correction, float(np.abs(result.u - proposed).max()))
            self.min_barrier = min(self.min_barrier, float(result.barrier.min()))
        self.seconds += seconds

    def as_dict(self) -> dict[str, Any]:
        """``shield_*`` counters: agent-steps, inputs changed, infeasible steps (maximal braking, (S8)), the largest
        change of an input (clipping a proposal outside the box included), the smallest barrier value (S4) met [m]
        and the filter's own time per agent-step."""
        return {"shield_agent_steps": self.agent_steps, "shield_active": self.active,
                "shield_infeasible": self.infeasible, "shield_max_correction": self.max_correction,
                "shield_min_barrier": self.min_barrier,
                "shield_ms_per_agent_step": 1e3 * self.seconds / self.agent_steps if self.agent_steps else 0.0}


# ---------------------------------------------------------------- the policy wrapper


class SafetyShield(FlockingPolicy):
    """Any flocking policy with its inputs filtered by the barrier certificate (S7)-(S8).

    The shield reads the local observation (``obs_mode="local"``: each robot's own state, its neighbours' states
    within r_c, its beta-points within r_beta). A wrapped policy that reads local observations gets the same
    columns; one that reads flat observations (a student, an SB3 model, the zero and random baselines) gets the
    flat observation of the same state in its own layout (:meth:`flockenv.env.FlockingEnv.flat_observations`, the
    numbers a flat env would give it; noise-free envs only), so that it acts exactly as it would unshielded.

    >>> from policies.registry import make_env, make_policy
    >>> shielded = SafetyShield(make_policy("distilled"))   # or make_policy("shielded:distilled")
    >>> env = make_env(shielded, "obstacles", initial_states="paper", duration=3.0)
    >>> observations, _ = env.reset(seed=0)
    >>> shielded.reset(env)
    >>> actions = shielded.act(observations)
    """

    obs_mode = "local"

    def __init__(self, policy: FlockingPolicy, config: ShieldConfig | None = None) -> None:
        super().__init__()
        if not isinstance(policy, FlockingPolicy):
            raise TypeError(f"SafetyShield wraps a FlockingPolicy, got {type(policy).__name__}")
        if isinstance(policy, SafetyShield):
            raise ValueError("the policy is shielded already")
        if policy.obs_mode not in ("local", "flat"):
            raise ValueError(f"the wrapped policy reads obs_mode={policy.obs_mode!r}; the shield knows 'local' and "
                             "'flat'")
        if config is not None and not isinstance(config, ShieldConfig):
            raise TypeError(f"config must be a ShieldConfig, got {type(config).__name__}")
        self.policy = policy
        self.config = config if config is not None else ShieldConfig()
        self.name = f"shielded:{policy.name}"
        kwargs = dict(policy.env_kwargs)
        if policy.obs_mode == "flat":  # the flat layout is the wrapped policy's, read through flat_observations
            for key in FLAT_LAYOUT_KEYS:
                kwargs.pop(key, None)
        kwargs["dtype"] = "float64"
        self.env_kwargs = kwargs
        self._stats = ShieldStats()
        self._env: Any = None
        self._slots: tuple[int, int] | None = None
        self.last_result: ShieldResult | None = None
        """The filter's result of the last ``act`` (inputs, which changed, barriers, bounds)."""

    @property
    def dt(self) -> float | None:
        return self.policy.dt

    def reset(self, env: Any) -> None:
        super().reset(env)
        base = getattr(env, "unwrapped", env)
        self.plant = ShieldModel.of(base.settings)
        self.plant.reach(self.config)  # the ranges leave room for the distances
        self._env = base
        self._stats = ShieldStats()
        if self.policy.obs_mode == "flat":
            s = base.settings
            if s.position_noise > 0 or s.state_noise > 0:
                raise ValueError(f"{self.policy.name} reads flat observations, which the shield takes of the current "
                                 "state; that needs noise-free sensing (position_noise = state_noise = 0)")
            import flockenv

            layout = {k: self.policy.env_kwargs[k] for k in FLAT_LAYOUT_KEYS if k in self.policy.env_kwargs}
            twin = flockenv.parallel_env(scenario=s.scenario, obs_mode="flat", dynamics=dynamics_name(s.model),
                                         **layout)  # binds the flat policy (agents, layout checks); never stepped
            self.policy.reset(twin)
            self._slots = (twin.settings.max_neighbours, twin.settings.max_obstacles)
        else:
            self.policy.reset(env)
            self._slots = None

    def act_batch(self, observations: dict[str, np.ndarray], agents: list[str] | None = None) -> np.ndarray:
        """The safe inputs (N, 2) of ``agents`` from their local observations as columns."""
        self._check_bound()
        if not isinstance(observations, dict) or "neighbour_states" not in observations:
            raise ValueError("the shield reads local observations (a dict of columns with 'state', "
                             "'neighbour_states', ...): build the env with make_env(shield) or obs_mode='local'")
        names = self._rows(agents, len(observations["state"]))
        if self._slots is not None:
            flat = self._env.flat_observations(*self._slots)
            missing = [a for a in names if a not in flat]
            if missing:
                raise ValueError(f"no live agent(s) {missing[:3]} in the env the shield was reset with")
            proposed = self.policy.act_batch(np.stack([flat[a] for a in names]), names)
        else:
            proposed = self.policy.act_batch(observations, names)
        proposed = np.asarray(proposed, dtype=float)
        t0 = time.perf_counter()
        result = filter_inputs(observations["state"], observations["neighbour_states"],
                               observations["neighbour_mask"], observations["beta_points"],
                               observations["beta_mask"], proposed, self.plant, self.config)
        self._stats.add(result, proposed, time.perf_counter() - t0)
        inner = getattr(self.policy, "info", {})
        correction = result.u[:, 0] - proposed[:, 0]
        self.info = {a: {**inner.get(a, {}), "shield_active": bool(result.active[r]),
                         "shield_infeasible": bool(result.infeasible[r]),
                         "shield_correction_force": float(correction[r])} for r, a in enumerate(names)}
        self.last_result = result
        return result.u

    def stats(self) -> dict[str, Any]:
        """The wrapped policy's counters and the shield's (:meth:`ShieldStats.as_dict`)."""
        return {**self.policy.stats(), **self._stats.as_dict()}


# ---------------------------------------------------------------- the env wrapper


class ShieldedEnv(BaseParallelWrapper):
    """A flocking env whose every proposed action passes the shield before it is applied.

    For learning inside the shield (e.g. PPO): the agent's observations, rewards and spaces are the wrapped env's
    (any ``obs_mode``); the shield senses each robot's neighbours within r_c and obstacles within r_beta from the
    true states (:func:`sensed_columns`, noise-free), filters the proposed actions (S7)-(S8) and steps the env with
    the result. Each agent's info gains :data:`ENV_INFO_KEYS` (the proposal and the correction, applied =
    proposed + correction; zeros at reset), so that a learner can penalise or imitate the correction.
    ``correction_penalty`` w (default 0: the env's rewards unchanged) subtracts w |applied - proposed|^2 (force and
    torque, [N^2]) from each agent's reward and reports it as ``info["shield_penalty"]``.

    >>> import flockenv
    >>> env = ShieldedEnv(flockenv.parallel_env(scenario="obstacles", initial_states="paper"))
    >>> observations, infos = env.reset(seed=0)
    >>> observations, rewards, terminations, truncations, infos = env.step(
    ...     {a: env.action_space(a).sample() for a in env.agents})
    >>> sorted(k for k in infos["robot_0"] if k.startswith("shield_"))[:2]
    ['shield_active', 'shield_correction_force']
    """

    def __init__(self, env: Any, config: ShieldConfig | None = None, correction_penalty: float = 0.0) -> None:
        super().__init__(env)
        self.correction_penalty = real("correction_penalty", correction_penalty, nonnegative=True)
        """w [1/N^2]: reward -= w |applied - proposed|^2 per agent-step (0: none)."""
        base = env.unwrapped
        if not isinstance(getattr(base, "settings", None), SwarmSettings):
            raise TypeError(f"ShieldedEnv wraps a flocking env, got {type(base).__name__}")
        if config is not None and not isinstance(config, ShieldConfig):
            raise TypeError(f"config must be a ShieldConfig, got {type(config).__name__}")
        self.config = config if config is not None else ShieldConfig()
        self.plant = ShieldModel.of(base.settings)
        self.plant.reach(self.config)
        if base.settings.actuator_noise > 0:
            warnings.warn("actuator noise is added after the shield: its guarantee (docs/safety.md) does not hold",
                          stacklevel=2)
        self._stats = ShieldStats()
        self.last_proposed: np.ndarray | None = None
        """(N, 2) the actions proposed at the last step (rows of ``possible_agents`` that were live)."""
        self.last_correction: np.ndarray | None = None
        """(N, 2) applied - proposed at the last step."""

    def reset(self, seed: int | None = None, options: dict | None = None):
        observations, infos = self.env.reset(seed=seed, options=options)
        self._stats = ShieldStats()
        self.last_proposed = self.last_correction = None
        for agent in infos:
            infos[agent].update(_ZERO_INFO)
        return observations, infos

    def step(self, actions: dict[str, Any]):
        base = self.env.unwrapped
        if not base.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict from agent name to action, got {type(actions).__name__}")
        agents = list(base.agents)
        unknown = [a for a in actions if a not in base.agent_index]
        missing = [a for a in agents if a not in actions]
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {unknown[:5]}; live agents are {agents[:3]}...")
        if missing:
            raise ValueError(f"no action for agent(s) {missing[:5]}{'...' if len(missing) > 5 else ''}")
        proposed = np.stack([base.check_action(a, actions[a]) for a in agents])
        rows = [base.agent_index[a] for a in agents]
        sensed = sensed_columns(base.states[rows] if len(rows) != base.scenario.n_agents else base.states,
                                base.settings)
        t0 = time.perf_counter()
        result = filter_inputs(sensed["state"], sensed["neighbour_states"], sensed["neighbour_mask"],
                               sensed["beta_points"], sensed["beta_mask"], proposed, self.plant, self.config)
        self._stats.add(result, proposed, time.perf_counter() - t0)
        correction = result.u - proposed
        self.last_proposed, self.last_correction = proposed, correction
        observations, rewards, terminations, truncations, infos = self.env.step(
            dict(zip(agents, result.u, strict=True)))
        if self.correction_penalty > 0:
            penalty = self.correction_penalty * np.einsum("ij,ij->i", correction, correction)
            for r, agent in enumerate(agents):
                if agent in rewards:
                    rewards[agent] = rewards[agent] - float(penalty[r])
                if agent in infos:
                    infos[agent][PENALTY_INFO_KEY] = float(penalty[r])
        for r, agent in enumerate(agents):
            if agent in infos:
                infos[agent].update({"shield_active": bool(result.active[r]),
                                     "shield_infeasible": bool(result.infeasible[r]),
                                     "shield_proposed_force": float(proposed[r, 0]),
                                     "shield_proposed_torque": float(proposed[r, 1]),
                                     "shield_correction_force": float(correction[r, 0]),
                                     "shield_correction_torque": float(correction[r, 1])})
        return observations, rewards, terminations, truncations, infos

    def stats(self) -> dict[str, Any]:
        """The shield's counters since the last reset (:meth:`ShieldStats.as_dict`)."""
        return self._stats.as_dict()


# ---------------------------------------------------------------- the VecEnv wrapper (SB3)

def _shielded_vec_env_class() -> type:
    """Builds :class:`ShieldedVecEnv` on first use: it subclasses SB3's ``VecEnvWrapper``, and importing
    stable-baselines3 (and torch) with this module would cost every user of the shield that import."""
    try:
        from stable_baselines3.common.vec_env import VecEnvWrapper
    except ImportError:  # pragma: no cover - exercised only without the "rl" extra
        raise ImportError("ShieldedVecEnv needs stable-baselines3: pip install -e '.[rl]'") from None
    from flockenv.vector import BatchedFlockingEnv

    class ShieldedVecEnv(VecEnvWrapper):
        """A :class:`~flockenv.vector.BatchedFlockingEnv` (B swarms of N robots, one SB3 ``VecEnv`` row per robot)
        whose every proposed action passes the shield before it is applied: :class:`ShieldedEnv` for SB3.

        Each swarm is filtered by itself, decentralised, exactly as :class:`ShieldedEnv` filters one env: every
        robot senses the robots of its own swarm within r_c and the obstacles within r_beta from the true states
        (:func:`sensed_columns`, noise-free), and one call of the compiled filter (S7)-(S8) gives all B N inputs
        (the swarms' sensed slots padded to one width; an unsensed slot changes nothing). Swarm b's applied inputs
        are those of a :class:`ShieldedEnv` around the ``FlockingEnv`` the batched env's swarm b equals (seed
        s + b, the same proposals), bit for bit. Observations, dones and spaces are the wrapped env's; each row's
        info gains :data:`ENV_INFO_KEYS` every step (the proposal and the correction, applied = proposed +
        correction; ``reset_infos`` hold zeros), and at an episode end its ``info["episode"]`` also holds
        ``shield_active`` (the robot's steps the shield changed in that episode) and ``shield_correction_sq``
        (the sum of |applied - proposed|^2 over them, [N^2]).

        ``correction_penalty`` w (default 0: the rewards are the wrapped env's, bit for bit) subtracts
        w |applied - proposed|^2 from each row's reward (so that the policy learns to need the shield less),
        reported as ``info["shield_penalty"]``; the ``episode`` return ``r`` stays the task's (without it).
        SB3 clips an algorithm's actions to the action box before stepping, so the correction is then the shield's
        own change of the force (the torque passes unchanged).

        >>> from flockenv.vector import BatchedFlockingEnv
        >>> venv = ShieldedVecEnv(BatchedFlockingEnv(n_envs=2, scenario="obstacles", initial_states="random",
        ...                                          min_separation=2.0, seed=0))
        >>> obs = venv.reset()
        >>> obs, rewards, dones, infos = venv.step(venv.sample_actions())
        >>> venv.last_applied.shape, sorted(infos[0])[:2]
        ((40, 2), ['shield_active', 'shield_correction_force'])
        """

        def __init__(self, venv: Any, config: ShieldConfig | None = None, correction_penalty: float = 0.0) -> None:
            if not isinstance(venv, BatchedFlockingEnv):
                raise TypeError(f"ShieldedVecEnv wraps a flockenv.vector.BatchedFlockingEnv, got {type(venv).__name__}"
                                " (for a PettingZoo env: ShieldedEnv)")
            if config is not None and not isinstance(config, ShieldConfig):
                raise TypeError(f"config must be a ShieldConfig, got {type(config).__name__}")
            self.config = config if config is not None else ShieldConfig()
            self.correction_penalty = real("correction_penalty", correction_penalty, nonnegative=True)
            """w [1/N^2]: reward -= w |applied - proposed|^2 per robot-step (0: none)."""
            self.plant = ShieldModel.of(venv.settings)
            self.plant.reach(self.config)
            if venv.settings.actuator_noise > 0:
                warnings.warn("actuator noise is added after the shield: its guarantee (docs/safety.md) does not hold",
                              stacklevel=2)
            super().__init__(venv)
            self.n_swarms, self.n_agents = int(venv.n_swarms), int(venv.n_agents)
            self._stats = ShieldStats()
            self._correction_sq = 0.0
            self._episode_active = np.zeros(self.num_envs, dtype=np.int64)
            self._episode_sq = np.zeros(self.num_envs)
            self._pending: ShieldResult | None = None
            self.last_proposed: np.ndarray | None = None
            """(B N, 2) the actions proposed at the last step (float64, as the env checked them)."""
            self.last_applied: np.ndarray | None = None
            """(B N, 2) the inputs the shield applied at the last step."""
            self.last_correction: np.ndarray | None = None
            """(B N, 2) applied - proposed at the last step."""
            self.last_result: ShieldResult | None = None
            """The filter's result of the last step, all B N rows (:class:`ShieldResult`)."""
            self.reset_infos = [dict(_ZERO_INFO) for _ in range(self.num_envs)]

        def reset(self) -> Any:
            observations = self.venv.reset()
            self._stats = ShieldStats()
            self._correction_sq = 0.0
            self._episode_active[:] = 0
            self._episode_sq[:] = 0.0
            self.last_proposed = self.last_applied = self.last_correction = self.last_result = None
            self.reset_infos = [{**info, **_ZERO_INFO} for info in self.venv.reset_infos]
            return observations

        def sensed(self) -> dict[str, np.ndarray]:
            """What every robot senses now, the columns of :func:`sensed_columns` for all B N rows (swarm b's robots
            sense only their own swarm; neighbour slots padded to the widest swarm's, unsensed)."""
            states = self.venv.states  # (B, N, 5)
            settings, N = self.venv.settings, self.n_agents
            per_swarm = [sensed_columns(states[b], settings) for b in range(self.n_swarms)]
            if len(per_swarm) == 1:
                return per_swarm[0]
            width = max(c["neighbour_states"].shape[1] for c in per_swarm)
            nb_x = np.zeros((self.num_envs, width, states.shape[2]))
            nb_mask = np.zeros((self.num_envs, width), dtype=bool)
            for b, c in enumerate(per_swarm):
                k = c["neighbour_states"].shape[1]
                nb_x[b * N:(b + 1) * N, :k] = c["neighbour_states"]
                nb_mask[b * N:(b + 1) * N, :k] = c["neighbour_mask"]
            return {"state": states.reshape(self.num_envs, -1), "neighbour_states": nb_x, "neighbour_mask": nb_mask,
                    "beta_points": np.concatenate([c["beta_points"] for c in per_swarm]),
                    "beta_mask": np.concatenate([c["beta_mask"] for c in per_swarm])}

        def step_async(self, actions: np.ndarray) -> None:
            proposed = self.venv.checked_actions(actions)  # (B N, 2) float64; ValueError naming the row
            sensed = self.sensed()
            t0 = time.perf_counter()
            result = filter_inputs(sensed["state"], sensed["neighbour_states"], sensed["neighbour_mask"],
                                   sensed["beta_points"], sensed["beta_mask"], proposed, self.plant, self.config)
            self._stats.add(result, proposed, time.perf_counter() - t0)
            self.last_proposed, self.last_applied, self.last_result = proposed, result.u, result
            self.last_correction = result.u - proposed
            self._pending = result
            self.venv.step_async(result.u)

        def step_wait(self) -> Any:
            if self._pending is None:
                raise RuntimeError("step_wait() without step_async()")
            result, self._pending = self._pending, None
            observations, rewards, dones, infos = self.venv.step_wait()
            proposed, correction = self.last_proposed, self.last_correction
            sq = np.einsum("ij,ij->i", correction, correction)
            self._correction_sq += float(sq.sum())
            self._episode_active += result.active
            self._episode_sq += sq
            penalty = None
            if self.correction_penalty > 0:
                penalty = self.correction_penalty * sq
                rewards = (self.venv.last_rewards - penalty).astype(np.float32)
            columns = zip(result.active.tolist(), result.infeasible.tolist(), proposed[:, 0].tolist(),
                          proposed[:, 1].tolist(), correction[:, 0].tolist(), correction[:, 1].tolist(), strict=True)
            for info, (act, inf, pf, pt, cf, ct) in zip(infos, columns, strict=True):
                info.update({"shield_active": act, "shield_infeasible": inf, "shield_proposed_force": pf,
                             "shield_proposed_torque": pt, "shield_correction_force": cf,
                             "shield_correction_torque": ct})
            if penalty is not None:
                for info, value in zip(infos, penalty.tolist(), strict=True):
                    info[PENALTY_INFO_KEY] = value
            if dones.any():
                for r in np.flatnonzero(dones).tolist():
                    episode = infos[r].get("episode")
                    if episode is not None:
                        episode["shield_active"] = int(self._episode_active[r])
                        episode["shield_correction_sq"] = float(self._episode_sq[r])
                    self.reset_infos[r] = {**self.venv.reset_infos[r], **_ZERO_INFO}
                self._episode_active[dones] = 0
                self._episode_sq[dones] = 0.0
            return observations, rewards, dones, infos

        def stats(self) -> dict[str, Any]:
            """The shield's counters since the last reset (:meth:`ShieldStats.as_dict`, over all B N rows) and
            ``shield_correction_sq_mean``, the mean |applied - proposed|^2 per robot-step [N^2]."""
            out = self._stats.as_dict()
            steps = self._stats.agent_steps
            out["shield_correction_sq_mean"] = self._correction_sq / steps if steps else 0.0
            return out

    ShieldedVecEnv.__module__ = __name__
    ShieldedVecEnv.__qualname__ = "ShieldedVecEnv"
    return ShieldedVecEnv


def __getattr__(name: str) -> Any:
    """``ShieldedVecEnv``, built on first use (:func:`_shielded_vec_env_class`: SB3 is imported only then)."""
    if name == "ShieldedVecEnv":
        cls = _shielded_vec_env_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
