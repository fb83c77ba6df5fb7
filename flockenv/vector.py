"""Batched flocking env: B independent swarms of N robots stepped in one call.

:class:`BatchedFlockingEnv` is a Stable-Baselines3 ``VecEnv`` with one row per robot
(``num_envs = B * N``; row ``b * N + i`` is robot ``i`` of swarm ``b``; one shared policy acts
for every robot). It holds the states of all swarms in one array (B * N, n) and steps them with
the model's batched ``step`` (:mod:`flockenv.dynamics`, eq. 30): no physics copy, no
``FlockingEnv`` per swarm and no per-agent dicts.

Its observations and rewards are those of :class:`~flockenv.env.FlockingEnv` with
``obs_mode="flat"`` for the same states and actions: both envs build them with the helpers of
:mod:`flockenv.features` (:func:`~flockenv.features.swarm_geometry`,
:func:`~flockenv.features.flat_observations`, :func:`~flockenv.features.reward_terms`), which
this module re-exports under their old names.

>>> from flockenv.vector import BatchedFlockingEnv
>>> venv = BatchedFlockingEnv(n_envs=4, scenario="free_flocking", n_agents=8, initial_states="random", seed=0)
>>> venv.num_envs
32
>>> obs = venv.reset()
>>> obs.shape
(32, 50)
>>> obs, rewards, dones, infos = venv.step(venv.sample_actions())
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

try:  # BatchedFlockingEnv needs stable-baselines3; importing this module does not
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn
except ImportError:  # pragma: no cover - exercised only without the "rl" extra
    VecEnv = object
    VecEnvIndices = VecEnvObs = VecEnvStepReturn = Any

from flockenv import metrics
from flockenv.dynamics import Dynamics
from flockenv.env import AGENT_INFO_KEYS, REWARD_INFO_KEYS, SUMMARY_INFO_KEYS, FlockingEnv
from flockenv.features import (
    Geometry,
    choose_neighbour_search,
    flat_observations,
    reward_terms,
    swarm_geometry,
)
from flockenv.geometry import sigma_map_scalar
from flockenv.rewards import TERM_NAMES, RewardConfig
from flockenv.scenarios import Scenario, initial_states

BLOCK_ROWS = 4096
"""A step handles the swarms in blocks of about this many robots (rows): the arrays of a block stay in cache."""

SWARM_METRICS = ("t", "J_q", "d_a", "d_o", "n_edges", "centroid_to_target")


# ------------------------------------------------------------------ the VecEnv


class BatchedFlockingEnv(VecEnv):
    """B independent flocking swarms of N robots as one SB3 ``VecEnv`` of ``B * N`` single-robot rows.

    ## Description
    The swarms of :class:`~flockenv.env.FlockingEnv` (``obs_mode="flat"``), all stepped at once:
    one call of the model's batched ``step`` (eq. 30) for the B * N robots, neighbours from all
    pairs of a swarm for N <= :data:`DENSE_MAX_AGENTS` and from a grid of cells above,
    observations and rewards from the helpers of :mod:`flockenv.features`. Swarm ``b`` gives the same
    observations, rewards and dones as a ``FlockingEnv`` started from the same state and stepped
    with the same actions.

    ## Action Space
    ``Box(-u_max, u_max, (2,), float32)`` per row (force F [N], torque tau [N m]); actions of
    shape (B * N, 2) or (B * N * 2,). Finite actions outside the box saturate (counted in
    :attr:`saturation_count`); NaN or inf raise ``ValueError`` naming the row, swarm and robot.

    ## Observation Space
    ``FlockingEnv``'s flat observation ``Box(-inf, inf, (2 + 6K + 4K_o + 4,), float32)`` per row.

    ## Rewards
    Per row, ``FlockingEnv``'s reward (float32); the terms of the last step are in
    :attr:`last_reward_terms` (name -> (B * N,) float64) and the float64 rewards in :attr:`last_rewards`.

    ## Starting State
    As ``FlockingEnv``'s ``initial_states`` (``"paper"``, ``"random"``, ``"auto"`` or an (N, n)
    array), per swarm; ``set_options({"initial_states": ...})`` (per row ``b * N``) at the next reset.

    ## Seeding
    ``seed(s)`` (or ``seed=s``, or an SB3 algorithm's ``seed=``) makes swarm ``b`` draw its next
    reset from ``np.random.default_rng(s + b)``, exactly as ``FlockingEnv.reset(seed=s + b)``;
    later auto-resets continue that swarm's generator (as ``FlockingEnv.reset()`` does). Without
    a seed the swarms get independent generators spawned from one fresh ``SeedSequence``.

    ## Episode End
    Per swarm, independently: truncation at ``max_steps`` steps, termination at a collision with
    ``RewardConfig(terminate_on_collision=True)``. A finished swarm's rows are done and that swarm
    alone is reset at once (auto-reset); its rows' infos hold ``terminal_observation``,
    ``TimeLimit.truncated`` (True at a time limit, False at a termination), ``episode`` =
    ``{"r": robot's return, "l": length, "t": wall time, **summary}`` (Monitor style, for SB3's
    logger) and ``episode_summary`` (the :class:`~flockenv.metrics.EpisodeSummary` fields, computed
    online: no trajectory is stored), plus ``copy_index`` and ``agent_index``.

    ## Infos
    ``infos="minimal"`` (default): empty dicts except at episode ends (above). ``infos="full"``:
    every row also gets ``FlockingEnv``'s numeric entries but ``connected`` (``t``, ``J_q``, ``d_a``,
    ``d_o``, ``n_edges``, ``centroid_to_target``, the ``summary_*`` keys, ``n_neighbours``, ``saturated``,
    ``saturation_count``, ``reward_<term>``), which costs a Python loop over the rows.
    :meth:`swarm_metrics` gives those swarm metrics as (B,) arrays at any time.

    ## Arguments
    | argument | default | meaning |
    |---|---|---|
    | n_envs | 1 | number of swarms B |
    | seed | None | base seed of the first reset (swarm b gets seed + b) |
    | neighbour_search | "auto" | "dense", "grid", "kdtree" or "auto" (dense up to 32 robots, grid above) |
    | infos | "minimal" | "minimal" or "full" |
    | **env_kwargs | | :class:`~flockenv.env.FlockingEnv`'s arguments (scenario, n_agents, initial_states, |
    | | | dt, max_steps, dynamics, max_neighbours, max_obstacles, reward, transient_skip, scenario options); |
    | | | ``obs_mode`` must be "flat", ``render_mode`` None and the sensor/actuator noises 0 |

    The step has no Python loop over robots or swarms with the dense or the grid search (the loops
    are compiled, :mod:`flockenv.kernels`); the kd-tree search loops over swarms (O(N log N) each);
    an auto-reset loops over the finished swarms only, to draw each one's initial states from its own
    generator.
    """

    metadata = {"render_modes": []}

    def __init__(self, n_envs: int = 1, seed: int | None = None, neighbour_search: str = "auto",
                 infos: str = "minimal", block_rows: int = BLOCK_ROWS, **env_kwargs: Any) -> None:
        if VecEnv is object:
            raise ImportError("BatchedFlockingEnv needs stable-baselines3: pip install -e '.[rl]'")
        if int(n_envs) != n_envs or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs}")
        if infos not in ("minimal", "full"):
            raise ValueError(f"infos must be 'minimal' or 'full', got {infos!r}")
        obs_mode = env_kwargs.pop("obs_mode", "flat")
        if obs_mode != "flat":
            raise ValueError(f"BatchedFlockingEnv needs obs_mode='flat', got {obs_mode!r}")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("BatchedFlockingEnv does not render; use FlockingEnv(render_mode=...) for a swarm")
        # one FlockingEnv parses and checks the arguments: same scenario, model, spaces and defaults
        self.template = FlockingEnv(obs_mode="flat", **env_kwargs)
        tpl = self.template
        noisy = {name: getattr(tpl, name, 0.0) for name in ("position_noise", "state_noise", "actuator_noise")}
        if any(noisy.values()):
            raise ValueError(f"BatchedFlockingEnv has no sensor or actuator noise (got {noisy}); "
                             "use flockenv.sb3_vec.SwarmVecEnv for noisy swarms")
        self.scenario: Scenario = tpl.scenario
        self.model: Dynamics = tpl.model
        self.reward_config: RewardConfig = tpl.reward_config
        self.max_steps = tpl.max_steps
        self.dt = tpl.dt
        self.transient_skip = tpl.transient_skip
        self.max_neighbours = tpl.max_neighbours
        self.max_obstacles = tpl.max_obstacles
        self.n_swarms = int(n_envs)
        self.n_agents = self.scenario.n_agents
        self.neighbour_search = choose_neighbour_search(self.n_agents, neighbour_search)
        """The neighbour search of the step: "dense", "grid" or "kdtree" (the same neighbours)."""
        self.info_mode = infos
        self.render_mode = None
        spec = env_kwargs.get("initial_states", "auto")
        if isinstance(spec, str):
            if spec == "auto":
                spec = "paper" if self.scenario.paper_states is not None else "random"
        else:
            spec = initial_states(self.scenario, spec, np.random.default_rng(0), self.model.state_dim)
        self._initial_spec = spec
        agent = tpl.possible_agents[0]
        super().__init__(self.n_swarms * self.n_agents, tpl.observation_space(agent), tpl.action_space(agent))
        self._obstacles = self.scenario.obstacle_array
        self._target = self.scenario.target_array
        self._u_max = np.asarray(self.scenario.u_max, dtype=float)
        self._u_low = -self._u_max
        self._sigma_d = float(sigma_map_scalar(self.scenario.d, self.scenario.epsilon))  # sigma_eps(d), eq. 9
        self._sigma_d_beta = float(sigma_map_scalar(self.scenario.d_beta, self.scenario.epsilon))
        B, N, M = self.n_swarms, self.n_agents, self.num_envs
        per_block = max(1, int(block_rows) // N)  # swarms per block
        self._blocks = [(slice(s * N, min(s + per_block, B) * N), slice(s, min(s + per_block, B)))
                        for s in range(0, B, per_block)]
        self._swarm_of_row = np.repeat(np.arange(B), N)
        self._x = np.zeros((M, self.model.state_dim))
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._swarm_seeds: list[int | None] = [None] * B
        self._actions: np.ndarray | None = None
        self._obs = np.zeros((M, *self.observation_space.shape), dtype=np.float32)
        self.steps = np.zeros(B, dtype=np.int64)
        self.saturation_count = np.zeros(M, dtype=np.int64)
        self.last_rewards = np.zeros(M)
        self.last_reward_terms: dict[str, np.ndarray] = {name: np.zeros(M) for name in TERM_NAMES}
        self._returns = np.zeros(M)
        self._target_dist = np.zeros(M)
        # online episode statistics (EpisodeSummary without a stored trajectory), per swarm / per row
        self._stats = metrics.RunningSummary(B, N, self.dt, self.transient_skip, self.scenario.r_beta)
        self._block_geos: list[Geometry] | None = None  # geometry of each block's current states
        self._t_start = time.time()
        self._started = False
        if seed is not None:
            self.seed(seed)

    # ------------------------------------------------------------------ seeding

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Swarm b draws its next reset from ``default_rng(seed + b)``; returns the seed of every row."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._swarm_seeds = [int(seed) + b for b in range(self.n_swarms)]
        return [s for s in self._swarm_seeds for _ in range(self.n_agents)]

    # ------------------------------------------------------------------ VecEnv API

    def reset(self) -> VecEnvObs:
        if not self._started and all(s is None for s in self._swarm_seeds):
            children = np.random.SeedSequence().spawn(self.n_swarms)
            self._rngs = [np.random.default_rng(c) for c in children]
        self._started = True
        self._obs = np.zeros_like(self._obs)  # a new array: never write into one handed out before
        self._reset_swarms(np.arange(self.n_swarms))
        self.reset_infos = [{"copy_index": b, "agent_index": i} for b in range(self.n_swarms)
                            for i in range(self.n_agents)]
        self._reset_seeds()
        self._reset_options()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        if not self._started:
            raise RuntimeError("step() before reset(); call reset() first")
        u = self._action_array(self._actions)
        self._actions = None
        B, N, M = self.n_swarms, self.n_agents, self.num_envs
        u_applied = np.minimum(np.maximum(u, self._u_low), self._u_max)  # saturation, as np.clip
        saturated = (u_applied != u).any(axis=1)
        self.saturation_count += saturated
        self.steps += 1
        self._stats.add_inputs(u_applied)
        if len(self._blocks) == 1:
            obs, reward, terms, collided, geo = self._advance(self._blocks[0], u_applied)
            self._block_geos = [geo]
        else:  # block by block (a loop over a few blocks of swarms, not over swarms): cache-sized arrays
            obs = np.empty_like(self._obs)
            reward, collided = np.empty(M), np.empty(M, dtype=np.int64)
            terms = np.empty((len(TERM_NAMES), M))
            geos = []
            for block in self._blocks:
                rs = block[0]
                obs[rs], reward[rs], terms[:, rs], collided[rs], geo = self._advance(block, u_applied[rs])
                geos.append(geo)
            self._block_geos = geos
        self.last_rewards = reward
        self.last_reward_terms = dict(zip(TERM_NAMES, terms, strict=True))
        self._returns += reward
        self._obs = obs
        if self.reward_config.terminate_on_collision:
            terminated = np.bincount(self._swarm_of_row, collided > 0, minlength=B) > 0
            truncated = (self.steps >= self.max_steps) & ~terminated
            done = terminated | truncated
        else:
            truncated = done = self.steps >= self.max_steps
        dones = np.repeat(done, N)
        infos = self._step_infos(saturated, terms) if self.info_mode == "full" else [{} for _ in range(M)]
        rewards = reward.astype(np.float32)
        if done.any():
            finished = np.flatnonzero(done)
            summaries = self.episode_summaries(finished)
            elapsed = round(time.time() - self._t_start, 6)
            for b, summary in zip(finished.tolist(), summaries, strict=True):
                rows = range(b * N, (b + 1) * N)
                trunc = bool(truncated[b])
                length = int(self.steps[b])
                for i, r in enumerate(rows):
                    info = infos[r]
                    info["terminal_observation"] = obs[r].copy()
                    info["TimeLimit.truncated"] = trunc
                    info["episode_summary"] = dict(summary)
                    info["episode"] = {"r": float(self._returns[r]), "l": length, "t": elapsed, **summary}
                    info["copy_index"], info["agent_index"] = b, i
            self._reset_swarms(finished)
            for b in finished.tolist():
                for i in range(N):
                    self.reset_infos[b * N + i] = {"copy_index": b, "agent_index": i}
        return obs, rewards, dones, infos  # obs is this step's new array (finished swarms' rows reset)

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The batched env's attribute, once per requested row (all rows share it)."""
        value = getattr(self, attr_name)
        return [value] * len(self._row_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the batched env (shared by all rows, whatever ``indices``)."""
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call a method of the batched env once; every requested row gets the result."""
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._row_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._row_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    # ------------------------------------------------------------------ extras

    @property
    def states(self) -> np.ndarray:
        """Current states (B, N, n) (a copy)."""
        return self._x.reshape(self.n_swarms, self.n_agents, -1).copy()

    def sample_actions(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """Uniformly random actions (B * N, 2) float32 in the action box."""
        rng = np.random.default_rng() if rng is None else rng
        hi = self._u_max
        return rng.uniform(-hi, hi, (self.num_envs, len(hi))).astype(np.float32)

    def swarm_metrics(self) -> dict[str, np.ndarray]:
        """``FlockingEnv``'s swarm infos of the current states as (B,) arrays: t, J_q (eq. 31, inf
        without an edge), d_a, d_o (inf without a pair), n_edges, centroid_to_target (inf without a target)."""
        if self._block_geos is None:
            self._block_geos = [self._observe(self._x[rows])[1] for rows, _ in self._blocks]
        B, N = self.n_swarms, self.n_agents
        count, sq = np.zeros(B, dtype=np.int64), np.zeros(B)
        for (_, swarms), geo in zip(self._blocks, self._block_geos, strict=True):
            nbrs = geo.nbrs
            swarm = nbrs.pair_i // N
            nb = swarms.stop - swarms.start
            count[swarms] = np.bincount(swarm, minlength=nb)
            sq[swarms] = np.bincount(swarm, (nbrs.pair_dist - self.scenario.d) ** 2, minlength=nb)
        j_q = np.where(count > 0, sq / np.maximum(count, 1), np.inf)  # inf without an edge, as FlockingEnv
        if self._target is not None:
            centroid = self.model.position(self._x).reshape(B, N, 2).mean(axis=1)
            c2t = np.linalg.norm(centroid - self._target, axis=-1)
        else:
            c2t = np.full(B, np.inf)
        return {"t": self.steps * self.dt, "J_q": j_q, "d_a": self._stats.d_a.copy(), "d_o": self._stats.d_o.copy(),
                "n_edges": count // 2, "centroid_to_target": c2t}

    def episode_summaries(self, swarms: Sequence[int] | np.ndarray | None = None) -> list[dict[str, float]]:
        """The :class:`~flockenv.metrics.EpisodeSummary` of each swarm's episode so far, as dicts."""
        swarms = np.arange(self.n_swarms) if swarms is None else np.asarray(swarms, dtype=np.int64)
        j_q = self.swarm_metrics()["J_q"]
        return [summary.as_dict() for summary in self._stats.summaries(swarms, self.steps[swarms], j_q[swarms])]

    # ------------------------------------------------------------------ internals

    def _row_indices(self, indices: VecEnvIndices) -> range | list[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def _action_array(self, actions: Any) -> np.ndarray:
        m = self.model.input_dim
        try:
            u = np.asarray(actions, dtype=float)
        except (TypeError, ValueError) as err:
            raise ValueError(f"actions are not numeric ({err})") from None
        if u.size != self.num_envs * m:
            raise ValueError(f"actions must have shape ({self.num_envs}, {m}), got {u.shape}")
        u = u.reshape(self.num_envs, m)
        if not np.isfinite(u).all():
            r = int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])
            b, i = divmod(r, self.n_agents)
            raise ValueError(f"action of row {r} (swarm {b}, robot_{i}) is not finite: {u[r]}")
        return u

    def _observe(self, x: np.ndarray) -> tuple[np.ndarray, Geometry]:
        """Observations and geometry of the robots ``x`` (b' * N, n) of some whole swarms."""
        sc = self.scenario
        geo = swarm_geometry(self.model, x, self.n_agents, sc.r_c, self.max_neighbours, self._obstacles,
                             self._target, sc.d_l, self.neighbour_search)
        return flat_observations(self.model, x, geo, sc, self.max_obstacles), geo

    def _advance(self, block: tuple[slice, slice], u: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, Geometry]:
        """One step of the swarms of ``block`` (rows, swarms) with applied inputs ``u``: dynamics (eq. 30),
        observations, reward terms and the episode statistics. Returns obs, reward, the reward terms (T, rows)
        in ``TERM_NAMES`` order, collisions, geometry."""
        rows, swarms = block
        x = self.model.step(self._x[rows], u)  # every robot of the block at once
        self._x[rows] = x
        obs, geo = self._observe(x)
        terms, collided = reward_terms(self.model, x, u, geo, self._target_dist[rows], self.scenario,
                                       self.reward_config, self._sigma_d, self._sigma_d_beta)
        self._target_dist[rows] = geo.target_dist
        reward = np.add.reduce(terms, axis=0)
        self._record_stats(swarms, geo)
        return obs, reward, terms, collided, geo

    def _record_stats(self, swarms: np.ndarray | slice | None, geo: Geometry) -> None:
        """d_a, d_o of the new sample of ``swarms`` (None: all; the swarms of ``geo``) and the episode's running
        min_d_a (after ``transient_skip``), min_d_o and first/last step near an obstacle (t_o)."""
        sel = slice(None) if swarms is None else swarms
        self._stats.add_sample(sel, self.steps[sel], geo.nbrs.swarm_min, geo.beta_dist)

    def _reset_swarms(self, swarms: np.ndarray) -> None:
        """Draw new initial states for ``swarms`` (sorted indices) and recompute their observations."""
        N, nx = self.n_agents, self.model.state_dim
        x = self._x.reshape(self.n_swarms, N, nx)
        for b in swarms.tolist():
            seed = self._swarm_seeds[b]
            if seed is not None or self._rngs[b] is None:
                self._rngs[b] = np.random.default_rng(seed)
                self._swarm_seeds[b] = None
            options = self._options[b * N] or {}
            spec = options.get("initial_states", self._initial_spec)
            x[b] = initial_states(self.scenario, spec, self._rngs[b], nx)
        rows = (swarms[:, None] * N + np.arange(N)).reshape(-1)
        obs, geo = self._observe(x[swarms].reshape(-1, nx))
        self._obs[rows] = obs
        self._target_dist[rows] = geo.target_dist
        self.steps[swarms] = 0
        self.saturation_count[rows] = 0
        self._returns[rows] = 0.0
        self._stats.reset(swarms)
        self._record_stats(swarms, geo)
        self._block_geos = None  # recomputed by block when swarm_metrics() asks for it
        for b in swarms.tolist():
            self._options[b * N] = {}

    def _step_infos(self, saturated: np.ndarray, terms: np.ndarray) -> list[dict[str, Any]]:
        """``FlockingEnv``-like per-row infos (``infos="full"``: its keys but ``connected``)."""
        B, N = self.n_swarms, self.n_agents
        swarm = self.swarm_metrics()
        columns = {key: np.asarray(value, dtype=float if key != "n_edges" else np.int64).tolist()
                   for key, value in swarm.items()}
        summaries = [s.as_dict() for s in self._stats.summaries(np.arange(B), self.steps, swarm["J_q"])]
        per_swarm = [{**{key: columns[key][b] for key in SWARM_METRICS},
                      **{key: summaries[b][key[len("summary_"):]] for key in SUMMARY_INFO_KEYS}} for b in range(B)]
        degree = np.concatenate([geo.nbrs.degree for geo in self._block_geos]).tolist()
        rows = zip(degree, saturated.tolist(), self.saturation_count.tolist(), *terms.tolist(), strict=True)
        keys = AGENT_INFO_KEYS + REWARD_INFO_KEYS
        return [{**per_swarm[r // N], **dict(zip(keys, row, strict=True)), "copy_index": r // N, "agent_index": r % N}
                for r, row in enumerate(rows)]
