"""Distillation of NLDMPF into a parameter-shared student: behaviour cloning, DAgger and a safety fine-tuning.

Round 0 (behaviour cloning): NLDMPF (the expert, :class:`policies.NLDMPF` with the paper's settings) flies
``episodes`` episodes: the paper's start and random starts of random swarm sizes (``agents``, the start box
scaled to keep the robots' density, robots at least ``min_separation`` apart) and, in the obstacle scenario,
obstacle layouts jittered about the paper's (``obstacle_jitter``). Every robot-step gives a sample: the robot's
flat observation (:meth:`flockenv.env.FlockingEnv.flat_observations`, the student's input) and the expert's input
(the label). The student (:mod:`policies.student`: an SB3 ``ActorCriticPolicy``, 2 x 256 tanh by default) is
fitted to the labels (mean squared error of its mean action).

Rounds 1, 2, ... (DAgger, Ross et al. 2011): the student drives; each robot applies the expert's input with
probability beta_r = ``beta0 * beta_decay^(r-1)`` and the student's otherwise, NLDMPF labels every robot-step of
the states so reached (it keeps its own plans as in closed loop: its warm start and the plans it broadcasts are
its own, whatever was applied), the data set grows and the student is trained on all of it.

Safety fine-tuning (``safety_steps``, after the last round): Adam steps on all the data (5% held out) of the
imitation loss plus ``safety_weight`` times a safety term, :func:`predicted_intrusion`: how far the student's
input, held for ``safety_horizon`` steps of eq. 30 with every sensed neighbour moving on at its sensed velocity,
brings a neighbour inside ``safety_radius`` (and, with ``safety_obstacle_radius`` > 0, the robot within that of a
sensed obstacle). Close encounters are a few in a thousand samples, so the mean squared error alone averages
NLDMPF's hard evasive inputs away; this term uses the known dynamics to make those errors cost.

From Python (the episodes one after another; ``experiments.distill`` maps them over a Ray sweep instead)::

    >>> from policies.learning import DistillConfig, distill
    >>> from policies.student import load_student
    >>> path = distill(DistillConfig(scenario="free_flocking", rounds=2, episodes=2, duration=10.0,
    ...                              gradient_steps=300), "runs/my_student")  # doctest: +SKIP
    >>> student = load_student(path)  # doctest: +SKIP

The folder gets the samples of every episode (``data/KEY.npz``), the student of each round
(``students/round_R.npz`` + ``.json``), the fine-tuned one (``students/safety.npz``), the last of them also as
``student.npz``, and ``distill.json``, the record of every round.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

import flockenv
from flockenv._atomic import replaced_atomically, write_json, write_npz
from flockenv.dynamics import Unicycle, make_dynamics
from flockenv.observations import FlatLayout, observation_size
from flockenv.scenarios import clear_random_start, scaled_start_box
from flockenv.validation import choice, integer, integers, mapping, optional_real, real
from policies.nldmpf import backend_for
from policies.registry import make_env, make_policy
from policies.rollout import run_episode
from policies.student import (
    ACTIVATIONS,
    ObsStats,
    StudentSpec,
    actor_parameters,
    file_sha256,
    load_student,
    make_student,
    read_student,
    save_student,
)

EpisodeMapper = Callable[[Callable[..., dict[str, Any]], list[tuple[str, dict[str, Any]]], str], list[dict[str, Any]]]
"""How a round's episodes are run: ``mapper(episode, [(key, settings), ...], desc)`` returns
``[episode(**settings) for each]`` in order (:func:`run_in_order` one after another; ``experiments.distill`` a
resumable Ray sweep)."""


def run_in_order(episode: Callable[..., dict[str, Any]], runs: list[tuple[str, dict[str, Any]]],
                 desc: str = "") -> list[dict[str, Any]]:
    """The default :data:`EpisodeMapper`: every episode in this process, one after another."""
    return [episode(**settings) for _, settings in runs]


TARGETS = ("action", "plan2")
"""What the student imitates: the expert's applied input u*_{k|k} (``action``) or the mean of the first two inputs
of its plan (``plan2``: without the period-2 alternation of NLDMPF's torque between neighbours)."""
SAFETY_LOSSES = ("intrusion", "excess")
"""The safety term of the final fine-tuning: :func:`predicted_intrusion` of the student's input (``intrusion``:
every predicted close pass costs, also one the expert's input would not avoid) or :func:`intrusion_excess`
(``excess``: only where the student's input is predicted less safe than the expert's: its label, which with
``target="plan2"`` is the mean of its plan's first two inputs)."""
MAX_EPISODES = 10**6
"""The most rounds and episodes per round a distillation takes (the settings of a round's episodes are listed)."""
MAX_AGENTS = 10**6
"""The largest swarm of a random episode (``agents``)."""
EVAL_SEEDS_BELOW = 10_000
"""Training episodes use seeds from here on, so that compare's ``--seeds`` (0, 1, ...) are unseen starts."""


@dataclass
class DistillConfig:
    """Settings of one distillation (written to ``distill.json``)."""

    scenario: str = "obstacles"
    rounds: int = 4
    """Data rounds: round 0 behaviour cloning (the expert drives), then DAgger rounds."""
    episodes: int = 12
    """Expert episodes per round (the first from the paper's start, the others random)."""
    duration: float | None = None
    """Simulated seconds per episode (default: the scenario's, 300 s / 50 s)."""
    short_episodes: int = 0
    """Further random-start episodes per round of ``short_duration`` each: the first seconds after a random start
    (robots close together at random speeds, where a student collides) are 5 s of a 300 s episode otherwise."""
    short_duration: float = 20.0
    agents: tuple[int, int] = (8, 40)
    """Swarm sizes of the random episodes, drawn uniformly in [LOW, HIGH]."""
    min_separation: float = 2.0
    """Random initial positions at least this far apart [m]."""
    obstacle_jitter: float = 3.0
    """Half the random episodes move every obstacle centre by U(-j, j) per coordinate [m] (0: the paper's layout)."""
    start_clearance: float = 0.0
    """A random start places again every robot closer than this [m] to an obstacle's boundary or inside one
    (:func:`flockenv.scenarios.clear_random_start`; 0: the env's own random start). The start box of a large swarm
    at the paper's density covers obstacles (from N = 160 on), and a start inside one teaches nothing."""
    beta0: float = 0.5
    beta_decay: float = 0.5
    target: str = "action"
    """What the student imitates (:data:`TARGETS`)."""
    net_arch: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    gradient_steps: int = 3000
    """Adam steps per round (on all the data so far)."""
    batch_size: int = 2048
    learning_rate: float = 1e-3
    validation: float = 0.05
    """Share of each round's samples held out for the validation loss."""
    safety_steps: int = 0
    """Adam steps of a final safety fine-tuning of the last round's student on all the data (the share
    ``validation`` held out; 0: none): the imitation loss plus ``safety_weight`` times a safety term
    (``safety_loss``), the learning rate cosine-decayed from ``safety_learning_rate``."""
    safety_loss: str = "intrusion"
    """The safety term (:data:`SAFETY_LOSSES`)."""
    safety_weight: float = 100.0
    safety_radius: float = 2.0
    """r_s of :func:`predicted_intrusion` [m] (twice ``flockenv.metrics.SAFETY_RADIUS``)."""
    safety_obstacle_radius: float = 0.0
    """r_o of :func:`predicted_intrusion`'s obstacle term [m]: the fine-tuning also makes an input cost that is
    predicted to bring the robot within r_o of a sensed obstacle (0: no obstacle term, neighbours only)."""
    safety_horizon: int = 5
    """Steps of eq. 30 that :func:`predicted_intrusion` looks ahead (5 x 0.3 s)."""
    safety_learning_rate: float = 1e-4
    max_neighbours: int = 6
    max_obstacles: int = 2
    seed: int = 0
    torch_threads: int = 2
    extra_scenario: dict[str, Any] = field(default_factory=dict)
    """Further scenario fields of every episode (e.g. a shorter ``dt`` is not allowed: NLDMPF runs at 0.3 s)."""
    nldmpf: dict[str, Any] = field(default_factory=dict)
    """The expert NLDMPF's backend options (``qp_solver``, ``workers``: :func:`policies.nldmpf.backend_for`;
    ``{"qp_solver": "batched"}`` labels the episodes 6-10x faster)."""

    def __post_init__(self) -> None:
        flockenv.make_scenario(self.scenario)
        self.nldmpf = mapping("nldmpf", self.nldmpf)
        backend_for("exact", self.nldmpf)
        self.extra_scenario = mapping("extra_scenario", self.extra_scenario)
        for name, minimum in (("rounds", 1), ("episodes", 1), ("short_episodes", 0)):
            setattr(self, name, integer(name, getattr(self, name), minimum, MAX_EPISODES))
        for name, minimum in (("gradient_steps", 1), ("batch_size", 1), ("safety_steps", 0), ("safety_horizon", 1),
                              ("max_neighbours", 0), ("max_obstacles", 0), ("seed", 0), ("torch_threads", 1)):
            setattr(self, name, integer(name, getattr(self, name), minimum))
        if isinstance(self.agents, (str, bytes)) or not hasattr(self.agents, "__len__") or len(self.agents) != 2:
            raise ValueError(f"agents must be a pair LOW, HIGH of swarm sizes, got {self.agents!r}")
        low, high = (integer(f"agents {end}", n, 2, MAX_AGENTS) for end, n in zip(("LOW", "HIGH"), self.agents,
                                                                                      strict=True))
        if low > high:
            raise ValueError(f"need 2 <= agents LOW <= HIGH, got agents {self.agents}")
        self.agents = (low, high)
        self.duration = optional_real("duration", self.duration, positive=True)
        self.short_duration = real("short_duration", self.short_duration, positive=True)
        self.target = choice("target", self.target, TARGETS)
        self.safety_loss = choice("safety_loss", self.safety_loss, SAFETY_LOSSES)
        self.activation = choice("activation", self.activation, ACTIVATIONS)
        self.net_arch = integers("net_arch", self.net_arch, 1)
        for name in ("beta0", "beta_decay"):
            setattr(self, name, real(name, getattr(self, name), low=0.0, high=1.0))
        for name in ("min_separation", "obstacle_jitter", "start_clearance", "safety_weight", "safety_radius",
                     "safety_obstacle_radius", "safety_learning_rate"):
            setattr(self, name, real(name, getattr(self, name), nonnegative=True))
        self.learning_rate = real("learning_rate", self.learning_rate, positive=True)
        self.validation = real("validation", self.validation, low=0.0, high=0.5, open_low=True, open_high=True)
        try:  # a network that can be built (its size)
            StudentSpec(observation_size(self.max_neighbours, self.max_obstacles), net_arch=self.net_arch,
                        activation=self.activation)
        except ValueError as err:
            raise ValueError(f"max_neighbours={self.max_neighbours}, max_obstacles={self.max_obstacles}: {err}"
                             ) from None
        try:  # every field of a Scenario, checked now (not in the first episode)
            flockenv.make_scenario(self.scenario, **self.extra_scenario)
        except TypeError as err:
            raise ValueError(f"extra_scenario: {err}") from None
        base = flockenv.make_scenario(self.scenario)  # the smallest random start box holds the swarm apart
        flockenv.make_scenario(self.scenario, **scaled_start_box(base, low), min_separation=self.min_separation)

    def beta(self, round_: int) -> float:
        """The probability that a robot applies the expert's input in round ``round_`` (1 in round 0)."""
        return 1.0 if round_ == 0 else self.beta0 * self.beta_decay ** (round_ - 1)

    def episode_settings(self, round_: int) -> list[dict[str, Any]]:
        """The settings of round ``round_``'s episodes (seeded by the round: the same every time)."""
        base = flockenv.make_scenario(self.scenario)
        rng = np.random.default_rng([self.seed, round_])
        episodes = []
        for e in range(self.episodes + self.short_episodes):
            short = e >= self.episodes
            paper = e == 0 and base.paper_states is not None
            n = base.n_agents if paper else int(rng.integers(self.agents[0], self.agents[1] + 1))
            options: dict[str, Any] = dict(self.extra_scenario)
            if not paper:
                options.update(**scaled_start_box(base, n), min_separation=self.min_separation)
                if base.obstacles and self.obstacle_jitter > 0 and e % 2 == 1:
                    shift = rng.uniform(-self.obstacle_jitter, self.obstacle_jitter, (len(base.obstacles), 2))
                    rows = np.asarray(base.obstacles, float)
                    rows[:, :2] += shift
                    options["obstacles"] = rows.tolist()
            if short:
                options["duration"] = self.short_duration
            elif self.duration is not None:
                options["duration"] = self.duration
            episodes.append({"scenario": self.scenario, "initial_states": "paper" if paper else "random",
                             "seed": EVAL_SEEDS_BELOW + 1000 * round_ + e, "scenario_options": options})
            if self.nldmpf:  # (absent by default: runs of earlier distillations, without the key, still resume)
                episodes[-1]["nldmpf"] = dict(self.nldmpf)
            if self.start_clearance > 0 and not paper:  # (absent by default, as nldmpf)
                episodes[-1]["start_clearance"] = self.start_clearance
        return episodes


# ---------------------------------------------------------------------- expert episodes


class LabelledMixture:
    """The policy that flies a distillation episode (for :func:`policies.rollout.run_episode`): the expert (an
    :class:`policies.NLDMPF`) labels every robot-step, recording the robot's flat observation
    (:meth:`flockenv.env.FlockingEnv.flat_observations`), the expert's input and its plan's second input; each
    robot applies the label with probability ``beta`` and the student's input otherwise (one draw per robot and
    step, from a generator seeded ``[seed, 1]``; without a student every robot applies the label). It has no
    ``act_batch``, so the expert reads the env's per-agent observations, as in closed loop."""

    def __init__(self, expert: Any, student: Any | None, beta: float, seed: int, max_neighbours: int,
                 max_obstacles: int) -> None:
        self.expert, self.student, self.beta = expert, student, beta
        self.name = expert.name
        self.layout = (max_neighbours, max_obstacles)
        self.rng = np.random.default_rng([seed, 1])
        self.rows: dict[str, list[np.ndarray]] = {"obs": [], "action": [], "plan1": []}
        self.env: Any = None

    def reset(self, env: Any) -> None:
        self.env = env
        self.expert.reset(env)

    def act(self, observations: dict[str, Any]) -> dict[str, np.ndarray]:
        flat = self.env.flat_observations(*self.layout)
        labels = self.expert.act(observations)
        agents = list(observations)
        x = np.stack([flat[a] for a in agents])
        u = np.stack([labels[a] for a in agents])
        self.rows["obs"].append(x)
        self.rows["action"].append(u)
        self.rows["plan1"].append(self.expert.plans_of(agents)[:, 1])
        applied = u
        if self.student is not None:
            mine = self.rng.random(len(agents)) >= self.beta
            applied = np.where(mine[:, None], self.student.act_batch(x), u)
        return dict(zip(agents, applied, strict=True))

    def stats(self) -> dict[str, Any]:
        return self.expert.stats()

    def samples(self) -> dict[str, np.ndarray]:
        """The recorded samples as float32 arrays: ``obs`` (S, D), ``action`` (S, m), ``plan1`` (S, m)."""
        return {name: np.concatenate(rows).astype(np.float32) for name, rows in self.rows.items()}


def expert_episode(scenario: str, initial_states: str, seed: int, scenario_options: dict[str, Any], beta: float,
                   student_sha256: str | None, max_neighbours: int, max_obstacles: int, data_dir: str,
                   key: str, nldmpf: dict[str, Any] | None = None, start_clearance: float = 0.0) -> dict[str, Any]:
    """One episode of a round (:class:`LabelledMixture` over :func:`policies.rollout.run_episode`): NLDMPF labels
    every robot-step; each robot applies the label with probability ``beta``, the student's input
    (``DATA_DIR/students/SHA.npz``) otherwise. Writes ``DATA_DIR/KEY.npz`` (``obs`` (S, D) float32 flat
    observations, ``action`` (S, m) the expert's inputs, ``plan1`` (S, m) the second input of its plan) and returns
    the sample count, the episode's metrics and collision counts. With ``start_clearance`` > 0 a random start has
    every robot that far outside the obstacles (:func:`flockenv.scenarios.clear_random_start`)."""
    start = time.perf_counter()
    expert = make_policy("nldmpf", scenario, nldmpf)
    states: str | np.ndarray = initial_states
    if start_clearance > 0 and initial_states == "random":
        states, _ = clear_random_start(flockenv.make_scenario(scenario, **scenario_options), seed, start_clearance)
    env = make_env(expert, scenario, initial_states=states, **scenario_options)
    student = None
    if student_sha256 is not None and beta < 1.0:
        student = load_student(Path(data_dir) / "students" / f"{student_sha256}.npz")
    mixture = LabelledMixture(expert, student, beta, seed, max_neighbours, max_obstacles)
    record = run_episode(env, mixture, seed=seed, progress=False)
    samples = mixture.samples()
    write_npz(Path(data_dir) / f"{key}.npz", **samples)
    return {"samples": len(samples["obs"]), "n_agents": env.scenario.n_agents, "summary": record.summary,
            "qp_failures": int(record.policy_stats["qp_failures"]), "wall_time_s": time.perf_counter() - start}


# ---------------------------------------------------------------------- training


def load_data(files: list[Path], target: str) -> tuple[np.ndarray, np.ndarray]:
    """The samples of ``files`` as (observations, labels) (``target``: :data:`TARGETS`)."""
    xs, ys = [], []
    for path in files:
        with np.load(path, allow_pickle=False) as data:
            xs.append(data["obs"])
            ys.append(data["action"] if target == "action" else 0.5 * (data["action"] + data["plan1"]))
    return np.concatenate(xs), np.concatenate(ys)


def predicted_intrusion(obs: Any, u: Any, model: Unicycle, max_neighbours: int, radius: float,
                        horizon: int, max_obstacles: int = 0, obstacle_radius: float = 0.0) -> Any:
    """How far a robot's input is predicted to bring its neighbours inside ``radius``: for flat observations
    ``obs`` (B, D) (raw, not normalised) and inputs ``u`` (B, 2) (torch tensors), ``sum_{k=1..H} sum_j mask_j
    relu(radius - |p_j(k) - q(k)|)^2`` (B,), where q(k) follows ``horizon`` forward-Euler steps of eq. 30
    (:meth:`flockenv.dynamics.Unicycle.next_components`) from the robot's own (v, omega) under ``u`` held and
    saturated to ``model.u_max`` (its gradient passed straight through the saturation), and each sensed neighbour
    j moves on at its sensed velocity, all in the robot's body frame at k = 0 (the flat observation's, read
    through :class:`flockenv.observations.FlatLayout`).

    With ``obstacle_radius`` r_o > 0 (and the observation's ``max_obstacles`` K_o beta-agent slots) also how far it
    brings the robot within r_o of an obstacle: ``+ sum_k sum_o mask_o relu(r_o - (|b_o| - q(k) . b_o / |b_o|))^2``
    with b_o the sensed beta-agent (the nearest point of obstacle o's boundary, Sec. 3.3) and ``|b_o| - q . b_o /
    |b_o|`` the robot's distance from the boundary's tangent at b_o (negated for a robot inside the obstacle, which
    the beta-agent's scaled spacing tells, so that the term drives it out). A circular obstacle lies beyond its
    tangent, so the term is zero only if the robot keeps r_o from every sensed obstacle (conservative: it also
    counts a pass beside the obstacle that crosses the tangent line)."""
    import torch

    high = torch.tensor(model.u_max, dtype=u.dtype, device=u.device)
    u = u - (u - torch.maximum(torch.minimum(u, high), -high)).detach()
    layout = FlatLayout(max_neighbours, 0)  # (the own and neighbour parts do not depend on K_o)
    own = obs[:, layout.OWN]  # the unicycle's body features (v, omega)
    nb = layout.neighbour_rows(obs)
    p, mask = nb[..., layout.NB_POSITION], nb[..., layout.NB_MASK]
    v = own[:, 0]
    nb_velocity = nb[..., layout.NB_VELOCITY] + torch.stack([v, torch.zeros_like(v)], dim=-1)[:, None]  # own + rel.
    x = torch.cat([obs.new_zeros((len(obs), 3)), own], dim=-1)  # (qx, qy, psi, v, omega), body frame at k = 0
    total = torch.zeros_like(v)
    for k in range(1, horizon + 1):
        x = torch.stack(model.next_components(x, u), dim=-1)  # eq. 30
        rel = p + nb_velocity * (k * model.dt) - x[:, None, 0:2]
        dist = torch.sqrt(torch.sum(rel**2, dim=-1) + 1e-12)
        total = total + torch.sum(mask * torch.relu(radius - dist) ** 2, dim=-1)
    if obstacle_radius > 0 and max_obstacles > 0:
        ob = FlatLayout(max_neighbours, max_obstacles).obstacle_rows(obs)
        b, b_mask = ob[..., layout.OB_POSITION], ob[..., layout.OB_MASK]
        b_norm = torch.sqrt(torch.sum(b**2, dim=-1) + 1e-12)
        # the outward side: away from b_o, or towards it from inside the obstacle (|q - q_o| - r < 0: the scaled
        # spacing (|q - q_o| - r - d_beta) / d_beta below -1)
        outward = torch.where(ob[..., layout.OB_SPACING] < -1.0, -1.0, 1.0)
        x = torch.cat([obs.new_zeros((len(obs), 3)), own], dim=-1)
        for _ in range(horizon):
            x = torch.stack(model.next_components(x, u), dim=-1)  # eq. 30, as above
            gap = outward * (b_norm - torch.sum(x[:, None, 0:2] * b, dim=-1) / b_norm)  # signed, from the tangent
            total = total + torch.sum(b_mask * torch.relu(obstacle_radius - gap) ** 2, dim=-1)
    return total


def intrusion_excess(obs: Any, u: Any, u_expert: Any, model: Unicycle, cfg: DistillConfig) -> Any:
    """``relu(I(u) - I(u_expert))`` (B,) with I = :func:`predicted_intrusion` (``cfg``'s radius and horizon):
    zero where the student's input is predicted as safe as the expert's, so that it penalises the unsafe
    errors only, never a close pass that no input could avoid."""
    import torch

    def intrusion(inputs: Any) -> Any:
        return predicted_intrusion(obs, inputs, model, cfg.max_neighbours, cfg.safety_radius, cfg.safety_horizon,
                                   cfg.max_obstacles, cfg.safety_obstacle_radius)

    return torch.relu(intrusion(u) - intrusion(u_expert))


def fit_student(policy: Any, stats: ObsStats, x: np.ndarray, y: np.ndarray, cfg: DistillConfig,
                seed: int, safety_model: Unicycle | None = None) -> dict[str, float]:
    """Adam on the mean squared error between the student's mean action and the labels ``y``, ``gradient_steps``
    minibatches drawn from ``x``, a share ``validation`` held out; the final training and validation losses.
    With ``safety_model`` (the robots' eq. 30), the safety fine-tuning instead: ``safety_steps`` minibatches of
    the loss plus ``safety_weight`` times the ``safety_loss`` term (:data:`SAFETY_LOSSES`), the learning rate
    cosine-decayed from ``safety_learning_rate``."""
    import torch

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(x))
    n_val = max(1, int(len(x) * cfg.validation))
    val, train = order[:n_val], order[n_val:]
    raw = torch.from_numpy(np.asarray(x, dtype=np.float32))
    xt = torch.from_numpy(stats.normalize(x))
    yt = torch.from_numpy(np.asarray(y, dtype=np.float32))
    safety = safety_model is not None
    steps = cfg.safety_steps if safety else cfg.gradient_steps
    optimiser = torch.optim.Adam(actor_parameters(policy), lr=cfg.safety_learning_rate if safety else cfg.learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps) if safety else None

    def mean_action(batch: torch.Tensor) -> torch.Tensor:
        return policy.action_net(policy.mlp_extractor.forward_actor(policy.extract_features(batch)))

    def safety_term(rows: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        if cfg.safety_loss == "excess":
            return torch.mean(intrusion_excess(raw[rows], u, yt[rows], safety_model, cfg))
        return torch.mean(predicted_intrusion(raw[rows], u, safety_model, cfg.max_neighbours, cfg.safety_radius,
                                              cfg.safety_horizon, cfg.max_obstacles, cfg.safety_obstacle_radius))

    policy.set_training_mode(True)
    losses, safety_values = [], []
    for step in range(steps):
        rows = torch.from_numpy(train[rng.integers(0, len(train), cfg.batch_size)])
        u = mean_action(xt[rows])
        loss = imitation = torch.mean((u - yt[rows]) ** 2)
        if safety:
            penalty = safety_term(rows, u)
            loss = imitation + cfg.safety_weight * penalty
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if schedule is not None:
            schedule.step()
        if step >= steps - 100:
            losses.append(imitation.item())
            if safety:
                safety_values.append(penalty.item())
    policy.set_training_mode(False)
    with torch.no_grad():
        rows = torch.from_numpy(val)
        u = mean_action(xt[rows])
        fit = {"train_loss": float(np.mean(losses)), "val_loss": float(torch.mean((u - yt[rows]) ** 2)),
               "label_variance": float(torch.mean(torch.var(yt[rows], dim=0)))}
        if safety:
            fit.update(train_safety=float(np.mean(safety_values)), val_safety=float(safety_term(rows, u)))
    return fit


# ---------------------------------------------------------------------- the loop


def distill(cfg: DistillConfig, out: str | Path, map_episodes: EpisodeMapper = run_in_order,
            resume: bool = False) -> Path:
    """Behaviour cloning, DAgger and the safety fine-tuning of ``cfg`` (the module docstring) into the folder
    ``out``; each round's episodes run by ``map_episodes``. ``resume``: reuse what an interrupted run in ``out``
    finished (a round's student if it was fitted on the same data). Returns ``OUT/student.npz``."""
    import torch

    out = Path(out)

    torch.set_num_threads(max(1, cfg.torch_threads))
    sc = flockenv.make_scenario(cfg.scenario, **cfg.extra_scenario)  # the episodes' robots (dt, u_max, eq. 30)
    spec = StudentSpec(obs_dim=observation_size(cfg.max_neighbours, cfg.max_obstacles),
                       action_high=tuple(float(v) for v in sc.u_max), net_arch=tuple(cfg.net_arch),
                       activation=cfg.activation)
    meta = {"name": "distilled", "dt": sc.dt, "scenario": cfg.scenario, "obs_mode": "flat",
            "env_kwargs": {"max_neighbours": cfg.max_neighbours, "max_obstacles": cfg.max_obstacles,
                           "dynamics": "unicycle"}, "distill": asdict(cfg)}
    for folder in (out / "data" / "students", out / "students"):
        folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)  # the student's initial weights: a run is reproducible from its seed
    policy, student_sha, files, record = make_student(spec), None, [], {"config": asdict(cfg), "rounds": []}
    earlier = {}  # the record of the rounds an interrupted run finished (their wall times)
    if resume and (out / "distill.json").exists():
        earlier = {r["round"]: r for r in json.loads((out / "distill.json").read_text())["rounds"]}
    for r in range(cfg.rounds):
        beta = cfg.beta(r)
        runs = [(f"round{r}_episode{e}", {**settings, "beta": beta, "student_sha256": student_sha if r else None,
                                          "max_neighbours": cfg.max_neighbours, "max_obstacles": cfg.max_obstacles,
                                          "key": f"round{r}_episode{e}"})
                for e, settings in enumerate(cfg.episode_settings(r))]
        start = time.perf_counter()
        episodes = map_episodes(partial(expert_episode, data_dir=str(out / "data")), runs,
                                f"round {r} episodes (beta {beta:g})")
        collect_s = time.perf_counter() - start
        files += [out / "data" / f"{key}.npz" for key, _ in runs]
        student_path = out / "students" / f"round_{r}.npz"
        start = time.perf_counter()
        data_keys = [f.stem for f in files]
        data = None  # this round's samples, if loaded (the safety fine-tuning reuses the last round's)
        reused = resume and student_path.exists() and student_path.with_suffix(".json").exists()
        if reused:
            policy_, _, stats_, stored = read_student(student_path)  # trained before the interruption, if on this data
            reused = stored["fit"].get("data") == data_keys
            if reused:
                policy, stats, fit = policy_, stats_, stored["fit"]
        if not reused:
            data = x, y = load_data(files, cfg.target)
            stats = ObsStats.of(x)
            fit = fit_student(policy, stats, x, y, cfg, seed=1000 * cfg.seed + r)
            fit["samples"], fit["data"] = int(len(x)), data_keys
            save_student(student_path, policy, spec, stats, {**meta, "name": "bc" if r == 0 else "dagger",
                                                             "round": r, "fit": fit})
        train_s = time.perf_counter() - start
        if r in earlier and reused:
            collect_s, train_s = earlier[r]["collect_wall_s"], earlier[r]["train_wall_s"]
        student_sha = file_sha256(student_path)  # the next round's episodes load it by this name
        for suffix in (".npz", ".json"):
            copy = out / "data" / "students" / f"{student_sha}{suffix}"
            with replaced_atomically(copy, suffix) as tmp:
                shutil.copyfile(student_path.with_suffix(suffix), tmp)
        record["rounds"].append({"round": r, "beta": beta, **fit, "collect_wall_s": collect_s,
                                 "train_wall_s": train_s, "episodes": episodes})
        bad = sum(e["summary"]["collisions"] > 0 or e["summary"]["obstacle_entries"] > 0 for e in episodes)
        print(f"round {r}: beta {beta:g}, {fit['samples']} samples, loss {fit['train_loss']:.4f} (validation "
              f"{fit['val_loss']:.4f}, label variance {fit['label_variance']:.4f}), {bad}/{len(episodes)} episodes "
              f"with a collision; {collect_s:.0f} s of episodes, {train_s:.0f} s of training")
        write_json(out / "distill.json", record)
    if cfg.safety_steps > 0:
        fit = safety_finetune(policy, stats, files, data, student_sha, cfg, sc, spec, meta, out, resume)
        record["safety"] = fit
        write_json(out / "distill.json", record)
    return save_student(out / "student.npz", policy, spec, stats, {**meta, "fit": fit})


