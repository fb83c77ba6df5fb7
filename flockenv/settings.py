"""The checked settings of a flocking env, and its spaces: what both env adapters are built from.

:func:`make_settings` turns the keyword arguments of :class:`~flockenv.env.FlockingEnv` (and of
:class:`~flockenv.vector.BatchedFlockingEnv`) into one frozen :class:`SwarmSettings`, raising
``ValueError`` that names the argument for a bad one; the :class:`~flockenv.core.SwarmCore` and the
spaces (:func:`observation_space`, :func:`action_space`, :func:`state_space`) come from it.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np

from flockenv import scenarios
from flockenv.dynamics import Dynamics, make_dynamics
from flockenv.neighbours import choose_neighbour_search
from flockenv.observations import observation_size
from flockenv.rewards import RewardConfig
from flockenv.scenarios import Scenario, check_real, make_scenario
from flockenv.validation import integer as count

OBS_MODES = ("flat", "local")
DTYPES = ("float32", "float64")


@dataclass(frozen=True)
class SwarmSettings:
    """Everything that fixes a flocking env's dynamics, observations and rewards (checked)."""

    scenario: Scenario
    model: Dynamics
    """The robots' dynamics (eq. 30 or the double integrator) at the scenario's dt, mass, inertia and u_max."""
    reward: RewardConfig
    max_steps: int
    """Truncation step."""
    obs_mode: str
    """"flat" or "local"."""
    max_neighbours: int
    """K, the neighbours observed."""
    max_obstacles: int
    """K_o, the beta-agents observed."""
    transient_skip: float
    """Seconds left out of ``min_d_a`` in the episode summary."""
    position_noise: float
    state_noise: float
    actuator_noise: float
    initial_spec: str | np.ndarray
    """"paper", "random" or a private (N, n) array of initial states ("auto" resolved)."""
    dtype: np.dtype
    """Float type of ``state()`` and of the local observations."""
    neighbour_search: str
    """"dense", "grid" or "kdtree" (:mod:`flockenv.neighbours`; the same neighbours)."""

    @property
    def n_agents(self) -> int:
        return self.scenario.n_agents


def make_settings(scenario: str | Scenario = "obstacles", n_agents: int | None = None,
                  initial_states: str | np.ndarray = "auto", obs_mode: str = "flat", dt: float | None = None,
                  max_steps: int | None = None, dynamics: str = "unicycle", max_neighbours: int | None = None,
                  max_obstacles: int | None = None, reward: RewardConfig | None = None, transient_skip: float = 5.0,
                  position_noise: float = 0.0, state_noise: float = 0.0, actuator_noise: float = 0.0,
                  dtype: str = "float32", max_cycles: int | None = None, neighbour_search: str = "auto",
                  **options: Any) -> SwarmSettings:
    """The :class:`SwarmSettings` of :class:`~flockenv.env.FlockingEnv`'s arguments (its table);
    ``ValueError`` naming the argument for a bad one. ``options`` are Scenario fields."""
    steps_name = "max_steps"
    if max_cycles is not None:  # PettingZoo's name for the truncation step
        if max_steps is not None and max_steps != max_cycles:
            raise ValueError(f"max_cycles={max_cycles!r} is an alias of max_steps={max_steps!r}; give one of them")
        max_steps, steps_name = max_cycles, "max_cycles"
    overrides = dict(options)
    if n_agents is not None:
        overrides["n_agents"] = n_agents
    if dt is not None:
        overrides["dt"] = dt
    sc = make_scenario(scenario, **overrides)
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
    model = make_dynamics(dynamics, sc.dt, sc.mass, sc.inertia, sc.u_max)
    if np.any(np.abs(np.asarray(sc.u_max, dtype=float)) > np.finfo(np.float32).max):
        raise ValueError(f"u_max must fit the float32 action space (at most {np.finfo(np.float32).max:.3g}), "
                         f"got {sc.u_max}")
    if reward is not None and not isinstance(reward, RewardConfig):
        raise ValueError(f"reward must be a RewardConfig, got {type(reward).__name__}")
    skip = check_real("transient_skip", transient_skip)
    if not np.isfinite(skip) or skip < 0:
        raise ValueError(f"transient_skip must be a finite number of seconds >= 0, got {transient_skip!r}")
    for name, value in (("position_noise", position_noise), ("state_noise", state_noise),
                        ("actuator_noise", actuator_noise)):
        if not np.isfinite(check_real(name, value)) or value < 0:
            raise ValueError(f"{name} must be a finite standard deviation >= 0, got {value}")
    k, ko = _observation_slots(sc, obs_mode, max_neighbours, max_obstacles)
    settings = SwarmSettings(
        scenario=sc, model=model, reward=reward if reward is not None else RewardConfig(),
        max_steps=sc.max_steps if max_steps is None else count(steps_name, max_steps, minimum=1),
        obs_mode=obs_mode, max_neighbours=k, max_obstacles=ko, transient_skip=skip,
        position_noise=float(position_noise), state_noise=float(state_noise), actuator_noise=float(actuator_noise),
        initial_spec=_checked_initial_spec(sc, model, initial_states), dtype=float_dtype(dtype),
        neighbour_search=choose_neighbour_search(sc.n_agents, neighbour_search))
    check_memory(settings)  # one swarm; BatchedFlockingEnv checks its B
    return settings


