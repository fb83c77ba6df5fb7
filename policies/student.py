"""The distilled student: one parameter-shared SB3 ``ActorCriticPolicy`` acting for every robot on the flat
observation, kept as plain weights and JSON so that loading it runs no code.

``STEM.npz`` (written by :func:`save_student`) holds the actor's part of the policy's
``state_dict`` (``param/<name>`` arrays) and the observation statistics (``obs_mean``, ``obs_var``);
``STEM.json`` the network's shape (:class:`StudentSpec`), the normalisation's clip and epsilon, and what
:class:`~policies.learned.SB3Policy` needs to play it (``name``, ``dt``, ``env_kwargs`` of the observation
layout). ``np.load(..., allow_pickle=False)`` and ``json`` read them: unlike an SB3 ``.zip`` or a
``VecNormalize`` pickle, a student file cannot execute code. Being an SB3 policy class, the student is also
the starting point of PPO fine-tuning (``train_rl --init-student``).

>>> from policies.student import load_student
>>> policy = load_student("results/distill/student.npz")  # doctest: +SKIP
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

STUDENT_FORMAT = 1
"""Version of the student files' layout (stored in the JSON)."""
ACTIVATIONS = ("tanh", "relu")
CRITIC_PREFIXES = ("mlp_extractor.value_net.", "value_net.")
"""Parameters of the critic, which a student file leaves out (imitation trains the actor only; PPO fine-tuning
starts its critic afresh)."""
ACTOR_PREFIXES = ("mlp_extractor.policy_net.", "action_net.")
"""Parameters of the actor's mean action: what imitation trains and PPO fine-tuning starts from."""


def actor_parameters(policy: Any) -> list[Any]:
    """The parameters of an ``ActorCriticPolicy``'s mean action (:data:`ACTOR_PREFIXES`; not ``log_std``)."""
    return [p for name, p in policy.named_parameters() if name.startswith(ACTOR_PREFIXES)]


