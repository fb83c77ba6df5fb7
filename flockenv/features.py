"""Per-step swarm features: what :class:`~flockenv.env.FlockingEnv` and
:class:`~flockenv.vector.BatchedFlockingEnv` build a step's observations, rewards and infos from.

All functions work on M = B * N robots (B swarms of N robots stacked row by row; B = 1 for
``FlockingEnv``), with neighbours given by *global* row indices:

* :func:`swarm_geometry` -- a :class:`Geometry`: the proximity graph E(q) and the K nearest
  neighbours (Sec. 2.2; :func:`dense_neighbours` for small swarms, :func:`grid_neighbours` for
  large ones, :func:`kdtree_neighbours` as the reference), beta-agents (eqs. 21-22), the
  look-ahead reference (eq. 17), the heading;
* :func:`flat_observations` -- the flat egocentric observation (``FlockingEnv``'s table);
* :func:`reward_terms` -- every term of :class:`~flockenv.rewards.RewardConfig`.

Both envs call these functions, so their observations and rewards agree bit for bit. The loops
over robots are compiled (:mod:`flockenv.kernels`): O(M K) plus the neighbour search, O(B N^2)
dense, O(M) with the grid of cells, O(N log N) per swarm with a kd-tree (scipy).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from flockenv import kernels, metrics
from flockenv.dynamics import Dynamics
from flockenv.geometry import neighbour_pairs
from flockenv.rewards import INPUT_WEIGHTS, TERM_NAMES, RewardConfig
from flockenv.scenarios import Scenario

NEIGHBOUR_FEATURES = 6
"""Per neighbour in the flat observation: relative position (2), relative velocity (2), (|q_ij| - d)/d, mask."""
OBSTACLE_FEATURES = 4
"""Per beta-agent in the flat observation: relative position (2), (|q_io| - d_beta)/d_beta, mask."""
TARGET_FEATURES = 4
"""Target part of the flat observation: look-ahead vector (eq. 17) (2), distance / 100 [m], mask."""

DENSE_MAX_AGENTS = 32
"""``neighbour_search="auto"`` compares all pairs of a swarm up to this size and uses a grid of cells above."""
GRID_MAX_CELLS_PER_ROBOT = 16
"""The grid search falls back to kd-trees when the swarms are spread over more cells than this per robot."""
NEIGHBOUR_SEARCHES = ("dense", "grid", "kdtree")
_NO_TARGET = np.zeros(2)  # what the kernels get for "no target" (they ignore it)
PADDED_SORT_MAX_ELEMENTS = 1 << 22
""":func:`nearest_from_pairs` sorts a padded (n, max degree) matrix up to this size, else all edges at once."""


@functools.lru_cache(maxsize=64)
def _row_starts(m: int, width: int) -> np.ndarray:
    """``arange(m)[:, None] * width`` (read-only, cached): flat index of each row's first entry."""
    col = np.arange(m)[:, None] * width
    col.flags.writeable = False
    return col


# ------------------------------------------------------------------ neighbours


@dataclass
class Neighbours:
    """Proximity graph and nearest neighbours of M = B * N robots, with global row indices.

    ``pair_i``, ``pair_j``: every edge of E(q) (centre distance < r_c, Sec. 2.2) in both
    directions, sorted by (i, j) -- the order of :func:`~flockenv.geometry.neighbour_pairs`;
    ``pair_dist``: their centre distances ``|q_j - q_i|``; ``nb_idx`` (M, K): the K nearest
    neighbours within r_c, nearest first (ties by index), -1 pads; ``nb_dist`` (M, K): their
    distances, inf pads; ``swarm_min`` (B,): each swarm's smallest edge distance, i.e. d_a
    (inf without an edge); ``degree`` (M,): each robot's number of neighbours |N_i|.
    """

    pair_i: np.ndarray
    pair_j: np.ndarray
    pair_dist: np.ndarray
    nb_idx: np.ndarray
    nb_dist: np.ndarray
    swarm_min: np.ndarray
    degree: np.ndarray


