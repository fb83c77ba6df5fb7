"""flockenv: swarms of nonholonomic robots for predictive, classical and learned flocking.

Implements the environment of "Nonlinear Distributed Model Predictive Flocking with
Obstacle Avoidance" (Hastedt and Werner) as a PettingZoo ParallelEnv (:class:`FlockingEnv`, one
swarm) and a Stable-Baselines3 VecEnv of B swarms (:class:`flockenv.vector.BatchedFlockingEnv`):
two adapters over one batched swarm core (:class:`flockenv.core.SwarmCore`).

>>> import flockenv
>>> env = flockenv.parallel_env(scenario="free_flocking")
"""

from __future__ import annotations

from typing import Any

from pettingzoo import register
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec_wrapper

from flockenv.dynamics import DoubleIntegrator, Dynamics, Unicycle, make_dynamics
from flockenv.env import FlockingEnv
from flockenv.rewards import RewardConfig
from flockenv.scenarios import SCENARIOS, Scenario, free_flocking, make_scenario, obstacles

__version__ = "0.1.0"


def parallel_env(**kwargs) -> FlockingEnv:
    """The flocking ParallelEnv; keyword arguments as :class:`FlockingEnv`."""
    return FlockingEnv(**kwargs)


class FlockingAECEnv(parallel_to_aec_wrapper):
    """The AEC version of :class:`FlockingEnv` (PettingZoo's conversion), which checks each action at the
    acting agent's ``step`` (``ValueError`` naming the agent) rather than when the last agent of the cycle acts."""

    def step(self, action: Any) -> None:
        agent = self.agent_selection
        if not (self.terminations.get(agent, False) or self.truncations.get(agent, False)):
            self.env.check_action(agent, action)
        super().step(action)


def raw_env(**kwargs) -> FlockingAECEnv:
    """The AEC version of :func:`parallel_env`, without wrappers."""
    return FlockingAECEnv(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC version with PettingZoo's order-enforcing wrapper."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))


register("parallel", "flockenv/flocking-v0", entry_point="flockenv:parallel_env")
register("aec", "flockenv/flocking-v0", entry_point="flockenv:env")

__all__ = ["FlockingAECEnv", "FlockingEnv", "parallel_env", "raw_env", "env", "Scenario", "free_flocking", "obstacles",
           "make_scenario", "SCENARIOS", "RewardConfig", "Dynamics", "Unicycle", "DoubleIntegrator",
           "make_dynamics"]