@dataclass(frozen=True)
class StudentSpec:
    """The student network: the flat observation's length, the input bounds and the MLP."""

    obs_dim: int
    action_high: tuple[float, ...] = (1.0, 1.0)
    """Input bounds u_max (eq. 16): actions lie in [-u_max, u_max]."""
    net_arch: tuple[int, ...] = (256, 256)
    """Hidden layers of the actor (and, for PPO, of the critic)."""
    activation: str = "tanh"
    log_std_init: float = -1.0
    """Initial log standard deviation of the Gaussian action distribution (PPO's exploration)."""

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if self.obs_dim < 1 or not self.net_arch or min(self.net_arch) < 1:
            raise ValueError(f"obs_dim and every layer width must be >= 1, got {self.obs_dim}, {self.net_arch}")

    def spaces(self) -> tuple[gymnasium.spaces.Box, gymnasium.spaces.Box]:
        """The observation and action spaces (those of ``FlockingEnv(obs_mode="flat")``)."""
        high = np.asarray(self.action_high, dtype=np.float32)
        return (gymnasium.spaces.Box(-np.inf, np.inf, (self.obs_dim,), np.float32),
                gymnasium.spaces.Box(-high, high, dtype=np.float32))

    def policy_kwargs(self) -> dict[str, Any]:
        """``policy_kwargs`` of an SB3 PPO whose policy has this shape (to load the student's weights into)."""
        import torch

        layers = list(self.net_arch)
        return {"net_arch": {"pi": layers, "vf": layers}, "log_std_init": self.log_std_init,
                "activation_fn": {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[self.activation]}


def make_student(spec: StudentSpec) -> Any:
    """A new (randomly initialised) student: an SB3 ``ActorCriticPolicy`` of ``spec``'s shape on the CPU."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    obs_space, act_space = spec.spaces()
    return ActorCriticPolicy(obs_space, act_space, lambda _: 0.0, **spec.policy_kwargs())


@dataclass
class ObsStats:
    """Observation normalisation (as ``VecNormalize``: (obs - mean) / sqrt(var + epsilon), clipped)."""

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float = 10.0
    epsilon: float = 1e-8

    @classmethod
    def of(cls, observations: np.ndarray) -> ObsStats:
        """The statistics of a data set (rows of flat observations)."""
        x = np.asarray(observations, dtype=np.float64)
        return cls(x.mean(axis=0), x.var(axis=0))

    def normalize(self, observations: np.ndarray) -> np.ndarray:
        out = (np.asarray(observations, dtype=np.float64) - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(out, -self.clip_obs, self.clip_obs).astype(np.float32)


def read_student(path: str | Path) -> tuple[Any, StudentSpec, ObsStats, dict[str, Any]]:
    """The student of ``STEM.npz`` + ``STEM.json`` (no pickle): (policy, spec, statistics, the JSON)."""
    import torch

    path = Path(path)
    npz, meta_path = path.with_suffix(".npz"), path.with_suffix(".json")
    for p in (npz, meta_path):
        if not p.exists():
            raise FileNotFoundError(f"a student is STEM.npz with STEM.json beside it; {p} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as err:
        raise ValueError(f"{meta_path}: not a student's JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != STUDENT_FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise ValueError(f"{meta_path}: student format {found!r}, this version reads {STUDENT_FORMAT}")
    try:
        s = meta["spec"]
        spec = StudentSpec(obs_dim=int(s["obs_dim"]), action_high=tuple(float(v) for v in s["action_high"]),
                           net_arch=tuple(int(w) for w in s["net_arch"]), activation=s["activation"],
                           log_std_init=float(s["log_std_init"]))
        clip_obs, epsilon = float(meta["clip_obs"]), float(meta["epsilon"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{meta_path}: a missing or malformed field of the student's spec ({err!r})") from None
    policy = make_student(spec)
    with np.load(npz, allow_pickle=False) as data:
        missing_arrays = [k for k in ("obs_mean", "obs_var") if k not in data.files]
        if missing_arrays:
            raise ValueError(f"{npz}: no {missing_arrays} (the observation statistics)")
        arrays = {k: np.array(data[k]) for k in data.files}
    bad = [k for k, v in arrays.items() if v.dtype.kind != "f" or not np.all(np.isfinite(v))]
    if bad:
        raise ValueError(f"{npz}: {bad} hold non-finite or non-float values")
    state = {k.removeprefix("param/"): torch.from_numpy(v) for k, v in arrays.items() if k.startswith("param/")}
    stats = ObsStats(arrays["obs_mean"], arrays["obs_var"], clip_obs, epsilon)
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as err:  # a tensor of another shape
        raise ValueError(f"{npz}: weights do not fit the network of {meta_path} ({str(err).splitlines()[-1].strip()})"
                         ) from None
    if unexpected or any(not k.startswith(CRITIC_PREFIXES) for k in missing):
        raise ValueError(f"{npz}: weights do not fit the network of {meta_path} (missing "
                         f"{[k for k in missing if not k.startswith(CRITIC_PREFIXES)]}, unexpected {unexpected})")
    policy.set_training_mode(False)
    if stats.mean.shape != (spec.obs_dim,) or not (np.all(np.isfinite(stats.mean)) and np.all(stats.var >= 0)):
        raise ValueError(f"{npz}: observation statistics of shape {stats.mean.shape} for obs_dim {spec.obs_dim}")
    return policy, spec, stats, meta


def save_student(path: str | Path, policy: Any, spec: StudentSpec, stats: ObsStats, meta: dict[str, Any]) -> Path:
    """``STEM.npz`` (the actor's weights, the observation statistics) and ``STEM.json`` (spec, normalisation,
    ``meta``: at least ``name``, ``dt`` and ``env_kwargs``), each written atomically; returns the ``.npz`` path.
    :func:`read_student` reads them back."""
    from flockenv._atomic import write_json, write_npz

    path = Path(path).with_suffix(".npz")
    arrays = {f"param/{k}": v.detach().cpu().numpy() for k, v in policy.state_dict().items()
              if not k.startswith(CRITIC_PREFIXES)}  # the actor only: imitation never trains the critic
    write_npz(path, obs_mean=stats.mean, obs_var=stats.var, **arrays)
    write_json(path.with_suffix(".json"), {"format": STUDENT_FORMAT, "spec": asdict(spec),
                                           "clip_obs": stats.clip_obs, "epsilon": stats.epsilon, **meta})
    return path


def load_student(path: str | Path, name: str | None = None) -> Any:
    """A student file as a :class:`~policies.learned.SB3Policy` (plays it like any learned policy)."""
    from policies.learned import SB3Policy

    policy, _, stats, meta = read_student(path)
    learned = SB3Policy(policy, stats, meta, stats.clip_obs, stats.epsilon, name=name)
    learned.path = Path(path).with_suffix(".npz")
    return learned


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file (identifies a student in the settings of the runs it drove)."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


__all__ = ["ACTOR_PREFIXES", "CRITIC_PREFIXES", "STUDENT_FORMAT", "actor_parameters", "StudentSpec", "ObsStats",
           "make_student", "save_student", "read_student", "load_student", "file_sha256"]
