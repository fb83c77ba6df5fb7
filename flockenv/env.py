"""The flocking environment: a PettingZoo ParallelEnv of N robots (eq. 30)."""

from __future__ import annotations

import itertools
import numbers
import warnings
from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv

from flockenv import _kernels, metrics, settings
from flockenv.adapter import SwarmAdapter
from flockenv.core import (
    AGENT_INFO_KEYS,
    INFO_KEYS,
    INFO_MODES,
    RESET_OPTIONS,
    REWARD_INFO_KEYS,
    SUMMARY_INFO_KEYS,
    SWARM_INFO_KEYS,
    SwarmCore,
    check_reset_options,
)
from flockenv.observations import NEIGHBOUR_FEATURES, OBSTACLE_FEATURES, TARGET_FEATURES
from flockenv.render import SwarmRenderer
from flockenv.rewards import RewardConfig
from flockenv.scenarios import Scenario, check_real
from flockenv.settings import DTYPES, OBS_MODES

__all__ = ["AGENT_INFO_KEYS", "DTYPES", "FlockingEnv", "INFO_KEYS", "INFO_MODES", "NEIGHBOUR_FEATURES",
           "OBSTACLE_FEATURES", "OBS_MODES", "REWARD_INFO_KEYS", "RESET_OPTIONS", "SUMMARY_INFO_KEYS",
           "SWARM_INFO_KEYS", "TARGET_FEATURES"]


