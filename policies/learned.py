"""Learned flocking policies: a parameter-shared SB3 model (``experiments/train_rl.py``), which also plays the
distilled students (:mod:`policies.student`), and trivial baselines.

:class:`SB3Policy` loads what ``train_rl`` writes into its output folder::

    model.zip          the SB3 model (PPO or SAC)
    vecnormalize.pkl   the VecNormalize observation statistics
    config.json        the training configuration, with the env kwargs used

Only the files in the model's own folder are read (a model without its own statistics is refused, never
given another run's). **An SB3 ``.zip`` and a ``.pkl`` execute code when loaded**: load only models you
trust. A distilled student (``STEM.npz`` + ``STEM.json``, :func:`policies.student.load_student`, and the
shipped :func:`policies.student.pretrained` ones) is plain weights and JSON and runs no code when loaded.

:class:`SB3Policy` acts for every robot with one batched ``model.predict(deterministic=True)`` call on the
normalised flat observations. ``env_kwargs`` carries the observation layout of training
(``max_neighbours``, ``max_obstacles``, ``dynamics``) so that ``experiments.compare`` builds a
matching env; ``dt`` is the training sampling time.

>>> from policies.learned import SB3Policy
>>> policy = SB3Policy.load("/tmp/flockenv_rl/free_flocking/model.zip")  # doctest: +SKIP
"""

from __future__ import annotations

import json
import pickle
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from flockenv.dynamics import dynamics_name
from flockenv.settings import action_space, observation_space
from policies.base import FlockingPolicy

LAYOUT_KEYS = ("max_neighbours", "max_obstacles", "dynamics")
"""Env kwargs that fix the flat observation layout (and the meaning of the actions)."""


def _find_beside(model_path: Path, candidates: list[str], run_folder: bool = False) -> Path | None:
    """The first of ``candidates`` in the model's own folder (never another folder's: another run's files);
    ``run_folder``: also the folder above ``checkpoints/`` for a checkpoint of ``train_rl`` (its run's config)."""
    folders = [model_path.parent]
    if run_folder and model_path.parent.name == "checkpoints":
        folders.append(model_path.parent.parent)
    for folder in folders:
        for name in candidates:
            if (folder / name).exists():
                return folder / name
    return None


def _stats_candidates(model_path: Path) -> list[str]:
    stem = model_path.stem
    names = [f"{stem}_vecnormalize.pkl"]
    if "_model_" in stem:  # CheckpointCallback: rl_model_1000_steps.zip + rl_model_vecnormalize_1000_steps.pkl
        prefix, rest = stem.split("_model_", 1)
        names.append(f"{prefix}_model_vecnormalize_{rest}.pkl")
    names.append("vecnormalize.pkl")
    return names


