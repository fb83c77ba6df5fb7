"""The flocking environment: a PettingZoo ParallelEnv of N robots (eq. 30)."""

from __future__ import annotations

import difflib
import functools
import itertools
import math
import numbers
import warnings
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from flockenv import metrics, scenarios
from flockenv.dynamics import Dynamics, make_dynamics
from flockenv.features import (
    NEIGHBOUR_FEATURES,
    OBSTACLE_FEATURES,
    TARGET_FEATURES,
    Geometry,
    choose_neighbour_search,
    flat_observations,
    nearest_beta,
    reward_terms,
    swarm_geometry,
)
from flockenv.geometry import beta_agents, lookahead_reference, rotate_to_body, sigma_map_scalar
from flockenv.render import SwarmRenderer
from flockenv.rewards import TERM_NAMES, RewardConfig
from flockenv.scenarios import Scenario, check_real, initial_states, make_scenario

OBS_MODES = ("flat", "local")
INFO_MODES = ("full", "minimal", "verbose")
DTYPES = ("float32", "float64")
RESET_OPTIONS = ("initial_states",)
"""The keys ``reset(options=...)`` accepts."""
SWARM_INFO_KEYS = ("t", "J_q", "d_a", "d_o", "n_edges", "connected", "centroid_to_target")
"""Swarm metrics in every agent's info (the same values for all agents)."""
SUMMARY_INFO_KEYS = tuple(f"summary_{name}" for name in
                          ("d_a_final", "min_d_a", "min_d_o", "t_o", "rms_input", "J_q_final"))
"""The :class:`~flockenv.metrics.EpisodeSummary` of the episode so far (Table 1's metrics at the last step)."""
AGENT_INFO_KEYS = ("n_neighbours", "saturated", "saturation_count")
"""Per-agent entries of the info."""
REWARD_INFO_KEYS = tuple(f"reward_{name}" for name in TERM_NAMES)
"""The reward terms of :class:`~flockenv.rewards.RewardConfig`, one key each (their sum is the reward)."""
INFO_KEYS = SWARM_INFO_KEYS + SUMMARY_INFO_KEYS + AGENT_INFO_KEYS + REWARD_INFO_KEYS
"""Every key of ``infos="full"``, at every step and at reset: numbers only (bool, int or float)."""
__all__ = ["AGENT_INFO_KEYS", "DTYPES", "FlockingEnv", "INFO_KEYS", "INFO_MODES", "NEIGHBOUR_FEATURES",
           "OBSTACLE_FEATURES", "OBS_MODES", "REWARD_INFO_KEYS", "RESET_OPTIONS", "SUMMARY_INFO_KEYS",
           "SWARM_INFO_KEYS", "TARGET_FEATURES"]


