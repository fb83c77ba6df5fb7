"""The paper's scenarios (Sec. 4) as frozen dataclasses, and their initial states.

* ``free_flocking`` (Sec. 4.1, Fig. 2): N = 10, no target, no obstacles, 50 s.
* ``obstacles`` (Sec. 4.2, Table 1, Figs. 3-4): N = 20, target (85, 85), six
  obstacles, 300 s.

Initial states are ``"paper"`` (the original runs' states, shipped in ``flockenv/data``)
or ``"random"``, drawn as Sec. 4 says from a seeded ``numpy.random.Generator``.
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass, fields, replace
from functools import cache
from importlib import resources

import numpy as np

from flockenv.validation import check_real

MAX_EPSILON = 1e100
"""The largest sigma-map parameter eps (eq. 8): sigma_eps(z) = (sqrt(1 + eps^2 z^2) - 1) / eps overflows beyond."""
PAPER_OBSTACLES = ((35.0, 35.0, 6.0), (60.0, 35.0, 3.0), (30.0, 60.0, 2.0),
                   (55.0, 55.0, 1.0), (75.0, 45.0, 2.0), (15.0, 45.0, 1.0))
"""Obstacle centres and radii (x, y, r) [m] of Sec. 4.2."""


@dataclass(frozen=True)
class Scenario:
    """A flocking task: swarm, ranges, target and obstacles. Paper values as defaults."""

    name: str
    n_agents: int
    """Number of robots N."""
    duration: float
    """Simulated time [s] of one episode (sets ``max_steps = round(duration / dt)``)."""
    target: tuple[float, float] | None = None
    """gamma-agent position q^r [m] (Sec. 3.2), or None for free flocking."""
    obstacles: tuple[tuple[float, float, float], ...] = ()
    """Static circular obstacles (x, y, r) [m] (Sec. 3.3)."""
    d: float = 7.0
    """Desired inter-agent distance d [m] (Definition 1)."""
    r_c: float = 8.4
    """Communication / interaction range r_c [m] (Sec. 2.2)."""
    r_beta: float = 8.4
    """Obstacle sensing range r_beta [m] (eq. 21)."""
    d_beta: float = 6.0
    """Desired obstacle separation d_beta [m] (eq. 24)."""
    d_l: float = 2.0
    """Look-ahead distance d_l [m] of the virtual reference (eq. 17)."""
    epsilon: float = 10.0
    """sigma-map parameter eps (eq. 8), used by the reward."""
    dt: float = 0.3
    """Sampling time T [s] (Sec. 4.1)."""
    mass: float = 1.0
    """Robot mass M [kg] (eq. 30)."""
    inertia: float = 0.25
    """Robot inertia I_z [kg m^2] (eq. 30)."""
    u_max: tuple[float, float] = (1.0, 1.0)
    """Input bounds (F_max [N], tau_max [N m]) (eq. 16)."""
    init_low: tuple[float, float] = (0.0, 0.0)
    """Lower corner of the box of random initial positions [m]."""
    init_high: tuple[float, float] = (25.0, 25.0)
    """Upper corner of the box of random initial positions [m]."""
    init_speed: float = 1.0
    """Random initial speeds are drawn from [-init_speed, init_speed] [m/s]."""
    min_separation: float = 0.0
    """Random initial positions at least this far apart [m] (0: independent uniform draws, as Sec. 4,
    which can place two robots 0.3 m apart; e.g. 2.0 to judge collisions of random starts fairly)."""
    paper_states: str | None = None
    """Name of the shipped file of the original initial states, if any."""

    def __post_init__(self) -> None:
        if isinstance(self.n_agents, bool) or not isinstance(self.n_agents, numbers.Integral) or self.n_agents < 1:
            raise ValueError(f"n_agents must be a positive integer, got {self.n_agents!r}")
        object.__setattr__(self, "n_agents", int(self.n_agents))  # numpy's ints too (frozen: set once, here)
        for name in ("duration", "d", "r_c", "r_beta", "d_l", "epsilon", "dt", "mass", "inertia"):
            value = check_real(name, getattr(self, name))
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be positive and finite, got {value}")
        for name in ("d_beta", "init_speed", "min_separation"):
            value = check_real(name, getattr(self, name))
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        for name in ("duration", "d", "r_c", "r_beta", "d_l", "epsilon", "dt", "mass", "inertia", "d_beta",
                     "init_speed", "min_separation"):  # floats (an int such as 10**30 is no numpy number)
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.epsilon > MAX_EPSILON:
            raise ValueError(f"epsilon must be at most {MAX_EPSILON:g} (the sigma-map of eq. 8 overflows beyond), "
                             f"got {self.epsilon}")
        if self.d >= self.r_c:
            raise ValueError(f"desired distance d={self.d} must be smaller than r_c={self.r_c}")
        u_max = _pair("u_max", self.u_max)
        if not np.all(u_max > 0):
            raise ValueError(f"u_max must be a pair of positive bounds (F_max, tau_max), got {self.u_max}")
        low, high = _pair("init_low", self.init_low), _pair("init_high", self.init_high)
        if not np.all(low <= high):
            raise ValueError(f"init_low {self.init_low} must not exceed init_high {self.init_high}")
        if self.n_agents > 1 and self.min_separation > float(np.hypot(*(high - low))):
            raise ValueError(f"min_separation={self.min_separation} m is more than the diagonal of the box of random "
                             f"starts {self.init_low}-{self.init_high}: no two of {self.n_agents} robots fit")
        if self.obstacles is None:
            object.__setattr__(self, "obstacles", ())  # None: no obstacles (frozen: set once, here)
        obstacles = _obstacle_rows(self.obstacles)
        if np.any(obstacles[:, 2] <= 0):
            raise ValueError(f"obstacles must be (x, y, r) rows with r > 0, got {self.obstacles}")
        if self.target is not None:
            _pair("target", self.target)

    @property
    def obstacle_array(self) -> np.ndarray:
        """Obstacles as a (K, 3) array."""
        return np.asarray(self.obstacles, dtype=float).reshape(-1, 3)

    @property
    def target_array(self) -> np.ndarray | None:
        return None if self.target is None else np.asarray(self.target, dtype=float)

    @property
    def max_steps(self) -> int:
        return max(1, int(round(self.duration / self.dt)))

    def with_options(self, **overrides: object) -> Scenario:
        """A copy with some fields replaced; unknown names raise a TypeError naming them."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise TypeError(f"unknown scenario option(s) {unknown}; valid: {sorted(names)}")
        if "obstacles" in overrides:
            rows = _obstacle_rows(overrides["obstacles"])  # None: no obstacles
            overrides["obstacles"] = tuple(tuple(float(v) for v in row) for row in rows)
        for name in ("target", "u_max", "init_low", "init_high"):
            if name in overrides and overrides[name] is not None:
                overrides[name] = tuple(float(v) for v in _pair(name, overrides[name]))
        if "n_agents" in overrides and overrides["n_agents"] != self.n_agents:
            overrides.setdefault("paper_states", None)
        return replace(self, **overrides)


