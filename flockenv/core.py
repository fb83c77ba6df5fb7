"""The batched swarm core: B independent swarms of N robots as arrays, under both env adapters.

:class:`SwarmCore` owns everything a step of the flocking env is made of, for B swarms at once
(the shape of VMAS's batched world): the states (B N, n), one random generator per swarm (initial
states, sensor and actuator noise), saturation and the dynamics (eq. 30), the step's
:class:`Geometry` (proximity graph, beta-agents, look-ahead reference), the reward terms, the online
episode statistics (:class:`~flockenv.metrics.RunningSummary`) and the flat or local observations.
Rows are robots: row ``b * N + i`` is robot i of swarm b.

:class:`~flockenv.env.FlockingEnv` is its PettingZoo adapter (B = 1: dicts, validation, infos,
render) and :class:`~flockenv.vector.BatchedFlockingEnv` its SB3 ``VecEnv`` adapter; swarm b of a core
gives what a core of one swarm gives from the same seed and actions, bit for bit.
"""

from __future__ import annotations

import difflib
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from flockenv import _kernels, metrics
from flockenv.neighbours import SEARCHES, Neighbours, concat_neighbours
from flockenv.observations import SensorNoise, flat_observations, local_observations, observation_world, sense
from flockenv.rewards import TERM_NAMES, reward_terms, reward_weights
from flockenv.scenarios import initial_states
from flockenv.settings import SwarmSettings

BLOCK_ROWS = 4096
"""A step handles the swarms in blocks of about this many robots (rows): the arrays of a block stay in cache."""
SWARM_INFO_KEYS = ("t", "J_q", "d_a", "d_o", "n_edges", "connected", "centroid_to_target")
"""The swarm metrics (:meth:`SwarmCore.swarm_metrics`), in every agent's info."""
SUMMARY_INFO_KEYS = tuple(f"summary_{name}" for name in metrics.SUMMARY_FIELDS)
"""The :class:`~flockenv.metrics.EpisodeSummary` of the episode so far (Table 1's metrics at the last step)."""
AGENT_INFO_KEYS = ("n_neighbours", "saturated", "saturation_count")
"""Per-agent entries of the info."""
REWARD_INFO_KEYS = tuple(f"reward_{name}" for name in TERM_NAMES)
"""The reward terms of :class:`~flockenv.rewards.RewardConfig`, one key each (their sum is the reward)."""
ROW_INFO_KEYS = AGENT_INFO_KEYS + REWARD_INFO_KEYS
"""The entries of an info that are a robot's own (the others are its swarm's)."""
INFO_KEYS = SWARM_INFO_KEYS + SUMMARY_INFO_KEYS + AGENT_INFO_KEYS + REWARD_INFO_KEYS
"""Every key of ``infos="full"``, at every step and at reset: numbers only (bool, int or float)."""
RESET_OPTIONS = ("initial_states",)
"""The keys of a reset's options (``FlockingEnv.reset(options=...)``, ``BatchedFlockingEnv.set_options``)."""
INFO_MODES = ("full", "minimal", "verbose")
"""What the infos hold: "full" (:data:`INFO_KEYS`), "minimal" (the summary at the last step only) or "verbose"
(full plus the neighbours' names; ``FlockingEnv`` only: a batched env's rows carry numbers)."""


SMALL_INFO_ROWS = 16
"""Up to this many info rows, :meth:`SwarmCore.info_rows` fills them row by row, beyond it key by key (the same
dicts; ``python -m experiments.benchmark env``: each way is the faster one on its side, key by key a third
faster at 100 rows)."""

_ONE_FLAG = {flag: np.full(1, flag) for flag in (False, True)}
"""(1,) bool arrays, read-only: a single swarm's episode ends."""
for _flag in _ONE_FLAG.values():
    _flag.flags.writeable = False


