"""SuperSuit's route to stable-baselines3, seeded by SB3's ``seed=``.

``supersuit.concat_vec_envs_v1(..., base_class="stable_baselines3")`` (SuperSuit 3.11) returns an SB3 ``VecEnv``
that cannot be seeded: SB3's ``PPO(..., seed=0)`` calls ``venv.seed(0)``, which SB3's ``VecEnvWrapper`` forwards
to SuperSuit's concatenated Gymnasium vector env, and that has no ``seed`` method (Gymnasium 1.x seeds through
``reset(seed=...)`` only): ``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``. SuperSuit's
``reset(seed=...)`` goes the same way. The concatenated env's ``reset(seed=s)`` itself works (copy ``i`` of the
env is reset with ``s + i``), so :class:`SeededVecEnv` keeps the seed that ``seed()`` is given and passes it to
that ``reset`` at the next reset, as SB3's own ``VecEnv`` classes do.

>>> import flockenv
>>> from stable_baselines3 import PPO
>>> env = flockenv.parallel_env(scenario="free_flocking", n_agents=4, initial_states="random", max_steps=20)
>>> venv = supersuit_vec_env(env, copies=2)                 # 8 rows: 2 copies of 4 robots
>>> model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0).learn(256)  # doctest: +SKIP
"""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.vec_env import VecEnvWrapper


class SeededVecEnv(VecEnvWrapper):
    """SuperSuit's SB3 ``VecEnv`` (``concat_vec_envs_v1(..., base_class="stable_baselines3")``) with a ``seed``.

    ``seed(s)`` (what SB3's ``seed=`` calls) takes effect at the next ``reset()``, which resets copy ``i`` of
    the env with ``s + i``; later resets (and the automatic resets at episode ends) continue each copy's own
    random stream, so one seed fixes the whole run. ``seed(None)`` (or no ``seed`` call) leaves the copies
    unseeded.
    """

    def __init__(self, venv: Any) -> None:
        inner = getattr(venv, "venv", None)
        if inner is None or not hasattr(inner, "reset"):
            raise TypeError("SeededVecEnv wraps the VecEnv of supersuit.concat_vec_envs_v1(..., "
                            f"base_class='stable_baselines3'), got {type(venv).__name__}")
        super().__init__(venv)
        self._next_seed: int | None = None

    def seed(self, seed: int | None = None) -> list[int | None]:
        """Seed the next ``reset()``; returns the seed of each row (the rows of copy ``i`` share ``seed + i``)."""
        self._next_seed = None if seed is None else int(seed)
        per_copy = self.venv.num_envs // max(_copies(self.venv.venv), 1)
        return [None if seed is None else self._next_seed + row // per_copy for row in range(self.num_envs)]

    def reset(self) -> Any:
        seed, self._next_seed = self._next_seed, None
        observations, infos = self.venv.venv.reset(seed=seed)
        self.venv.reset_infos = self.reset_infos = list(infos)
        return observations

    def step_wait(self) -> Any:
        return self.venv.step_wait()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        """SuperSuit's ``get_attr`` asks the Gymnasium vector env, which has none: ``render_mode`` (what SB3
        asks for) is answered here, anything else as SuperSuit does."""
        if attr_name == "render_mode":
            return [self.venv.render_mode for _ in self._get_indices(indices)]
        return self.venv.get_attr(attr_name, indices)


def _copies(inner: Any) -> int:
    """The number of seeds SuperSuit's vector env hands out: its copies (``ConcatVecEnv.vec_envs``) or its
    worker processes (``ProcConcatVec.pipes``, one copy each as :func:`supersuit_vec_env` builds it)."""
    return len(getattr(inner, "vec_envs", None) or getattr(inner, "pipes", None) or ()) or 1


def supersuit_vec_env(env: Any, copies: int = 1, num_cpus: int = 0) -> SeededVecEnv:
    """``copies`` of a PettingZoo ParallelEnv (every robot one row) as a seedable SB3 ``VecEnv``:
    ``SeededVecEnv(concat_vec_envs_v1(pettingzoo_env_to_vec_env_v1(env), copies, num_cpus, "stable_baselines3"))``.

    ``num_cpus`` is 0 or 1 (all copies in this process) or ``copies`` (one process each): with
    ``1 < num_cpus < copies`` SuperSuit resets worker ``w`` with ``seed + w`` and its ``k``-th copy with
    ``seed + w + k``, so two copies would share a seed (``ValueError``).
    """
    import supersuit as ss

    copies, num_cpus = int(copies), int(num_cpus)
    if copies < 1:
        raise ValueError(f"copies must be a positive integer, got {copies}")
    if 1 < num_cpus < copies:
        raise ValueError(f"num_cpus must be 0, 1 or copies ({copies}), got {num_cpus}: SuperSuit would seed two "
                         "copies alike")
    return SeededVecEnv(ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), copies, num_cpus=num_cpus,
                                              base_class="stable_baselines3"))
