"""NLDMPF with its agents split over Ray actors, across a cluster's nodes: one barrier per control step, the same
inputs and trajectories as one process, bit for bit.

:class:`RayNLDMPF` is a :class:`~policies.base.FlockingPolicy` (``run_episode``, ``compare --nldmpf-actors K``
use it as they use :class:`~policies.nldmpf.NLDMPF`). It gives each of ``actors`` Ray actors a fixed block of the
env's agents; every actor holds an :class:`~policies.nldmpf.NLDMPF` of the same config, network and seed, bound to
the same env layout, and solves its agents' problems only (Algorithm 1 per agent). At every control step the driver
sends each actor its live agents' observation rows and one :class:`~policies.nldmpf.Broadcast`, what Algorithm 1's
messages carry: every live agent's state x_{j,k} and the plans U*_{j,k-1} all agents committed at the previous step,
with the step k and the swarm batch's padded widths. It waits for every actor (the barrier), then merges their
inputs, plans, per-agent infos and network counters.

What makes it bit-identical to one process: every actor's network delivers the whole swarm's messages from the
same broadcasts, so each actor's copy of the network, of the messages received and of the step counter is one
process's, draws of a lossy or random-delay network included (the same generator, seeded alike, the same calls);
the warm start is each agent's own plan, which its actor committed; each agent's problem is padded to the swarm's
widths, so that its arrays are one process's; every actor is called at every step, even with no live agent of its
own. Tested (``tests/experiments/test_ray_nldmpf.py``, ``tests/experiments/test_ray_cluster.py``).

Only the batched QP backend (``qp_solver="batched"``) is split: Clarabel's persistent solvers (one per QP shape,
:class:`policies.qp.ClarabelQP`, updated in place) keep the equilibration of the first QP they solved, so an agent's
Clarabel solution depends on which QPs its process solved before (measured: the same QP differs by 8e-10 after
another one, the inputs of the paper run's first step by 5e-7 between one process and two parts), and no split over
processes reproduces one process's order. :class:`RayNLDMPF` refuses it (and so the original solver's mode).

The actors are placed by Ray's ``SPREAD`` strategy (one per node while nodes are free), ``config.workers`` CPUs
each. Without an ``address`` a local Ray of its own is started (``ray.init(address="local")``, as
:mod:`experiments.sweep` does), with ``address`` the cluster is joined by :func:`experiments.sweep.connect_ray`; an
already initialised Ray is used as it is. :meth:`RayNLDMPF.close` ends the actors (and the Ray it started). A lost
actor (its node died) ends the episode with a ``RuntimeError``: its agents' state is gone, and the run cannot go on
as one process would. Ray is the optional ``ray`` extra (``pip install -e ".[ray]"``).

>>> from experiments.ray_nldmpf import RayNLDMPF
>>> from policies.registry import make_env
>>> from policies.rollout import run_episode
>>> with RayNLDMPF.from_paper("obstacles", actors=2, qp_solver="batched") as policy:  # doctest: +SKIP
...     record = run_episode(make_env(policy, initial_states="paper", duration=6.0), policy, seed=0)
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from policies.base import FlockingPolicy
from policies.network import IdealNetwork, Network
from policies.nldmpf import NLDMPF, PHASES, Broadcast, NLDMPFConfig, batch_widths, checked_states

PLACEMENT_TIMEOUT_S = 120.0
"""How long the actors may take to start [s] (a node's CPUs busy with other work: it ends with an error)."""
COUNTS = ("agent_steps", "sqp_iterations", "qp_failures", "fallbacks", "converged")
"""The counters of :meth:`NLDMPF.stats` that :meth:`RayNLDMPF.stats` sums over the actors."""


def _ray():
    """The ``ray`` module, or an ``ImportError`` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ImportError("RayNLDMPF runs NLDMPF on Ray actors and needs Ray: pip install -e '.[ray]'") from None
    return ray


class _Layout:
    """What :meth:`FlockingPolicy.reset` reads of an env (its settings and agents), sent to the actors instead of
    the env itself."""

    def __init__(self, env: Any) -> None:
        base = getattr(env, "unwrapped", env)
        self.settings = base.settings
        self.possible_agents = list(base.possible_agents)


class NLDMPFPart:
    """A Ray actor's part of the swarm: an NLDMPF that solves the problems of the agents it is given, with the
    whole swarm's messages (:meth:`NLDMPF.act_batch` with a :class:`Broadcast`)."""

    def __init__(self, config: NLDMPFConfig, network: Network, seed: int) -> None:
        self.policy = NLDMPF(config, network, seed)

    def node_id(self) -> str:
        """The id of the Ray node this actor runs on."""
        import ray

        return ray.get_runtime_context().get_node_id()

    def reset(self, layout: _Layout) -> None:
        import warnings

        with warnings.catch_warnings():  # the driver has warned already (e.g. a float32 env)
            warnings.simplefilter("ignore")
            self.policy.reset(layout)

    def act(self, observations: dict[str, np.ndarray], agents: list[str], broadcast: Broadcast
            ) -> tuple[np.ndarray, np.ndarray, dict[str, dict], float, tuple[int, int]]:
        """The inputs and plans of ``agents``, their infos, this call's seconds and the network's (sent, lost)."""
        start = time.perf_counter()
        u = self.policy.act_batch(observations, agents, broadcast)
        plans = self.policy.plans_of(agents)
        network = self.policy.network
        return u, plans, self.policy.info, time.perf_counter() - start, (network.sent, network.lost)

    def stats(self) -> dict[str, Any]:
        return self.policy.stats()


class RayNLDMPF(FlockingPolicy):
    """NLDMPF (Algorithm 1 for every agent) with the agents' problems solved on ``actors`` Ray actors, spread over
    the cluster's nodes; the same inputs, plans and trajectories as :class:`~policies.nldmpf.NLDMPF` with the same
    ``config``, ``network`` and ``seed`` in one process (see the module docstring)."""

    obs_mode = NLDMPF.obs_mode
    env_kwargs = NLDMPF.env_kwargs
    name = NLDMPF.name

    def __init__(self, config: NLDMPFConfig | None = None, network: Network | None = None, seed: int = 0,
                 actors: int = 2, address: str | None = None) -> None:
        super().__init__()
        if isinstance(actors, bool) or not isinstance(actors, (int, np.integer)) or actors < 1:
            raise ValueError(f"actors must be an integer >= 1, got {actors!r}")
        self.config = config if config is not None else NLDMPFConfig()
        if self.config.qp_solver != "batched":
            raise ValueError(f"RayNLDMPF needs qp_solver='batched', got {self.config.qp_solver!r}: Clarabel's "
                             "persistent solvers keep the scaling of the first QP they solved, so an agent's solution "
                             "depends on the QPs its process solved before, and a split over processes would not give "
                             "one process's run (see experiments.ray_nldmpf)")
        self.network = network if network is not None else IdealNetwork()
        """The network the actors simulate (each a copy, all alike); its ``sent``/``lost`` counters are the actors'."""
        self.seed = int(seed)
        self.n_actors = int(actors)
        self.address = address
        """The Ray cluster to join (its head's HOST:PORT); None: a local Ray of its own, or the one initialised."""
        self._local = NLDMPF(self.config, IdealNetwork(), self.seed)  # checks each env as one process would
        self._actors: list[Any] = []
        self._started_ray = False
        self.actor_nodes: list[str] = []
        """The Ray node id of each actor (once started)."""
        self.plans = np.zeros((0, self.config.horizon, 2))
        self.k = 0
        self._counts = {"steps": 0, "wall_time_s": 0.0, "time_barrier_s": 0.0}

    @classmethod
    def from_paper(cls, scenario: str = "obstacles", n_sqp: int | None = None, network: Network | None = None,
                   seed: int = 0, solver: str = "exact", actors: int = 2, address: str | None = None,
                   **overrides: Any) -> RayNLDMPF:
        """:meth:`NLDMPF.from_paper`'s controller on ``actors`` Ray actors."""
        return cls(NLDMPFConfig.from_paper(scenario, n_sqp, solver, **overrides), network, seed, actors, address)

    @classmethod
    def from_policy(cls, policy: NLDMPF, actors: int = 2, address: str | None = None) -> RayNLDMPF:
        """``policy`` (an unbound :class:`NLDMPF`: its config, network, seed and name) on ``actors`` Ray actors."""
        if not isinstance(policy, NLDMPF):
            raise TypeError(f"RayNLDMPF.from_policy takes an NLDMPF, got {type(policy).__name__}")
        if policy.on_solve is not None:
            raise ValueError("an NLDMPF with an on_solve hook cannot run on Ray actors (each actor solves a part of "
                             "the swarm in its own process); run it in one process")
        out = cls(policy.config, policy.network, policy.seed, actors, address)
        out.name = policy.name
        return out

    @property
    def dt(self) -> float | None:
        return self.config.dt

    # ------------------------------------------------------------------ Ray

    def _start(self) -> None:
        """Ray (joined, or started locally) and the actors, placed by ``SPREAD``; their nodes in :attr:`actor_nodes`."""
        ray = _ray()
        if not ray.is_initialized():
            if self.address is not None:
                from experiments.sweep import connect_ray

                connect_ray(self.address)
            else:  # "local": a Ray of its own, whatever RAY_ADDRESS says (as experiments.sweep)
                ray.init(address="local", num_cpus=self.n_actors * self.config.workers, include_dashboard=False,
                         log_to_driver=False)
            self._started_ray = True
        need, cpus = self.n_actors * self.config.workers, ray.cluster_resources().get("CPU", 0)
        if cpus < need:
            self.close()
            raise ValueError(f"{self.n_actors} NLDMPF actors of {self.config.workers} CPU(s) each need {need} CPUs; "
                             f"the Ray cluster has {cpus:g}: use fewer actors (or workers)")
        actor = ray.remote(NLDMPFPart).options(num_cpus=self.config.workers, scheduling_strategy="SPREAD",
                                                max_restarts=0)
        self._actors = [actor.remote(self.config, self.network, self.seed) for _ in range(self.n_actors)]
        nodes = [a.node_id.remote() for a in self._actors]
        ready, _ = ray.wait(nodes, num_returns=len(nodes), timeout=PLACEMENT_TIMEOUT_S)
        if len(ready) < len(nodes):
            free = ray.available_resources().get("CPU", 0)
            self.close()
            raise RuntimeError(f"{len(nodes) - len(ready)} of {len(nodes)} NLDMPF actors did not start within "
                               f"{PLACEMENT_TIMEOUT_S:g} s ({free:g} of the cluster's {cpus:g} CPUs free; other work "
                               "holds the rest?)")
        self.actor_nodes = self._get(nodes)

    def _get(self, refs: list[Any]) -> list[Any]:
        """``ray.get(refs)``; a ``RuntimeError`` naming the cause if an actor is gone."""
        ray = _ray()
        try:
            return ray.get(refs)
        except ray.exceptions.RayActorError as err:
            raise RuntimeError(f"an NLDMPF actor of RayNLDMPF was lost (its node or process died): its agents' "
                               f"controllers are gone, and the episode cannot go on as one process would ({err})"
                               ) from None

    def close(self) -> None:
        """End the actors, and the Ray this policy started."""
        if self._actors:
            ray = _ray()
            for a in self._actors:
                ray.kill(a)
            self._actors = []
        if self._started_ray:
            _ray().shutdown()
            self._started_ray = False

    def __enter__(self) -> RayNLDMPF:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ policy

    def reset(self, env: Any) -> None:
        super().reset(env)
        self._local.reset(env)  # NLDMPF's checks of the env (dt, d < r_c), here and before any actor starts
        if not self._actors:
            self._start()
        layout = _Layout(env)
        self._get([a.reset.remote(layout) for a in self._actors])
        self.network.reset(self.scenario.r_c, np.random.default_rng(self.seed))  # (the actors' copies alike)
        n = len(self.agents)
        self.plans = np.zeros((n, self.config.horizon, self.model.input_dim))
        self.owner = np.arange(n) * self.n_actors // n  # agent i's actor: contiguous blocks
        """The actor of each agent of the env (by index)."""
        self.k = 0
        self._counts = {"steps": 0, "wall_time_s": 0.0, "time_barrier_s": 0.0}

    def plans_of(self, agents: list[str]) -> np.ndarray:
        """The plans U*_{i,k} (len(agents), H, m) the agents committed at their last control step (a copy)."""
        self._check_bound()
        return self.plans[[self.index[a] for a in agents]]

    def act_batch(self, observations: dict[str, np.ndarray], agents: list[str] | None = None) -> np.ndarray:
        """u*_{i,k|k} (N, m) of the agents ``agents`` (the live agents: the swarm) from their local observations as
        columns, their problems solved by their actors; one barrier."""
        self._check_bound()
        start = time.perf_counter()
        agents = self._rows(agents, len(observations["state"]))
        idx = np.array([self.index[a] for a in agents], dtype=np.int64)
        states = checked_states(observations, agents)
        # the broadcast goes with each call: a few kB, which Ray sends inline (a ray.put of it cost 3 ms more here)
        broadcast = Broadcast(self.k, agents, states, self.plans.copy(), batch_widths(observations))
        columns = {key: np.asarray(value) for key, value in observations.items()}
        parts = [np.flatnonzero(self.owner[idx] == a) for a in range(self.n_actors)]
        calls = [actor.act.remote({key: value[rows] for key, value in columns.items()}, [agents[r] for r in rows],
                                  broadcast) for actor, rows in zip(self._actors, parts, strict=True)]
        results = self._get(calls)
        u = np.zeros((len(agents), self.model.input_dim))
        info: dict[str, dict] = {}
        for rows, (u_part, plans, part_info, _, _) in zip(parts, results, strict=True):
            u[rows] = u_part
            self.plans[idx[rows]] = plans
            info.update(part_info)
        self.info = {a: info[a] for a in agents}
        self.network.sent, self.network.lost = results[0][4]
        self.k += 1
        elapsed = time.perf_counter() - start
        c = self._counts
        c["steps"] += 1
        c["wall_time_s"] += elapsed
        c["time_barrier_s"] += elapsed - max(r[3] for r in results)
        return u

    def stats(self) -> dict[str, Any]:
        """:meth:`NLDMPF.stats` of the whole swarm: the counters summed over the actors, the wall time the driver's
        (``time_barrier_s`` of it: what the slowest actor's step did not take, i.e. sending, gathering and
        merging), the phases' ``time_<phase>_s`` summed over the actors (seconds of work, which on several nodes run
        side by side); ``actors`` (their count), ``actor_nodes`` and ``actor_stats`` (each actor's own)."""
        s: dict[str, Any] = dict(self._counts)
        parts = self._get([a.stats.remote() for a in self._actors]) if self._actors and self.model is not None else []
        for key in COUNTS:
            s[key] = sum(p[key] for p in parts)
        for phase in PHASES:
            s[f"time_{phase}_s"] = sum(p.get(f"time_{phase}_s", 0.0) for p in parts)
        s["mean_sqp_iterations"] = s["sqp_iterations"] / max(s["agent_steps"], 1)
        s["ms_per_agent_step"] = 1e3 * s["wall_time_s"] / max(s["agent_steps"], 1)
        s["qp_solver"] = self.config.qp_solver
        s.update(actors=self.n_actors, actor_nodes=list(self.actor_nodes), actor_stats=parts)
        return s