def dense_neighbours(q: np.ndarray, r_c: float, k: int) -> Neighbours:
    """:class:`Neighbours` of swarms ``q`` (B, N, 2), every pair of a swarm compared (compiled, O(B N^2)).

    Same edges, distances and neighbour order as the kd-tree functions of :mod:`flockenv.geometry`
    (a distance is ``sqrt(dx^2 + dy^2)``, bit for bit what ``np.linalg.norm`` gives).
    """
    q = np.asarray(q, dtype=float)
    B, N, _ = q.shape
    return Neighbours(*kernels.dense_graph(q.reshape(B * N, 2), N, float(r_c), int(k)))


def grid_neighbours(q: np.ndarray, r_c: float, k: int) -> Neighbours:
    """:class:`Neighbours` of swarms ``q`` (B, N, 2) from a grid of cells of side r_c (compiled, O(B N)).

    The same values as :func:`dense_neighbours`, bit for bit. Swarms spread over more than
    :data:`GRID_MAX_CELLS_PER_ROBOT` cells per robot (the grid's memory) go to :func:`kdtree_neighbours`.
    """
    q = np.asarray(q, dtype=float)
    B, N, _ = q.shape
    flat = q.reshape(B * N, 2)
    cells = np.floor(flat.max(axis=0) / r_c) - np.floor(flat.min(axis=0) / r_c) + 1.0
    if not B * cells[0] * cells[1] <= max(GRID_MAX_CELLS_PER_ROBOT * B * N, 1 << 16):
        return kdtree_neighbours(q, r_c, k)
    return Neighbours(*kernels.grid_graph(flat, N, float(r_c), int(k)))


def kdtree_neighbours(q: np.ndarray, r_c: float, k: int) -> Neighbours:
    """:class:`Neighbours` of swarms ``q`` (B, N, 2) from a kd-tree per swarm: O(N log N) each.

    The edges are :func:`~flockenv.geometry.neighbour_pairs`' (what ``FlockingEnv`` uses); the K nearest
    neighbours are taken from those edges (:func:`nearest_from_pairs`), which saves the second tree and
    the k-NN query of :func:`~flockenv.geometry.nearest_neighbours` and gives the same lists.
    """
    q = np.asarray(q, dtype=float)
    B, N, _ = q.shape
    parts = []
    for b in range(B):
        i, j, dist = neighbour_pairs(q[b], r_c, return_distance=True)
        nb_idx, nb_dist = nearest_from_pairs(N, i, j, dist, k)
        parts.append(Neighbours(i, j, dist, nb_idx, nb_dist, np.array([metrics.min_distance(dist)]),
                                np.bincount(i, minlength=N)))
    return _concat_neighbours(parts, [b * N for b in range(B)])