@dataclass
class Geometry:
    """What a step's observations, rewards and metrics need of the true states of M robots, computed once.

    ``q`` (M, 2) positions, ``nbrs`` the proximity graph and nearest neighbours (Sec. 2.2), ``beta_dist``
    (M, K) the distances |q_io| to the beta-agents on every obstacle (eqs. 21-22), ``look`` (M, 2) the
    look-ahead reference q^r (eq. 17) and ``target_dist`` (M,) |q_gamma - q| (None and zeros without a target).
    """

    q: np.ndarray
    nbrs: Neighbours
    beta_dist: np.ndarray
    look: np.ndarray | None
    target_dist: np.ndarray


def check_reset_options(options: Any, stacklevel: int = 3) -> None:
    """A reset's options, checked the same way by both adapters: a dict; a misspelt key (close to one of
    :data:`RESET_OPTIONS`) raises naming it; any other unknown key warns (PettingZoo's ``parallel_api_test``
    probes ``reset(options={"options": 1})``)."""
    if not isinstance(options, dict):
        raise ValueError(f"options must be a dict or None, got {type(options).__name__}")
    for key in options:
        if key in RESET_OPTIONS:
            continue
        close = difflib.get_close_matches(str(key), RESET_OPTIONS, n=1, cutoff=0.6)
        if close:
            raise ValueError(f"unknown reset option {key!r}; did you mean {close[0]!r}? valid: {list(RESET_OPTIONS)}")
        warnings.warn(f"reset option {key!r} is unknown and ignored; valid: {list(RESET_OPTIONS)}",
                      stacklevel=stacklevel)


