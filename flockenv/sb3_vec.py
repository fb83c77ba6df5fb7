"""Stable-Baselines3 ``VecEnv`` over B copies of the flocking ParallelEnv (one row per robot).

:class:`SwarmVecEnv` stacks B copies of :class:`~flockenv.env.FlockingEnv` (``obs_mode="flat"``)
with N robots each into ``num_envs = B * N`` rows: row ``b * N + i`` is robot ``i`` of copy ``b``.
One SB3 policy then acts for every robot (parameter sharing).

Why our own adapter and not SuperSuit's ``pettingzoo_env_to_vec_env_v1`` +
``concat_vec_envs_v1(..., base_class="stable_baselines3")``? With pettingzoo 1.27,
supersuit 3.11 and stable-baselines3 2.9 that route (checked on this env) has these traps:

1. **No seeding.** ``SB3VecEnvWrapper.seed`` forwards to gymnasium's ``ConcatVecEnv``, which has
   no ``seed`` method: ``vec_env.seed(0)`` and ``PPO(..., env, seed=0)`` raise
   ``AttributeError``, and SB3 never passes a seed to ``reset()``, so runs are not reproducible.
2. **No time-limit flag.** ``SB3VecEnvWrapper.step_wait`` turns ``terminated or truncated``
   into ``done`` but never sets ``infos[i]["TimeLimit.truncated"]``: PPO treats every time
   limit as a real termination and does not bootstrap the value there.
3. **Terminal infos overwritten.** At an auto-reset the reset infos are merged *over* the
   last step's infos (``{**info, **reset_info}``): ``t``, ``J_q``, ``d_a``, ``d_o``... of the
   terminal step are replaced by those of the next episode's first state.
4. **No Monitor info.** SB3's logger reads ``infos[i]["episode"]`` (``r``, ``l``, ``t``) as Monitor
   info; the env leaves that key alone (its episode summary is in the ``summary_*`` keys).

:class:`SwarmVecEnv` instead: seeds copy ``b`` with ``seed + b`` at the next reset
(``seed()``, the ``seed`` argument, or an SB3 algorithm's ``seed=``; without any seed it
draws one base seed, so copies are independent even if the env functions return clones);
runs every copy's episodes independently and auto-resets a finished copy only, with
``infos[i]["terminal_observation"]``; marks time limits with
``infos[i]["TimeLimit.truncated"] = True`` (terminations stay plain dones); keeps the terminal
step's infos (reset infos go to ``reset_infos``); forwards the env's per-agent infos
(``J_q``, ``d_a``, ``d_o``, ``reward_<term>``, ``summary_*``, ...) with ``copy_index`` (b) and ``agent_index``
(i), and at the end of an episode sets
``infos[i]["episode"] = {"r": robot's return, "l": length, "t": wall time, **summary}`` (Monitor
style, for SB3's logger) and ``infos[i]["episode_summary"]`` (the env's summary alone, which
survives an extra ``VecMonitor``).

>>> from flockenv.sb3_vec import SwarmVecEnv
>>> venv = SwarmVecEnv(n_envs=2, scenario="free_flocking", n_agents=4, initial_states="random", seed=0)
>>> venv.num_envs
8
>>> venv.reset().shape
(8, 50)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from flockenv.env import FlockingEnv

EnvFn = Callable[[], FlockingEnv]


class SwarmVecEnv(VecEnv):
    """B copies of a flocking ParallelEnv as one SB3 ``VecEnv`` of ``B * N`` single-robot rows.

    :param env_fns: functions that each build one env (B = ``len(env_fns)``); or None to
        build ``n_envs`` envs from ``env_kwargs`` (``flockenv.parallel_env(**env_kwargs)``).
    :param n_envs: number of copies B when ``env_fns`` is None.
    :param seed: base seed of the first reset (copy b gets ``seed + b``); None = random.
    :param env_kwargs: keyword arguments of :class:`~flockenv.env.FlockingEnv`.
    """

    def __init__(self, env_fns: Sequence[EnvFn] | None = None, n_envs: int = 1, seed: int | None = None,
                 **env_kwargs: Any) -> None:
        if env_fns is None:
            if n_envs < 1:
                raise ValueError(f"n_envs must be >= 1, got {n_envs}")
            env_kwargs.setdefault("obs_mode", "flat")
            env_kwargs.setdefault("record_trajectory", False)  # RL: constant memory; summaries are kept online
            env_fns = [lambda: FlockingEnv(**env_kwargs)] * n_envs
        elif env_kwargs:
            raise TypeError("pass either env_fns or env keyword arguments, not both")
        self.envs: list[FlockingEnv] = [fn() for fn in env_fns]
        if not self.envs:
            raise ValueError("SwarmVecEnv needs at least one env")
        if len({id(e) for e in self.envs}) != len(self.envs):
            raise ValueError("the env functions returned the same env object twice; build a new env in each")
        first = self.envs[0]
        self.agents: list[str] = list(first.possible_agents)
        self.n_agents = len(self.agents)
        self.n_copies = len(self.envs)
        obs_space = first.observation_space(self.agents[0])
        act_space = first.action_space(self.agents[0])
        for k, env in enumerate(self.envs):
            if getattr(env, "obs_mode", "flat") != "flat":
                raise ValueError(f"env {k} has obs_mode={env.obs_mode!r}; SwarmVecEnv needs obs_mode='flat'")
            if list(env.possible_agents) != self.agents:
                raise ValueError(f"env {k} has agents {env.possible_agents[:3]}..., env 0 has {self.agents[:3]}...; "
                                 "all copies need the same number of robots")
            if env.observation_space(self.agents[0]) != obs_space or env.action_space(self.agents[0]) != act_space:
                raise ValueError(f"env {k} has other observation or action spaces than env 0")
        super().__init__(self.n_copies * self.n_agents, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self._returns = np.zeros(self.num_envs, dtype=np.float64)
        self._lengths = np.zeros(self.n_copies, dtype=np.int64)
        self._started = False
        self._t_start = time.time()
        if seed is not None:
            self.seed(seed)

    # ------------------------------------------------------------------ seeding

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Copy b is reset with ``seed + b`` at the next reset; returns the seed of every row."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._seeds = [int(seed) + b for b in range(self.n_copies) for _ in range(self.n_agents)]
        return list(self._seeds)

    def _copy_rows(self, b: int) -> slice:
        return slice(b * self.n_agents, (b + 1) * self.n_agents)

    def _stack(self, observations: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack([observations[a] for a in self.agents]).astype(self.observation_space.dtype, copy=False)

    def _rows_infos(self, infos: dict[str, dict], b: int) -> list[dict[str, Any]]:
        rows = [infos.get(a, {}) for a in self.agents]
        for i, info in enumerate(rows):
            info["copy_index"], info["agent_index"] = b, i
        return rows

    # ------------------------------------------------------------------ VecEnv API

    def reset(self) -> VecEnvObs:
        if not self._started and all(s is None for s in self._seeds):
            self.seed(None)  # independent copies even if the env functions returned clones
        self._started = True
        obs = np.empty((self.num_envs, *self.observation_space.shape), dtype=self.observation_space.dtype)
        for b, env in enumerate(self.envs):
            rows = self._copy_rows(b)
            options = self._options[rows.start] or None
            observations, infos = env.reset(seed=self._seeds[rows.start], options=options)
            obs[rows] = self._stack(observations)
            self.reset_infos[rows] = self._rows_infos(infos, b)
        self._returns[:] = 0.0
        self._lengths[:] = 0
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async()")
        actions = self._actions.reshape(self.num_envs, *self.action_space.shape)
        self._actions = None
        obs = np.empty((self.num_envs, *self.observation_space.shape), dtype=self.observation_space.dtype)
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        all_infos: list[dict[str, Any]] = []
        for b, env in enumerate(self.envs):
            rows = self._copy_rows(b)
            observations, rew, term, trunc, infos = env.step(dict(zip(self.agents, actions[rows], strict=True)))
            r = np.array([rew[a] for a in self.agents], dtype=np.float64)
            rewards[rows] = r
            self._returns[rows] += r
            self._lengths[b] += 1
            row_infos = self._rows_infos(infos, b)
            obs[rows] = self._stack(observations)
            terminated = any(term.values())
            truncated = any(trunc.values())
            if terminated or truncated:
                dones[rows] = True
                returns = self._returns[rows].copy()
                summary = env.episode_summary().as_dict()  # kept online by the env: no trajectory needed
                for i, info in enumerate(row_infos):
                    info["episode_summary"] = dict(summary)
                    info["episode"] = {"r": float(returns[i]), "l": int(self._lengths[b]),
                                       "t": round(time.time() - self._t_start, 6), **summary}
                    info["terminal_observation"] = obs[rows.start + i].copy()
                    info["TimeLimit.truncated"] = bool(truncated and not terminated)
                options = self._options[rows.start] or None
                observations, reset_infos = env.reset(seed=self._seeds[rows.start], options=options)
                self._seeds[rows] = [None] * self.n_agents
                self._options[rows] = [{} for _ in range(self.n_agents)]
                obs[rows] = self._stack(observations)
                self.reset_infos[rows] = self._rows_infos(reset_infos, b)
                self._returns[rows] = 0.0
                self._lengths[b] = 0
            all_infos.extend(row_infos)
        return obs, rewards, dones, all_infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    # ------------------------------------------------------------------ attributes (per row)

    def _row_indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            return [int(indices)]
        return [int(i) for i in indices]

    def _copies(self, indices: VecEnvIndices) -> list[int]:
        """The copy of every requested row."""
        return [i // self.n_agents for i in self._row_indices(indices)]

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of each row's env copy (rows of one copy share it)."""
        if not hasattr(self, "envs"):
            raise AttributeError(attr_name)
        return [getattr(self.envs[b], attr_name) for b in self._copies(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set the attribute on the env copies of the given rows."""
        for b in sorted(set(self._copies(indices))):
            setattr(self.envs[b], attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call the method once per env copy; each row gets its copy's result."""
        results: dict[int, Any] = {}
        copies = self._copies(indices)
        for b in dict.fromkeys(copies):
            results[b] = getattr(self.envs[b], method_name)(*method_args, **method_kwargs)
        return [results[b] for b in copies]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """ParallelEnvs are never wrapped in gymnasium wrappers (such as SB3's ``Monitor``)."""
        return [False] * len(self._row_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per env copy (not per row)."""
        return [env.render() for env in self.envs]
