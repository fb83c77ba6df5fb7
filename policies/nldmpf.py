"""NLDMPF: nonlinear distributed model predictive flocking (Algorithm 1, Problems 2-4).

Every agent runs its own controller and uses only what it can know: its own state, the
states and last plans its neighbours broadcast over the :class:`~policies.network.Network`
(shifted by one step with a zero appended and simulated forward, eqs. 4-5), the
beta-agents it senses (eqs. 21-22) and its reference (eq. 17). For speed the agents'
problems are evaluated and linearised together, batched over agents; each agent's QP is
still its own: solved by Clarabel agent by agent (``qp_solver="clarabel"``, :mod:`policies.qp`),
or condensed and solved with every other agent's in one compiled call (``qp_solver="batched"``,
:mod:`policies.condensed_qp`, optionally on several threads: ``workers``).

>>> import flockenv
>>> from policies import NLDMPF
>>> env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64")
>>> policy = NLDMPF.from_paper("obstacles")  # or qp_solver="batched", workers=2 for large swarms
>>> observations, infos = env.reset(seed=0)
>>> policy.reset(env)
>>> actions = policy.act(observations)
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from importlib import resources
from typing import Any

import numpy as np

from flockenv.dynamics import rollout
from flockenv.geometry import lookahead_reference
from flockenv.scenarios import MAX_EPSILON
from flockenv.validation import integer, mapping, optional_real, real
from policies.base import FlockingPolicy, check_startup, neighbours_known
from policies.network import MAX_DELAY, IdealNetwork, Network
from policies.ocp import CostWeights, Iterate, LocalProblems, NLDMPFProblem
from policies.sqp import SQPResult, SQPSettings, SQPSolver, check_qp_solver, check_workers

SOLVERS = ("exact", "original")
"""NLDMPF's solver modes: this project's exact-Hessian SQP, or the original's quasi-Newton SQP emulated."""

PHASES = ("messages", "local_problems", "linearise", "qps", "line_search", "other")
"""The phases of a control step that :meth:`NLDMPF.stats` times (``time_<phase>_s``): the network's delivery, the
agents' NLP data and warm starts, then the SQP's (:data:`policies.sqp.SQP_PHASES`), and the rest."""


MAX_HORIZON = 1000
"""The longest prediction horizon H_p [steps] (300 s at the paper's dt; each agent's QP grows with H_p)."""

BACKEND_OPTIONS = ("qp_solver", "workers")
"""The fields of :class:`NLDMPFConfig` that choose how its SQP is computed, not what it computes (the scripts'
``--qp-solver`` and ``--nldmpf-workers``)."""


def backend_for(solver: str, options: dict[str, Any] | None) -> dict[str, Any]:
    """The backend options (:data:`BACKEND_OPTIONS`) of NLDMPF with ``solver``: as given for the exact solver, none
    (Clarabel, one thread) for the original's, whose dense quasi-Newton QPs only Clarabel takes. Checked here."""
    options = mapping("nldmpf backend options", options or {})
    unknown = sorted(set(options) - set(BACKEND_OPTIONS))
    if unknown:
        raise ValueError(f"unknown NLDMPF backend option(s) {unknown}; choose from {BACKEND_OPTIONS}")
    check_qp_solver(options.get("qp_solver", "clarabel"), "cost")
    check_workers(options.get("workers", 1), options.get("qp_solver", "clarabel"))
    return options if solver == "exact" else {}


