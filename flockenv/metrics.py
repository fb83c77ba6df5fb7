"""The paper's performance measures, as pure functions (Sec. 4).

Each per-time function takes positions ``q`` (N, 2) (or states (N, n) whose first two
columns are the position); each ``*_series`` function takes a trajectory (T, N, n).
The env's infos, the experiments and the tests all use these definitions:

* ``J_q`` -- alpha-lattice irregularity, eq. 31: mean of (|q_ij| - d)^2 over the
  ordered pairs with centre distance < r_c (inf when there is no edge, like d_a).
* ``d_a`` -- minimum centre-to-centre distance over neighbouring pairs (inf if none).
* ``d_o`` -- minimum centre-to-boundary distance over agents and obstacles, counted
  when within r_beta (inf if none).
* ``t_o`` -- time from the first to the last sample at which any agent is within
  r_beta of any obstacle boundary (0 if never).
* ``rms_input`` -- sum over agents of each agent's RMS of the input vector [F, tau],
  i.e. sum_i sqrt(mean_k |u_{i,k}|^2).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from flockenv import _kernels
from flockenv.geometry import beta_agents
from flockenv.neighbours import neighbour_pairs

SERIES_DENSE_MAX_AGENTS = 128
"""The ``*_series`` functions take every pair's distance at every sample (T, N(N-1)/2) up to this many robots,
and a kd-tree per sample above (the faster there). The env's per-step search is :mod:`flockenv.neighbours`'."""


def _positions(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape[-1] < 2:
        raise ValueError(f"expected positions or states with >= 2 columns, got shape {x.shape}")
    return x[..., :2]


def edge_distances(q: np.ndarray, r_c: float) -> np.ndarray:
    """Centre distances |q_ij| of all ordered neighbouring pairs (edge set E(q))."""
    q = _positions(q)
    i, j = neighbour_pairs(q, r_c)
    return np.linalg.norm(q[j] - q[i], axis=-1)


def irregularity_of_distances(dist: np.ndarray, d: float) -> float:
    """J_q of eq. 31 from the edge distances |q_ij|; inf when there is no edge (no lattice at all, as d_a
    is inf without a pair: infos stay comparable, since NaN != NaN would break seed and equality checks)."""
    if not len(dist):
        return float("inf")
    e = np.asarray(dist, dtype=float) - d
    return float(np.add.reduce(e * e) / len(e))  # = np.mean((dist - d) ** 2), bit for bit, fewer calls


def min_distance(dist: np.ndarray) -> float:
    """Smallest of some distances, inf when there are none (d_a, d_o)."""
    return float(np.min(dist)) if len(dist) else float("inf")


def lattice_irregularity(q: np.ndarray, d: float, r_c: float) -> float:
    """J_q of eq. 31; inf when the proximity graph has no edge."""
    return irregularity_of_distances(edge_distances(q, r_c), d)


def min_agent_distance(q: np.ndarray, r_c: float) -> float:
    """d_a: minimum centre distance over neighbouring pairs (inf if no edge)."""
    return min_distance(edge_distances(q, r_c))


def obstacle_distances(q: np.ndarray, obstacles: np.ndarray) -> np.ndarray:
    """Centre-to-boundary distance |q_io| (N, K) of each agent to each obstacle."""
    return beta_agents(_positions(q), obstacles)[1]


def min_obstacle_distance(q: np.ndarray, obstacles: np.ndarray, r_beta: float) -> float:
    """d_o: minimum centre-to-boundary distance, counted when within r_beta (inf if none)."""
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if len(obstacles) == 0:
        return float("inf")
    dist = obstacle_distances(q, obstacles)
    return min_distance(dist[dist <= r_beta])


def is_connected(q: np.ndarray, r_c: float) -> bool:
    """Whether the proximity graph G(q) (Sec. 2.2) is connected."""
    q = _positions(q)
    return graph_is_connected(len(q), *neighbour_pairs(q, r_c))


def graph_is_connected(n: int, i: np.ndarray, j: np.ndarray) -> bool:
    """Whether the graph on n nodes with edges (i, j) (either direction) is connected."""
    if n <= 1:
        return True
    if len(i) < n - 1:  # a connected graph has at least n - 1 edges
        return False
    return _kernels.n_components(int(n), np.asarray(i, dtype=np.int64), np.asarray(j, dtype=np.int64)) == 1


# ---------------------------------------------------------------- trajectories


def _pair_distance_series(states: np.ndarray, r_c: float) -> tuple[np.ndarray, np.ndarray]:
    """For each time: (sum over edges of (|q_ij|), masks) via dense pairwise distances.

    Returns distances (T, P) over unordered pairs and a mask (T, P) of pairs < r_c.
    """
    q = _positions(states)
    n = q.shape[1]
    iu, ju = np.triu_indices(n, k=1)
    dist = np.linalg.norm(q[:, ju] - q[:, iu], axis=-1)
    return dist, dist < r_c


def lattice_irregularity_series(states: np.ndarray, d: float, r_c: float) -> np.ndarray:
    """J_q (eq. 31) at every sample of a trajectory (T, N, n); NaN where there is no edge (a gap in a plot)."""
    states = np.asarray(states, dtype=float)
    if states.shape[1] > SERIES_DENSE_MAX_AGENTS:
        series = np.array([lattice_irregularity(x, d, r_c) for x in states])
        return np.where(np.isinf(series), np.nan, series)
    dist, mask = _pair_distance_series(states, r_c)
    count = mask.sum(axis=1)
    total = np.where(mask, (dist - d) ** 2, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def min_agent_distance_series(states: np.ndarray, r_c: float) -> np.ndarray:
    """d_a at every sample of a trajectory (T, N, n)."""
    states = np.asarray(states, dtype=float)
    if states.shape[1] > SERIES_DENSE_MAX_AGENTS:
        return np.array([min_agent_distance(x, r_c) for x in states])
    dist, mask = _pair_distance_series(states, r_c)
    if dist.shape[1] == 0:
        return np.full(len(states), np.inf)
    return np.where(mask, dist, np.inf).min(axis=1)


def min_obstacle_distance_series(states: np.ndarray, obstacles: np.ndarray, r_beta: float) -> np.ndarray:
    """d_o at every sample of a trajectory (T, N, n)."""
    states = np.asarray(states, dtype=float)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if len(obstacles) == 0:
        return np.full(len(states), np.inf)
    q = _positions(states)
    rel = q[:, :, None, :] - obstacles[None, None, :, :2]
    dist = np.linalg.norm(rel, axis=-1) - obstacles[None, None, :, 2]
    return np.where(dist <= r_beta, dist, np.inf).min(axis=(1, 2))


def obstacle_clearance_time(t: np.ndarray, states: np.ndarray, obstacles: np.ndarray, r_beta: float) -> float:
    """t_o: first to last sample time at which any agent is within r_beta of an obstacle boundary."""
    near = np.isfinite(min_obstacle_distance_series(states, obstacles, r_beta))
    if not near.any():
        return 0.0
    k = np.flatnonzero(near)
    t = np.asarray(t, dtype=float)
    return float(t[k[-1]] - t[k[0]])


SAFETY_RADIUS = 1.0
"""Centre distance [m] below which two robots count as colliding (:func:`collision_counts`); the default of
``RewardConfig.collision_radius``, with which the env counts them online."""


def collision_counts(t: np.ndarray, states: np.ndarray, obstacles: np.ndarray, safety_radius: float = SAFETY_RADIUS,
                     transient_skip: float = 5.0) -> dict[str, int]:
    """Samples of a trajectory (T, N, n) at times t with a collision.

    ``collisions``: samples at which two robot centres are closer than ``safety_radius``, either after the first
    ``transient_skip`` seconds or, before, closer than that pair started (random starts may place two robots
    closer than the radius: only their getting closer still counts); ``obstacle_entries``: samples with a robot
    centre inside an obstacle (|q_i - y_k| < R_k, the beta-agent distance of eq. 21 negative).
    """
    t, states = np.asarray(t, dtype=float), np.asarray(states, dtype=float)
    q = _positions(states)
    after = t >= t[0] + transient_skip
    collisions = 0
    if states.shape[1] <= SERIES_DENSE_MAX_AGENTS:
        dist, _ = _pair_distance_series(states, safety_radius)
        close = (dist < safety_radius) & (after[:, None] | (dist < dist[:1]))
        collisions = int(close.any(axis=1).sum())
    else:
        for k in range(len(q)):
            i, j, dist = neighbour_pairs(q[k], safety_radius, return_distance=True)
            start = np.linalg.norm(q[0, j] - q[0, i], axis=-1)
            collisions += bool(np.any(after[k] | (dist < start)))  # after[k] counts only with a close pair
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    entries = 0
    if len(obstacles):
        centre = np.linalg.norm(q[:, :, None, :] - obstacles[None, None, :, :2], axis=-1)
        entries = int((centre < obstacles[:, 2]).any(axis=(1, 2)).sum())
    return {"collisions": collisions, "obstacle_entries": entries}


def rms_input(actions: np.ndarray) -> float:
    """Sum over agents of each agent's RMS input, sum_i sqrt(mean_k |u_ik|^2), actions (T, N, m)."""
    actions = np.asarray(actions, dtype=float)
    if actions.size == 0:
        return 0.0
    return float(np.sqrt(np.mean(np.sum(actions**2, axis=-1), axis=0)).sum())


