"""The interface every flocking policy shares (NLDMPF, Olfati-Saber, learned).

A policy is bound to an env with ``reset(env)`` (agent ids, dt, dynamics model,
scenario; clears its memory) and maps one step's observations to one action per live
agent with ``act(observations)`` (PettingZoo's dicts), or to an (N, m) array with
``act_batch(columns, agents)`` from the observations as columns (every agent's rows of one array
per key, :meth:`flockenv.env.FlockingEnv.observation_columns`). A policy implements
``act_batch``; ``act`` is written once, here, on top of it. Controllers read only the observations an agent of
Algorithm 1 could sense (``obs_mode="local"``) plus what their ``Network`` delivers.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from flockenv.dynamics import Dynamics
from flockenv.scenarios import Scenario
from flockenv.settings import SwarmSettings

STARTUPS = ("algorithm", "original")
"""How a controller's first control step (k = 0) sees its neighbours:

* ``"algorithm"``: as Algorithm 1 reads (send, receive, then solve), every neighbour in range
  is known at k = 0;
* ``"original"``: as the authors' simulation framework ran it, which calls every controller
  *before* the network delivers messages: at k = 0 the neighbour set is empty, from k = 1 on
  each agent uses what was sent at the end of the previous step. The paper's figures and
  Table 1 come from this start-up (the stored obstacle run records 0 neighbours for all 20
  robots at k = 0)."""


def check_startup(startup: str) -> None:
    if startup not in STARTUPS:
        raise ValueError(f"startup must be one of {STARTUPS}, got {startup!r}")


def neighbours_known(startup: str, k: int) -> bool:
    """Whether a controller at control step ``k`` knows its neighbours (see :data:`STARTUPS`)."""
    return k > 0 or startup == "algorithm"


class FlockingPolicy(ABC):
    """Base class: ``reset(env)`` then ``act(observations)`` every step."""

    obs_mode: str = "local"
    """Observation mode of the env this policy reads ("local" or "flat")."""
    name: str = "policy"
    """Short name used in tables and file names."""
    env_kwargs: dict[str, Any] = {}
    """Env settings this policy expects beyond ``obs_mode`` (e.g. the controllers' ``dtype="float64"``), for
    ``flockenv.parallel_env(obs_mode=policy.obs_mode, **policy.env_kwargs)``."""

    def __init__(self) -> None:
        self.agents: list[str] = []
        self.model: Dynamics | None = None
        self.scenario: Scenario | None = None
        self.info: dict[str, dict[str, Any]] = {}
        """Per-agent diagnostics of the last ``act`` call (merged into the step's infos by rollouts)."""

    @property
    def dt(self) -> float | None:
        """Sampling time [s] this policy is designed for; None = any (the env's)."""
        return None

    def reset(self, env: Any) -> None:
        """Bind to ``env`` (a FlockingEnv, possibly wrapped: its ``unwrapped.settings``, the checked
        :class:`~flockenv.settings.SwarmSettings`) and clear all memory."""
        base = getattr(env, "unwrapped", env)
        settings = getattr(base, "settings", None)
        if not isinstance(settings, SwarmSettings):
            raise TypeError(f"{type(self).__name__}.reset needs a flocking env (its unwrapped env has the "
                            f"SwarmSettings as .settings), got {type(base).__name__}")
        if settings.obs_mode != self.obs_mode:
            raise ValueError(f"{type(self).__name__} reads obs_mode={self.obs_mode!r} observations, "
                             f"but the env has obs_mode={settings.obs_mode!r}")
        env_dt = settings.scenario.dt
        if self.dt is not None and not np.isclose(env_dt, self.dt):
            raise ValueError(f"{getattr(self, 'name', type(self).__name__)} runs at dt={self.dt} s but the env at "
                             f"dt={env_dt} s: build the env with dt=policy.dt (policies.registry.make_env does)")
        dtype = self.env_kwargs.get("dtype")
        if dtype is not None and np.dtype(dtype) != settings.dtype:
            warnings.warn(f"{type(self).__name__} expects dtype={dtype!r} observations, the env gives "
                          f"{settings.dtype}: its inputs are rounded, and results differ from the "
                          f"reference runs (make the env with dtype={dtype!r})", stacklevel=2)
        self.agents = list(base.possible_agents)
        self.index = {a: i for i, a in enumerate(self.agents)}
        self.model = settings.model
        self.scenario = settings.scenario
        self.info = {}

    def act(self, observations: dict[str, Any]) -> dict[str, np.ndarray]:
        """One action per agent in ``observations`` (:meth:`act_batch` on their rows, stacked)."""
        self._check_bound()
        agents = list(observations)
        if not agents:
            return {}
        self._rows(agents, len(agents))  # unknown agents named before anything is stacked
        u = self.act_batch(stack_observations([observations[a] for a in agents]), agents)
        return {a: u[r] for r, a in enumerate(agents)}

    @abstractmethod
    def act_batch(self, observations: Any, agents: list[str] | None = None) -> np.ndarray:
        """The inputs (N, m) of the agents ``agents`` (default: every agent of the env, in order) from their
        observations as columns: an (N, D) array (``obs_mode="flat"``) or a dict of (N, ...) arrays ("local")."""

    def _rows(self, agents: list[str] | None, n: int) -> list[str]:
        """The agents of ``n`` rows of observations (every agent of the env by default), checked."""
        agents = list(self.agents) if agents is None else list(agents)
        if len(agents) != n:
            raise ValueError(f"{n} rows of observations for {len(agents)} agents")
        unknown = [a for a in agents if a not in self.index]
        if unknown:
            raise ValueError(f"observations for unknown agent(s) {unknown}")
        return agents

    def stats(self) -> dict[str, Any]:
        """Counters accumulated since ``reset`` (e.g. solver failures)."""
        return {}

    def _check_bound(self) -> None:
        if self.model is None:
            raise RuntimeError(f"{type(self).__name__}.act() called before reset(env)")


def stack_observations(observations: list[Any]) -> Any:
    """Per-agent observations as columns: flat ones as one (N, D) array, local ones (dicts) as a dict of arrays."""
    if isinstance(observations[0], dict):
        return {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    return np.stack([np.asarray(o) for o in observations])
