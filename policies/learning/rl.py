"""Training a parameter-shared RL policy (PPO or SAC, stable-baselines3) on a flockenv scenario.

Every robot of B env copies is one row of the training VecEnv, a :class:`~flockenv.vector.BatchedFlockingEnv`
(the swarm core's SB3 adapter, which steps all copies at once with every option of the env), so one network acts
for all robots. Observations (and rewards, for learning only) are normalised with ``VecNormalize``. PPO can start
from a distilled student (``TrainConfig.init_student``: its actor, network shape and observation statistics). With
``TrainConfig.shield`` the policy learns inside the safety shield (:class:`policies.shield.ShieldedVecEnv`: the env
applies the filtered input; the evaluations run the policy inside the shield too, the final one also without it).
:func:`train` writes ``model.zip``, ``vecnormalize.pkl``, ``config.json``, ``progress.csv``, ``eval.csv``,
``best_model.zip`` and ``checkpoints/`` into a folder::

    >>> from policies.learning.rl import TrainConfig, train
    >>> model_path = train(TrainConfig(scenario="free_flocking", total_timesteps=20_000), "runs/ppo")  # doctest: +SKIP

``python -m experiments.train_rl`` is its command line (one option per :class:`TrainConfig` field, seed sweeps).
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecNormalize

import flockenv
from flockenv import settings
from flockenv._atomic import register, replaced_atomically, write_json
from flockenv.metrics import SUMMARY_FIELDS
from flockenv.rewards import RewardConfig
from flockenv.validation import boolean, choice, integer, integers, mapping, real
from flockenv.vector import BatchedFlockingEnv
from policies.rollout import run_episode
from policies.student import ACTOR_PREFIXES, MAX_LOG_STD, actor_parameters

ALGOS = ("ppo", "sac")
STUDENT_STATS_COUNT = 1e12
"""Weight (in samples) of a student's observation statistics when PPO's VecNormalize continues them: so large that
they stay the student's (its actor reads the observations as it was taught to)."""
SUMMARY_KEYS = SUMMARY_FIELDS