@dataclass(frozen=True)
class NLDMPFConfig:
    """Settings of the NLDMPF controller; defaults are the paper's (Sec. 4.1-4.2)."""

    horizon: int = 5
    """Prediction horizon H_p [steps]."""
    epsilon: float = 10.0
    """sigma-map parameter eps (eq. 8)."""
    d: float | None = None
    """Desired inter-agent distance d [m]; None = the env's scenario value (7)."""
    d_beta: float | None = None
    """Desired obstacle separation d_beta [m] (eq. 24); None = the scenario's (6)."""
    d_l: float | None = None
    """Look-ahead distance d_l [m] (eq. 17); None = the scenario's (2)."""
    weights: CostWeights = field(default_factory=CostWeights)
    """Cost weights R, Q_alpha^-, Q_alpha^+, Q_beta, Q_x, Q_gamma."""
    sqp: SQPSettings = field(default_factory=SQPSettings)
    """N_SQP, the early-stop tolerance and the line search."""
    dt: float | None = 0.3
    """Sampling time [s] the controller is tuned for; the env must use it (None: any)."""
    max_plan_age: int = 3
    """Steps a neighbour's last received plan is kept (shifted by its age) when newer messages are
    lost or late; older plans are dropped and the neighbour is predicted with zero inputs."""
    startup: str = "algorithm"
    """First control step: "algorithm" (neighbours known at k = 0, Algorithm 1) or "original" (no
    neighbours at k = 0, as the authors' simulation ran; :data:`policies.base.STARTUPS`)."""
    qp_solver: str = "clarabel"
    """How each SQP iteration's QPs are solved (:data:`policies.sqp.QP_SOLVERS`): "clarabel" (the QP of
    :func:`policies.qp.build_cvxpy_qp`, one persistent Clarabel solver per shape, agent by agent) or
    "batched" (every agent's QP condensed to its inputs and solved exactly in one compiled call, 7-10x
    faster end to end; the exact solver only: ``sqp.hessian="cost"``)."""
    workers: int = 1
    """Threads over which the batched backend's compiled kernels (linearisation, QPs, merit values) spread the
    agents, one barrier per kernel call (``qp_solver="batched"`` only); each agent's arithmetic is the same
    on any thread, so every ``workers`` gives the same trajectories, bit for bit."""

    def __post_init__(self) -> None:
        check_startup(self.startup)
        if not isinstance(self.weights, CostWeights) or not isinstance(self.sqp, SQPSettings):
            raise ValueError(f"weights must be a CostWeights and sqp an SQPSettings, got "
                             f"{type(self.weights).__name__} and {type(self.sqp).__name__}")
        check_qp_solver(self.qp_solver, self.sqp.hessian)
        check_workers(self.workers, self.qp_solver)
        object.__setattr__(self, "workers", int(self.workers))  # 2.0 -> 2
        object.__setattr__(self, "horizon", integer("horizon", self.horizon, 1, MAX_HORIZON))  # 5.0 -> 5
        object.__setattr__(self, "epsilon", real("epsilon", self.epsilon, positive=True, high=MAX_EPSILON))
        for name in ("d", "d_beta", "d_l", "dt"):  # None: the scenario's (dt: any)
            object.__setattr__(self, name, optional_real(name, getattr(self, name), positive=True))
        object.__setattr__(self, "max_plan_age", integer("max_plan_age", self.max_plan_age, 0, MAX_DELAY))

    @classmethod
    def from_paper(cls, scenario: str = "obstacles", n_sqp: int | None = None, solver: str = "exact",
                   **overrides: Any) -> NLDMPFConfig:
        """The original run's settings (``policies/data/controller_configs.json``).

        ``scenario`` is ``"free_flocking"`` (Q_alpha^+ = 1) or ``"obstacles"`` (Q_alpha^+ = 0.1,
        N_SQP = 10). ``n_sqp`` picks N_SQP (free flocking was run with 1, 3, 10, 100). The
        SQP stops early once converged (step below 1e-4, :class:`SQPSettings`), as the
        original's general SQP did. The start-up is the original simulation's (no neighbours at
        k = 0, ``startup="original"``), a departure from Algorithm 1 that the paper's numbers
        come from; pass ``startup="algorithm"`` for Algorithm 1 as printed.

        ``solver`` is ``"exact"`` (this project's SQP: exact Jacobians and cost Hessian) or
        ``"original"`` (the authors' solver emulated, :meth:`SQPSettings.original`).
        """
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        configs = json.loads(resources.files("policies").joinpath("data", "controller_configs.json").read_text())
        if scenario == "free_flocking":
            key = f"nldmpf_free_flocking_NSQP_{n_sqp if n_sqp is not None else 10}"
        elif scenario == "obstacles":
            key = "nldmpf_obstacle"
        else:
            raise ValueError(f"no paper settings for scenario {scenario!r}; choose 'free_flocking' or 'obstacles'")
        if key not in configs:
            raise ValueError(f"no paper settings {key!r}; free flocking was run with n_sqp in 1, 3, 10, 100")
        c = configs[key]
        weights = CostWeights(
            input_weight=tuple(np.diag(c["lambda_u"])),
            q_rep=float(c["lambda_rep"]), q_attr=float(c["lambda_attr"]), q_obs=float(c["lambda_obs"]),
            align_weight=(0.0, 0.0, 0.0, *np.diag(c["lambda_vel"])),
            ref_weight=(c["q_pos"], c["q_pos"], c["q_psi"], c["q_v"], c["q_dpsi"]))
        n_iter = int(n_sqp if n_sqp is not None else c["maxIterations"])
        sqp = SQPSettings(n_sqp=n_iter) if solver == "exact" else SQPSettings.original(n_iter)
        config = cls(horizon=int(c["Hp"]), epsilon=float(c["epsilon"]), d=float(c["d"]), d_beta=float(c["do"]),
                     d_l=float(c["d_l"]), weights=weights, sqp=sqp, startup="original")
        return replace(config, **overrides) if overrides else config