class SB3Policy(FlockingPolicy):
    """A stable-baselines3 model acting for every robot (parameter sharing) on flat observations."""

    obs_mode = "flat"

    def __init__(self, model: Any, obs_rms: Any | None = None, config: dict[str, Any] | None = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8, name: str | None = None) -> None:
        super().__init__()
        self.sb3_model = model
        self._needs_torch = bool(getattr(model, "needs_torch", True))  # (looked up once: a missing attribute of a
        # torch Module costs 2.5 us per lookup; False for a student's numpy actor, policies.student.NumpyActor)
        self.obs_rms = obs_rms
        self.clip_obs = float(clip_obs)
        self.epsilon = float(epsilon)
        self.config: dict[str, Any] = dict(config or {})
        self.name = name or self.config.get("name") or self.config.get("algo", "sb3")
        env_kwargs = self.config.get("env_kwargs", {})
        self.env_kwargs: dict[str, Any] = {k: env_kwargs[k] for k in LAYOUT_KEYS if env_kwargs.get(k) is not None}
        """Env kwargs of the observation layout used in training (passed on by experiments.compare)."""
        space = model.observation_space
        self.obs_shape: tuple[int, ...] = tuple(space.shape)
        self.low = np.asarray(model.action_space.low, dtype=np.float64)
        self.high = np.asarray(model.action_space.high, dtype=np.float64)
        self.path: Path | None = None

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu") -> SB3Policy:
        """Load ``model.zip`` (or a folder holding it) with the VecNormalize stats and config.json in its folder.

        The zip and the stats are pickles, which run code when loaded: only load models you trust (a
        distilled student, :func:`policies.student.load_student`, is the safe format)."""
        path = Path(path)
        if path.is_dir():
            path = path / "model.zip"
        if not path.exists():
            raise FileNotFoundError(f"no saved model at {path}")
        config_path = _find_beside(path, ["config.json"], run_folder=True)
        config = json.loads(config_path.read_text()) if config_path else {}
        algo = str(config.get("algo", "ppo")).lower()
        from stable_baselines3 import PPO, SAC

        algos = {"ppo": PPO, "sac": SAC}
        if algo not in algos:
            raise ValueError(f"{config_path}: unknown algo {algo!r}; known: {sorted(algos)}")
        model = algos[algo].load(str(path), device=device)
        stats_path = _find_beside(path, _stats_candidates(path))
        obs_rms, clip_obs, epsilon = None, 10.0, 1e-8
        if stats_path is not None:
            with open(stats_path, "rb") as fh:
                stats = pickle.load(fh)  # a VecNormalize without its venv
            if getattr(stats, "norm_obs", True):
                obs_rms = stats.obs_rms
            clip_obs, epsilon = float(stats.clip_obs), float(stats.epsilon)
        elif config.get("normalize_obs", False):
            raise FileNotFoundError(f"{path} was trained with observation normalisation, but no vecnormalize.pkl "
                                    f"is beside it")
        policy = cls(model, obs_rms, config, clip_obs, epsilon)
        policy.path = path
        return policy

    @staticmethod
    def files(path: str | Path) -> list[Path]:
        """The files :meth:`load` reads for ``path``: the zip, and its config.json and VecNormalize statistics
        where they are (e.g. to identify a model by its content)."""
        path = Path(path)
        if path.is_dir():
            path = path / "model.zip"
        found = [_find_beside(path, ["config.json"], run_folder=True), _find_beside(path, _stats_candidates(path))]
        return [path, *(f for f in found if f is not None)]

    @property
    def dt(self) -> float | None:
        dt = self.config.get("dt")
        return None if dt is None else float(dt)

    def reset(self, env: Any) -> None:
        super().reset(env)
        settings = getattr(env, "unwrapped", env).settings  # the env's checked settings (FlockingPolicy.reset)
        shape = tuple(observation_space(settings).shape)
        if shape != self.obs_shape:
            layout = {k: getattr(settings, k) for k in ("max_neighbours", "max_obstacles")}
            raise ValueError(f"{self.name}: the env's flat observations have shape {shape} (layout {layout}), the "
                             f"model was trained on {self.obs_shape} (env kwargs {self.env_kwargs}); build the env "
                             f"with the training's max_neighbours/max_obstacles/dynamics")
        act = action_space(settings)
        if tuple(act.shape) != self.low.shape:
            raise ValueError(f"{self.name}: the env's actions have shape {act.shape}, the model's {self.low.shape}")
        if not (np.allclose(act.low, self.low) and np.allclose(act.high, self.high)):
            raise ValueError(f"{self.name}: the env's input bounds are {act.high.tolist()}, the model was trained "
                             f"with {self.high.tolist()} (u_max): its actions would mean other forces")
        trained = self.env_kwargs.get("dynamics")
        if trained is not None and trained != dynamics_name(settings.model):
            raise ValueError(f"{self.name}: trained on dynamics={trained!r}, the env has "
                             f"dynamics={dynamics_name(settings.model)!r}: its actions would mean other inputs")

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Apply the saved VecNormalize statistics (as ``VecNormalize.normalize_obs``)."""
        if self.obs_rms is None:
            return obs.astype(np.float32)
        out = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon)
        return np.clip(out, -self.clip_obs, self.clip_obs).astype(np.float32)

    def _check_bound(self) -> None:
        if not self.agents:
            raise RuntimeError(f"{type(self).__name__}.act() called before reset(env)")

    def act_batch(self, observations: np.ndarray, agents: list[str] | None = None) -> np.ndarray:
        """The deterministic inputs (M, m) for M flat observations (M, D), as float32 (no env needed: e.g. a
        DAgger student acting on ``FlockingEnv.flat_observations()``; ``agents`` is not read)."""
        observations = np.asarray(observations, dtype=np.float32)
        if self._needs_torch:
            with _torch_threads(1 if len(observations) < ONE_THREAD_BELOW else None):
                actions, _ = self.sb3_model.predict(self.normalize(observations), deterministic=True)
        else:  # a student's numpy actor (policies.student.NumpyActor)
            actions, _ = self.sb3_model.predict(self.normalize(observations), deterministic=True)
        return np.clip(np.asarray(actions, dtype=np.float64).reshape(len(observations), -1), self.low, self.high)


ONE_THREAD_BELOW = 2048
"""Batches of fewer rows run on one torch thread: a 2 x 256 MLP on one swarm (20 rows) took 25 us per agent-step on
one thread and 1.9 ms on two while the other core was busy (intra-op threads wait on each other)."""


@contextmanager
def _torch_threads(n: int | None):
    """torch's intra-op thread count set to ``n`` inside the block (None: unchanged), then restored."""
    import torch

    before = torch.get_num_threads()
    if n is not None and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def __getattr__(name: str) -> Any:
    """``pretrained`` and ``PRETRAINED``, moved to :mod:`policies.student`: deprecated aliases. The import is lazy
    because :mod:`policies.student` imports this module (:class:`SB3Policy`); this compatibility shim is the only
    import of it here, so there is no circle at import time."""
    if name in ("pretrained", "PRETRAINED"):
        import warnings

        from policies import student

        warnings.warn(f"policies.learned.{name} moved to policies.student.{name}", DeprecationWarning, stacklevel=2)
        return getattr(student, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class ZeroPolicy(FlockingPolicy):
    """Zero input for every robot (a baseline for learned policies)."""

    obs_mode = "flat"
    name = "zero"

    def act_batch(self, observations: np.ndarray, agents: list[str] | None = None) -> np.ndarray:
        self._check_bound()
        return np.zeros((len(observations), self.model.input_dim))


class RandomPolicy(FlockingPolicy):
    """Inputs uniform in the input box, from a seeded generator (a baseline for learned policies)."""

    obs_mode = "flat"
    name = "random"

    def __init__(self, seed: int | None = None) -> None:
        super().__init__()
        self.rng = np.random.default_rng(seed)

    def act_batch(self, observations: np.ndarray, agents: list[str] | None = None) -> np.ndarray:
        self._check_bound()
        u_max = np.broadcast_to(np.asarray(self.scenario.u_max, dtype=float), (self.model.input_dim,))
        return np.stack([self.rng.uniform(-u_max, u_max) for _ in range(len(observations))]) \
            if len(observations) else np.zeros((0, self.model.input_dim))
