"""The distilled student: one parameter-shared SB3 ``ActorCriticPolicy`` acting for every robot on the flat
observation, kept as plain weights and JSON so that loading it runs no code.

``STEM.npz`` (written by :func:`save_student`) holds the actor's part of the policy's
``state_dict`` (``param/<name>`` arrays) and the observation statistics (``obs_mean``, ``obs_var``);
``STEM.json`` the network's shape (:class:`StudentSpec`), the normalisation's clip and epsilon, and what
:class:`~policies.learned.SB3Policy` needs to play it (``name``, ``dt``, ``env_kwargs`` of the observation
layout). ``np.load(..., allow_pickle=False)`` and ``json`` read them: unlike an SB3 ``.zip`` or a
``VecNormalize`` pickle, a student file cannot execute code. Being an SB3 policy class, the student is also
the starting point of PPO fine-tuning (``train_rl --init-student``).

The shipped students (:data:`PRETRAINED`) load by scenario name, :func:`pretrained`:

>>> from policies.student import load_student, pretrained
>>> policy = load_student("results/distill/student.npz")  # doctest: +SKIP
>>> shipped = pretrained("obstacles")  # doctest: +SKIP
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from flockenv.validation import choice, integer, integers, real, reals
from policies.learned import ONE_THREAD_BELOW, SB3Policy

STUDENT_FORMAT = 1
"""Version of the student files' layout (stored in the JSON)."""
ACTIVATIONS = ("tanh", "relu")
MAX_PARAMETERS = 10**8
"""The largest actor a :class:`StudentSpec` describes (weights and biases; 400 MB of float32)."""
MAX_LOG_STD = 20.0
"""The bound on ``|log_std_init|`` (a standard deviation from 2e-9 to 5e8 times the input bounds)."""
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
        choice("activation", self.activation, ACTIVATIONS)
        object.__setattr__(self, "obs_dim", integer("obs_dim", self.obs_dim, 1))
        object.__setattr__(self, "net_arch", integers("net_arch", self.net_arch, 1))
        object.__setattr__(self, "action_high", reals("action_high", self.action_high, 2, positive=True))
        object.__setattr__(self, "log_std_init", real("log_std_init", self.log_std_init, low=-MAX_LOG_STD,
                                                      high=MAX_LOG_STD))
        widths = (self.obs_dim, *self.net_arch, len(self.action_high))
        size = sum((a + 1) * b for a, b in zip(widths, widths[1:], strict=False))  # weights and biases
        if size > MAX_PARAMETERS:
            shown = f"{size:.3g}" if size < 1e300 else "over 1e300"  # (an int beyond any float has no :g)
            raise ValueError(f"obs_dim={self.obs_dim} and net_arch={self.net_arch} make an actor of {shown} "
                             f"parameters, more than {MAX_PARAMETERS:.0e}: choose narrower layers")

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


def read_student_arrays(path: str | Path) -> tuple[StudentSpec, ObsStats, dict[str, Any], dict[str, np.ndarray]]:
    """The checked contents of ``STEM.npz`` + ``STEM.json`` (no pickle, no torch): (spec, statistics, the JSON,
    the actor's arrays by parameter name)."""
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
    with np.load(npz, allow_pickle=False) as data:
        missing_arrays = [k for k in ("obs_mean", "obs_var") if k not in data.files]
        if missing_arrays:
            raise ValueError(f"{npz}: no {missing_arrays} (the observation statistics)")
        arrays = {k: np.array(data[k]) for k in data.files}
    bad = [k for k, v in arrays.items() if v.dtype.kind != "f" or not np.all(np.isfinite(v))]
    if bad:
        raise ValueError(f"{npz}: {bad} hold non-finite or non-float values")
    stats = ObsStats(arrays["obs_mean"], arrays["obs_var"], clip_obs, epsilon)
    if stats.mean.shape != (spec.obs_dim,) or not (np.all(np.isfinite(stats.mean)) and np.all(stats.var >= 0)):
        raise ValueError(f"{npz}: observation statistics of shape {stats.mean.shape} for obs_dim {spec.obs_dim}")
    params = {k.removeprefix("param/"): v for k, v in arrays.items() if k.startswith("param/")}
    return spec, stats, meta, params


def read_student(path: str | Path) -> tuple[Any, StudentSpec, ObsStats, dict[str, Any]]:
    """The student of ``STEM.npz`` + ``STEM.json`` (no pickle) as an SB3 ``ActorCriticPolicy`` (torch): (policy,
    spec, statistics, the JSON)."""
    import torch

    npz, meta_path = Path(path).with_suffix(".npz"), Path(path).with_suffix(".json")
    spec, stats, meta, params = read_student_arrays(path)
    policy = make_student(spec)
    state = {k: torch.from_numpy(v) for k, v in params.items()}
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as err:  # a tensor of another shape
        raise ValueError(f"{npz}: weights do not fit the network of {meta_path} ({str(err).splitlines()[-1].strip()})"
                         ) from None
    if unexpected or any(not k.startswith(CRITIC_PREFIXES) for k in missing):
        raise ValueError(f"{npz}: weights do not fit the network of {meta_path} (missing "
                         f"{[k for k in missing if not k.startswith(CRITIC_PREFIXES)]}, unexpected {unexpected})")
    policy.set_training_mode(False)
    return policy, spec, stats, meta