def _checked_initial_spec(sc: Scenario, model: Dynamics, initial_states: str | np.ndarray) -> str | np.ndarray:
    """``"paper"``, ``"random"`` or a private (N, n) copy; ``"auto"`` resolved. Paper states and arrays are
    checked now (wrong shape, NaN, none shipped), not at the first reset."""
    if isinstance(initial_states, str):
        if initial_states == "auto":
            initial_states = "paper" if sc.paper_states is not None else "random"
        elif initial_states not in ("paper", "random"):
            raise ValueError(f"initial_states must be 'paper', 'random', 'auto' or an array, got {initial_states!r}")
    if isinstance(initial_states, str) and initial_states == "random":
        return initial_states
    checked = scenarios.initial_states(sc, initial_states, np.random.default_rng(0), model.state_dim)
    return initial_states if isinstance(initial_states, str) else checked


PYTHON_BYTES_PER_AGENT = 4096
"""What ``FlockingEnv`` keeps per robot in Python objects, about: its name, its entries in the spaces, observation and
info dicts (a full info of ~25 numbers is ~2 kB)."""


def check_memory(settings: SwarmSettings, n_swarms: int = 1, python_bytes_per_row: int = PYTHON_BYTES_PER_AGENT,
                 available: int | None = None) -> int:
    """The bytes a step of ``n_swarms`` swarms of these settings holds, about (states, inputs, neighbour slots,
    beta-agent distances, observations, reward terms, and ``python_bytes_per_row`` per robot); ``ValueError``
    naming the sizes when that exceeds ``available`` bytes (default: 80% of this machine's memory), before
    anything is allocated, rather than a ``MemoryError`` deep inside a step."""
    n, m = settings.model.state_dim, settings.model.input_dim
    k, ko, n_obstacles = settings.max_neighbours, settings.max_obstacles, len(settings.scenario.obstacles)
    dim = observation_size(k, ko) if settings.obs_mode == "flat" else (k + 1) * (n + 1) + 3 * ko + 3
    per_row = 8 * (3 * n + 3 * m + 3 * k + 3 * n_obstacles + 2 * dim + 16) + int(python_bytes_per_row)
    rows = int(n_swarms) * settings.n_agents
    need = rows * per_row
    if available is None:
        available = _physical_memory()
        if available is None:
            return need
        available = int(0.8 * available)
    if need > available:
        sizes = f"n_envs={n_swarms} swarms of n_agents={settings.n_agents} robots" if n_swarms != 1 else \
            f"n_agents={settings.n_agents}"
        raise ValueError(f"{sizes} need about "
                         f"{need / 2**30:.1f} GiB for a step, more than the {available / 2**30:.1f} GiB available: "
                         "use fewer robots (or swarms), or fewer observation slots")
    return need


