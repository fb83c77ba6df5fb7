"""What both env adapters share: the settings, held once, and the core that steps them.

:class:`SwarmAdapter` is the base of :class:`~flockenv.env.FlockingEnv` (PettingZoo, B = 1) and
:class:`~flockenv.vector.BatchedFlockingEnv` (SB3 ``VecEnv``, B swarms). It holds the checked
:class:`~flockenv.settings.SwarmSettings` and the :class:`~flockenv.core.SwarmCore`; every setting an
adapter shows (``env.dt``, ``env.obs_mode``, ...) is a read-only view of :attr:`settings`, so that a
policy, a wrapper and the core read one object. Only :attr:`max_steps` may change between episodes
(a curriculum).
"""

from __future__ import annotations

import numpy as np

from flockenv.core import SwarmCore
from flockenv.dynamics import Dynamics
from flockenv.rewards import RewardConfig
from flockenv.scenarios import Scenario
from flockenv.settings import SwarmSettings
from flockenv.validation import integer


class SwarmAdapter:
    """The settings and core of an env adapter; subclasses set :attr:`settings` and :attr:`_core`."""

    settings: SwarmSettings
    """The checked settings (:func:`flockenv.settings.make_settings`): what a policy binds to."""
    _core: SwarmCore

    @property
    def scenario(self) -> Scenario:
        return self.settings.scenario

    @property
    def model(self) -> Dynamics:
        """The robots' dynamics (eq. 30, or the double integrator)."""
        return self.settings.model

    @property
    def reward_config(self) -> RewardConfig:
        return self.settings.reward

    @property
    def dt(self) -> float:
        """Sampling time T [s]."""
        return self.settings.scenario.dt

    @property
    def n_agents(self) -> int:
        """N, the robots of a swarm."""
        return self.settings.scenario.n_agents

    @property
    def n_obstacles(self) -> int:
        return len(self.settings.scenario.obstacles)

    @property
    def obs_mode(self) -> str:
        return self.settings.obs_mode

    @property
    def dtype(self) -> np.dtype:
        return self.settings.dtype

    @property
    def transient_skip(self) -> float:
        return self.settings.transient_skip

    @property
    def max_neighbours(self) -> int:
        return self.settings.max_neighbours

    @property
    def max_obstacles(self) -> int:
        return self.settings.max_obstacles

    @property
    def position_noise(self) -> float:
        return self.settings.position_noise

    @property
    def state_noise(self) -> float:
        return self.settings.state_noise

    @property
    def actuator_noise(self) -> float:
        return self.settings.actuator_noise

    @property
    def neighbour_search(self) -> str:
        """The neighbour search of the step: "dense", "grid" or "kdtree" (the same neighbours)."""
        return self.settings.neighbour_search

    @property
    def max_steps(self) -> int:
        """Truncation step (settable, e.g. for a curriculum; counts from the episode's start)."""
        return self._core.max_steps

    @max_steps.setter
    def max_steps(self, value: int) -> None:
        self._core.max_steps = integer("max_steps", value, 1)