class FlockingEnv(ParallelEnv, EzPickle):
    """Swarm of nonholonomic robots flocking among obstacles towards a target.

    ## Description
    N robots with the dynamics of eq. 30 of "Nonlinear Distributed Model Predictive
    Flocking with Obstacle Avoidance" (forward Euler, ``psi+ = psi + T omega``) form an
    alpha-lattice with inter-agent distance ``d`` (Sec. 3.1), optionally reach a static
    gamma-agent (Sec. 3.2) and avoid static circular obstacles that appear to each robot as
    beta-agents (Sec. 3.3). Scenarios: ``free_flocking`` (Sec. 4.1) and ``obstacles`` (Sec. 4.2).

    ## Action Space
    ``Box(-u_max, u_max, (2,), float32)`` per agent: force F [N] and torque tau [N m]
    (``[ax, ay]`` for the double integrator). Finite actions outside the box saturate, as a
    real actuator does, and are counted in ``infos[agent]["saturated"]``. NaN/inf, a wrong
    shape, a missing or an unknown agent raise ``ValueError`` naming the agent.

    ## Observation Space
    ``obs_mode="flat"`` (default, for learning): ``Box(-inf, inf, (2 + 6K + 4K_o + 4,), float32)``,
    egocentric, in the body frame of the robot (rotated by psi):

    | index | meaning |
    |---|---|
    | 0-1 | own speed v [m/s] and yaw rate omega [rad/s] (double integrator: own velocity) |
    | 2+6k .. 7+6k | k-th nearest neighbour within r_c: relative position (2), relative velocity (2), |
    |              | (abs(q_ij) - d)/d, mask |
    | 2+6K+4m .. | m-th nearest beta-agent within r_beta: relative position (2), (abs(q_io) - d_beta)/d_beta, mask |
    | last 4 | look-ahead vector to the target (eq. 17) (2), distance to the target / 100 [m], mask |

    Missing neighbours, beta-agents or target are zero with mask 0.

    ``obs_mode="local"``: a ``Dict`` with what an agent of Algorithm 1 senses, absolute
    world-frame values (float32, or float64 with ``dtype="float64"``, which the controllers'
    reference runs use): ``state`` (n,), ``neighbour_ids`` (K,) agent indices (-1 pads),
    ``neighbour_states`` (K, n), ``neighbour_mask`` (K,), ``beta_points`` (K_o, 2) (eqs. 21-22),
    ``beta_mask`` (K_o,), ``target`` (2,) and ``target_mask`` (1,). Neighbours are the K nearest
    with centre distance < r_c, nearest first. K and K_o are at least 1 (a slot with mask 0 where
    there is nothing to sense, e.g. no obstacles or a single robot): no space has size zero.

    ``state()``: the stacked states (N n,) of all robots, ``state_space`` a float32 ``Box`` (float64 with
    ``dtype="float64"``), e.g. for a centralised critic (MAPPO).

    ## Rewards
    Per agent, the sum of the terms of :class:`~flockenv.rewards.RewardConfig` (lattice
    deviation via the sigma-map, goal tracking, progress, alignment, obstacle clearance,
    input effort, collision penalty); every term is in ``infos[agent]["reward_<term>"]``.

    ## Starting State
    ``initial_states="paper"``: the original runs' states (shipped with the package);
    ``"random"``: positions uniform in the scenario's box, psi in [0, 2 pi], v in [-1, 1],
    omega = 0 (Sec. 4), from the generator seeded by ``reset(seed=...)``; or an (N, n) array.
    ``"auto"`` (default) is ``"paper"`` when the scenario has paper states, else ``"random"``.

    ## Episode End
    * Truncation: ``max_steps`` steps (default ``round(duration / dt)``; ``max_cycles`` is an alias).
    * Termination: only with ``RewardConfig(terminate_on_collision=True)``, at a collision.

    ## Infos
    ``infos="full"`` (default): a flat dict of numbers (bool, int, float) per agent with the same keys
    (:data:`INFO_KEYS`) at reset and at every step, so that every RL client can tensorise it:

    * swarm metrics (:data:`SWARM_INFO_KEYS`): ``t``, ``J_q`` (eq. 31), ``d_a``, ``d_o``, ``n_edges``
      (undirected), ``connected``, ``centroid_to_target``. No NaN: J_q without an edge, d_a without a pair,
      d_o without a detected obstacle and ``centroid_to_target`` without a target are inf;
    * the episode so far (:data:`SUMMARY_INFO_KEYS`): ``summary_d_a_final``, ``summary_min_d_a``,
      ``summary_min_d_o``, ``summary_t_o``, ``summary_rms_input``, ``summary_J_q_final``, the fields of
      :class:`flockenv.metrics.EpisodeSummary` kept online; at the last step, Table 1's metrics of the episode;
    * per agent (:data:`AGENT_INFO_KEYS`): ``n_neighbours``, ``saturated``, ``saturation_count``, and each
      reward term as ``reward_<term>`` (:data:`REWARD_INFO_KEYS`, 0 at reset).

    ``infos="verbose"`` adds ``neighbours`` (the names of the agents within r_c, a list). ``infos="minimal"``
    gives empty dicts but the ``summary_*`` keys at the last step: building N dicts a step is the largest
    cost of a large swarm's step (about 60% at N = 1000); the swarm metrics stay available through
    :meth:`swarm_metrics`, the summary through :meth:`episode_summary`. No key is ``"episode"``, which
    SB3's Monitor and gymnasium's ``RecordEpisodeStatistics`` claim.

    ## Arguments
    | argument | default | meaning |
    |---|---|---|
    | scenario | "obstacles" | name or :class:`~flockenv.scenarios.Scenario` |
    | n_agents | scenario's | number of robots |
    | initial_states | "auto" | "paper", "random", "auto" or an (N, n) array |
    | obs_mode | "flat" | "flat" or "local" |
    | dt | scenario's (0.3 s) | sampling time T [s] |
    | max_steps | duration / dt | truncation step (``max_cycles``: the same, PettingZoo's name) |
    | render_mode | None | "rgb_array" or "human" (a live window, drawn every step; a warning without a display) |
    | render_speed | 1.0 | real-time factor of ``render_mode="human"`` (10: ten simulated seconds per second) |
    | dynamics | "unicycle" | "unicycle" (eq. 30) or "double_integrator" |
    | max_neighbours | flat 6, local max(1, min(N-1, 32)) | K (local: >= 1) |
    | max_obstacles | flat 2, local max(1, number of obstacles) | K_o (local: >= 1) |
    | reward | RewardConfig() | reward weights |
    | transient_skip | 5.0 | seconds left out of ``min_d_a`` in the episode summary |
    | position_noise | 0.0 | std [m] of Gaussian noise on sensed positions (own and neighbours') |
    | state_noise | 0.0 | std of Gaussian noise on the other sensed states (psi [rad], v [m/s], omega [rad/s]) |
    | actuator_noise | 0.0 | std of Gaussian noise added to the commanded inputs before saturation |
    | infos | "full" | "full", "verbose" or "minimal" (see Infos) |
    | dtype | "float32" | float type of ``state()`` and of the local observations: "float32" or "float64" |
    | record_trajectory | True | keep every state and input for :meth:`trajectory` (off: constant memory) |
    | **options | | Scenario fields: obstacles, target, d, r_c, r_beta, d_beta, d_l, u_max, ... |

    >>> import flockenv
    >>> env = flockenv.parallel_env(scenario="obstacles", obs_mode="local")
    >>> observations, infos = env.reset(seed=0)
    >>> actions = {agent: env.action_space(agent).sample() for agent in env.agents}
    >>> observations, rewards, terminations, truncations, infos = env.step(actions)
    """

    metadata = {"name": "flocking_v0", "render_modes": ["human", "rgb_array"], "render_fps": 10,
                "is_parallelizable": True}

    def __init__(self, scenario: str | Scenario = "obstacles", n_agents: int | None = None,
                 initial_states: str | np.ndarray = "auto", obs_mode: str = "flat",
                 dt: float | None = None, max_steps: int | None = None, render_mode: str | None = None,
                 dynamics: str = "unicycle", max_neighbours: int | None = None,
                 max_obstacles: int | None = None, reward: RewardConfig | None = None,
                 transient_skip: float = 5.0, position_noise: float = 0.0, state_noise: float = 0.0,
                 actuator_noise: float = 0.0, infos: str = "full", render_speed: float = 1.0,
                 dtype: str = "float32", record_trajectory: bool = True, max_cycles: int | None = None,
                 **options: Any) -> None:
        EzPickle.__init__(self, scenario=scenario, n_agents=n_agents, initial_states=initial_states,
                          obs_mode=obs_mode, dt=dt, max_steps=max_steps, render_mode=render_mode,
                          position_noise=position_noise, state_noise=state_noise, actuator_noise=actuator_noise,
                          dynamics=dynamics, max_neighbours=max_neighbours, max_obstacles=max_obstacles,
                          reward=reward, transient_skip=transient_skip, infos=infos, render_speed=render_speed,
                          dtype=dtype, record_trajectory=record_trajectory, max_cycles=max_cycles, **options)
        if max_cycles is not None:  # PettingZoo's name for the truncation step
            if max_steps is not None and max_steps != max_cycles:
                raise ValueError(f"max_cycles={max_cycles!r} is an alias of max_steps={max_steps!r}; give one of them")
            max_steps = max_cycles
        overrides = dict(options)
        if n_agents is not None:
            overrides["n_agents"] = n_agents
        if dt is not None:
            overrides["dt"] = dt
        self.scenario: Scenario = make_scenario(scenario, **overrides)
        sc = self.scenario
        self._check_modes(obs_mode, render_mode, render_speed, infos, record_trajectory)
        self.dtype = _float_dtype(dtype)
        self.record_trajectory = bool(record_trajectory)
        self.obs_mode = obs_mode
        self.info_mode = infos
        self.render_mode = render_mode
        self.model: Dynamics = make_dynamics(dynamics, sc.dt, sc.mass, sc.inertia, sc.u_max)
        self.dt = sc.dt
        steps_name = "max_steps" if max_cycles is None else "max_cycles"
        self.max_steps = sc.max_steps if max_steps is None else _count(steps_name, max_steps, minimum=1)
        if reward is not None and not isinstance(reward, RewardConfig):
            raise ValueError(f"reward must be a RewardConfig, got {type(reward).__name__}")
        self.reward_config = reward if reward is not None else RewardConfig()
        self.transient_skip = check_real("transient_skip", transient_skip)
        if not np.isfinite(self.transient_skip) or self.transient_skip < 0:
            raise ValueError(f"transient_skip must be a finite number of seconds >= 0, got {transient_skip!r}")
        for name, value in (("position_noise", position_noise), ("state_noise", state_noise),
                            ("actuator_noise", actuator_noise)):
            if not np.isfinite(check_real(name, value)) or value < 0:
                raise ValueError(f"{name} must be a finite standard deviation >= 0, got {value}")
        self.position_noise = float(position_noise)
        self.state_noise = float(state_noise)
        self.actuator_noise = float(actuator_noise)
        self._initial_spec = self._checked_initial_spec(initial_states)
        self.n_obstacles = len(sc.obstacles)
        self.max_neighbours, self.max_obstacles = self._observation_slots(max_neighbours, max_obstacles)
        self._warn_about_layout()
        self._make_spaces()
        self._obstacles = sc.obstacle_array
        self._target = sc.target_array
        self._sigma_d = float(sigma_map_scalar(sc.d, sc.epsilon))
        self._sigma_d_beta = float(sigma_map_scalar(sc.d_beta, sc.epsilon))
        self._rng = np.random.default_rng()
        self._renderer = SwarmRenderer(render_mode, dt=sc.dt, realtime_factor=float(render_speed)) \
            if render_mode is not None else None
        self._x = np.zeros((sc.n_agents, self.model.state_dim))
        self._geo: Geometry | None = None
        self._summary = metrics.RunningSummary(1, sc.n_agents, sc.dt, self.transient_skip, sc.r_beta)

    def _check_modes(self, obs_mode: str, render_mode: str | None, render_speed: float, infos: str,
                     record_trajectory: bool) -> None:
        """``ValueError`` naming the argument for an unknown mode or a bad render speed / log switch."""
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if not (np.isfinite(check_real("render_speed", render_speed)) and render_speed > 0):
            raise ValueError(f"render_speed must be a positive real-time factor, got {render_speed!r}")
        if infos not in INFO_MODES:
            raise ValueError(f"infos must be one of {INFO_MODES}, got {infos!r}")
        if not isinstance(record_trajectory, (bool, np.bool_)):
            raise ValueError(f"record_trajectory must be True or False, got {record_trajectory!r}")

    def _checked_initial_spec(self, initial_states: str | np.ndarray) -> str | np.ndarray:
        """``"paper"``, ``"random"`` or a private (N, n) copy; ``"auto"`` resolved. Paper states and arrays are
        checked now (wrong shape, NaN, none shipped), not at the first reset."""
        sc = self.scenario
        if isinstance(initial_states, str):
            if initial_states == "auto":
                initial_states = "paper" if sc.paper_states is not None else "random"
            elif initial_states not in ("paper", "random"):
                raise ValueError(f"initial_states must be 'paper', 'random', 'auto' or an array, "
                                 f"got {initial_states!r}")
        if isinstance(initial_states, str) and initial_states == "random":
            return initial_states
        checked = scenarios.initial_states(sc, initial_states, np.random.default_rng(0), self.model.state_dim)
        return initial_states if isinstance(initial_states, str) else checked

    def _observation_slots(self, max_neighbours: int | None, max_obstacles: int | None) -> tuple[int, int]:
        """K and K_o. Local observations keep at least one (masked) slot: a zero-size Box has no encoder in
        most RL libraries."""
        n, flat = self.scenario.n_agents, self.obs_mode == "flat"
        default_k = 6 if flat else max(1, min(n - 1, 32))
        default_ko = 2 if flat else max(1, self.n_obstacles)
        least = 0 if flat else 1
        return (default_k if max_neighbours is None else _count("max_neighbours", max_neighbours, least),
                default_ko if max_obstacles is None else _count("max_obstacles", max_obstacles, least))

    def _make_spaces(self) -> None:
        """Agent names and every space: actions ``Box(-u_max, u_max)``, observations, ``state_space``."""
        sc = self.scenario
        n = sc.n_agents
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self._agent_set = frozenset(self.possible_agents)
        self._search = choose_neighbour_search(n)  # all pairs for small swarms, a grid of cells above
        self.agents: list[str] = []
        u_max = np.asarray(sc.u_max, dtype=np.float32)
        self._u_max = np.asarray(sc.u_max, dtype=float)
        self._u_low = -self._u_max
        self._action_space = gymnasium.spaces.Box(-u_max, u_max, dtype=np.float32)
        self._observation_space = self._make_observation_space()
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._observation_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, self._action_space)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (n * self.model.state_dim,), dtype=self.dtype)

    # ------------------------------------------------------------------ spaces

    def _make_observation_space(self) -> gymnasium.spaces.Space:
        n, k, ko = self.scenario.n_agents, self.max_neighbours, self.max_obstacles
        if self.obs_mode == "flat":
            size = 2 + NEIGHBOUR_FEATURES * k + OBSTACLE_FEATURES * ko + TARGET_FEATURES
            return gymnasium.spaces.Box(-np.inf, np.inf, (size,), dtype=np.float32)
        nx = self.model.state_dim
        box = functools.partial(gymnasium.spaces.Box, -np.inf, np.inf, dtype=self.dtype)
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

    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        self._check_agent(agent)
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        self._check_agent(agent)
        return self._action_space

    def _check_agent(self, agent: str) -> None:
        if agent not in self.agent_index:
            raise ValueError(f"unknown agent {agent!r}; agents are robot_0 .. robot_{self.scenario.n_agents - 1}")

    # ------------------------------------------------------------------ API

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
                raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
            self._rng = np.random.default_rng(seed)
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
        self._check_reset_options(options or {})
        spec = self._initial_spec
        if options and "initial_states" in options:
            spec = options["initial_states"]
        self._x = initial_states(self.scenario, spec, self._rng, self.model.state_dim)
        self.agents = list(self.possible_agents)
        self._steps = 0
        self._t = 0.0
        self._saturation_count = np.zeros(self.scenario.n_agents, dtype=np.int64)
        self._states_log = [self._x.copy()]
        self._actions_log: list[np.ndarray] = []
        self._times_log = [0.0]
        self._update_geometry()
        self._warn_inside_obstacles()
        self._summary.reset()
        self._add_sample()
        if self._renderer is not None:
            self._renderer.reset()
        observations = self._observations()
        infos = self._infos(np.zeros(self.scenario.n_agents, dtype=bool), None)
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        u = self._action_array(actions)
        if self.actuator_noise > 0:  # the actuator adds noise, then saturates
            u_applied = np.clip(u + self._rng.normal(0.0, self.actuator_noise, u.shape), -self._u_max, self._u_max)
            saturated = np.any(np.abs(u) > self._u_max, axis=1)
        else:
            u_applied = np.minimum(np.maximum(u, self._u_low), self._u_max)  # saturation (np.clip, fewer calls)
            saturated = (u_applied != u).any(axis=1)
        self._saturation_count += saturated
        self._x = self.model.step(self._x, u_applied)  # eq. 30
        self._steps += 1
        self._t = self._steps * self.dt
        if self.record_trajectory:
            self._states_log.append(self._x)  # never written in place: each step makes a new array
            self._actions_log.append(u_applied)
            self._times_log.append(self._t)
        target_dist_prev = self._geo.target_dist
        self._update_geometry()
        self._summary.add_inputs(u_applied)
        self._add_sample()
        reward, terms, collided = self._rewards(u_applied, target_dist_prev)
        terminated = bool(self.reward_config.terminate_on_collision and collided.any())
        truncated = self._steps >= self.max_steps and not terminated
        observations = self._observations()
        infos = self._infos(saturated, terms, last=terminated or truncated)
        agents = self.agents
        rewards = dict(zip(agents, reward.tolist(), strict=True))
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The states of all robots (N n,), ``state_space``'s dtype: e.g. a centralised critic's input."""
        return self._x.reshape(-1).astype(self.dtype)

    def render(self):
        if self._renderer is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        nbrs = self._geo.nbrs
        return self._renderer.draw(self.model.position(self._x), self.model.heading(self._x),
                                   (nbrs.pair_i, nbrs.pair_j), self._obstacles, self._target, self._t)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()

    # ------------------------------------------------------------------ records

    @property
    def states(self) -> np.ndarray:
        """Current states (N, n) (a copy)."""
        return self._x.copy()

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The episode so far: times (T+1,), states (T+1, N, n), applied actions (T, N, m)."""
        self._check_reset("trajectory")
        if not self.record_trajectory:
            raise RuntimeError("trajectory() needs record_trajectory=True; this env keeps no log "
                               "(episode_summary() and swarm_metrics() still work)")
        actions = np.stack(self._actions_log) if self._actions_log else np.zeros((0, len(self._x), 2))
        return np.asarray(self._times_log), np.stack(self._states_log), actions

    def swarm_metrics(self) -> dict[str, Any]:
        """The swarm entries of the infos for the current states (t, J_q, d_a, d_o, n_edges, connected,
        centroid_to_target), whatever ``infos`` is."""
        self._check_reset("swarm_metrics")
        return self._swarm_infos()

    def episode_summary(self) -> metrics.EpisodeSummary:
        """Table 1's metrics of the episode so far, kept online (:class:`flockenv.metrics.RunningSummary`:
        the values :func:`flockenv.metrics.episode_summary` gives for :meth:`trajectory`, with or without the log)."""
        self._check_reset("episode_summary")
        values = self._summary.summary_one(self._steps, self._j_q())
        return metrics.EpisodeSummary(*values, transient_skip=self.transient_skip)

    def check_action(self, agent: str, action: Any) -> np.ndarray:
        """``action`` of ``agent`` as a float array (m,); ``ValueError`` naming the agent if it is unknown, not
        numeric (complex, None, strings), of the wrong shape or not finite. ``step`` checks every action so."""
        self._check_agent(agent)
        return _checked_action(agent, action, self.model.input_dim)

    @staticmethod
    def _check_reset_options(options: dict) -> None:
        """A misspelt option (close to one of :data:`RESET_OPTIONS`) raises; any other unknown key warns, since
        PettingZoo's ``parallel_api_test`` probes ``reset(options={"options": 1})``."""
        for key in options:
            if key in RESET_OPTIONS:
                continue
            close = difflib.get_close_matches(str(key), RESET_OPTIONS, n=1, cutoff=0.6)
            if close:
                raise ValueError(f"unknown reset option {key!r}; did you mean {close[0]!r}? "
                                 f"valid: {list(RESET_OPTIONS)}")
            warnings.warn(f"reset option {key!r} is unknown and ignored; valid: {list(RESET_OPTIONS)}", stacklevel=3)

    def _add_sample(self) -> None:
        """d_a and d_o of the current states (eq. 21: the nearest beta-agent, if within r_beta) into the
        running episode summary."""
        bd = self._geo.beta_dist
        d_o = float(np.minimum.reduce(bd, axis=None)) if bd.size else math.inf
        self._summary.add_one(self._steps, float(self._geo.nbrs.swarm_min[0]),
                              d_o if d_o <= self.scenario.r_beta else math.inf)

    def _j_q(self) -> float:
        """J_q (eq. 31) of the current states."""
        return metrics.irregularity_of_distances(self._geo.nbrs.pair_dist, self.scenario.d)

    def _check_reset(self, name: str) -> None:
        if self._geo is None:
            raise RuntimeError(f"{name}() before reset(); call reset() first")

    def _warn_about_layout(self) -> None:
        """Warn about a target inside an obstacle (the swarm can never reach it)."""
        sc = self.scenario
        if sc.target is not None and len(sc.obstacles):
            obs = sc.obstacle_array
            inside = np.hypot(*(obs[:, :2] - np.asarray(sc.target)).T) < obs[:, 2]
            if inside.any():
                warnings.warn(f"the target {sc.target} lies inside obstacle(s) {obs[inside].tolist()}: "
                              "the swarm cannot reach it", stacklevel=3)

    def _warn_inside_obstacles(self) -> None:
        """Warn when a robot starts inside an obstacle (its beta-agent is undefined there, eq. 22)."""
        bd = self._geo.beta_dist
        if bd.size and (bd < 0).any():
            # one fixed text, so that Python shows it once per place rather than at every reset of a long run
            warnings.warn("robots start inside an obstacle (check initial_states, init_low and init_high)",
                          stacklevel=3)

    # ------------------------------------------------------------------ internals

    def _action_array(self, actions: dict[str, Any]) -> np.ndarray:
        """The actions as an (N, m) float array in agent order; ``ValueError`` naming the agent on bad input."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict from agent name to action, got {type(actions).__name__}")
        n, m = self.scenario.n_agents, self.model.input_dim
        if len(actions) == n and actions.keys() == self._agent_set:  # fast path: every agent, one conversion
            try:
                values = np.asarray(list(actions.values()))
            except (TypeError, ValueError):
                values = None
            if values is not None and values.dtype.kind in "fiu" and values.shape == (n, m) \
                    and np.isfinite(values).all():
                values = values.astype(float, copy=False)
                if list(actions) == self.possible_agents:
                    return values
                u = np.empty((n, m))
                u[[self.agent_index[a] for a in actions]] = values
                return u
        unknown = [a for a in actions if a not in self.agent_index]
        if unknown:
            raise ValueError(f"actions for unknown agent(s) {unknown}; live agents are {self.agents[:3]}...")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent(s) {missing[:5]}{'...' if len(missing) > 5 else ''}")
        u = np.zeros((n, m))
        for agent, action in actions.items():  # slow path: find the offending agent
            u[self.agent_index[agent]] = _checked_action(agent, action, m)
        return u

    def _update_geometry(self) -> None:
        """The :class:`~flockenv.features.Geometry` of the current states (graph, beta-agents, eq. 17)."""
        sc = self.scenario
        self._geo = swarm_geometry(self.model, self._x, sc.n_agents, sc.r_c, self.max_neighbours, self._obstacles,
                                   self._target, sc.d_l, self._search)

    def _sensed(self, x: np.ndarray) -> np.ndarray:
        """A noisy measurement of states (..., n): Gaussian noise on positions and on the other states."""
        noise = self._rng.normal(0.0, 1.0, x.shape)
        noise[..., :2] *= self.position_noise
        noise[..., 2:] *= self.state_noise
        return x + noise

    def _observations(self) -> dict[str, Any]:
        sc, model, geo = self.scenario, self.model, self._geo
        x, q = self._x, geo.q
        n, ko = len(x), self.max_obstacles
        if self.obs_mode == "flat" and not (self.position_noise > 0 or self.state_noise > 0):
            obs = flat_observations(model, x, geo, sc, ko)  # the batched env's builder
            return dict(zip(self.agents, obs, strict=True))
        # who is sensed: decided by the true positions; the K nearest neighbours and beta-agents of the geometry
        nb_idx, nb_dist = geo.nbrs.nb_idx, geo.nbrs.nb_dist
        nb_mask = nb_idx >= 0
        safe_nb = np.where(nb_mask, nb_idx, 0)
        ob_idx, ob_mask = nearest_beta(geo.beta_dist, ko, sc.r_beta)  # eq. 21
        rows = np.arange(n)[:, None]
        beta_pts = geo.beta_points[rows, ob_idx] if self.n_obstacles else np.zeros((n, ko, 2))
        has_target = self._target is not None
        x_nb = x[safe_nb]  # (N, K, n): what each agent senses of its neighbours
        if self.position_noise > 0 or self.state_noise > 0:
            # every agent measures itself and each neighbour independently; beta-agents are
            # projected from the agent's own (noisy) position estimate
            x, x_nb = self._sensed(x), self._sensed(x_nb)
            q = model.position(x)
            nb_dist = np.where(nb_mask, np.linalg.norm(model.position(x_nb) - q[:, None], axis=-1), np.inf)
            if self.n_obstacles:
                points, _ = beta_agents(q, self._obstacles)
                beta_pts = points[rows, ob_idx]
        if self.obs_mode == "local":
            # whole-swarm arrays, handed out row by row (each step's arrays are fresh, never env internals)
            dtype = self.dtype
            columns = {
                "state": x.astype(dtype),
                "neighbour_ids": nb_idx.copy(),  # not a view of the env's geometry
                "neighbour_states": np.where(nb_mask[..., None], x_nb, 0.0).astype(dtype, copy=False),
                "neighbour_mask": nb_mask.astype(np.int8),
                "beta_points": np.where(ob_mask[..., None], beta_pts, 0.0).astype(dtype, copy=False),
                "beta_mask": ob_mask.astype(np.int8),
                "target": np.tile(self._target if has_target else np.zeros(2), (n, 1)).astype(dtype, copy=False),
                "target_mask": np.full((n, 1), has_target, dtype=np.int8),
            }
            keys = list(columns)
            rows = zip(*(list(v) for v in columns.values()), strict=True)
            return {a: dict(zip(keys, row, strict=True)) for a, row in zip(self.agents, rows, strict=True)}
        heading = model.heading(x)
        vel = model.velocity(x)
        rel_q = rotate_to_body(model.position(x_nb) - q[:, None], heading[:, None])
        rel_v = rotate_to_body(model.velocity(x_nb) - vel[:, None], heading[:, None])
        nb_feat = np.concatenate([rel_q, rel_v, ((nb_dist - sc.d) / sc.d)[..., None], nb_mask[..., None]], axis=-1)
        nb_feat = np.where(nb_mask[..., None], nb_feat, 0.0)
        ob_dist = np.take_along_axis(geo.beta_dist, ob_idx, axis=1) if self.n_obstacles else np.zeros((n, ko))
        if self.n_obstacles and (self.position_noise > 0 or self.state_noise > 0):  # from the noisy position
            ob_dist = np.linalg.norm(q[:, None] - self._obstacles[ob_idx, :2], axis=-1) - self._obstacles[ob_idx, 2]
        rel_b = rotate_to_body(beta_pts - q[:, None], heading[:, None])
        d_beta = max(sc.d_beta, 1e-9)
        ob_feat = np.concatenate([rel_b, ((ob_dist - sc.d_beta) / d_beta)[..., None], ob_mask[..., None]], axis=-1)
        ob_feat = np.where(ob_mask[..., None], ob_feat, 0.0)
        if has_target:
            look = rotate_to_body(lookahead_reference(q, self._target, sc.d_l) - q, heading)  # eq. 17
            tg_feat = np.column_stack([look, np.linalg.norm(self._target - q, axis=-1) / 100.0, np.ones(n)])
        else:
            tg_feat = np.zeros((n, TARGET_FEATURES))
        obs = np.concatenate([model.body_features(x), nb_feat.reshape(n, -1), ob_feat.reshape(n, -1), tg_feat],
                             axis=1).astype(np.float32)
        return {a: obs[i] for i, a in enumerate(self.agents)}

    def _rewards(self, u: np.ndarray, target_dist_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rewards (N,), the reward terms (T, N) in ``TERM_NAMES`` order and who collided (N,) bool."""
        terms, collided = reward_terms(self.model, self._x, u, self._geo, target_dist_prev, self.scenario,
                                       self.reward_config, self._sigma_d, self._sigma_d_beta)
        return np.add.reduce(terms, axis=0), terms, collided > 0

    def _swarm_infos(self) -> dict[str, Any]:
        """The swarm metrics of the current states (every agent's info holds them)."""
        geo = self._geo
        nbrs = geo.nbrs
        if self._target is not None:
            cx, cy = (np.add.reduce(geo.q, axis=0) / len(geo.q)).tolist()
            tx, ty = self._target.tolist()
            centroid_to_target = math.hypot(cx - tx, cy - ty)
        else:
            centroid_to_target = float("inf")  # not NaN: infos stay comparable
        return {
            "t": self._t,
            "J_q": self._j_q(),
            "d_a": float(nbrs.swarm_min[0]),  # = metrics.min_distance(pair_dist)
            "d_o": float(self._summary.d_o[0]),  # the nearest beta-agent if it is detected (eq. 21)
            "n_edges": len(nbrs.pair_i) // 2,
            "connected": metrics.graph_is_connected(len(self._x), nbrs.pair_i, nbrs.pair_j),
            "centroid_to_target": centroid_to_target,
        }

    def _summary_infos(self, j_q: float) -> dict[str, float]:
        """The ``summary_*`` entries: the episode so far (:data:`SUMMARY_INFO_KEYS`)."""
        return dict(zip(SUMMARY_INFO_KEYS, self._summary.summary_one(self._steps, j_q), strict=True))

    def _infos(self, saturated: np.ndarray, terms: np.ndarray | None, last: bool = False) -> dict[str, dict]:
        if self.info_mode == "minimal":
            if not last:
                return {agent: {} for agent in self.agents}
            summary = self._summary_infos(self._j_q())
            return {agent: dict(summary) for agent in self.agents}
        swarm = self._swarm_infos()
        swarm.update(self._summary_infos(swarm["J_q"]))
        nbrs = self._geo.nbrs
        n = len(self._x)
        if terms is None:
            terms = np.zeros((len(TERM_NAMES), n))
        # per-agent entries from Python lists (indexing numpy arrays element by element is slow at large N)
        columns = [nbrs.degree.tolist(), saturated.tolist(), self._saturation_count.tolist(), *terms.tolist()]
        keys = AGENT_INFO_KEYS + REWARD_INFO_KEYS
        infos = {}
        for agent, row in zip(self.agents, zip(*columns, strict=True), strict=True):
            info = swarm.copy()
            info.update(zip(keys, row, strict=True))
            infos[agent] = info
        if self.info_mode == "verbose":
            names = list(map(self.possible_agents.__getitem__, nbrs.pair_j.tolist()))  # pairs are sorted by i
            ends = list(itertools.accumulate(nbrs.degree.tolist()))
            for agent, a, b in zip(self.agents, [0, *ends[:-1]], ends, strict=True):
                infos[agent]["neighbours"] = names[a:b]
        return infos


def _count(name: str, value: Any, minimum: int) -> int:
    """``value`` as an int >= ``minimum``; ``ValueError`` naming ``name`` for a fraction, a bool or a string."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not float(value).is_integer():
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def _float_dtype(dtype: Any) -> np.dtype:
    """``dtype`` ("float32", "float64" or the numpy types) as a numpy dtype; ``ValueError`` otherwise."""
    try:
        resolved = np.dtype(dtype) if isinstance(dtype, (str, type, np.dtype)) else None
    except TypeError:
        resolved = None
    if resolved is None or resolved.name not in DTYPES:
        raise ValueError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    return resolved


def _checked_action(agent: str, action: Any, m: int) -> np.ndarray:
    """One agent's action as a float array (m,); ``ValueError`` naming the agent for a non-numeric (None,
    complex, string), wrongly shaped or non-finite action."""
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action of {agent} is not numeric: {action!r} ({err})") from None
    if raw.dtype.kind not in "fiu":
        raise ValueError(f"action of {agent} must be real numbers, got {action!r} (dtype {raw.dtype})")
    if raw.shape != (m,):
        raise ValueError(f"action of {agent} must have shape ({m},), got {raw.shape}")
    a = raw.astype(float)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action of {agent} is not finite: {a}")
    return a