def _physical_memory() -> int | None:
    """This machine's memory in bytes, where the OS tells it (POSIX), else None."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


MAX_FREE_SLOTS = 64
"""Observation slots (neighbours, obstacles) allowed beyond what a scenario can fill (a fixed layout, e.g. a
student's K = 6 in a swarm of 3, is fine; a million slots allocated every step is refused)."""


def _observation_slots(sc: Scenario, obs_mode: str, max_neighbours: int | None,
                       max_obstacles: int | None) -> tuple[int, int]:
    """K and K_o. Local observations keep at least one (masked) slot: a zero-size Box has no encoder in
    most RL libraries."""
    n, flat = sc.n_agents, obs_mode == "flat"
    default_k = 6 if flat else max(1, min(n - 1, 32))
    default_ko = 2 if flat else max(1, len(sc.obstacles))
    least = 0 if flat else 1
    k = default_k if max_neighbours is None else count("max_neighbours", max_neighbours, least)
    ko = default_ko if max_obstacles is None else count("max_obstacles", max_obstacles, least)
    for name, value, useful in (("max_neighbours", k, n - 1), ("max_obstacles", ko, len(sc.obstacles))):
        if value > max(useful, MAX_FREE_SLOTS):  # slots no robot can ever fill, each allocated every step
            raise ValueError(f"{name}={value} slots, but at most {useful} can ever be filled here (N = {n}, "
                             f"{len(sc.obstacles)} obstacles): use at most {max(useful, MAX_FREE_SLOTS)}")
    return k, ko


def float_dtype(dtype: Any) -> np.dtype:
    """``dtype`` ("float32", "float64" or the numpy types) as a numpy dtype; ``ValueError`` otherwise."""
    try:
        resolved = np.dtype(dtype) if isinstance(dtype, (str, type, np.dtype)) else None
    except (TypeError, ValueError, SyntaxError):  # numpy parses a string as a format ("0" -> SyntaxError)
        resolved = None
    if resolved is None or resolved.name not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    return resolved


# ------------------------------------------------------------------ spaces


def action_space(settings: SwarmSettings) -> gymnasium.spaces.Box:
    """One robot's ``Box(-u_max, u_max, (2,), float32)``: force F [N] and torque tau [N m]."""
    u_max = np.asarray(settings.scenario.u_max, dtype=np.float32)
    return gymnasium.spaces.Box(-u_max, u_max, dtype=np.float32)


def observation_space(settings: SwarmSettings) -> gymnasium.spaces.Space:
    """One robot's observation space: the flat ``Box`` or the local ``Dict`` (``FlockingEnv``'s table)."""
    n, k, ko = settings.n_agents, settings.max_neighbours, settings.max_obstacles
    if settings.obs_mode == "flat":
        return gymnasium.spaces.Box(-np.inf, np.inf, (observation_size(k, ko),), dtype=np.float32)
    nx = settings.model.state_dim
    box = functools.partial(gymnasium.spaces.Box, -np.inf, np.inf, dtype=settings.dtype)
    flags = functools.partial(gymnasium.spaces.Box, 0, 1, dtype=np.int8)
    return gymnasium.spaces.Dict({
        "state": box((nx,)),
        "neighbour_ids": gymnasium.spaces.Box(-1, n - 1, (k,), dtype=np.int64),
        "neighbour_states": box((k, nx)),
        "neighbour_mask": flags((k,)),
        "beta_points": box((ko, 2)),
        "beta_mask": flags((ko,)),
        "target": box((2,)),
        "target_mask": flags((1,)),
    })


def state_space(settings: SwarmSettings) -> gymnasium.spaces.Box:
    """The stacked states (N n,) of a swarm (a centralised critic's input)."""
    return gymnasium.spaces.Box(-np.inf, np.inf, (settings.n_agents * settings.model.state_dim,),
                                dtype=settings.dtype)
