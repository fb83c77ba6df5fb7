"""Batched flocking env: B independent swarms of N robots stepped in one call, as an SB3 ``VecEnv``.

:class:`BatchedFlockingEnv` is the Stable-Baselines3 ``VecEnv`` adapter of the swarm core
(:class:`~flockenv.core.SwarmCore`, the same core :class:`~flockenv.env.FlockingEnv` adapts for
PettingZoo): one row per robot (``num_envs = B * N``; row ``b * N + i`` is robot ``i`` of swarm ``b``;
one shared policy acts for every robot), no ``FlockingEnv`` per swarm and no per-agent dicts.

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

from flockenv import settings
from flockenv.adapter import SwarmAdapter
from flockenv.core import (
    BLOCK_ROWS,
    INFO_MODES,
    SWARM_INFO_KEYS,
    SwarmCore,
    check_reset_options,
)
from flockenv.rewards import TERM_NAMES
from flockenv.validation import integer

BATCHED_INFO_MODES = tuple(mode for mode in INFO_MODES if mode != "verbose")
"""The :data:`~flockenv.core.INFO_MODES` of the batched env (no neighbour names)."""


class BatchedFlockingEnv(SwarmAdapter, VecEnv):
    """B independent flocking swarms of N robots as one SB3 ``VecEnv`` of ``B * N`` single-robot rows.

    ## Description
    The swarms of :class:`~flockenv.env.FlockingEnv`, all stepped at once by one
    :class:`~flockenv.core.SwarmCore`: one call of the model's batched ``step`` (eq. 30) for the B * N
    robots, neighbours from all pairs of a swarm for N <= :data:`~flockenv.neighbours.DENSE_MAX_AGENTS` and
    from a grid of cells above. Every option of ``FlockingEnv`` works here (flat or local observations,
    sensor and actuator noise, the double integrator, float64): swarm ``b`` gives the same observations,
    rewards and dones as a ``FlockingEnv`` reset with seed ``s + b`` (or started from the same state) and
    stepped with the same actions, bit for bit.

    ## Action Space
    ``Box(-u_max, u_max, (2,), float32)`` per row (force F [N], torque tau [N m]); actions of
    shape (B * N, 2) or (B * N * 2,). Finite actions outside the box saturate (counted in
    :attr:`saturation_count`); NaN or inf raise ``ValueError`` naming the row, swarm and robot.

    ## Observation Space
    ``FlockingEnv``'s observation space per row: the flat ``Box(-inf, inf, (2 + 6K + 4K_o + 4,), float32)``,
    observations (B * N, D); or with ``obs_mode="local"`` its ``Dict``, observations a dict of (B * N, ...)
    arrays (SB3's ``MultiInputPolicy``); ``neighbour_ids`` are robot indices within the swarm.

    ## Rewards
    Per row, ``FlockingEnv``'s reward (float32); the terms of the last step are in
    :attr:`last_reward_terms` (name -> (B * N,) float64) and the float64 rewards in :attr:`last_rewards`.

    ## Starting State
    As ``FlockingEnv``'s ``initial_states`` (``"paper"``, ``"random"``, ``"auto"`` or an (N, n)
    array), per swarm; ``set_options({"initial_states": ...})`` (per row ``b * N``) at the next reset.

    ## Seeding
    ``seed(s)`` (or ``seed=s``, or an SB3 algorithm's ``seed=``) makes swarm ``b`` draw its next
    reset from ``np.random.default_rng(s + b)``, exactly as ``FlockingEnv.reset(seed=s + b)``;
    later auto-resets continue that swarm's generator (as ``FlockingEnv.reset()`` does), and the swarm's
    sensor and actuator noise comes from it too. Without a seed the swarms get independent generators
    spawned from one fresh ``SeedSequence``.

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
    every row also gets ``FlockingEnv``'s numeric entries (:data:`~flockenv.env.INFO_KEYS`: the swarm
    metrics, the ``summary_*`` keys, ``n_neighbours``, ``saturated``, ``saturation_count``, ``reward_<term>``),
    which costs a Python loop over the rows. :meth:`swarm_metrics` gives the swarm metrics as (B,) arrays
    at any time.

    ## Arguments
    | argument | default | meaning |
    |---|---|---|
    | n_envs | 1 | number of swarms B |
    | seed | None | base seed of the first reset (swarm b gets seed + b) |
    | neighbour_search | "auto" | "dense", "grid", "kdtree" or "auto" (dense up to 32 robots, grid above) |
    | infos | "minimal" | "minimal" or "full" |
    | block_rows | 4096 | a step handles about this many robots at a time (cache-sized arrays) |
    | **env_kwargs | | :class:`~flockenv.env.FlockingEnv`'s arguments (scenario, n_agents, initial_states, |
    | | | obs_mode, dt, max_steps, dynamics, max_neighbours, max_obstacles, reward, transient_skip, noises, |
    | | | dtype, scenario options) but ``render_mode`` and the log switches |

    The step has no Python loop over robots or swarms with the dense or the grid search (the loops
    are compiled, :mod:`flockenv._kernels`); the kd-tree search loops over swarms (O(N log N) each), and so
    do the noise draws (each swarm's from its generator) and an auto-reset (over the finished swarms only).
    """

    metadata = {"render_modes": []}

    def __init__(self, n_envs: int = 1, seed: int | None = None, neighbour_search: str = "auto",
                 infos: str = "minimal", block_rows: int = BLOCK_ROWS, **env_kwargs: Any) -> None:
        if VecEnv is object:
            raise ImportError("BatchedFlockingEnv needs stable-baselines3: pip install -e '.[rl]'")
        integer("n_envs", n_envs, 1)
        integer("block_rows", block_rows, 1)
        if infos not in BATCHED_INFO_MODES:
            raise ValueError(f"infos must be one of {BATCHED_INFO_MODES}, got {infos!r}")
        for name in ("render_mode", "record_trajectory", "render_speed"):
            if env_kwargs.pop(name, None) not in (None, False):
                raise ValueError(f"BatchedFlockingEnv has no {name}; use FlockingEnv({name}=...) for one swarm")
        self.settings = settings.make_settings(neighbour_search=neighbour_search, **env_kwargs)
        s = self.settings
        settings.check_memory(s, n_envs, python_bytes_per_row=512)  # B swarms' arrays (and a dict or two per row)
        self.n_swarms = int(n_envs)
        self.info_mode = infos
        self.render_mode = None
        super().__init__(self.n_swarms * self.n_agents, settings.observation_space(s), settings.action_space(s))
        self._core = SwarmCore(s, self.n_swarms, block_rows)
        self._swarm_seeds: list[int | None] = [None] * self.n_swarms
        self._actions: np.ndarray | None = None
        self._returns = np.zeros(self.num_envs)
        self._t_start = time.time()
        self._started = False
        if seed is not None:
            self.seed(seed)

    # ------------------------------------------------------------------ seeding

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Swarm b draws its next reset from ``default_rng(seed + b)``; returns the seed of every row."""
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        integer("seed", seed, 0)  # as FlockingEnv.reset(seed=...): None or an integer >= 0
        self._swarm_seeds = [int(seed) + b for b in range(self.n_swarms)]
        return [s for s in self._swarm_seeds for _ in range(self.n_agents)]

    # ------------------------------------------------------------------ VecEnv API

    def reset(self) -> VecEnvObs:
        if not self._started and all(s is None for s in self._swarm_seeds):
            children = np.random.SeedSequence().spawn(self.n_swarms)
            self._core.generators = [np.random.default_rng(c) for c in children]
        self._started = True
        self._reset_swarms(np.arange(self.n_swarms))
        self.reset_infos = [{"copy_index": b, "agent_index": i} for b in range(self.n_swarms)
                            for i in range(self.n_agents)]
        self._reset_seeds()
        self._reset_options()
        return self._core.observations

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        """Options of the next reset (:data:`~flockenv.core.RESET_OPTIONS`), for every row or one dict per row
        (row ``b * N`` holds swarm b's); checked as ``FlockingEnv.reset`` checks its ``options``."""
        rows = [options or {}] * self.num_envs if options is None or isinstance(options, dict) else list(options)
        if len(rows) != self.num_envs:
            raise ValueError(f"set_options takes one dict for every row or a list of {self.num_envs} (one per row), "
                             f"got a list of {len(rows)}")
        rows = [{} if row is None else row for row in rows]
        for row in rows:
            check_reset_options(row)
        super().set_options(rows)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        if not self._started:
            raise RuntimeError("step() before reset(); call reset() first")
        u = self._action_array(self._actions)
        self._actions = None
        core, N = self._core, self.n_agents
        saturated = core.step(u)
        self._returns += core.rewards
        terminated, truncated = core.episode_ends()
        done = terminated | truncated
        infos = self._step_infos(saturated) if self.info_mode == "full" else [{} for _ in range(self.num_envs)]
        rewards = core.rewards.astype(np.float32)
        obs = core.observations
        if done.any():
            finished = np.flatnonzero(done)
            summaries = self.episode_summaries(finished)
            elapsed = round(time.time() - self._t_start, 6)
            for b, summary in zip(finished.tolist(), summaries, strict=True):
                trunc, length = bool(truncated[b]), int(core.steps[b])
                for i in range(N):
                    r = b * N + i
                    info = infos[r]
                    info["terminal_observation"] = self._row_observation(obs, r)
                    info["TimeLimit.truncated"] = trunc
                    info["episode_summary"] = dict(summary)
                    info["episode"] = {"r": float(self._returns[r]), "l": length, "t": elapsed, **summary}
                    info["copy_index"], info["agent_index"] = b, i
            self._reset_swarms(finished)
            for b in finished.tolist():
                for i in range(N):
                    self.reset_infos[b * N + i] = {"copy_index": b, "agent_index": i}
        # this step's new observations, the finished swarms' rows those of their next episode's start
        return core.observations, rewards, np.repeat(done, N), infos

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
        return self._core.x.reshape(self.n_swarms, self.n_agents, -1).copy()

    @property
    def steps(self) -> np.ndarray:
        """Steps of each swarm's episode so far (B,)."""
        return self._core.steps

    @property
    def saturation_count(self) -> np.ndarray:
        """Saturated steps of each row's episode so far (B * N,)."""
        return self._core.saturation_count

    @property
    def last_rewards(self) -> np.ndarray:
        """The last step's rewards (B * N,) float64."""
        return self._core.rewards

    @property
    def last_reward_terms(self) -> dict[str, np.ndarray]:
        """The last step's reward terms, name -> (B * N,) float64."""
        return dict(zip(TERM_NAMES, self._core.reward_terms, strict=True))

    def sample_actions(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """Uniformly random actions (B * N, 2) float32 in the action box."""
        rng = np.random.default_rng() if rng is None else rng
        hi = self._core.u_max
        return rng.uniform(-hi, hi, (self.num_envs, len(hi))).astype(np.float32)

    def swarm_metrics(self) -> dict[str, np.ndarray]:
        """``FlockingEnv``'s swarm infos of the current states as (B,) arrays: t, J_q (eq. 31, inf
        without an edge), d_a, d_o (inf without a pair), n_edges, connected, centroid_to_target (inf without
        a target)."""
        per_swarm = self._core.swarm_metrics()
        return {key: np.array([swarm[key] for swarm in per_swarm]) for key in SWARM_INFO_KEYS}

    def episode_summaries(self, swarms: Sequence[int] | np.ndarray | None = None) -> list[dict[str, float]]:
        """The :class:`~flockenv.metrics.EpisodeSummary` of each swarm's episode so far, as dicts."""
        swarms = np.arange(self.n_swarms) if swarms is None else np.asarray(swarms, dtype=np.int64)
        return [summary.as_dict() for summary in self._core.summaries(swarms)]

    # ------------------------------------------------------------------ internals

    def _row_indices(self, indices: VecEnvIndices) -> range | list[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def checked_actions(self, actions: Any) -> np.ndarray:
        """``actions`` as the next step would apply them: a float64 (num_envs, m) array, one row per robot (from
        the shapes :meth:`step_async` takes), every row checked (``ValueError`` naming the first bad row, e.g. a
        NaN). For a wrapper that changes the actions before they are stepped (:class:`policies.shield.ShieldedVecEnv`);
        ``RuntimeError`` before :meth:`reset`."""
        if not self._started:
            raise RuntimeError("step() before reset(); call reset() first")
        return self._action_array(actions)

    def _action_array(self, actions: Any) -> np.ndarray:
        m, raw = self.model.input_dim, np.asarray(actions)
        if raw.shape not in ((self.num_envs, m), (self.num_envs * m,)):  # another shape would mix up the rows
            raise ValueError(f"actions must have shape ({self.num_envs}, {m}) (one row per robot) or "
                             f"({self.num_envs * m},) (those rows flat), got {raw.shape}")
        return self._core.checked_inputs(raw.reshape(self.num_envs, m), self._row_name)

    def _row_name(self, r: int) -> str:
        b, i = divmod(r, self.n_agents)
        return f"row {r} (swarm {b}, robot_{i})"

    @staticmethod
    def _row_observation(obs: np.ndarray | dict[str, np.ndarray], r: int) -> np.ndarray | dict[str, np.ndarray]:
        """Row r of the observations (a copy)."""
        if isinstance(obs, dict):
            return {key: value[r].copy() for key, value in obs.items()}
        return obs[r].copy()

    def _reset_swarms(self, swarms: np.ndarray) -> None:
        """New episodes for ``swarms`` (sorted indices): a seeded swarm gets a new generator, then the core
        draws the initial states (``set_options``' ``initial_states``, else the settings')."""
        N, core = self.n_agents, self._core
        for b in swarms.tolist():
            seed = self._swarm_seeds[b]
            if seed is not None or core.generators[b] is None:
                core.generators[b] = np.random.default_rng(seed)
                self._swarm_seeds[b] = None
        specs = [(self._options[b * N] or {}).get("initial_states") for b in swarms.tolist()]
        core.reset(swarms, specs)
        rows = (swarms[:, None] * N + np.arange(N)).reshape(-1)
        self._returns[rows] = 0.0
        for b in swarms.tolist():
            self._options[b * N] = {}

    def _step_infos(self, saturated: np.ndarray) -> list[dict[str, Any]]:
        """``FlockingEnv``'s per-row infos (``infos="full"``, :data:`~flockenv.env.INFO_KEYS`) with
        ``copy_index`` and ``agent_index``."""
        rows = self._core.info_rows(saturated, self._core.reward_terms)
        N = self.n_agents
        for r, info in enumerate(rows):
            info["copy_index"], info["agent_index"] = divmod(r, N)
        return rows