def _pair(name: str, value: object) -> np.ndarray:
    """``value`` as a finite float array of shape (2,); ``ValueError`` naming ``name`` otherwise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair of real numbers, got {value!r}") from None
    if arr.shape != (2,) or np.asarray(value).dtype.kind not in "iuf" or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a pair of finite real numbers, got {value!r}")
    return arr


def _obstacle_rows(obstacles: object) -> np.ndarray:
    """Obstacles as a finite (K, 3) float array of rows (x, y, r); ``ValueError`` for any other shape."""
    if isinstance(obstacles, (str, bytes, dict)):
        raise ValueError(f"obstacles must be (K, 3) rows (x, y, r), got {obstacles!r}")
    if obstacles is None or (hasattr(obstacles, "__len__") and len(obstacles) == 0):
        return np.zeros((0, 3))
    try:
        arr = np.asarray(obstacles, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"obstacles must be (K, 3) rows (x, y, r), got {obstacles!r}") from None
    if arr.ndim != 2 or arr.shape[1] != 3 or np.asarray(obstacles).dtype.kind not in "iuf" \
            or not np.all(np.isfinite(arr)):
        raise ValueError(f"obstacles must be a finite (K, 3) array of rows (x, y, r), got shape {arr.shape}: "
                         f"{obstacles!r}")
    return arr


def free_flocking(**overrides: object) -> Scenario:
    """Sec. 4.1: ten robots form an alpha-lattice; no gamma- or beta-agents."""
    base = Scenario(name="free_flocking", n_agents=10, duration=50.0,
                    init_low=(0.0, 0.0), init_high=(25.0, 25.0), paper_states="initial_states_10.json")
    return base.with_options(**overrides)


def obstacles(**overrides: object) -> Scenario:
    """Sec. 4.2: twenty robots reach (85, 85) through a cluster of six obstacles."""
    base = Scenario(name="obstacles", n_agents=20, duration=300.0, target=(85.0, 85.0),
                    obstacles=PAPER_OBSTACLES, init_low=(-15.0, -15.0), init_high=(15.0, 15.0),
                    paper_states="initial_states_20.json")
    return base.with_options(**overrides)


SCENARIOS = {"free_flocking": free_flocking, "obstacles": obstacles}


def make_scenario(scenario: str | Scenario, **overrides: object) -> Scenario:
    """A scenario by name (``free_flocking``, ``obstacles``) or a given one, with overrides."""
    if isinstance(scenario, Scenario):
        return scenario.with_options(**overrides)
    if not isinstance(scenario, str) or scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIOS)}")
    return SCENARIOS[scenario](**overrides)


@cache
def _load_paper_states(filename: str) -> np.ndarray:
    text = resources.files("flockenv").joinpath("data", filename).read_text()
    return np.asarray(json.loads(text)["states"], dtype=float)


def scaled_start_box(scenario: Scenario, n_agents: int) -> dict[str, object]:
    """Scenario options of ``n_agents`` robots at ``scenario``'s density: its random start box grown (or shrunk)
    about its centre by sqrt(n_agents / scenario.n_agents) per side."""
    low, high = np.asarray(scenario.init_low, float), np.asarray(scenario.init_high, float)
    centre, half = (low + high) / 2, (high - low) / 2 * math.sqrt(n_agents / scenario.n_agents)
    return {"n_agents": n_agents, "init_low": (centre - half).tolist(), "init_high": (centre + half).tolist()}


def paper_initial_states(scenario: Scenario) -> np.ndarray:
    """The original runs' initial states (N, 5) rows [qx, qy, psi, v, omega]."""
    if scenario.paper_states is None:
        raise ValueError(f"scenario {scenario.name!r} with n_agents={scenario.n_agents} has no paper initial "
                         "states; use initial_states='random' or pass an array")
    states = _load_paper_states(scenario.paper_states).copy()
    if len(states) != scenario.n_agents:
        raise ValueError(f"the paper's initial states hold {len(states)} robots, scenario asks for {scenario.n_agents}")
    return states