class NLDMPF(FlockingPolicy):
    """The NLDMPF controller of Algorithm 1 for every agent of a swarm."""

    obs_mode = "local"
    env_kwargs = {"dtype": "float64"}  # the reference runs' precision
    name = "nldmpf"

    def __init__(self, config: NLDMPFConfig | None = None, network: Network | None = None, seed: int = 0) -> None:
        super().__init__()
        self.config = config if config is not None else NLDMPFConfig()
        self.network = network if network is not None else IdealNetwork()
        self.seed = int(seed)
        """Seed of the network's randomness (packet loss, random delays), fresh at every reset."""
        self.problem: NLDMPFProblem | None = None
        """The agents' NLPs (Problems 2-4), set at :meth:`reset`."""
        self.solver: SQPSolver | None = None
        """Their SQP and its QP backend (``config.qp_solver``), set at :meth:`reset`."""
        self.on_solve: Callable[[int, LocalProblems, Iterate, SQPResult], None] | None = None
        """Called after every control step's SQP with (k, the agents' NLPs, the warm start, the result), e.g. to
        record the NLPs a benchmark replays; None (default) calls nothing."""

    @classmethod
    def from_paper(cls, scenario: str = "obstacles", n_sqp: int | None = None,
                   network: Network | None = None, seed: int = 0, solver: str = "exact", **overrides: Any) -> NLDMPF:
        """NLDMPF with the original run's settings; see :meth:`NLDMPFConfig.from_paper`."""
        return cls(NLDMPFConfig.from_paper(scenario, n_sqp, solver, **overrides), network, seed)

    @property
    def dt(self) -> float | None:
        return self.config.dt

    def reset(self, env: Any) -> None:
        super().reset(env)
        cfg, sc = self.config, self.scenario
        if cfg.dt is not None and not np.isclose(sc.dt, cfg.dt):
            raise ValueError(f"NLDMPF is configured for dt={cfg.dt} s but the env runs at dt={sc.dt} s; "
                             "build the env with dt=policy.dt or set NLDMPFConfig(dt=None)")
        self.d = sc.d if cfg.d is None else cfg.d
        self.d_beta = sc.d_beta if cfg.d_beta is None else cfg.d_beta
        self.d_l = sc.d_l if cfg.d_l is None else cfg.d_l
        if self.d >= sc.r_c:
            raise ValueError(f"NLDMPF's d={self.d} m must be smaller than the env's r_c={sc.r_c} m (a neighbour at "
                             "the desired distance would be out of range): set NLDMPFConfig(d=...) below r_c")
        self.problem = NLDMPFProblem(self.model, cfg.horizon, cfg.epsilon, self.d, self.d_beta, cfg.weights,
                                     compiled=cfg.qp_solver == "batched", workers=cfg.workers)
        self.solver = SQPSolver(self.problem, cfg.qp_solver, cfg.workers)
        n = len(self.agents)
        self.plans = np.zeros((n, cfg.horizon, self.model.input_dim))  # U*_{i,k-1} = 0 (Algorithm 1)
        self.network.reset(sc.r_c, np.random.default_rng(self.seed))
        self.received = MessageStore(n)  # the newest message of each sender at each agent (its sent step)
        self._sent_plans: dict[int, np.ndarray] = {}  # U*_{j,k-1} of every agent as broadcast at step k
        self.k = 0
        self._stats = {"steps": 0, "agent_steps": 0, "sqp_iterations": 0, "qp_failures": 0, "fallbacks": 0,
                       "converged": 0, "wall_time_s": 0.0, "time_messages_s": 0.0, "time_local_problems_s": 0.0}

    def plans_of(self, agents: list[str]) -> np.ndarray:
        """The plans U*_{i,k} (len(agents), H, m) the agents committed at their last control step (a copy; zeros
        before the first), e.g. a plan's second input as a distillation target."""
        self._check_bound()
        return self.plans[[self.index[a] for a in agents]]

    def stats(self) -> dict[str, Any]:
        """Counts since :meth:`reset` (steps, SQP iterations, QP failures, fallbacks, converged SQPs), the wall time
        and its split into :data:`PHASES` (``time_<phase>_s``, once reset)."""
        s = dict(self._stats)
        s["mean_sqp_iterations"] = s["sqp_iterations"] / max(s["agent_steps"], 1)
        s["ms_per_agent_step"] = 1e3 * s["wall_time_s"] / max(s["agent_steps"], 1)
        s["qp_solver"] = self.config.qp_solver
        if self.solver is not None:  # the SQP's phases; "other": checks, bookkeeping and the shifts
            s.update({f"time_{phase}_s": seconds for phase, seconds in self.solver.seconds.items()})
            s["time_other_s"] = s["wall_time_s"] - sum(s[f"time_{p}_s"] for p in PHASES if p != "other")
        return s

    def act_batch(self, observations: dict[str, np.ndarray], agents: list[str] | None = None,
                  broadcast: Broadcast | None = None) -> np.ndarray:
        """u*_{i,k|k} (N, m) of the agents ``agents`` (Algorithm 1, lines 2-11) from their local observations as
        columns, committing their plans U*_{i,k}.

        Nothing of the plan's first input is used again (the warm start and the plans neighbours receive are
        shifted, eq. 4), so the controller's next step depends on the state reached, not on which input was
        applied: a DAgger student may drive while NLDMPF labels every step (``experiments.distill``).

        ``broadcast``: this controller solves the problems of ``agents`` only, a part of the swarm whose every
        live agent sends what the :class:`Broadcast` holds (the other parts solved elsewhere, e.g. by Ray actors:
        ``experiments.ray_nldmpf``); ``agents`` may then be empty. The network delivers the whole swarm's messages
        and each agent's problem is padded as in the swarm's batch, so that its input and plan are those of one
        controller acting for every live agent, bit for bit (None, the default: ``agents`` are the swarm)."""
        self._check_bound()
        start = time.perf_counter()
        agents = self._rows(agents, len(observations["state"]))
        idx = np.array([self.index[a] for a in agents], dtype=np.int64)
        states = checked_states(observations, agents)
        swarm, swarm_states, widths = (idx, states, None) if broadcast is None else self._take_broadcast(broadcast)
        # Algorithm 1, lines 2-3: send x_{i,k} and U*_{i,k-1}; receive the neighbours'
        self._sent_plans[self.k] = self.plans.copy()
        receivers, senders, sent = self.network.deliver(swarm, self.model.position(swarm_states), self.k)
        self.received.update(swarm[receivers], senders, sent)
        if broadcast is not None and not len(idx):  # a part without live agents this step: its messages, the step
            self._forget_old_messages()
            self.k += 1
            self.info = {}
            return np.zeros((0, self.model.input_dim))
        delivered = time.perf_counter()
        probs = self._local_problems(idx, observations, states, swarm, swarm_states, widths)
        # warm start: own previous plan shifted by one step, zero appended
        U_ws = _shift(self.plans[idx])
        start_it = self.problem.warm_start(probs, U_ws, self.config.sqp.slack_start)
        prepared = time.perf_counter()
        result = self.solver.solve(probs, start_it, self.config.sqp)  # lines 5-9
        if self.on_solve is not None:
            self.on_solve(self.k, probs, start_it, result)
        U = result.iterate.U
        U[result.failed] = start_it.U[result.failed]  # fall back to the shifted previous plan
        U = np.clip(U, -self.problem.u_max, self.problem.u_max)
        self.plans[idx] = U  # line 10
        self.k += 1
        elapsed = time.perf_counter() - start
        s = self._stats
        s["steps"] += 1
        s["agent_steps"] += len(idx)
        s["sqp_iterations"] += int(result.iterations.sum())
        s["qp_failures"] += int(result.qp_failures.sum())
        s["fallbacks"] += int(result.failed.sum())
        s["converged"] += int(result.converged.sum())
        s["wall_time_s"] += elapsed
        s["time_messages_s"] += delivered - start
        s["time_local_problems_s"] += prepared - delivered
        self.info = {a: {"sqp_iterations": int(result.iterations[r]), "qp_failures": int(result.qp_failures[r]),
                         "fallback": bool(result.failed[r]), "converged": bool(result.converged[r])}
                     for r, a in enumerate(agents)}
        return U[:, 0].copy()  # line 11: apply u*_k

    def _take_broadcast(self, broadcast: Broadcast) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        """The swarm's ids, states and padded widths of a :class:`Broadcast`, checked; its plans become this
        controller's U*_{j,k-1}."""
        if not isinstance(broadcast, Broadcast):
            raise TypeError(f"broadcast must be a Broadcast, got {type(broadcast).__name__}")
        if broadcast.step != self.k:
            raise ValueError(f"a broadcast of control step {broadcast.step} to a controller at step {self.k}")
        swarm = np.array([self.index[a] for a in self._rows(broadcast.agents, len(broadcast.states))],
                         dtype=np.int64)
        if np.shape(broadcast.plans) != self.plans.shape:
            raise ValueError(f"broadcast plans of shape {np.shape(broadcast.plans)}, expected {self.plans.shape}")
        self.plans[:] = broadcast.plans
        return swarm, np.asarray(broadcast.states, dtype=float), tuple(broadcast.widths)

    def _forget_old_messages(self) -> None:
        """Drop the plans and messages older than ``max_plan_age`` steps (never used again)."""
        oldest = self.k - self.config.max_plan_age
        self._sent_plans = {s: p for s, p in self._sent_plans.items() if s >= oldest}
        self.received.forget_before(oldest)

    def _local_problems(self, idx: np.ndarray, obs: dict[str, np.ndarray], states: np.ndarray,
                        swarm: np.ndarray | None = None, swarm_states: np.ndarray | None = None,
                        widths: tuple[int, int] | None = None) -> LocalProblems:
        """Each agent's NLP data from its own observation (columns) and the messages received (eqs. 4-5, 17-18,
        21-23). ``swarm``, ``swarm_states``: the ids and states of every sender (default: ``idx``, ``states``);
        ``widths``: pad to these neighbour and obstacle counts (default: the batch's largest)."""
        H, n, m = self.config.horizon, self.model.state_dim, self.model.input_dim
        B = len(idx)
        swarm, swarm_states = (idx, states) if swarm is None else (swarm, swarm_states)
        nb_width, beta_width = (None, None) if widths is None else widths
        nb_ids, nb_mask, sensed = _compact(obs["neighbour_ids"], obs["neighbour_mask"], obs["neighbour_states"],
                                           nb_width)
        if not neighbours_known(self.config.startup, self.k):  # the original start-up: controllers run before
            nb_ids, nb_mask, sensed = nb_ids[:, :0], nb_mask[:, :0], sensed[:, :0]  # the first messages arrive
        V = nb_ids.shape[1]
        _, beta_mask, beta = _compact(obs["beta_points"][..., 0], obs["beta_mask"], obs["beta_points"], beta_width)
        beta = np.where(beta_mask[..., None], beta, 0.0)
        rows, cols = np.nonzero(nb_mask)
        senders = nb_ids[rows, cols].astype(np.int64)
        sent = self.received.lookup(idx[rows], senders)  # -1: nothing received from this neighbour
        age = np.where(sent >= 0, self.k - sent, self.config.max_plan_age + 1)
        nb_x0 = np.zeros((B, V, n))
        nb_plan = np.zeros((B, V, H, m))  # already shifted (eq. 4)
        now = age == 0  # this step's message: x_{j,k} and U*_{j,k-1} (Algorithm 1, line 3)
        row_of = np.full(len(self.agents), -1, dtype=np.int64)
        row_of[swarm] = np.arange(len(swarm))
        nb_x0[rows, cols] = np.where(now[:, None], swarm_states[row_of[senders]], sensed[rows, cols])
        # lost or late: the sensed state and the last plan shifted by its age, or none beyond max_plan_age
        for s in np.unique(sent[(age <= self.config.max_plan_age) & (sent >= 0)]):
            pick = sent == s
            nb_plan[rows[pick], cols[pick]] = _shift(self._sent_plans[int(s)][senders[pick]], 1 + self.k - int(s))
        self._forget_old_messages()
        # eq. 5: simulate the shifted plans from the neighbours' states
        nb_pred = rollout(self.model, nb_x0, nb_plan) if V else np.zeros((B, 0, H, n))
        has_ref = np.asarray(obs["target_mask"]).reshape(B, -1)[:, 0].astype(bool)
        x_ref = np.zeros((B, n))
        if has_ref.any():
            targets = np.asarray(obs["target"])
            q = self.model.position(states)
            x_ref[:, :2] = np.where(has_ref[:, None], lookahead_reference(q, targets, self.d_l), 0.0)  # eq. 17
        # the NLP is translation invariant: centre each agent's coordinates on its own position so that
        # the QP data are O(d), not O(|q|) (its absolute tolerances then mean the same everywhere)
        origin = self.model.position(states).copy()
        x0 = states.copy()
        x0[:, :2] -= origin
        nb_pred[..., :2] -= origin[:, None, None, :]
        beta -= origin[:, None, :]
        x_ref[:, :2] = np.where(has_ref[:, None], x_ref[:, :2] - origin, 0.0)
        return LocalProblems(x0, nb_pred, nb_mask, beta, beta_mask, x_ref, has_ref)


