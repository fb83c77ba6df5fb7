"""Per-agent rewards for learning, built from the paper's cost terms.

Each term is reported by name as ``infos[agent]["reward_<term>"]``; the reward is their sum.
All terms are <= 0 except ``progress``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
    collision_radius: float = 1.0
    """Centre distance [m] (to robots) or centre-to-boundary distance (to obstacles) counted as a collision."""
    terminate_on_collision: bool = False
    """End the episode (termination, not truncation) at the first collision."""

    def __post_init__(self) -> None:
        for name in ("lattice", "isolation", "goal", "progress", "alignment", "obstacle", "effort",
                     "collision", "collision_radius"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"reward weight {name} must be finite and >= 0, got {value}")


INPUT_WEIGHTS = np.array([0.2, 0.1])
"""Diagonal of R per step (Sec. 4.1), used by the effort term."""

TERM_NAMES = ("lattice", "isolation", "goal", "progress", "alignment", "obstacle", "effort", "collision")