class FlockingEnv(SwarmAdapter, ParallelEnv, EzPickle):
    """Swarm of nonholonomic robots flocking among obstacles towards a target.

    ## Description
    N robots with the dynamics of eq. 30 of "Nonlinear Distributed Model Predictive
    Flocking with Obstacle Avoidance" (forward Euler, ``psi+ = psi + T omega``) form an
    alpha-lattice with inter-agent distance ``d`` (Sec. 3.1), optionally reach a static
    gamma-agent (Sec. 3.2) and avoid static circular obstacles that appear to each robot as
    beta-agents (Sec. 3.3). Scenarios: ``free_flocking`` (Sec. 4.1) and ``obstacles`` (Sec. 4.2).
    The PettingZoo adapter (dicts, validation, infos, render) of a :class:`~flockenv.core.SwarmCore`
    of one swarm; :class:`~flockenv.vector.BatchedFlockingEnv` adapts the same core for B swarms.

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
    | neighbour_search | "auto" | "dense", "grid" or "kdtree" (the same neighbours; auto: dense up to 32 robots) |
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
                 neighbour_search: str = "auto", **options: Any) -> None:
        EzPickle.__init__(self, scenario=scenario, n_agents=n_agents, initial_states=initial_states,
                          obs_mode=obs_mode, dt=dt, max_steps=max_steps, render_mode=render_mode,
                          position_noise=position_noise, state_noise=state_noise, actuator_noise=actuator_noise,
                          dynamics=dynamics, max_neighbours=max_neighbours, max_obstacles=max_obstacles,
                          reward=reward, transient_skip=transient_skip, infos=infos, render_speed=render_speed,
                          dtype=dtype, record_trajectory=record_trajectory, max_cycles=max_cycles,
                          neighbour_search=neighbour_search, **options)
        self.settings = settings.make_settings(
            scenario, n_agents=n_agents, initial_states=initial_states, obs_mode=obs_mode, dt=dt, max_steps=max_steps,
            dynamics=dynamics, max_neighbours=max_neighbours, max_obstacles=max_obstacles, reward=reward,
            transient_skip=transient_skip, position_noise=position_noise, state_noise=state_noise,
            actuator_noise=actuator_noise, dtype=dtype, max_cycles=max_cycles, neighbour_search=neighbour_search,
            **options)
        self._check_modes(render_mode, render_speed, infos, record_trajectory)
        s = self.settings
        self.info_mode = infos
        self.record_trajectory = bool(record_trajectory)
        self.render_mode = render_mode
        self._warn_about_layout()
        self._make_spaces()
        self._core = SwarmCore(s, n_swarms=1)
        self._core.generators[0] = np.random.default_rng()
        self._renderer = SwarmRenderer(render_mode, dt=self.dt, realtime_factor=float(render_speed)) \
            if render_mode is not None else None
        self._started = False

    def __getstate__(self) -> dict[str, Any]:
        """Before the first reset, the arguments (EzPickle: each copy gets a fresh random generator, so that copies
        draw different episodes); after it, the whole env, its episode included (states, random generators, step
        count, online summary, logs): a pickled or copied env goes on exactly where this one is. A live window is
        not carried: the copy opens its own."""
        if not self._started:
            return EzPickle.__getstate__(self)
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "_core" not in state:  # the arguments only: a new env
            EzPickle.__setstate__(self, state)
            return
        self.__dict__.update(state)
        if self.render_mode is not None:
            self._renderer = SwarmRenderer(self.render_mode, dt=self.dt,
                                           realtime_factor=float(self._ezpickle_kwargs.get("render_speed", 1.0)))

    def _check_modes(self, render_mode: str | None, render_speed: float, infos: str, record_trajectory: bool) -> None:
        """``ValueError`` naming the argument for an unknown mode or a bad render speed / log switch."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        if not (np.isfinite(check_real("render_speed", render_speed)) and render_speed > 0):
            raise ValueError(f"render_speed must be a positive real-time factor, got {render_speed!r}")
        if infos not in INFO_MODES:
            raise ValueError(f"infos must be one of {INFO_MODES}, got {infos!r}")
        if not isinstance(record_trajectory, (bool, np.bool_)):
            raise ValueError(f"record_trajectory must be True or False, got {record_trajectory!r}")

    def _make_spaces(self) -> None:
        """Agent names and every space: actions ``Box(-u_max, u_max)``, observations, ``state_space``."""
        n = self.scenario.n_agents
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agent_index = {a: i for i, a in enumerate(self.possible_agents)}
        self._agent_set = frozenset(self.possible_agents)
        self.agents: list[str] = []
        self._action_space = settings.action_space(self.settings)
        self._observation_space = settings.observation_space(self.settings)
        self.observation_spaces = dict.fromkeys(self.possible_agents, self._observation_space)
        self.action_spaces = dict.fromkeys(self.possible_agents, self._action_space)
        self.state_space = settings.state_space(self.settings)

    # ------------------------------------------------------------------ spaces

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
        core = self._core
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
                raise ValueError(f"seed must be None or an integer >= 0, got {seed!r}")
            core.generators[0] = np.random.default_rng(seed)
        options = {} if options is None else options
        check_reset_options(options)  # a dict, with known keys
        core.reset(np.zeros(1, dtype=np.int64), [options.get("initial_states")])
        self._started = True
        self.agents = list(self.possible_agents)
        self._states_log = [core.x.copy()]
        self._actions_log: list[np.ndarray] = []
        self._times_log = [0.0]
        if self._renderer is not None:
            self._renderer.reset()
        observations = self._observation_dicts()
        infos = self._infos(np.zeros(self.scenario.n_agents, dtype=bool), None)
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        core = self._core
        u = self._action_array(actions)
        saturated = core.step(u)
        if self.record_trajectory:
            self._states_log.append(core.x)  # never written in place: each step makes a new array
            self._actions_log.append(core.applied_inputs)
            self._times_log.append(self._t)
        terminated, truncated = core.episode_ends()
        terminated, truncated = terminated.item(), truncated.item()  # one swarm
        observations = self._observation_dicts()
        infos = self._infos(saturated, core.reward_terms, last=terminated or truncated)
        agents = self.agents
        rewards = dict(zip(agents, core.rewards.tolist(), strict=True))
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The states of all robots (N n,), ``state_space``'s dtype: e.g. a centralised critic's input."""
        self._check_reset("state")
        return self._core.x.reshape(-1).astype(self.dtype)

    def render(self):
        if self._renderer is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        self._check_reset("render")
        x, nbrs = self._core.x, self._core.neighbours()
        return self._renderer.draw(self.model.position(x), self.model.heading(x), (nbrs.pair_i, nbrs.pair_j),
                                   self._core.obstacles, self._core.target, self._t)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()

    # ------------------------------------------------------------------ records

    @property
    def states(self) -> np.ndarray:
        """Current states (N, n) (a copy)."""
        self._check_reset("states")
        return self._core.x.copy()

    @property
    def _t(self) -> float:
        return self._core.steps.item() * self.settings.scenario.dt

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The episode so far: times (T+1,), states (T+1, N, n), applied actions (T, N, m)."""
        self._check_reset("trajectory")
        if not self.record_trajectory:
            raise RuntimeError("trajectory() needs record_trajectory=True; this env keeps no log "
                               "(episode_summary() and swarm_metrics() still work)")
        actions = np.stack(self._actions_log) if self._actions_log else np.zeros((0, self.scenario.n_agents, 2))
        return np.asarray(self._times_log), np.stack(self._states_log), actions

    def swarm_metrics(self) -> dict[str, Any]:
        """The swarm entries of the infos for the current states (t, J_q, d_a, d_o, n_edges, connected,
        centroid_to_target), whatever ``infos`` is."""
        self._check_reset("swarm_metrics")
        return self._core.swarm_metrics()[0]

    def episode_summary(self) -> metrics.EpisodeSummary:
        """Table 1's metrics of the episode so far, kept online (:class:`flockenv.metrics.RunningSummary`:
        the values :func:`flockenv.metrics.episode_summary` gives for :meth:`trajectory`, with or without the log)."""
        self._check_reset("episode_summary")
        return self._core.summaries(np.zeros(1, dtype=np.int64))[0]

    def observation_columns(self) -> Any:
        """This step's observations as columns, row r for ``env.agents[r]``: an (N, D) array (``obs_mode="flat"``)
        or a dict of (N, ...) arrays ("local"), the very arrays :meth:`step` splits into each agent's observation
        (a policy's ``act_batch(env.observation_columns(), env.agents)`` skips the split and the re-stacking).
        Read-only, valid until the next step."""
        self._check_reset("observation_columns")
        return self._core.observations

    def flat_observations(self, max_neighbours: int = 6, max_obstacles: int = 2) -> dict[str, np.ndarray]:
        """The flat observation (``obs_mode="flat"``'s layout with these slots) of every live agent in the current
        state, whatever this env's ``obs_mode``: e.g. a student's input beside the local observation its NLDMPF
        expert reads (``experiments.distill``). The same arrays as a flat env with these slots in the same
        state; noise-free envs only (:meth:`flockenv.core.SwarmCore.flat_observations_now`)."""
        self._check_reset("flat_observations")
        obs = self._core.flat_observations_now(settings.count("max_neighbours", max_neighbours, 0),
                                               settings.count("max_obstacles", max_obstacles, 0))
        return {a: obs[self.agent_index[a]] for a in self.agents}

    def check_action(self, agent: str, action: Any) -> np.ndarray:
        """``action`` of ``agent`` as a float array (m,); ``ValueError`` naming the agent if it is unknown, not
        numeric (complex, None, strings), of the wrong shape or not finite. ``step`` checks every action so."""
        self._check_agent(agent)
        return _checked_action(agent, action, self.model.input_dim)

    def _check_reset(self, name: str) -> None:
        if not self._started:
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
            if values is not None and values.dtype.kind in "fiu" and values.shape == (n, m):  # real, (N, m)
                names = list(actions)
                u, finite = _kernels.finite_rows(values)  # a float64 copy, and whether all are finite
                values = u if finite else self._core.finite_inputs(values, names.__getitem__)  # raises, naming one
                if names == self.possible_agents:
                    return values
                u = np.empty((n, m))
                u[[self.agent_index[a] for a in names]] = values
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

    def _observation_dicts(self) -> dict[str, Any]:
        """The core's observations, one entry per agent (local: a dict of that agent's rows)."""
        obs = self._core.observations
        if isinstance(obs, np.ndarray):  # flat
            return dict(zip(self.agents, obs, strict=True))
        keys = list(obs)
        rows = zip(*(list(v) for v in obs.values()), strict=True)
        return {a: dict(zip(keys, row, strict=True)) for a, row in zip(self.agents, rows, strict=True)}

    def _infos(self, saturated: np.ndarray, terms: np.ndarray | None, last: bool = False) -> dict[str, dict]:
        if self.info_mode == "minimal":
            if not last:
                return {agent: {} for agent in self.agents}
            summary = self._core.summary_infos()[0]
            return {agent: dict(summary) for agent in self.agents}
        infos = self._core.info_rows(saturated, terms, self.agents)
        if self.info_mode == "verbose":
            nbrs = self._core.neighbours()
            names = list(map(self.possible_agents.__getitem__, nbrs.pair_j.tolist()))  # pairs are sorted by i
            ends = list(itertools.accumulate(nbrs.degree.tolist()))
            for agent, a, b in zip(self.agents, [0, *ends[:-1]], ends, strict=True):
                infos[agent]["neighbours"] = names[a:b]
        return infos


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