def checked_states(observations: dict[str, np.ndarray], agents: list[str]) -> np.ndarray:
    """The observed own states (N, n) of ``agents`` as floats; ``ValueError`` naming the agents whose state is not
    finite."""
    states = np.asarray(observations["state"]).astype(float)
    if not np.all(np.isfinite(states)):
        bad = [agents[i] for i in np.flatnonzero(~np.all(np.isfinite(states), axis=1))]
        raise ValueError(f"non-finite state in the observation of {bad}")
    return states


def _compact(ids: np.ndarray, masks: np.ndarray, values: np.ndarray, width: int | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row the valid entries first, in their order, cut to the largest count (or to ``width``, at least that):
    (ids, mask, values)."""
    ids, masks, values = np.asarray(ids), np.asarray(masks).astype(bool), np.asarray(values)
    width = int(masks.sum(axis=1).max(initial=0)) if width is None else int(width)
    order = np.argsort(~masks, axis=1, kind="stable")[:, :width]
    take = np.take_along_axis
    return (take(ids, order, axis=1), take(masks, order, axis=1),
            take(values, order.reshape(order.shape + (1,) * (values.ndim - 2)), axis=1))


def batch_widths(observations: dict[str, np.ndarray]) -> tuple[int, int]:
    """The largest neighbour and beta-agent counts of a batch of local observations (columns): the widths to which
    NLDMPF pads its agents' problems (a :class:`Broadcast`'s ``widths``)."""
    return tuple(int(np.asarray(observations[key]).astype(bool).sum(axis=1).max(initial=0))
                 for key in ("neighbour_mask", "beta_mask"))


@dataclass(frozen=True)
class Broadcast:
    """What every live agent of a swarm sends at control step ``step`` (Algorithm 1, line 2), handed to a controller
    that solves only some of their problems (:meth:`NLDMPF.act_batch`'s ``broadcast``)."""

    step: int
    """The control step k (checked against the controller's)."""
    agents: list[str]
    """Every live agent, in the order one controller of the whole swarm would act for them."""
    states: np.ndarray
    """(len(agents), n): their states x_{j,k} (their observations' ``state``)."""
    plans: np.ndarray
    """(N, H, m): the plans U*_{j,k-1} every agent of the env committed at its last step (zeros before the first),
    as :meth:`NLDMPF.plans_of` of every agent gives them."""
    widths: tuple[int, int]
    """The swarm batch's largest neighbour and beta-agent counts (:func:`batch_widths`), to which each agent's problem
    is padded as in one controller of the whole swarm (its arrays then are that controller's)."""


class MessageStore:
    """The newest message of each sender that each agent received: its sent step, per (receiver, sender) id."""

    def __init__(self, n_agents: int) -> None:
        self.n = int(n_agents)
        self._keys = np.zeros(0, dtype=np.int64)  # receiver * n + sender, sorted
        self._sent = np.zeros(0, dtype=np.int64)

    def update(self, receivers: np.ndarray, senders: np.ndarray, sent: np.ndarray) -> None:
        """What arrived this step replaces what a receiver held of that sender (one message per pair)."""
        keys = np.concatenate([self._keys, receivers * self.n + senders])
        steps = np.concatenate([self._sent, sent])
        order = np.argsort(keys, kind="stable")  # the arrivals after the held message of the same pair
        keys, steps = keys[order], steps[order]
        last = np.ones(len(keys), dtype=bool)
        last[:-1] = keys[1:] != keys[:-1]
        self._keys, self._sent = keys[last], steps[last]

    def lookup(self, receivers: np.ndarray, senders: np.ndarray) -> np.ndarray:
        """The sent step of the message held for each (receiver, sender); -1 where none is."""
        keys = receivers * self.n + senders
        at = np.minimum(np.searchsorted(self._keys, keys), max(len(self._keys) - 1, 0))
        found = (self._keys[at] == keys) if len(self._keys) else np.zeros(len(keys), dtype=bool)
        return np.where(found, self._sent[at] if len(self._keys) else -1, -1)

    def forget_before(self, step: int) -> None:
        """Drop messages sent before ``step``: no older plan is used (``max_plan_age``), and none is held instead."""
        keep = self._sent >= step
        self._keys, self._sent = self._keys[keep], self._sent[keep]

    def __len__(self) -> int:
        return len(self._keys)

    def ages(self, now: int) -> np.ndarray:
        """The age in steps of every message held."""
        return now - self._sent


def _shift(U: np.ndarray, steps: int = 1) -> np.ndarray:
    """(u_{k|k-1}, ..., u_{k+H-2|k-1}, 0): drop the first input(s), append zeros (eq. 4)."""
    out = np.zeros_like(U)
    if steps < U.shape[-2]:
        out[..., :U.shape[-2] - steps, :] = U[..., steps:, :]
    return out