@dataclass(frozen=True)
class EpisodeSummary:
    """Table 1's columns plus J_q_final and the RMS input (Sec. 4.2)."""

    d_a_final: float
    """d_a at the last sample."""
    min_d_a: float
    """min over time of d_a, skipping samples before ``transient_skip`` seconds (inf when none is left)."""
    min_d_o: float
    """min over time of d_o (inf when no obstacle was ever within r_beta)."""
    t_o: float
    """obstacle clearance time [s]."""
    rms_input: float
    """sum over agents of each agent's RMS of [F, tau]."""
    J_q_final: float
    """J_q (eq. 31) at the last sample."""
    transient_skip: float
    """seconds of initial transient left out of ``min_d_a``."""
    collisions: int = 0
    """samples with two robot centres closer than the safety radius (:func:`collision_counts`' rule)."""
    obstacle_entries: int = 0
    """samples with a robot centre inside an obstacle (a negative beta-agent distance, eq. 21)."""

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


SAFETY_FIELDS = ("collisions", "obstacle_entries")
"""The counts of an :class:`EpisodeSummary` (:func:`collision_counts`' rule, kept online by the env)."""
SUMMARY_FIELDS = tuple(f.name for f in fields(EpisodeSummary) if f.name not in ("transient_skip", *SAFETY_FIELDS))
"""The metrics of an :class:`EpisodeSummary` (d_a_final, min_d_a, min_d_o, t_o, rms_input, J_q_final): the one list
the env's ``summary_*`` infos, the training logs and the tables take their keys from."""


