"""Per-agent rewards for learning, built from the paper's cost terms.

Each term is reported by name as ``infos[agent]["reward_<term>"]``; the reward is their sum.
All terms are <= 0 except ``progress``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from flockenv import _kernels
from flockenv.geometry import sigma_map_scalar
from flockenv.metrics import SAFETY_RADIUS
from flockenv.validation import boolean, real

if TYPE_CHECKING:
    from flockenv.dynamics import Dynamics
    from flockenv.neighbours import Neighbours
    from flockenv.scenarios import Scenario


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward terms (0 switches a term off)."""

    lattice: float = 1.0
    """-w * mean over neighbours of (sigma_eps(q_ij) - sigma_eps(d))^2: alpha-lattice deviation, eqs. 9, 14.b-c."""
    isolation: float = 1.0
    """-w for an agent without any neighbour (the lattice term alone would reward leaving the swarm)."""
    goal: float = 0.1
    """-w * |q_i^r - q_i|^2 with the look-ahead reference of eq. 17: goal tracking, eq. 20."""
    progress: float = 1.0
    """+w * (decrease of the distance to the target during the step) [m]: shaping towards the gamma-agent."""
    alignment: float = 0.002
    """-w * mean over neighbours of |(v, omega)_i - (v, omega)_j|^2: alignment, fourth term of eq. 15."""
    obstacle: float = 1.2
    """-w * sum over detected obstacles of max(0, sigma_eps(d_beta) - sigma_eps(q_io))^2: eqs. 24, 26, 29."""
    effort: float = 1.0
    """-w * u^T diag(0.2, 0.1) u: input penalty, first term of eq. 15 (R of Sec. 4.1)."""
    collision: float = 10.0
    """-w per other robot or obstacle boundary closer than ``collision_radius``."""
    collision_radius: float = SAFETY_RADIUS
    """Centre distance [m] (to robots) or centre-to-boundary distance (to obstacles) counted as a collision: the
    env's one safety radius, which the penalty, the termination and the episode summary's ``collisions`` (robot
    pairs; :class:`flockenv.metrics.RunningSummary`) use. (``obstacle_entries`` counts centres inside an obstacle.)"""
    terminate_on_collision: bool = False
    """End the episode (termination, not truncation) at the first collision."""

    def __post_init__(self) -> None:
        for name in ("lattice", "isolation", "goal", "progress", "alignment", "obstacle", "effort",
                     "collision", "collision_radius"):
            object.__setattr__(self, name, real(f"reward weight {name}", getattr(self, name), nonnegative=True))
        object.__setattr__(self, "terminate_on_collision",
                           boolean("terminate_on_collision", self.terminate_on_collision))


INPUT_WEIGHTS = np.array([0.2, 0.1])
"""Diagonal of R per step (Sec. 4.1), used by the effort term."""

TERM_NAMES = ("lattice", "isolation", "goal", "progress", "alignment", "obstacle", "effort", "collision")


def reward_terms(model: Dynamics, x: np.ndarray, u: np.ndarray, nbrs: Neighbours, q: np.ndarray,
                 look: np.ndarray | None, target_dist: np.ndarray, target_dist_prev: np.ndarray,
                 beta_dist: np.ndarray, weights: _kernels.RewardWeights) -> tuple[np.ndarray, np.ndarray]:
    """Every term of :class:`RewardConfig` for M robots as a table (T, M) and the collision count (M,).

    Row t of the table is term :data:`TERM_NAMES` [t] of every robot (0 when its weight is 0); the reward is
    the table's column sum. ``x``, ``q`` the states and positions after the step, ``u`` (M, m) the applied
    (saturated) float inputs, ``nbrs`` the proximity graph after it, ``look`` the look-ahead references (eq. 17)
    (None without a target), ``target_dist`` and ``target_dist_prev`` the distances to the target after and
    before the step, ``beta_dist`` (M, K) the beta-agent distances (eq. 21), ``weights`` the constants of
    :func:`reward_weights`.
    """
    return _kernels.reward_table(nbrs.pair_i, nbrs.pair_j, nbrs.pair_dist, nbrs.degree,  # the graph E(q)
                                 model.body_features(x), u, q, look if look is not None else q, target_dist,
                                 target_dist_prev, beta_dist,  # the step, per robot
                                 *weights)


def reward_weights(config: RewardConfig, scenario: Scenario) -> _kernels.RewardWeights:
    """The constants of :func:`reward_terms`: the weights in :data:`TERM_NAMES` order, diag(R), sigma_eps(d)
    and sigma_eps(d_beta) (eqs. 8-9) and the scenario's epsilon, r_beta and whether it has a target."""
    sc = scenario
    weights = np.array([getattr(config, name) for name in TERM_NAMES], dtype=float)
    weights.flags.writeable = False
    return _kernels.RewardWeights(weights, INPUT_WEIGHTS, float(config.collision_radius), sc.target is not None,
                                  float(sc.epsilon), float(sigma_map_scalar(sc.d, sc.epsilon)),
                                  float(sigma_map_scalar(sc.d_beta, sc.epsilon)), float(sc.r_beta))