class SwarmCore:
    """B flocking swarms of N robots stepped as arrays (eq. 30); see the module docstring.

    :param settings: the checked settings (:func:`flockenv.settings.make_settings`).
    :param n_swarms: B.
    :param block_rows: a step handles about this many robots at a time (cache-sized arrays).

    Each swarm's generator (:attr:`generators`, set by the adapter) draws its initial states at
    :meth:`reset`, its actuator noise and then its sensor noise at every :meth:`step`, in that order.
    """

    def __init__(self, settings: SwarmSettings, n_swarms: int = 1, block_rows: int = BLOCK_ROWS) -> None:
        sc = settings.scenario
        self.settings = settings
        self.scenario, self.model = sc, settings.model
        self.n_swarms, self.n_agents = int(n_swarms), sc.n_agents
        B, N = self.n_swarms, self.n_agents
        self.n_rows = M = B * N
        self.obstacles, self.target = sc.obstacle_array, sc.target_array
        self.u_max = np.asarray(sc.u_max, dtype=float)
        self._u_low = -self.u_max
        self.noise = SensorNoise(settings.position_noise, settings.state_noise)
        self._actuator_noisy = settings.actuator_noise > 0
        self._step_rows = getattr(self.model, "step_rows", self.model.step)  # the compiled twin, where a model has one
        self._world = observation_world(sc, settings.max_obstacles)
        self._reward_weights = reward_weights(settings.reward, sc)
        per_block = max(1, int(block_rows) // N)  # swarms per block
        self.blocks = [(slice(s * N, min(s + per_block, B) * N), slice(s, min(s + per_block, B)))
                       for s in range(0, B, per_block)]
        """(rows, swarms) of each block."""
        self.swarm_of_row = np.repeat(np.arange(B), N)
        self.max_steps = settings.max_steps
        """Truncation step (an adapter may change it between episodes)."""
        self.x = np.zeros((M, self.model.state_dim))
        """States (B N, n)."""
        self.generators: list[np.random.Generator | None] = [None] * B
        """Each swarm's random generator (None: a fresh one at its next reset)."""
        self.steps = np.zeros(B, dtype=np.int64)
        self.saturation_count = np.zeros(M, dtype=np.int64)
        self.target_dist = np.zeros(M)
        self.stats = metrics.RunningSummary(B, N, sc.dt, settings.transient_skip, sc.r_beta,
                                            settings.reward.collision_radius)
        """The online episode statistics of every swarm (Table 1's metrics and the collision counts, at the reward's
        collision radius, without a stored trajectory)."""
        self.geometries: list[Geometry] | None = None
        """The :class:`Geometry` of each block's current states (None until :meth:`geometry_of_blocks`)."""
        self.observations: np.ndarray | dict[str, np.ndarray] | None = None
        """The current observations: flat (B N, D) float32, or local columns (B N, ...); new arrays each step."""
        self.rewards = np.zeros(M)
        self.reward_terms = np.zeros((len(TERM_NAMES), M))
        """The last step's reward terms (T, B N) in ``TERM_NAMES`` order."""
        self.collided = np.zeros(M, dtype=bool)
        self.applied_inputs = np.zeros((M, self.model.input_dim))
        self._input_shape = (M, self.model.input_dim)
        self._all_swarms = np.arange(B)
        """The last step's inputs after actuator noise and saturation (B N, m)."""

    # ------------------------------------------------------------------ episodes

    def reset(self, swarms: np.ndarray, specs: list[Any] | None = None) -> None:
        """New episodes for ``swarms`` (sorted indices): initial states from each one's generator (``specs``:
        an initial-state spec per swarm, default the settings'), their geometry, statistics and observations."""
        N, nx = self.n_agents, self.model.state_dim
        everything = len(swarms) == self.n_swarms
        for k, b in enumerate(swarms.tolist()):
            if self.generators[b] is None:
                self.generators[b] = np.random.default_rng()
            spec = self.settings.initial_spec if specs is None or specs[k] is None else specs[k]
            self.x[b * N:(b + 1) * N] = initial_states(self.scenario, spec, self.generators[b], nx)
        rows = slice(0, self.n_rows) if everything else (swarms[:, None] * N + np.arange(N)).reshape(-1)
        x = self.x[rows]
        geo = self._geometry(x)
        if geo.beta_dist.size and (geo.beta_dist < 0).any():
            # one fixed text, so that Python shows it once per place rather than at every reset of a long run
            warnings.warn("robots start inside an obstacle (check initial_states, init_low and init_high)",
                          stacklevel=3)
        self.target_dist[rows] = geo.target_dist
        self.steps[swarms] = 0
        self.saturation_count[rows] = 0
        self.stats.reset(swarms)
        self._record_sample(swarms, geo)
        obs = self._observe(x, geo, [self.generators[b] for b in swarms.tolist()])
        if everything or self.observations is None:
            self.observations = obs
        elif isinstance(obs, dict):
            for key, value in obs.items():
                self.observations[key][rows] = value
        else:
            self.observations[rows] = obs
        self.geometries = [geo] if everything and len(self.blocks) == 1 else None
        self._check_finite("reset")

    def checked_inputs(self, actions: Any, row_name: Callable[[int], str]) -> np.ndarray:
        """The commanded inputs of every robot, ``actions`` (B N, m), as a new float64 array: real numbers and
        finite, else ``ValueError`` (naming the robot, ``row_name(r)`` of its row r, for NaN or inf). Both
        adapters' one rule; a finite input outside the box is not an error (:meth:`step` saturates it)."""
        raw = np.asarray(actions)
        if raw.dtype.kind not in "fiu":
            raise ValueError(f"actions must be real numbers, got an array of {raw.dtype}")
        if raw.shape != self._input_shape:
            raise ValueError(f"actions must have shape {self._input_shape}, got {raw.shape}")
        return self.finite_inputs(raw, row_name)

    @staticmethod
    def finite_inputs(raw: np.ndarray, row_name: Callable[[int], str]) -> np.ndarray:
        """:meth:`checked_inputs` of a real array of the right shape: a float64 copy if finite, else
        ``ValueError`` naming the first robot with NaN or inf (``row_name`` of its row)."""
        u, finite = _kernels.finite_rows(raw)  # a float copy, and whether all are finite
        if not finite:
            r = int(np.flatnonzero(~np.isfinite(u).all(axis=1))[0])
            raise ValueError(f"action of {row_name(r)} is not finite: {u[r]}")
        return u

    def step(self, u: np.ndarray) -> np.ndarray:
        """One step of every swarm with the commanded inputs ``u`` (B N, m) (finite floats): actuator noise,
        saturation to +-u_max, the dynamics (eq. 30), geometry, rewards, statistics and observations.
        Returns which robots' inputs saturated (B N,) bool."""
        if self._actuator_noisy:  # the actuator adds noise, then saturates
            u_applied = np.clip(u + self._actuator_noise(u.shape[1]), -self.u_max, self.u_max)
            saturated = np.any(np.abs(u) > self.u_max, axis=1)
            self.saturation_count += saturated
            self.stats.add_inputs(u_applied)
        else:  # saturation (eq. 16), its count and the RMS input's running sum in one compiled loop
            u_applied, saturated = _kernels.actuate(u, self._u_low, self.u_max, self.saturation_count,
                                                    self.stats.u_sq_sum)
        self.applied_inputs = u_applied
        if self.n_swarms == 1:
            self.steps[0] += 1  # (a tenth of the cost of the ufunc on one element)
        else:
            self.steps += 1
        if len(self.blocks) == 1:
            self.x = self._step_rows(self.x, u_applied)  # a new array: FlockingEnv's log keeps the old one
            self.observations, self.rewards, self.reward_terms, self.collided, geo = self._advance(
                self.blocks[0], self.x, u_applied)
            self.geometries = [geo]
        else:  # block by block (a loop over a few blocks of swarms, not over swarms): cache-sized arrays
            self.rewards, self.reward_terms = np.empty(self.n_rows), np.empty((len(TERM_NAMES), self.n_rows))
            self.collided = np.empty(self.n_rows, dtype=bool)
            parts, geos = [], []
            for block in self.blocks:
                rows = block[0]
                self.x[rows] = self._step_rows(self.x[rows], u_applied[rows])
                obs, self.rewards[rows], self.reward_terms[:, rows], self.collided[rows], geo = self._advance(
                    block, self.x[rows], u_applied[rows])
                parts.append(obs)
                geos.append(geo)
            self.observations = _concatenate(parts)
            self.geometries = geos
        self._check_finite("step")
        return saturated

    def _check_finite(self, when: str) -> None:
        """``FloatingPointError`` naming what became non-finite: no NaN or inf leaves the env (settings whose
        arithmetic overflows: a huge dt, noise or coordinates, a tiny mass or inertia)."""
        obs = self.observations
        if isinstance(obs, dict):  # the local observation's measured states and the points derived from them
            bad = _kernels.first_non_finite_local(self.x, self.rewards, obs["state"], obs["neighbour_states"],
                                                  obs["beta_points"], obs["target"])
        else:
            bad = _kernels.first_non_finite(self.x, self.rewards, obs)
        if bad:
            what = ("the robots' states", "the rewards", "the observations")[bad - 1]
            raise FloatingPointError(
                f"{what} became NaN or infinite at the {when} (step {self.steps.max()}): the settings overflow "
                "(dt, mass, inertia, d, u_max, the noise or the coordinates of obstacles, target and initial states "
                "out of range?); the env never returns non-finite values")

    def episode_ends(self) -> tuple[np.ndarray, np.ndarray]:
        """(terminated, truncated) (B,) of the swarms after the last step: a collision with
        ``RewardConfig(terminate_on_collision=True)``, else the time limit."""
        if self.n_swarms == 1:  # Python scalars and two shared read-only arrays: a microsecond less per step
            terminated = bool(self.settings.reward.terminate_on_collision and self.collided.any())
            truncated = not terminated and self.steps.item() >= self.max_steps
            return _ONE_FLAG[terminated], _ONE_FLAG[truncated]
        limit = self.steps >= self.max_steps
        if not self.settings.reward.terminate_on_collision:
            return np.zeros(self.n_swarms, dtype=bool), limit
        terminated = np.bincount(self.swarm_of_row, self.collided, minlength=self.n_swarms) > 0
        return terminated, limit & ~terminated

    # ------------------------------------------------------------------ metrics

    def geometry_of_blocks(self) -> list[Geometry]:
        """The :class:`Geometry` of each block's current states (computed now if a reset left it out)."""
        if self.geometries is None:
            self.geometries = [self._geometry(self.x[rows]) for rows, _ in self.blocks]
        return self.geometries

    def flat_observations_now(self, max_neighbours: int, max_obstacles: int) -> np.ndarray:
        """The flat observations (B N, 2 + 6K + 4K_o + 4) of the current states with K = ``max_neighbours``
        and K_o = ``max_obstacles`` slots, whatever the settings' obs_mode: e.g. a student's input beside the
        local observation an expert reads. Noise-free sensing only (with sensor noise the env's observations
        are one draw, which another layout could not share); K at most the settings' (their neighbour search)."""
        if self.noise.position > 0 or self.noise.state > 0:
            raise ValueError("flat observations of the current state need noise-free sensing (position_noise "
                             "and state_noise 0): with noise each layout would need its own draw")
        have = self.settings.max_neighbours
        if min(max_neighbours, self.n_agents - 1) > have:
            raise ValueError(f"max_neighbours={max_neighbours} exceeds the env's {have} neighbour slots: build the "
                             "env with more")
        world = observation_world(self.scenario, max_obstacles)
        parts = []
        for (rows, _), geo in zip(self.blocks, self.geometry_of_blocks(), strict=True):
            nb_idx = geo.nbrs.nb_idx[:, :max_neighbours]
            if nb_idx.shape[1] < max_neighbours:  # slots no robot of so small a swarm can fill
                pad = np.full((len(nb_idx), max_neighbours - nb_idx.shape[1]), -1, dtype=nb_idx.dtype)
                nb_idx = np.concatenate([nb_idx, pad], axis=1)
            sensed = sense(self.x[rows], nb_idx, self.noise, [], self.n_agents)
            parts.append(flat_observations(self.model, sensed, geo.beta_dist, world))
        return _concatenate(parts)

    def neighbours(self) -> Neighbours:
        """The proximity graph of every swarm's current states (rows of all swarms; each block's own
        :class:`Geometry` counts rows from the block's first)."""
        geos = self.geometries if self.geometries is not None else self.geometry_of_blocks()
        if len(geos) == 1:
            return geos[0].nbrs
        return concat_neighbours([geo.nbrs for geo in geos], [rows.start for rows, _ in self.blocks])

    def lattice_irregularity(self, nbrs: Neighbours | None = None) -> list[float]:
        """J_q (eq. 31) of each swarm's current states (B floats), inf without an edge; ``nbrs``:
        :meth:`neighbours`, if known."""
        nbrs, d = self.neighbours() if nbrs is None else nbrs, self.scenario.d
        if self.n_swarms == 1:
            return [metrics.irregularity_of_distances(nbrs.pair_dist, d)]
        return [metrics.irregularity_of_distances(part, d) for part in self._by_swarm(nbrs, nbrs.pair_dist)[0]]

    def _by_swarm(self, nbrs: Neighbours, *edge_arrays: np.ndarray) -> list[list[np.ndarray]]:
        """Each of ``edge_arrays`` (one value per edge of ``nbrs``) split into one part per swarm: the edges are
        sorted by row, so a swarm's edges are consecutive."""
        ends = np.searchsorted(nbrs.pair_i, np.arange(1, self.n_swarms) * self.n_agents)
        return [np.split(values, ends) for values in edge_arrays]

    def swarm_metrics(self, j_q: list[float] | None = None, nbrs: Neighbours | None = None) -> list[dict[str, Any]]:
        """The swarm metrics (:data:`SWARM_INFO_KEYS`) of each swarm's current states, one dict of Python numbers
        per swarm: t, J_q (eq. 31; ``j_q`` if known), d_a, d_o (eq. 21), n_edges (undirected), connected,
        centroid_to_target; inf without an edge, a pair, a detected obstacle or a target (never NaN). ``nbrs``:
        :meth:`neighbours`, if known."""
        N, B = self.n_agents, self.n_swarms
        nbrs = self.neighbours() if nbrs is None else nbrs
        j_q = self.lattice_irregularity(nbrs) if j_q is None else j_q
        if B == 1:  # the same values from Python scalars (a few microseconds less per step of a small swarm)
            if self.target is not None:
                cx, cy = _kernels.centroid(self.model.position(self.x))
                tx, ty = self.target.tolist()
                centroid_to_target = math.hypot(cx - tx, cy - ty)
            else:
                centroid_to_target = math.inf
            return [{"t": self.steps.item() * self.scenario.dt, "J_q": j_q[0], "d_a": float(self.stats.d_a[0]),
                     "d_o": float(self.stats.d_o[0]), "n_edges": len(nbrs.pair_i) // 2,
                     "connected": metrics.graph_is_connected(N, nbrs.pair_i, nbrs.pair_j),
                     "centroid_to_target": centroid_to_target}]
        n_edges = (np.bincount(nbrs.pair_i // N, minlength=B) // 2).tolist()
        connected = [metrics.graph_is_connected(N, i - b * N, j - b * N)
                     for b, (i, j) in enumerate(zip(*self._by_swarm(nbrs, nbrs.pair_i, nbrs.pair_j), strict=True))]
        if self.target is not None:
            centroid = (np.add.reduce(self.model.position(self.x).reshape(B, N, 2), axis=1) / N).tolist()
            tx, ty = self.target.tolist()
            centroid_to_target = [math.hypot(cx - tx, cy - ty) for cx, cy in centroid]
        else:
            centroid_to_target = [math.inf] * B
        columns = ((self.steps * self.scenario.dt).tolist(), j_q, self.stats.d_a.tolist(), self.stats.d_o.tolist(),
                   n_edges, connected, centroid_to_target)
        return [dict(zip(SWARM_INFO_KEYS, row, strict=True)) for row in zip(*columns, strict=True)]

    def summaries(self, swarms: np.ndarray, j_q: list[float] | None = None) -> list[metrics.EpisodeSummary]:
        """The :class:`~flockenv.metrics.EpisodeSummary` of each of ``swarms``' episode so far (J_q of all
        swarms, ``j_q``, if known)."""
        j_q = np.asarray(self.lattice_irregularity() if j_q is None else j_q)
        return self.stats.summaries(swarms, self.steps[swarms], j_q[swarms])

    def summary_infos(self, j_q: list[float] | None = None) -> list[dict[str, float]]:
        """The ``summary_*`` entries of the infos (:data:`SUMMARY_INFO_KEYS`), one dict per swarm (J_q of all
        swarms, ``j_q``, if known)."""
        j_q = self.lattice_irregularity() if j_q is None else j_q
        values = self.stats.summary_values(self._all_swarms, self.steps, j_q)
        return [dict(zip(SUMMARY_INFO_KEYS, row, strict=True)) for row in values]

    def info_rows(self, saturated: np.ndarray, terms: np.ndarray | None,
                  names: Sequence[str] | None = None) -> list[dict[str, Any]] | dict[str, dict[str, Any]]:
        """The infos of ``infos="full"`` (:data:`INFO_KEYS`), one dict of Python numbers per robot (B N): its swarm's
        metrics and summary, then its own entries; ``saturated`` (B N,) the last step's saturation, ``terms`` its
        reward terms (T, B N) (None: zeros, at a reset). With ``names`` (one per row), a dict from name to row
        (a ParallelEnv's infos, built in place), else the list of rows."""
        N = self.n_agents
        nbrs = self.neighbours()  # the blocks' graphs joined once for every use
        j_q = self.lattice_irregularity(nbrs)
        per_swarm = self.swarm_metrics(j_q, nbrs)
        for swarm, values in zip(per_swarm, self.stats.summary_values(self._all_swarms, self.steps, j_q), strict=True):
            swarm.update(zip(SUMMARY_INFO_KEYS, values, strict=True))
        if terms is None:
            terms = np.zeros((len(TERM_NAMES), self.n_rows))
        # per-row entries from Python lists (indexing numpy arrays element by element is slow at large N)
        columns = [nbrs.degree.tolist(), saturated.tolist(), self.saturation_count.tolist(), *terms.tolist()]
        small = self.n_rows <= SMALL_INFO_ROWS  # row by row (the same dicts; measured faster for a few rows)
        # A row has one value per key of ROW_INFO_KEYS (the columns above), so its zip is not strict: a keyword
        # argument to zip costs about 0.5 us a call, 3% of a step of 8 robots (measured: 14.3 against 18.9 us).
        if small and names is not None and self.n_swarms == 1:  # a ParallelEnv's infos, built in place
            swarm, infos = per_swarm[0], {}
            for name, row in zip(names, zip(*columns, strict=True), strict=True):
                infos[name] = info = swarm.copy()
                info.update(zip(ROW_INFO_KEYS, row))  # noqa: B905 (see above)
            return infos
        rows = [swarm.copy() for swarm in per_swarm for _ in range(N)]  # each swarm's N rows
        if small:
            for info, row in zip(rows, zip(*columns, strict=True), strict=True):
                info.update(zip(ROW_INFO_KEYS, row))  # noqa: B905 (see above)
        else:
            for key, column in zip(ROW_INFO_KEYS, columns, strict=True):  # one entry per key: the columns above
                for info, value in zip(rows, column, strict=True):
                    info[key] = value
        return rows if names is None else dict(zip(names, rows, strict=True))

    # ------------------------------------------------------------------ internals

    def _advance(self, block: tuple[slice, slice], x: np.ndarray, u: np.ndarray):
        """Geometry, reward terms (T, rows), rewards, collisions, statistics and observations of the block's
        new states ``x`` after the applied inputs ``u``."""
        rows, swarms = block
        geo = self._geometry(x)
        terms, collided = reward_terms(self.model, x, u, geo.nbrs, geo.q, geo.look, geo.target_dist,
                                       self.target_dist[rows], geo.beta_dist, self._reward_weights)
        if len(self.blocks) == 1:
            self.target_dist = geo.target_dist  # a new array every step
        else:
            self.target_dist[rows] = geo.target_dist
        self._record_sample(swarms, geo)
        obs = self._observe(x, geo, self.generators[swarms])
        return obs, np.add.reduce(terms, axis=0), terms, collided > 0, geo

    def _geometry(self, x: np.ndarray) -> Geometry:
        """The :class:`Geometry` of the robots ``x`` (b N, n) of some whole swarms."""
        s, model = self.settings, self.model
        q = model.position(x)
        nbrs = SEARCHES[s.neighbour_search](q.reshape(-1, self.n_agents, 2), self.scenario.r_c, s.max_neighbours)
        world = self._world  # its target is zeros without one, which the kernel ignores
        beta_dist, look, target_dist = _kernels.beta_and_target(  # eqs. 21-22, 17
            q, world.obstacles, world.target, world.with_target, world.d_l)
        return Geometry(q=q, nbrs=nbrs, beta_dist=beta_dist, look=look if world.with_target else None,
                        target_dist=target_dist)

    def _observe(self, x: np.ndarray, geo: Geometry, generators: list[np.random.Generator]):
        """Observations of the robots ``x`` of some whole swarms (their generators draw the sensor noise)."""
        s = self.settings
        sensed = sense(x, geo.nbrs.nb_idx, self.noise, generators, self.n_agents)
        if s.obs_mode == "flat":
            return flat_observations(self.model, sensed, geo.beta_dist, self._world)
        return local_observations(self.model, sensed, geo.beta_dist, self._world, self.n_agents, s.dtype)

    def _actuator_noise(self, m: int) -> np.ndarray:
        """Gaussian actuator noise (B N, m), each swarm's from its generator."""
        N, sigma = self.n_agents, self.settings.actuator_noise
        if self.n_swarms == 1:
            return self.generators[0].normal(0.0, sigma, (N, m))
        return np.concatenate([rng.normal(0.0, sigma, (N, m)) for rng in self.generators])

    def _record_sample(self, swarms: np.ndarray | slice, geo: Geometry) -> None:
        """The new sample of ``swarms`` (the swarms of ``geo``), its d_a and its beta-agent distances (which give
        d_o, eq. 21), into the running episode statistics."""
        nbrs = geo.nbrs
        steps = self.steps if len(self.blocks) == 1 and len(nbrs.swarm_min) == self.n_swarms else self.steps[swarms]
        self.stats.add_sample(swarms, steps, nbrs.swarm_min, geo.beta_dist, (nbrs.pair_i, nbrs.pair_j, nbrs.pair_dist))


def _concatenate(parts: list[np.ndarray | dict[str, np.ndarray]]) -> np.ndarray | dict[str, np.ndarray]:
    """The blocks' observations as one array (flat) or one dict of columns (local)."""
    if isinstance(parts[0], dict):
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return np.concatenate(parts)