def episode_summary(t: np.ndarray, states: np.ndarray, actions: np.ndarray, *, d: float, r_c: float,
                    obstacles: np.ndarray, r_beta: float, transient_skip: float = 5.0,
                    safety_radius: float = SAFETY_RADIUS) -> EpisodeSummary:
    """Summarise a trajectory: states (T, N, n) at times t (T,), actions (T', N, m); the collision counts at
    ``safety_radius`` (:func:`collision_counts`)."""
    t = np.asarray(t, dtype=float)
    states = np.asarray(states, dtype=float)
    if states.ndim != 3 or len(t) != len(states):
        raise ValueError(f"states must be (T, N, n) with T = len(t); got {states.shape} and {t.shape}")
    d_a = min_agent_distance_series(states, r_c)
    after = t >= t[0] + transient_skip
    d_o = min_obstacle_distance_series(states, obstacles, r_beta)
    return EpisodeSummary(
        d_a_final=float(d_a[-1]),
        min_d_a=float(d_a[after].min()) if after.any() else float("inf"),  # min over no sample, as d_a, d_o
        min_d_o=float(d_o.min()),
        t_o=obstacle_clearance_time(t, states, obstacles, r_beta),
        rms_input=rms_input(actions),
        J_q_final=lattice_irregularity(states[-1], d, r_c),
        transient_skip=float(transient_skip),
        **collision_counts(t, states, obstacles, safety_radius, transient_skip),
    )