MAX_PLACEMENT_DRAWS = 10_000
"""Draws per robot before :func:`random_initial_states` gives up on ``min_separation``."""


def random_initial_states(scenario: Scenario, rng: np.random.Generator, state_dim: int = 5) -> np.ndarray:
    """States drawn as Sec. 4: q in the box, psi in [0, 2 pi], v in [-1, 1], omega = 0.

    For the double integrator (state_dim 4) the velocity is v [cos psi, sin psi]. With
    ``scenario.min_separation`` > 0 a robot placed closer than that to an earlier one is drawn again
    (the same states as without it when no two robots are that close); ``ValueError`` if the box is too
    small for the swarm.
    """
    n = scenario.n_agents
    q = rng.uniform(scenario.init_low, scenario.init_high, size=(n, 2))
    if scenario.min_separation > 0:
        q = _separated(q, scenario, rng)
    psi = rng.uniform(0.0, 2.0 * np.pi, size=n)
    v = rng.uniform(-scenario.init_speed, scenario.init_speed, size=n)
    if state_dim == 5:
        return np.column_stack([q, psi, v, np.zeros(n)])
    if state_dim == 4:
        return np.column_stack([q, v * np.cos(psi), v * np.sin(psi)])
    raise ValueError(f"no random initial states for state dimension {state_dim}")