def nearest_from_pairs(n: int, i: np.ndarray, j: np.ndarray, dist: np.ndarray, k: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest neighbours (n, k) of each agent, nearest first, from all edges (i, j) with distances ``dist``.

    The edges must be sorted by (i, j), as :func:`~flockenv.geometry.neighbour_pairs` gives them. Same result
    as :func:`~flockenv.geometry.nearest_neighbours` for those edges (equal distances are ordered by j); -1 and
    inf pad.
    """
    idx = np.full((n, k), -1, dtype=np.int64)
    nd = np.full((n, k), np.inf)
    if k == 0 or len(i) == 0:
        return idx, nd
    count = np.bincount(i, minlength=n)
    rank = np.arange(len(i)) - (np.cumsum(count) - count)[i]  # position within the agent's (j-sorted) group
    width = int(count.max())
    if n * width <= PADDED_SORT_MAX_ELEMENTS:  # sort each agent's row of a padded (n, max degree) matrix
        flat = i * width + rank
        padded = np.full(n * width, np.inf)
        padded[flat] = dist
        cols = np.full(n * width, -1, dtype=np.int64)
        cols[flat] = j
        kk = min(k, width)
        order = padded.reshape(n, width).argsort(axis=1, kind="stable")[:, :kk] + _row_starts(n, width)
        idx[:, :kk] = cols.take(order)
        nd[:, :kk] = padded.take(order)
        return idx, nd
    order = np.lexsort((dist, i))  # stable: equal distances stay in j order
    # i is sorted, so the groups keep their places: sorted position p is rank[p] within the group of i[p]
    keep = rank < k
    sel = order[keep]
    rows, ranks = i[keep], rank[keep]
    idx[rows, ranks] = j[sel]
    nd[rows, ranks] = dist[sel]
    return idx, nd


def _concat_neighbours(parts: list[Neighbours], offsets: list[int]) -> Neighbours:
    if len(parts) == 1 and offsets[0] == 0:
        return parts[0]
    pairs = list(zip(parts, offsets, strict=True))
    return Neighbours(
        pair_i=np.concatenate([p.pair_i + o for p, o in pairs]),
        pair_j=np.concatenate([p.pair_j + o for p, o in pairs]),
        pair_dist=np.concatenate([p.pair_dist for p in parts]),
        nb_idx=np.concatenate([np.where(p.nb_idx >= 0, p.nb_idx + o, -1) for p, o in pairs]),
        nb_dist=np.concatenate([p.nb_dist for p in parts]),
        swarm_min=np.concatenate([p.swarm_min for p in parts]),
        degree=np.concatenate([p.degree for p in parts]),
    )


def nearest_beta(beta_dist: np.ndarray, k: int, r_beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (M, k) of the k nearest obstacles by beta-agent distance and a mask of the detected ones (eq. 21).

    ``beta_dist`` (M, K) are the centre-to-boundary distances of :func:`~flockenv.geometry.beta_agents`;
    an obstacle is detected when its distance is <= r_beta. Missing entries are index 0, mask False.
    """
    return kernels.nearest_beta_rows(np.asarray(beta_dist, dtype=float), int(k), float(r_beta))


# ------------------------------------------------------------------ geometry of a step


@dataclass
class Geometry:
    """Everything a step's observations, rewards and infos need, computed once from the states.

    For M robots: ``q`` (M, 2) positions, ``velocity`` (M, 2) world-frame velocities, ``cos``
    and ``sin`` (M,) of the heading (rotation into the body frame), ``nbrs`` the proximity graph
    and nearest neighbours, ``beta_points`` (M, K_all, 2) and ``beta_dist`` (M, K_all) the
    beta-agents on every obstacle and their distances |q_io| (eqs. 21-22), ``look`` (M, 2) the
    look-ahead reference q^r (eq. 17) and ``target_dist`` (M,) |q_gamma - q| (None and zeros
    without a target).
    """

    q: np.ndarray
    velocity: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    nbrs: Neighbours
    beta_points: np.ndarray
    beta_dist: np.ndarray
    look: np.ndarray | None
    target_dist: np.ndarray


def swarm_geometry(model: Dynamics, x: np.ndarray, n_agents: int, r_c: float, max_neighbours: int,
                   obstacles: np.ndarray, target: np.ndarray | None, d_l: float, search: str) -> Geometry:
    """The :class:`Geometry` of the robots ``x`` (B * N, n) of B whole swarms of ``n_agents`` robots.

    ``search``: the neighbour search, ``"dense"`` (:func:`dense_neighbours`), ``"grid"``
    (:func:`grid_neighbours`) or ``"kdtree"`` (:func:`kdtree_neighbours`), all with the same result
    (:func:`choose_neighbour_search` picks one); ``obstacles`` (K, 3) rows (x, y, r); ``target`` (2,) or None.
    """
    q = model.position(x)
    qs = q.reshape(-1, n_agents, 2)
    nbrs = _SEARCHES[search](qs, r_c, max_neighbours)
    with_target = target is not None
    beta_points, beta_dist, look, target_dist = kernels.beta_and_target(  # eqs. 21-22, 17
        q, obstacles, target if with_target else _NO_TARGET, with_target, float(d_l))
    heading = model.heading(x)
    return Geometry(q=q, velocity=model.velocity(x), cos=np.cos(heading), sin=np.sin(heading), nbrs=nbrs,
                    beta_points=beta_points, beta_dist=beta_dist, look=look if with_target else None,
                    target_dist=target_dist)


_SEARCHES = {"dense": dense_neighbours, "grid": grid_neighbours, "kdtree": kdtree_neighbours}


def choose_neighbour_search(n_agents: int, choice: str = "auto") -> str:
    """The neighbour search for swarms of ``n_agents``: ``choice`` itself, or for ``"auto"`` all pairs up to
    :data:`DENSE_MAX_AGENTS` robots and the grid above (both measured the faster there, experiments/benchmark)."""
    if choice == "auto":
        return "dense" if n_agents <= DENSE_MAX_AGENTS else "grid"
    if choice not in NEIGHBOUR_SEARCHES:
        raise ValueError(f"neighbour_search must be 'auto' or one of {NEIGHBOUR_SEARCHES}, got {choice!r}")
    return choice


# ------------------------------------------------------------------ observations


def observation_size(max_neighbours: int, max_obstacles: int) -> int:
    """Length of the flat observation: own state (2), K neighbours, K_o beta-agents, target."""
    return 2 + NEIGHBOUR_FEATURES * max_neighbours + OBSTACLE_FEATURES * max_obstacles + TARGET_FEATURES


def flat_observations(model: Dynamics, x: np.ndarray, geo: Geometry, scenario: Scenario,
                      max_obstacles: int) -> np.ndarray:
    """The flat egocentric observation (M, 2 + 6K + 4K_o + 4) float32 of every robot (``FlockingEnv``'s table).

    :param x: states (M, n) of M robots (one or several swarms stacked).
    :param geo: their :class:`Geometry` (K = ``geo.nbrs.nb_idx.shape[1]`` neighbours).
    :param max_obstacles: K_o, the number of nearest detected beta-agents observed.
    """
    sc = scenario
    look = geo.look if geo.look is not None else geo.q
    return kernels.flat_observations(geo.q, geo.velocity, geo.cos, geo.sin, model.body_features(x),
                                     geo.nbrs.nb_idx, geo.nbrs.nb_dist, geo.beta_points, geo.beta_dist, look,
                                     geo.target_dist, geo.look is not None, float(sc.d), float(sc.d_beta),
                                     float(sc.r_beta), int(max_obstacles))


# ------------------------------------------------------------------ rewards


def reward_terms(model: Dynamics, x: np.ndarray, u: np.ndarray, geo: Geometry, target_dist_prev: np.ndarray,
                 scenario: Scenario, weights: RewardConfig, sigma_d: float, sigma_d_beta: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Every reward term of :class:`~flockenv.rewards.RewardConfig` as a table (T, M) and the collision count (M,).

    Row t of the table is term :data:`~flockenv.rewards.TERM_NAMES` [t] of every robot (0 when its weight
    is 0); the reward is the table's column sum. ``u`` (M, m) are the applied (saturated) inputs, ``geo``
    the :class:`Geometry` after the step, ``target_dist_prev`` the distances to the target before it,
    ``sigma_d = sigma_eps(d)`` and ``sigma_d_beta = sigma_eps(d_beta)`` (eq. 8).
    """
    sc, nbrs = scenario, geo.nbrs
    look = geo.look if geo.look is not None else geo.q
    return kernels.reward_table(nbrs.pair_i, nbrs.pair_j, nbrs.pair_dist, nbrs.degree, model.body_features(x),
                                np.asarray(u, dtype=float), geo.q, look, geo.look is not None, geo.target_dist,
                                np.asarray(target_dist_prev, dtype=float), geo.beta_dist, float(sc.epsilon),
                                float(sigma_d), float(sigma_d_beta), float(sc.r_beta), _weights(weights),
                                float(weights.collision_radius), INPUT_WEIGHTS)


@functools.lru_cache(maxsize=16)
def _weights(config: RewardConfig) -> np.ndarray:
    """The weights of ``config`` in :data:`~flockenv.rewards.TERM_NAMES` order (read-only, cached)."""
    w = np.array([getattr(config, name) for name in TERM_NAMES], dtype=float)
    w.flags.writeable = False
    return w