@dataclass
class TrainConfig:
    """Settings of one training run (written to ``config.json``)."""

    scenario: str = "free_flocking"
    total_timesteps: int = 200_000
    """Robot-steps (rows of the VecEnv) over all stages."""
    algo: str = "ppo"
    seed: int = 0
    n_envs: int = 4
    """Env copies B (each with N robots: B * N rows)."""
    n_agents: int | None = None
    """N (default: the scenario's)."""
    initial_states: str = "random"
    episode_steps: int | None = None
    """Truncation step K (default: the scenario's duration / dt)."""
    dt: float | None = None
    dynamics: str = "unicycle"
    max_neighbours: int = 6
    max_obstacles: int = 2
    scenario_options: dict[str, Any] = field(default_factory=dict)
    """Scenario fields, KEY=VALUE with JSON values, e.g. init_high="[12,12]"."""
    reward: dict[str, Any] = field(default_factory=dict)
    """RewardConfig weights, KEY=VALUE."""
    normalize_obs: bool = True
    normalize_reward: bool = True
    curriculum: bool = False
    """Train on smaller swarms first, then on the full N."""
    curriculum_agents: list[int] = field(default_factory=list)
    """Swarm sizes of the stages before the full N (default: about N / 2)."""
    curriculum_fraction: float = 0.3
    """Share of ``total_timesteps`` spent in the smaller swarms (split equally over them)."""
    learning_rate: float = 3e-4
    lr_schedule: str = "constant"
    """"constant" or "linear" (decay to 0 at ``total_timesteps``, over all stages)."""
    gamma: float = 0.99
    n_steps: int = 128
    """PPO: steps per row and rollout (rollout size n_steps * B * N)."""
    batch_size: int = 512
    n_epochs: int = 10
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    log_std_init: float = -0.5
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    buffer_size: int = 300_000
    """SAC replay buffer size."""
    learning_starts: int = 2_000
    """SAC: steps before the first update."""
    gradient_steps: int = 4
    """SAC: gradient steps per VecEnv step."""
    eval_freq: int = 20_000
    """Timesteps between evaluations (0: none)."""
    eval_episodes: int = 2
    checkpoint_freq: int = 100_000
    """Timesteps between checkpoints (0: none)."""
    final_eval_episodes: int = 5
    """Episodes of the final comparison with the zero-input and random policies (0: none)."""
    torch_threads: int = 1
    tensorboard: bool = False
    """Also write TensorBoard logs to OUT/tensorboard."""
    progress: bool = True
    verbose: int = 0
    name: str | None = None
    """Policy name in tables (default: the algo)."""
    init_student: str | None = None
    """PPO only: start from a distilled student (STEM.npz of experiments.distill): its actor's weights, network
    shape and observation statistics (net_arch is the student's; max_neighbours and max_obstacles must be)."""
    critic_warmup: int = 0
    """Robot-steps at the start during which only the critic learns (the actor is frozen): with
    ``init_student``, a fresh critic's first advantages would otherwise undo the student."""
    shield: bool = False
    """Train inside the safety shield (policies.shield.ShieldedVecEnv, default ShieldConfig, docs/safety.md): the
    env applies the filtered input, the proposed action and the correction are in the step infos; the evaluations
    (eval.csv, the final comparison) run the policy inside the shield, the final evaluation also without it."""
    shield_penalty: float = 0.0
    """With shield: W in reward -= W |applied - proposed|^2 per robot-step (force and torque [N^2]), so that the
    policy learns to need the correction less (0: none; the evaluations report the task reward without it)."""

    def __post_init__(self) -> None:
        choice("scenario", self.scenario, tuple(flockenv.SCENARIOS))
        choice("algo", self.algo, ALGOS)
        choice("initial_states", self.initial_states, ("random", "paper"))
        choice("lr_schedule", self.lr_schedule, ("constant", "linear"))
        for name, minimum in (("total_timesteps", 1), ("n_envs", 1), ("seed", 0), ("n_steps", 1), ("batch_size", 1),
                              ("n_epochs", 1), ("buffer_size", 1), ("learning_starts", 0), ("gradient_steps", 1),
                              ("eval_freq", 0), ("eval_episodes", 1), ("checkpoint_freq", 0),
                              ("final_eval_episodes", 0), ("torch_threads", 1), ("critic_warmup", 0), ("verbose", 0),
                              ("max_neighbours", 0), ("max_obstacles", 0)):
            setattr(self, name, integer(name, getattr(self, name), minimum))
        for name in ("n_agents", "episode_steps"):
            if getattr(self, name) is not None:
                setattr(self, name, integer(name, getattr(self, name), 1))
        for name in ("normalize_obs", "normalize_reward", "curriculum", "tensorboard", "progress"):
            setattr(self, name, boolean(name, getattr(self, name)))
        self.scenario_options = mapping("scenario_options", self.scenario_options)
        self.reward = mapping("reward", self.reward)
        if isinstance(self.init_student, os.PathLike):
            self.init_student = os.fspath(self.init_student)
        for name in ("name", "init_student"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, str) and value):
                raise ValueError(f"{name} must be None or a non-empty string, got {value!r}")
        self.shield = boolean("shield", self.shield)
        self.shield_penalty = real("shield_penalty", self.shield_penalty, nonnegative=True)
        if self.shield_penalty and not self.shield:
            raise ValueError(f"shield_penalty={self.shield_penalty} penalises the shield's correction: needs shield")
        if self.critic_warmup and self.algo != "ppo":
            raise ValueError(f"critic_warmup needs algo 'ppo', got critic_warmup={self.critic_warmup} with "
                             f"algo {self.algo!r}")
        self.curriculum_fraction = real("curriculum_fraction", self.curriculum_fraction, low=0.0, high=1.0,
                                        open_low=True, open_high=True)
        self.learning_rate = real("learning_rate", self.learning_rate, positive=True)
        self.gamma = real("gamma", self.gamma, low=0.0, high=1.0, open_low=True)
        self.gae_lambda = real("gae_lambda", self.gae_lambda, low=0.0, high=1.0)
        self.clip_range = real("clip_range", self.clip_range, positive=True)
        self.ent_coef = real("ent_coef", self.ent_coef, nonnegative=True)
        self.log_std_init = real("log_std_init", self.log_std_init, low=-MAX_LOG_STD, high=MAX_LOG_STD)
        self.net_arch = list(integers("net_arch", self.net_arch, 1))
        if isinstance(self.curriculum_agents, (str, bytes, dict)) or not hasattr(self.curriculum_agents, "__len__"):
            raise ValueError(f"curriculum_agents must be a list of swarm sizes, got {self.curriculum_agents!r}")
        self.curriculum_agents = [integer("curriculum_agents", n, 1) for n in self.curriculum_agents]
        names = {f.name for f in fields(flockenv.Scenario)}
        scenario_fields = {k: v for k, v in self.scenario_options.items() if k in names}
        try:  # the scenario's fields among the options (the others are the env's), named by the option
            flockenv.make_scenario(self.scenario, **scenario_fields)
        except ValueError as err:
            raise ValueError(f"scenario_options: {err}") from None
        try:  # unknown names, named by their field
            RewardConfig(**self.reward)
        except TypeError as err:
            raise ValueError(f"reward: {err} (the weights: {[f.name for f in fields(RewardConfig)]})") from None
        try:  # the env's settings (scenario_options, reward, dt, n_agents, ...), checked now
            settings.make_settings(**self.env_kwargs())
        except TypeError as err:  # an unknown option: one of scenario_options (the others are this class's fields)
            raise ValueError(f"scenario_options: {err}") from None
        if self.init_student is not None:
            self.net_arch = list(self.student()[1].net_arch)  # checked now, before any training; its shape
        if self.shield:
            self.shield_config()

    def shield_config(self) -> Any:
        """The :class:`policies.shield.ShieldConfig` of training and evaluation (None without ``shield``), checked
        against the env (unicycles; sensing ranges that leave room for the safety distance)."""
        if not self.shield:
            return None
        from policies.shield import ShieldConfig, ShieldModel

        config = ShieldConfig()
        try:
            ShieldModel.of(settings.make_settings(**self.env_kwargs())).reach(config)
        except ValueError as err:
            raise ValueError(f"shield: {err}") from None
        return config

    def record(self) -> dict[str, Any]:
        """The fields as a dict (``config.json``, a sweep's run settings); ``shield`` and ``shield_penalty`` only
        when the shield is used, so that a run without it records what it did before they existed."""
        out = asdict(self)
        if not self.shield:
            for name in ("shield", "shield_penalty"):
                out.pop(name)
        return out

    def student(self) -> tuple[Any, Any, Any, dict[str, Any]] | None:
        """The ``init_student`` (:func:`policies.student.read_student`), checked against these settings; None
        without one."""
        if self.init_student is None:
            return None
        from policies.student import read_student

        if self.algo != "ppo" or not self.normalize_obs:
            raise ValueError("init_student starts PPO from a student: needs algo 'ppo' and normalize_obs")
        try:
            student = read_student(self.init_student)
        except FileNotFoundError as err:
            raise ValueError(f"init_student: {err}") from None
        layout = student[3].get("env_kwargs", {})
        mine = {"max_neighbours": self.max_neighbours, "max_obstacles": self.max_obstacles, "dynamics": self.dynamics}
        if any(layout.get(k) != v for k, v in mine.items()):
            raise ValueError(f"init_student {self.init_student} reads the layout {layout}, these settings give "
                             f"{mine}: set max_neighbours/max_obstacles/dynamics to the student's")
        return student

    # ------------------------------------------------------------------ envs

    def full_n_agents(self) -> int:
        return flockenv.make_scenario(self.scenario, **self.scenario_options).n_agents if self.n_agents is None \
            else int(self.n_agents)

    def env_kwargs(self, n_agents: int | None = None) -> dict[str, Any]:
        """Kwargs of :class:`~flockenv.env.FlockingEnv` for a swarm of ``n_agents`` (default: the full N).

        A smaller swarm starts in the scenario's box shrunk about its centre by sqrt(n / N)
        (the same density of robots) and from random states.
        """
        full = self.full_n_agents()
        n = full if n_agents is None else int(n_agents)
        options = dict(self.scenario_options)
        initial = self.initial_states
        if n != full:
            sc = flockenv.make_scenario(self.scenario, **options)
            low, high = np.asarray(sc.init_low, float), np.asarray(sc.init_high, float)
            centre, half = (low + high) / 2, (high - low) / 2 * math.sqrt(n / full)
            options["init_low"], options["init_high"] = tuple(centre - half), tuple(centre + half)
            initial = "random"
        kwargs: dict[str, Any] = {"scenario": self.scenario, "n_agents": n, "initial_states": initial,
                                  "obs_mode": "flat", "max_steps": self.episode_steps, "dynamics": self.dynamics,
                                  "max_neighbours": self.max_neighbours, "max_obstacles": self.max_obstacles,
                                  **options}
        if self.dt is not None:
            kwargs["dt"] = self.dt
        if self.reward:
            kwargs["reward"] = RewardConfig(**self.reward)
        return kwargs

    def stages(self) -> list[tuple[int, int, int]]:
        """(n_agents, env copies, timesteps) per stage; every stage has B * N rows."""
        full = self.full_n_agents()
        rows = self.n_envs * full
        if not self.curriculum:
            return [(full, self.n_envs, self.total_timesteps)]
        sizes = list(self.curriculum_agents) or [max(d for d in range(2, max(full // 2, 2) + 1) if rows % d == 0)]
        for n in sizes:
            if not 1 <= n < full or rows % n:
                raise ValueError(f"curriculum swarm size {n} must be < N={full} and divide B*N={rows} "
                                 f"(the number of VecEnv rows stays constant)")
        early = int(self.total_timesteps * self.curriculum_fraction) // len(sizes)
        stages = [(n, rows // n, early) for n in sizes]
        stages.append((full, self.n_envs, self.total_timesteps - early * len(sizes)))
        return stages


def json_kwargs(kwargs: dict[str, Any]) -> dict[str, Any]:
    """Env kwargs as JSON (RewardConfig as a dict)."""
    out = dict(kwargs)
    if isinstance(out.get("reward"), RewardConfig):
        out["reward"] = asdict(out["reward"])
    return out


# ---------------------------------------------------------------------- callbacks


class TqdmCallback(BaseCallback):
    """A tqdm progress bar over all stages (SB3's ``progress_bar=True`` needs ``rich``)."""

    def __init__(self, total: int, enabled: bool = True) -> None:
        super().__init__()
        self.total, self.enabled = total, enabled
        self.bar: Any = None

    def _on_training_start(self) -> None:
        if self.enabled and self.bar is None:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=self.total, unit="step", desc="training", smoothing=0.05)

    def _on_step(self) -> bool:
        if self.bar is not None:
            self.bar.update(min(self.num_timesteps, self.total) - self.bar.n)
        return True

    def close(self) -> None:
        if self.bar is not None:
            self.bar.n = min(self.num_timesteps, self.total)
            self.bar.close()
            self.bar = None


class CriticWarmupCallback(BaseCallback):
    """Freezes the actor (its layers, action net and log std) for the updates of the rollouts that start within the
    first ``steps`` timesteps: those PPO updates train the critic only."""

    def __init__(self, steps: int) -> None:
        super().__init__()
        self.steps, self.frozen = int(steps), False

    def _actor_parameters(self) -> list[Any]:
        return [*actor_parameters(self.model.policy), self.model.policy.log_std]

    def _on_rollout_start(self) -> None:
        frozen = self.num_timesteps < self.steps  # for the update that follows this rollout
        if frozen != self.frozen:
            self._set_frozen(frozen)

    def _on_step(self) -> bool:
        return True

    def _set_frozen(self, frozen: bool) -> None:
        for parameter in self._actor_parameters():
            parameter.requires_grad_(not frozen)
        self.frozen = frozen


class EpisodeMetricsCallback(BaseCallback):
    """Logs the env's episode summary of finished training episodes as ``flocking/<metric>`` (one per copy)."""

    def _on_step(self) -> bool:
        for info, done in zip(self.locals.get("infos", []), self.locals.get("dones", []), strict=False):
            summary = info.get("episode_summary") if done else None
            if summary is None or info.get("agent_index", 0) != 0:
                continue
            for key in SUMMARY_KEYS:
                value = summary.get(key)
                if value is not None and np.isfinite(value):
                    self.logger.record_mean(f"flocking/{key}", float(value))
        return True


class ShieldMetricsCallback(BaseCallback):
    """Logs, per rollout, what the shield did in training (``shield/active``: the share of robot-steps whose input it
    changed; ``shield/infeasible``: robot-steps of maximal braking, (S8); ``shield/correction_rms`` [N]), from the
    counters of the training env's :class:`policies.shield.ShieldedVecEnv`."""

    def __init__(self) -> None:
        super().__init__()
        self._last: tuple[Any, int, int, int, float] | None = None

    def _shielded(self) -> Any:
        venv = self.training_env
        while venv is not None and not hasattr(venv, "last_correction"):
            venv = getattr(venv, "venv", None)
        return venv

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        venv = self._shielded()
        if venv is None:
            return
        stats = venv.stats()
        now = (venv, stats["shield_agent_steps"], stats["shield_active"], stats["shield_infeasible"],
               stats["shield_correction_sq_mean"] * stats["shield_agent_steps"])
        last = self._last if self._last is not None and self._last[0] is venv else (venv, 0, 0, 0, 0.0)
        steps = now[1] - last[1]
        if steps > 0:
            self.logger.record("shield/active", (now[2] - last[2]) / steps)
            self.logger.record("shield/infeasible", now[3] - last[3])
            self.logger.record("shield/correction_rms", math.sqrt(max(now[4] - last[4], 0.0) / steps))
        self._last = now


def evaluate_sb3(model: Any, normalizer: VecNormalize | None, env_kwargs: dict[str, Any], episodes: int,
                 seed: int, shield: Any = None) -> dict[str, float]:
    """Deterministic episodes of ``model`` on one env copy; means of the paper's metrics over episodes. With
    ``shield`` (a :class:`policies.shield.ShieldConfig`) the policy acts inside the shield
    (:class:`policies.shield.ShieldedVecEnv`), and the rows also hold ``shield_active_share`` (the share of robot-steps
    whose input it changed), ``shield_infeasible`` (robot-steps of maximal braking, (S8)) and
    ``shield_correction_rms`` (the RMS of |applied - proposed| [N])."""
    venv = BatchedFlockingEnv(n_envs=1, seed=seed, infos="full", **env_kwargs)
    if shield is not None:
        from policies.shield import ShieldedVecEnv

        venv = ShieldedVecEnv(venv, shield)
    rows: list[dict[str, float]] = []
    obs = venv.reset()
    for _ in range(episodes):
        J_q, d_a, d_o = [], [], []
        while True:
            norm = normalizer.normalize_obs(obs) if normalizer is not None and normalizer.norm_obs else obs
            actions, _ = model.predict(norm, deterministic=True)
            obs, _, dones, infos = venv.step(actions)
            J_q.append(infos[0]["J_q"])
            d_a.append(infos[0]["d_a"])
            d_o.append(infos[0]["d_o"])
            if dones[0]:
                break
        summary = infos[0]["episode_summary"]
        row = {"mean_reward": float(np.mean([info["episode"]["r"] for info in infos])),
               "length": float(infos[0]["episode"]["l"]), "J_q_mean": _finite_mean(J_q),
               "d_a_min": _finite_min(d_a), "d_o_min": _finite_min(d_o)}
        row.update({k: float(summary[k]) for k in SUMMARY_KEYS})
        if shield is not None:
            robot_steps = float(infos[0]["episode"]["l"]) * len(infos)
            row["shield_active_share"] = sum(info["episode"]["shield_active"] for info in infos) / robot_steps
            row["shield_correction_rms"] = math.sqrt(sum(info["episode"]["shield_correction_sq"] for info in infos)
                                                     / robot_steps)
        rows.append(row)
    if shield is not None:
        total = venv.stats()["shield_infeasible"]
        for row in rows:
            row["shield_infeasible"] = total / len(rows)  # the mean per episode, as the other columns
    venv.close()
    return {k: _finite_mean([r[k] for r in rows]) for k in rows[0]}


def _finite_mean(values: list[float]) -> float:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("inf")


def _finite_min(values: list[float]) -> float:
    v = np.asarray(values, dtype=float)
    return float(v.min()) if len(v) else float("inf")


class FlockingEvalCallback(BaseCallback):
    """At the start and every ``eval_freq`` timesteps: deterministic episodes on the full swarm, logged as ``eval/*``
    and to a CSV.

    Saves the best model so far (by mean episode reward per robot) as ``best_model.zip`` with
    ``best_model_vecnormalize.pkl``.
    """

    def __init__(self, env_kwargs: dict[str, Any], out: Path, eval_freq: int, episodes: int, seed: int,
                 shield: Any = None) -> None:
        super().__init__()
        self.env_kwargs, self.out, self.eval_freq = env_kwargs, out, int(eval_freq)
        self.shield = shield
        """A :class:`policies.shield.ShieldConfig`: the policy is evaluated inside the shield (what it trains in)."""
        self.episodes, self.seed = int(episodes), int(seed)
        self.csv_path = out / "eval.csv"
        self.best = -math.inf
        self.last_eval = 0
        self.results: list[dict[str, float]] = []

    def _on_training_start(self) -> None:
        if self.eval_freq > 0 and self.num_timesteps == 0 and not self.results:
            self.evaluate()  # the starting point of the learning curve (a student's, with --init-student)

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.num_timesteps - self.last_eval >= self.eval_freq:
            self.evaluate()
        return True

    def evaluate(self) -> dict[str, float]:
        self.last_eval = self.num_timesteps
        normalizer = self.model.get_vec_normalize_env()
        result = {"timesteps": float(self.num_timesteps),
                  **evaluate_sb3(self.model, normalizer, self.env_kwargs, self.episodes, self.seed, self.shield)}
        for key, value in result.items():
            if key != "timesteps" and np.isfinite(value):
                self.logger.record(f"eval/{key}", value)
        self.results.append(result)
        new = not self.csv_path.exists()
        if new:
            register(self.csv_path)  # appended row by row, not replaced: its output folder's manifest lists it
        with open(self.csv_path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(result))
            if new:
                writer.writeheader()
            writer.writerow(result)
        if result["mean_reward"] > self.best:
            self.best = result["mean_reward"]
            save_model(self.model, self.out / "best_model.zip")
            if normalizer is not None:
                save_model(normalizer, self.out / "best_model_vecnormalize.pkl")
        return result


# ---------------------------------------------------------------------- training


@dataclass(frozen=True)
class LinearSchedule:
    """Learning rate decaying linearly to 0 at ``total_timesteps``, for one ``learn`` call of a stage.

    SB3 passes ``progress_remaining = 1 - t / t_end`` of the current ``learn`` call, whose end
    ``t_end`` is ``end_fraction * total_timesteps``.
    """

    initial: float
    end_fraction: float

    def __call__(self, progress_remaining: float) -> float:
        return self.initial * max(0.0, 1.0 - (1.0 - progress_remaining) * self.end_fraction)


def save_model(obj: Any, path: Path) -> Path:
    """``obj.save`` (an SB3 model's zip, a ``VecNormalize`` pickle) atomically: into a temp file beside ``path``,
    renamed onto it once complete (a full disk or a kill never leaves a truncated model)."""
    with replaced_atomically(path, path.suffix) as tmp:
        obj.save(tmp)
    return path


def make_model(cfg: TrainConfig, venv: VecNormalize, tensorboard_log: str | None) -> Any:
    """The SB3 model of ``cfg``; with ``init_student``, PPO starts from the student's actor and ``venv``'s observation
    statistics from the student's (the critic starts untrained)."""
    import torch
    from stable_baselines3 import PPO, SAC

    policy_kwargs: dict[str, Any] = {"net_arch": list(cfg.net_arch)}
    if cfg.algo == "ppo":
        student = cfg.student()
        if student is not None:
            policy_kwargs = student[1].policy_kwargs()
        policy_kwargs["log_std_init"] = cfg.log_std_init
        model = PPO("MlpPolicy", venv, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
                    batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                    clip_range=cfg.clip_range, ent_coef=cfg.ent_coef, policy_kwargs=policy_kwargs, seed=cfg.seed,
                    verbose=cfg.verbose, tensorboard_log=tensorboard_log, device="cpu")
        if student is not None:
            weights, stats = student[0].state_dict(), student[2]
            actor = {k: v for k, v in weights.items() if k.startswith(ACTOR_PREFIXES)}
            model.policy.load_state_dict(actor, strict=False)
            with torch.no_grad():
                model.policy.log_std.fill_(cfg.log_std_init)
            venv.obs_rms.mean, venv.obs_rms.var = stats.mean.copy(), stats.var.copy()
            venv.obs_rms.count = STUDENT_STATS_COUNT
        return model
    return SAC("MlpPolicy", venv, learning_rate=cfg.learning_rate, buffer_size=cfg.buffer_size,
               learning_starts=cfg.learning_starts, batch_size=cfg.batch_size, gamma=cfg.gamma,
               gradient_steps=cfg.gradient_steps, policy_kwargs=policy_kwargs, seed=cfg.seed, verbose=cfg.verbose,
               tensorboard_log=tensorboard_log, device="cpu")


def make_venv(cfg: TrainConfig, n_agents: int, copies: int, seed: int,
              previous: VecNormalize | None = None) -> VecNormalize:
    """A normalised training VecEnv of ``copies`` swarms of ``n_agents`` (inside the shield with ``cfg.shield``);
    with ``previous``, continue its running statistics."""
    venv = BatchedFlockingEnv(n_envs=copies, seed=seed, **cfg.env_kwargs(n_agents))
    if cfg.shield:
        from policies.shield import ShieldedVecEnv

        venv = ShieldedVecEnv(venv, cfg.shield_config(), cfg.shield_penalty)
    norm = VecNormalize(venv, norm_obs=cfg.normalize_obs, norm_reward=cfg.normalize_reward, gamma=cfg.gamma)
    if previous is not None:
        norm.obs_rms, norm.ret_rms = previous.obs_rms, previous.ret_rms
    return norm


def baseline_returns(policy: Any, env_kwargs: dict[str, Any], episodes: int, seed: int,
                     shield: Any = None) -> list[float]:
    """Episode return per robot (mean over robots) of a FlockingPolicy, on seeds ``seed``, ``seed + 1``, ...;
    with ``shield`` (a :class:`policies.shield.ShieldConfig`) inside it (:class:`policies.shield.ShieldedEnv`)."""
    returns = []
    for k in range(episodes):
        env = flockenv.parallel_env(**env_kwargs)
        if shield is not None:
            from policies.shield import ShieldedEnv

            env = ShieldedEnv(env, shield)
        record = run_episode(env, policy, seed=seed + k, progress=False)
        returns.append(record.total_reward / len(env.possible_agents))
    return returns


def final_comparison(model_path: Path, env_kwargs: dict[str, Any], episodes: int, seed: int,
                     shield: Any = None) -> dict[str, Any]:
    """Mean episode reward per robot of the saved policy, zero input and uniform random input; with ``shield`` all
    three inside the shield, and ``learned_unshielded``: the saved policy without it."""
    from policies.learned import RandomPolicy, SB3Policy, ZeroPolicy

    out = {}
    candidates = [("learned", SB3Policy.load(model_path), shield), ("zero", ZeroPolicy(), shield),
                  ("random", RandomPolicy(seed), shield)]
    if shield is not None:
        candidates.append(("learned_unshielded", SB3Policy.load(model_path), None))
    for name, policy, shielded in candidates:
        returns = baseline_returns(policy, env_kwargs, episodes, seed, shielded)
        out[name] = {"mean": float(np.mean(returns)), "std": float(np.std(returns)), "returns": returns}
    return out


def train(cfg: TrainConfig, out: str | Path) -> Path:
    """Train as ``cfg`` says, writing into the folder ``out`` (made if missing); returns the path of ``model.zip``."""
    import torch

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    torch.set_num_threads(max(1, cfg.torch_threads))
    tensorboard_log = _tensorboard_folder(cfg, out)
    full_kwargs = cfg.env_kwargs()
    config = _run_config(cfg, full_kwargs)
    write_json(out / "config.json", config)
    formats = ["csv"] + (["stdout"] if cfg.verbose else []) + (["tensorboard"] if tensorboard_log else [])
    register(out / "progress.csv")  # what SB3 writes itself, listed in the output folder's manifest
    for folder, used in (("checkpoints", cfg.checkpoint_freq > 0), ("tensorboard", tensorboard_log is not None)):
        if used:
            register(out / folder, folder=True)
    logger = configure(str(out), formats)
    shield = cfg.shield_config()
    evaluation = FlockingEvalCallback(full_kwargs, out, cfg.eval_freq, cfg.eval_episodes, seed=10_000 + cfg.seed,
                                      shield=shield)
    start = time.perf_counter()
    model, venv = _learn_stages(cfg, out, logger, evaluation, tensorboard_log)
    wall = time.perf_counter() - start
    if cfg.eval_freq > 0:
        evaluation.evaluate()
    model_path = out / "model.zip"
    save_model(model, model_path)
    save_model(venv, out / "vecnormalize.pkl")
    config["training"] = {"wall_time_s": wall, "timesteps": int(model.num_timesteps),
                          "timesteps_per_s": model.num_timesteps / wall,
                          "final_eval": evaluation.results[-1] if evaluation.results else None}
    if shield is not None and cfg.eval_freq > 0:  # what was trained is the policy inside the shield; also without
        config["training"]["final_eval_unshielded"] = evaluate_sb3(model, venv, full_kwargs, cfg.eval_episodes,
                                                                   10_000 + cfg.seed)
    if cfg.final_eval_episodes > 0:
        config["final_comparison"] = final_comparison(model_path, full_kwargs, cfg.final_eval_episodes,
                                                      seed=20_000 + cfg.seed, shield=shield)
    write_json(out / "config.json", config)
    venv.close()
    logger.close()  # flush and close progress.csv
    return model_path


def _tensorboard_folder(cfg: TrainConfig, out: Path) -> str | None:
    """``out/tensorboard`` with ``--tensorboard`` (which needs the tensorboard package), else None."""
    if not cfg.tensorboard:
        return None
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        raise SystemExit("--tensorboard needs the tensorboard package (pip install tensorboard)") from None
    return str(out / "tensorboard")


def _run_config(cfg: TrainConfig, full_kwargs: dict[str, Any]) -> dict[str, Any]:
    """What ``config.json`` records before training: the settings, the stages, the env's kwargs (with the
    observation slots it chose) and the observation shape."""
    probe = flockenv.parallel_env(**full_kwargs)
    return {**cfg.record(), "name": cfg.name or cfg.algo, "dt": probe.dt, "stages": cfg.stages(),
            "env_kwargs": json_kwargs({**full_kwargs, "max_neighbours": probe.max_neighbours,
                                       "max_obstacles": probe.max_obstacles}),
            "obs_shape": list(probe.observation_space(probe.possible_agents[0]).shape)}


def _learn_stages(cfg: TrainConfig, out: Path, logger: Any, evaluation: FlockingEvalCallback,
                  tensorboard_log: str | None) -> tuple[Any, VecNormalize]:
    """One model trained through the curriculum's stages (one stage without it), each on a new VecEnv that
    continues the previous one's normalisation statistics; returns the model and the last VecEnv."""
    stages = cfg.stages()
    progress = TqdmCallback(cfg.total_timesteps, cfg.progress)
    venv: VecNormalize | None = None
    model: Any = None
    done = 0
    for k, (n, copies, steps) in enumerate(stages):
        previous = venv
        venv = make_venv(cfg, n, copies, cfg.seed + 1000 * k, previous=previous)
        if previous is not None:
            previous.close()
        if model is None:
            model = make_model(cfg, venv, tensorboard_log)
            model.set_logger(logger)
        else:
            model.set_env(venv)
        callbacks: list[BaseCallback] = [progress, EpisodeMetricsCallback(), evaluation]
        if cfg.shield:
            callbacks.append(ShieldMetricsCallback())
        if cfg.critic_warmup > 0:
            callbacks.append(CriticWarmupCallback(cfg.critic_warmup))
        if cfg.checkpoint_freq > 0:
            callbacks.append(CheckpointCallback(max(cfg.checkpoint_freq // venv.num_envs, 1), str(out / "checkpoints"),
                                                save_vecnormalize=True))
        if len(stages) > 1:
            print(f"stage {k + 1}/{len(stages)}: {n} robots x {copies} copies, {steps} timesteps")
        done += steps
        if cfg.lr_schedule == "linear":
            model.lr_schedule = LinearSchedule(cfg.learning_rate, done / cfg.total_timesteps)
        model.learn(steps, callback=CallbackList(callbacks), reset_num_timesteps=k == 0, log_interval=1)
    progress.close()
    return model, venv