class RunningSummary:
    """The :class:`EpisodeSummary` of B episodes (one per swarm of N robots) kept sample by sample.

    Needs no stored trajectory: d_a and d_o of each new sample (:meth:`add_sample`) update the running
    min_d_a (samples at t >= ``transient_skip`` only, t_0 = 0), min_d_o, the first and last step with an
    obstacle within r_beta (t_o) and the collision counts (:func:`collision_counts`' rule at
    ``safety_radius``); each step's applied inputs (:meth:`add_inputs`) update the sums of |u|^2 behind
    the RMS input. The values of :func:`episode_summary` and :func:`collision_counts` of the whole
    trajectory (the RMS input to rounding: it sums step by step, ``np.mean`` pairwise). A single swarm
    (B = 1) takes a scalar path through :meth:`add_sample` and :meth:`summary_values`, with the same values.
    """

    def __init__(self, n_swarms: int, n_agents: int, dt: float, transient_skip: float, r_beta: float,
                 safety_radius: float = SAFETY_RADIUS) -> None:
        self.n_swarms, self.n_agents = int(n_swarms), int(n_agents)
        self.dt, self.transient_skip, self.r_beta = float(dt), float(transient_skip), float(r_beta)
        self.safety_radius = float(safety_radius)
        B = self.n_swarms
        self.d_a = np.full(B, np.inf)
        """d_a of each swarm's last sample."""
        self.d_o = np.full(B, np.inf)
        """d_o of each swarm's last sample."""
        self.min_d_a = np.full(B, np.inf)
        self.min_d_o = np.full(B, np.inf)
        self.first_near = np.full(B, -1, dtype=np.int64)
        self.last_near = np.full(B, -1, dtype=np.int64)
        self.u_sq_sum = np.zeros(B * self.n_agents)
        self.collisions = np.zeros(B, dtype=np.int64)
        self.obstacle_entries = np.zeros(B, dtype=np.int64)
        self._swarm_index = np.arange(B)
        self.close_at_start: list[dict[tuple[int, int], float]] = [{} for _ in range(B)]
        """Each swarm's pairs (i, j) closer than the safety radius at its first sample, and their distance."""

    def reset(self, swarms: np.ndarray | slice = slice(None)) -> None:
        """Start new episodes for ``swarms`` (their first sample follows with :meth:`add_sample`)."""
        swarms = np.arange(self.n_swarms)[swarms] if isinstance(swarms, slice) else np.asarray(swarms)
        self.u_sq_sum.reshape(self.n_swarms, self.n_agents)[swarms] = 0.0
        for arr in (self.min_d_a, self.min_d_o):
            arr[swarms] = np.inf
        self.first_near[swarms] = -1
        self.last_near[swarms] = -1
        self.collisions[swarms] = 0
        self.obstacle_entries[swarms] = 0
        for b in swarms.tolist():
            self.close_at_start[b] = {}

    def add_sample(self, swarms: np.ndarray | slice, steps: np.ndarray, d_a: np.ndarray, beta_dist: np.ndarray,
                   pairs: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """The sample at step ``steps`` of ``swarms``: their d_a (one each), the beta-agent distances
        ``beta_dist`` (rows of the swarms' robots, one column per obstacle), which give d_o (eq. 21), and the
        edges ``pairs`` = (i, j, |q_ij|) of their proximity graph (rows counted from the first swarm's first)."""
        if self.n_swarms == 1:  # the same updates with Python scalars, a few microseconds less per step
            step, d_a_now = int(steps[0]), float(d_a[0])
            d_o = _kernels.smallest(beta_dist)  # inf without an obstacle
            if d_o < 0.0:  # a centre inside an obstacle (eq. 21)
                self.obstacle_entries[0] += 1
            if d_o > self.r_beta:
                d_o = math.inf
            self.d_a[0] = d_a_now
            self.d_o[0] = d_o
            after = step * self.dt >= self.transient_skip
            if after and d_a_now < self.min_d_a[0]:
                self.min_d_a[0] = d_a_now
            if d_o < self.min_d_o[0]:
                self.min_d_o[0] = d_o
            if d_o < math.inf:
                if self.first_near[0] < 0:
                    self.first_near[0] = step
                self.last_near[0] = step
            if d_a_now < self.safety_radius:
                self.collisions[0] += self._collided(0, step, after, pairs, 0)
            return
        index = self._swarm_index[swarms] if isinstance(swarms, slice) else np.asarray(swarms)
        in_transient = _kernels.record_samples(index, steps, d_a, beta_dist, self.r_beta, self.dt,
                                               self.transient_skip, self.safety_radius, self.d_a, self.d_o,
                                               self.min_d_a, self.min_d_o, self.first_near, self.last_near,
                                               self.obstacle_entries, self.collisions)
        for k in np.flatnonzero(in_transient).tolist():  # closer than the radius in the transient: pair by pair
            b = int(index[k])
            self.collisions[b] += self._collided(b, int(steps[k]), False, pairs, k * self.n_agents)

    def _collided(self, b: int, step: int, after: bool, pairs: tuple, first_row: int) -> bool:
        """Whether swarm ``b``'s sample (its d_a below the safety radius) counts as a collision: after the
        transient, yes; before, only if a pair is closer than it started (:func:`collision_counts`). The first
        sample in the transient records the pairs closer than the radius and their distances."""
        if after:  # (no later sample is in the transient either: the start's pairs are never needed)
            return True
        pair_i, pair_j, pair_dist = pairs
        N, radius = self.n_agents, self.safety_radius
        rows = slice(*np.searchsorted(pair_i, (first_row, first_row + N)))  # the edges of this swarm (sorted by i)
        close = np.flatnonzero(pair_dist[rows] < radius)
        i = (pair_i[rows][close] - first_row).tolist()
        j = (pair_j[rows][close] - first_row).tolist()
        dist = pair_dist[rows][close].tolist()
        if step == 0:
            self.close_at_start[b] = dict(zip(zip(i, j, strict=True), dist, strict=True))
        if after:
            return True
        start = self.close_at_start[b]
        return any(d < start.get(edge, math.inf) for edge, d in zip(zip(i, j, strict=True), dist, strict=True))

    def summary_values(self, swarms: np.ndarray, steps: np.ndarray, j_q: np.ndarray) -> list[tuple]:
        """For ``swarms`` after ``steps`` steps each with their current J_q (eq. 31): the values of
        :data:`SUMMARY_FIELDS` (d_a_final, min_d_a, min_d_o, t_o, rms_input, J_q_final) of each, as floats."""
        if self.n_swarms == 1:
            step = steps.item()
            rms = float(np.add.reduce(np.sqrt(self.u_sq_sum / step))) if step > 0 else 0.0
            first = self.first_near.item()
            t_o = self.last_near.item() * self.dt - first * self.dt if first >= 0 else 0.0
            return [(self.d_a.item(), self.min_d_a.item(), self.min_d_o.item(), t_o, rms, float(j_q[0]))]
        N = self.n_agents
        per_row = np.sqrt(self.u_sq_sum.reshape(self.n_swarms, N)[swarms] / np.maximum(steps, 1)[:, None])
        rms = np.where(steps > 0, per_row.sum(axis=1), 0.0)
        near = self.first_near[swarms] >= 0
        t_o = np.where(near, self.last_near[swarms] * self.dt - self.first_near[swarms] * self.dt, 0.0)
        return [(float(self.d_a[b]), float(self.min_d_a[b]), float(self.min_d_o[b]), float(t_o[k]), float(rms[k]),
                 float(j_q[k])) for k, b in enumerate(np.asarray(swarms).tolist())]

    def add_inputs(self, u: np.ndarray) -> None:
        """One step's applied inputs (B * N, m) of every swarm."""
        np.add(self.u_sq_sum, np.add.reduce(u * u, axis=1), out=self.u_sq_sum)  # += (u * u).sum(axis=1)

    def summaries(self, swarms: np.ndarray, steps: np.ndarray, j_q: np.ndarray) -> list[EpisodeSummary]:
        """The summaries of ``swarms`` after ``steps`` steps each, with their current J_q (eq. 31)."""
        values = self.summary_values(swarms, steps, j_q)
        return [EpisodeSummary(*row, transient_skip=self.transient_skip, collisions=int(self.collisions[b]),
                               obstacle_entries=int(self.obstacle_entries[b]))
                for row, b in zip(values, np.asarray(swarms).tolist(), strict=True)]