def safety_finetune(policy: Any, stats: ObsStats, files: list[Path], data: tuple[np.ndarray, np.ndarray] | None,
                    source_sha256: str, cfg: DistillConfig, sc: Any, spec: StudentSpec, meta: dict[str, Any],
                    out: Path, resume: bool) -> dict[str, Any]:
    """The final safety fine-tuning of ``policy`` (the last round's student, file hash ``source_sha256``, trained
    in place) on the data of ``files`` (``data``: those samples if already loaded, else None) (:func:`fit_student`
    with the robots' eq. 30), kept as ``OUT/students/safety.npz``; a resumed run reuses it if it was fitted on the
    same data with the same settings. Its fit record."""
    path = out / "students" / "safety.npz"
    settings = {name: getattr(cfg, name) for name in ("safety_steps", "safety_loss", "safety_weight", "safety_radius",
                                                      "safety_horizon", "safety_learning_rate", "target",
                                                      "batch_size", "validation", "max_neighbours", "seed")}
    if cfg.safety_obstacle_radius > 0:  # (absent by default: an earlier fine-tuning, without the key, still resumes)
        settings["safety_obstacle_radius"] = cfg.safety_obstacle_radius
    wanted = {"data": [f.stem for f in files], "settings": settings, "source_sha256": source_sha256}
    if resume and path.exists() and path.with_suffix(".json").exists():
        policy_, _, _, stored = read_student(path)
        if all(stored["fit"].get(key) == value for key, value in wanted.items()):
            policy.load_state_dict(policy_.state_dict())
            return stored["fit"]
    start = time.perf_counter()
    x, y = load_data(files, cfg.target) if data is None else data
    model = make_dynamics("unicycle", sc.dt, sc.mass, sc.inertia, tuple(sc.u_max))
    fit = fit_student(policy, stats, x, y, cfg, seed=1000 * cfg.seed + cfg.rounds, safety_model=model)
    fit.update(samples=int(len(x)), wall_s=time.perf_counter() - start, **wanted)
    save_student(path, policy, spec, stats, {**meta, "name": "dagger-safety", "fit": fit})
    print(f"safety fine-tuning: loss {fit['train_loss']:.4f} (validation {fit['val_loss']:.4f}), {cfg.safety_loss} "
          f"{fit['train_safety']:.2e} (validation {fit['val_safety']:.2e}); "
          f"{fit['wall_s']:.0f} s")
    return fit