def _separated(q: np.ndarray, scenario: Scenario, rng: np.random.Generator) -> np.ndarray:
    """``q`` with every robot closer than ``min_separation`` to an earlier one drawn again in the box."""
    q = q.copy()
    for i in range(1, len(q)):
        for _ in range(MAX_PLACEMENT_DRAWS):
            if np.min(np.linalg.norm(q[:i] - q[i], axis=1)) >= scenario.min_separation:
                break
            q[i] = rng.uniform(scenario.init_low, scenario.init_high)
        else:
            raise ValueError(f"cannot place {len(q)} robots {scenario.min_separation} m apart in the box "
                             f"{scenario.init_low}-{scenario.init_high}: widen it or lower min_separation")
    return q


def clear_random_start(scenario: Scenario, seed: int, clearance: float) -> tuple[np.ndarray, int]:
    """The env's random start of ``seed`` (:func:`random_initial_states` of the generator ``reset(seed=seed)``
    seeds) with every robot closer than ``clearance`` [m] to an obstacle's boundary (or inside it) placed again,
    uniformly in the start box, at least ``clearance`` outside every obstacle and ``scenario.min_separation`` from
    every other robot (a second generator, seeded ``[seed, 1]``). A start box grown for a large swarm at the paper's
    density (:func:`scaled_start_box`, from N = 160 on) covers obstacles, and a start inside one is an obstacle entry
    no controller avoids. Returns the states and how many robots were placed again (0: the env's own start)."""
    from flockenv.geometry import beta_agents

    states = random_initial_states(scenario, np.random.default_rng(seed))
    obstacles = scenario.obstacle_array
    if not len(obstacles):
        return states, 0
    rng = np.random.default_rng([seed, 1])
    moved = 0
    for i in range(len(states)):
        if beta_agents(states[i:i + 1, :2], obstacles)[1].min() >= clearance:
            continue
        moved += 1
        others = np.delete(states[:, :2], i, axis=0)
        for _ in range(MAX_PLACEMENT_DRAWS):
            q = rng.uniform(scenario.init_low, scenario.init_high)
            if beta_agents(q[None], obstacles)[1].min() >= clearance and \
                    (not len(others) or np.linalg.norm(others - q, axis=1).min() >= scenario.min_separation):
                states[i, :2] = q
                break
        else:
            raise ValueError(f"cannot place robot {i} of {len(states)} {clearance} m clear of the obstacles in the "
                             f"box {scenario.init_low}-{scenario.init_high}")
    return states, moved


def initial_states(scenario: Scenario, spec: str | np.ndarray, rng: np.random.Generator,
                   state_dim: int = 5) -> np.ndarray:
    """Initial states from ``"paper"``, ``"random"`` or an explicit (N, n) array."""
    if isinstance(spec, str):
        if spec == "paper":
            states = paper_initial_states(scenario)
            if state_dim == 4:  # same positions and velocities for a double integrator
                states = np.column_stack([states[:, :2], states[:, 3:4] * np.cos(states[:, 2:3]),
                                          states[:, 3:4] * np.sin(states[:, 2:3])])
            return states
        if spec == "random":
            return random_initial_states(scenario, rng, state_dim)
        raise ValueError(f"initial_states must be 'paper', 'random' or an array, got {spec!r}")
    try:
        states = np.array(spec, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"initial_states must be 'paper', 'random' or an ({scenario.n_agents}, {state_dim}) array "
                         f"of real numbers, got {spec!r}") from None
    if states.shape != (scenario.n_agents, state_dim):
        raise ValueError(f"initial_states must have shape ({scenario.n_agents}, {state_dim}), got {states.shape}")
    if not np.all(np.isfinite(states)):
        raise ValueError("initial_states contain NaN or inf")
    return states


__all__ = ["Scenario", "check_real", "free_flocking", "obstacles", "SCENARIOS", "make_scenario", "initial_states",
           "paper_initial_states", "random_initial_states", "clear_random_start", "scaled_start_box", "PAPER_OBSTACLES"]