class NumpyActor:
    """A student's actor as plain numpy (no torch): the deterministic action of SB3's ``ActorCriticPolicy``, the
    MLP ``mlp_extractor.policy_net`` (Linear, activation, ...) then ``action_net`` (Linear), in float32, clipped to
    the action box as SB3's ``predict`` clips it. The same actions as torch to float32 rounding (a test pins them
    to 1e-5), not bit for bit: another matrix product."""

    needs_torch = False
    """(:class:`~policies.learned.SB3Policy` sets no torch threads around it.)"""

    def __init__(self, spec: StudentSpec, params: dict[str, np.ndarray], source: str | Path = "student") -> None:
        self.observation_space, self.action_space = spec.spaces()
        self.activation = {"tanh": np.tanh, "relu": lambda h: np.maximum(h, np.float32(0.0))}[spec.activation]
        widths = (spec.obs_dim, *spec.net_arch)
        names = [f"mlp_extractor.policy_net.{2 * k}" for k in range(len(spec.net_arch))] + ["action_net"]
        shapes = [(b, a) for a, b in zip(widths, widths[1:], strict=False)] + [(len(spec.action_high), widths[-1])]
        self.layers = []
        for name, shape in zip(names, shapes, strict=True):
            weight, bias = params.get(f"{name}.weight"), params.get(f"{name}.bias")
            if weight is None or bias is None or weight.shape != shape or bias.shape != shape[:1]:
                found = None if weight is None else weight.shape
                raise ValueError(f"{source}: weights do not fit the network of its JSON ({name}.weight: expected "
                                 f"{shape}, found {found})")
            self.layers.append((np.ascontiguousarray(weight.T, dtype=np.float32), bias.astype(np.float32)))

    def predict(self, observations: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        """The mean actions (M, m) of normalised observations (M, D), as SB3's ``predict(deterministic=True)``."""
        h = np.asarray(observations, dtype=np.float32)
        with _one_blas_thread(len(h) < ONE_THREAD_BELOW):
            for weight, bias in self.layers[:-1]:
                h = self.activation(h @ weight + bias)
            weight, bias = self.layers[-1]
            out = h @ weight + bias
        return np.clip(out, self.action_space.low, self.action_space.high), None


_BLAS_LIBRARIES: list | None = None


@contextmanager
def _one_blas_thread(active: bool = True):
    """NumPy's BLAS on one thread inside the block (``active``), then restored, as the torch student runs on one
    thread below :data:`~policies.learned.ONE_THREAD_BELOW` rows: a 2 x 256 MLP on one swarm (20 rows) took 5.8 us
    per agent-step on one OpenBLAS thread and 54-160 us on two while the other core was busy
    (``python -m experiments.benchmark student``)."""
    global _BLAS_LIBRARIES
    if not active:
        yield
        return
    if _BLAS_LIBRARIES is None:
        from threadpoolctl import ThreadpoolController

        _BLAS_LIBRARIES = ThreadpoolController().select(user_api="blas").lib_controllers
    before = [lib.get_num_threads() for lib in _BLAS_LIBRARIES]
    for lib, n in zip(_BLAS_LIBRARIES, before, strict=True):
        if n != 1:
            lib.set_num_threads(1)
    try:
        yield
    finally:
        for lib, n in zip(_BLAS_LIBRARIES, before, strict=True):
            if n != 1:
                lib.set_num_threads(n)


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


BACKENDS = ("auto", "torch", "numpy")
"""How a student plays: through torch (SB3's policy, as the tables were made), plain numpy (:class:`NumpyActor`, no
torch needed), or "auto": torch where it is installed, else numpy."""


def load_student(path: str | Path, name: str | None = None, backend: str = "auto") -> SB3Policy:
    """A student file as a :class:`~policies.learned.SB3Policy` (plays it like any learned policy), its actor run by
    torch or numpy (:data:`BACKENDS`)."""
    choice("backend", backend, BACKENDS)
    if backend == "auto":
        backend = "torch" if _has_torch() else "numpy"
    if backend == "torch":
        policy, _, stats, meta = read_student(path)
    else:
        spec, stats, meta, params = read_student_arrays(path)
        policy = NumpyActor(spec, params, Path(path).with_suffix(".npz"))
    learned = SB3Policy(policy, stats, meta, stats.clip_obs, stats.epsilon, name=name)
    learned.path = Path(path).with_suffix(".npz")
    return learned


def _has_torch() -> bool:
    """Whether torch and stable-baselines3 can be imported (without importing them)."""
    from importlib.util import find_spec

    return find_spec("torch") is not None and find_spec("stable_baselines3") is not None


PRETRAINED = ("obstacles", "free_flocking")
"""The scenarios a distilled student ships for (``policies/data/distilled_<scenario>.npz`` + ``.json``)."""


def pretrained(scenario: str = "obstacles", backend: str = "auto") -> SB3Policy:
    """The shipped student distilled from NLDMPF on ``scenario`` (``python -m experiments.distill`` made it; plain
    weights and JSON, no code runs when loading), named ``distilled``; ``backend``: :func:`load_student`'s (without
    torch installed, numpy plays it)."""
    if scenario not in PRETRAINED:
        raise ValueError(f"no pretrained policy for scenario {scenario!r}; choose one of {PRETRAINED}")
    with resources.as_file(resources.files("policies").joinpath("data", f"distilled_{scenario}.npz")) as path:
        return load_student(path, name="distilled", backend=backend)


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of a file (identifies a student in the settings of the runs it drove)."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


__all__ = ["ACTOR_PREFIXES", "BACKENDS", "CRITIC_PREFIXES", "PRETRAINED", "STUDENT_FORMAT", "actor_parameters",
           "StudentSpec", "ObsStats", "NumpyActor", "make_student", "save_student", "read_student",
           "read_student_arrays", "load_student", "pretrained", "file_sha256"]
