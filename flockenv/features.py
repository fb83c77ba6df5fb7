"""Per-step swarm features: what :class:`~flockenv.env.FlockingEnv` and
:class:`~flockenv.vector.BatchedFlockingEnv` build a step's observations, rewards and infos from.

All functions work on M = B * N robots (B swarms of N robots stacked row by row; B = 1 for
``FlockingEnv``), with neighbours given by *global* row indices:

* :func:`swarm_geometry` -- a :class:`Geometry`: the proximity graph E(q) and the K nearest
  neighbours (Sec. 2.2; :func:`dense_neighbours` for small swarms, :func:`kdtree_neighbours`
  for large ones), beta-agents (eqs. 21-22), the look-ahead reference (eq. 17), the heading;
* :func:`flat_observations` -- the flat egocentric observation (``FlockingEnv``'s table);
* :func:`reward_terms` -- every term of :class:`~flockenv.rewards.RewardConfig`.

Both envs call these functions, so their observations and rewards agree bit for bit. The step
is vectorised over robots and swarms (no Python loop over robots): O(M K) plus the neighbour
search, O(B N^2) dense or O(N log N) per swarm with a kd-tree. At small N a step is a few
dozen numpy calls, so each function here is written to make few of them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from flockenv import metrics
from flockenv.dynamics import Dynamics
from flockenv.geometry import beta_agents, lookahead_reference, neighbour_pairs
from flockenv.rewards import INPUT_WEIGHTS, TERM_NAMES, RewardConfig
from flockenv.scenarios import Scenario

NEIGHBOUR_FEATURES = 6
"""Per neighbour in the flat observation: relative position (2), relative velocity (2), (|q_ij| - d)/d, mask."""
OBSTACLE_FEATURES = 4
"""Per beta-agent in the flat observation: relative position (2), (|q_io| - d_beta)/d_beta, mask."""
TARGET_FEATURES = 4
"""Target part of the flat observation: look-ahead vector (eq. 17) (2), distance / 100 [m], mask."""

DENSE_MAX_AGENTS = 64
"""``neighbour_search="auto"`` uses dense pairwise distances up to this swarm size, kd-trees above."""
DENSE_CHUNK_ELEMENTS = 1 << 21
"""Dense distances are computed for blocks of swarms of at most this many (B * N * N) entries (memory cap)."""
PADDED_SORT_MAX_ELEMENTS = 1 << 22
""":func:`nearest_from_pairs` sorts a padded (n, max degree) matrix up to this size, else all edges at once."""


# Gathers use take() on flat indices: with numpy 2.x it is several times faster than fancy indexing
# (x[idx] with an (M, K) index, x[rows, cols]) and gives the same values. Array methods and ufunc reductions
# (a.take, np.add.reduce) are called rather than the np.take / np.sum wrappers: at small N a step is a few
# hundred microseconds, and each wrapper adds about half a microsecond.


@functools.lru_cache(maxsize=64)
def _row_starts(m: int, width: int) -> np.ndarray:
    """``arange(m)[:, None] * width`` (read-only, cached): flat index of each row's first entry."""
    col = np.arange(m)[:, None] * width
    col.flags.writeable = False
    return col


@functools.lru_cache(maxsize=64)
def _offsets(n_swarms: int, n_agents: int) -> np.ndarray:
    """``b * N`` of every row (M, 1) (read-only, cached): local -> global robot index."""
    off = np.repeat(np.arange(n_swarms) * n_agents, n_agents)[:, None]
    off.flags.writeable = False
    return off


@functools.lru_cache(maxsize=64)
def _own_rows(m: int, k: int) -> np.ndarray:
    """``arange(m)`` repeated in k columns (m, k) (read-only, cached): each row's own index."""
    own = np.repeat(np.arange(m)[:, None], k, axis=1)
    own.flags.writeable = False
    return own


@functools.lru_cache(maxsize=64)
def _zeros(n: int) -> np.ndarray:
    """A read-only zero vector (n,) for switched-off reward terms (shared, never written)."""
    z = np.zeros(n)
    z.flags.writeable = False
    return z


# ------------------------------------------------------------------ neighbours


@dataclass
class Neighbours:
    """Proximity graph and nearest neighbours of M = B * N robots, with global row indices.

    ``pair_i``, ``pair_j``: every edge of E(q) (centre distance < r_c, Sec. 2.2) in both
    directions, sorted by (i, j) -- the order of :func:`~flockenv.geometry.neighbour_pairs`;
    ``pair_dist``: their centre distances ``|q_j - q_i|``; ``nb_idx`` (M, K): the K nearest
    neighbours within r_c, nearest first (ties by index), -1 pads; ``nb_dist`` (M, K): their
    distances, inf pads; ``swarm_min`` (B,): each swarm's smallest edge distance, i.e. d_a
    (inf without an edge).
    """

    pair_i: np.ndarray
    pair_j: np.ndarray
    pair_dist: np.ndarray
    nb_idx: np.ndarray
    nb_dist: np.ndarray
    swarm_min: np.ndarray


def dense_neighbours(q: np.ndarray, r_c: float, k: int) -> Neighbours:
    """:class:`Neighbours` of swarms ``q`` (B, N, 2) from dense pairwise distances (B, N, N).

    Same edges, distances and neighbour order as the kd-tree functions of :mod:`flockenv.geometry`
    (a distance is ``sqrt(dx^2 + dy^2)``, bit for bit what ``np.linalg.norm`` gives).
    Costs O(B N^2); blocks of swarms cap the memory at :data:`DENSE_CHUNK_ELEMENTS` entries.
    """
    q = np.asarray(q, dtype=float)
    B, N, _ = q.shape
    chunk = max(1, DENSE_CHUNK_ELEMENTS // (N * N))
    if B > chunk:
        starts = range(0, B, chunk)
        return _concat_neighbours([dense_neighbours(q[s:s + chunk], r_c, k) for s in starts], [s * N for s in starts])
    M = B * N
    qx, qy = q[..., 0], q[..., 1]
    dx = qx[:, None, :] - qx[:, :, None]  # [b, i, j] = q_j - q_i
    dy = qy[:, None, :] - qy[:, :, None]
    dx *= dx
    dy *= dy
    dx += dy
    dist = np.sqrt(dx, out=dx)
    dist.reshape(B, N * N)[:, ::N + 1] = np.inf  # no self-edges
    rows = dist.reshape(M, N)
    flat = (rows < r_c).ravel().nonzero()[0]  # row-major: sorted by (b, i, j)
    pair_i, local_j = np.divmod(flat, N)  # pair_i = b * N + i
    pair_j = local_j if B == 1 else local_j + (pair_i - pair_i % N)
    pair_dist = rows.take(flat)
    if k == 0 or N < 2:
        smin = rows.min(axis=1).reshape(B, N).min(axis=1) if N >= 2 else np.full(B, np.inf)
        return Neighbours(pair_i, pair_j, pair_dist, np.full((M, k), -1, dtype=np.int64), np.full((M, k), np.inf),
                          np.where(smin < r_c, smin, np.inf))
    kk = min(k, N)
    order = rows.argsort(axis=1, kind="stable")[:, :kk]
    nb_dist = rows.take(order + _row_starts(M, N))
    valid = nb_dist < r_c
    nb_idx = np.where(valid, order if B == 1 else order + _offsets(B, N), -1)
    nb_dist = np.where(valid, nb_dist, np.inf)
    swarm_min = np.minimum.reduce(nb_dist[:, 0].reshape(B, N), axis=1)  # nearest neighbours (inf: none)
    if kk < k:
        nb_idx = np.pad(nb_idx, ((0, 0), (0, k - kk)), constant_values=-1)
        nb_dist = np.pad(nb_dist, ((0, 0), (0, k - kk)), constant_values=np.inf)
    return Neighbours(pair_i, pair_j, pair_dist, nb_idx, nb_dist, swarm_min)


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
        parts.append(Neighbours(i, j, dist, nb_idx, nb_dist, np.array([metrics.min_distance(dist)])))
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
    )


def nearest_beta(beta_dist: np.ndarray, k: int, r_beta: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (M, k) of the k nearest obstacles by beta-agent distance and a mask of the detected ones (eq. 21).

    ``beta_dist`` (M, K) are the centre-to-boundary distances of :func:`~flockenv.geometry.beta_agents`;
    an obstacle is detected when its distance is <= r_beta. Missing entries are index 0, mask False.
    """
    order, _, mask = _nearest_beta(beta_dist, k, r_beta)
    return order, mask


def _nearest_beta(beta_dist: np.ndarray, k: int, r_beta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`nearest_beta` and the flat indices ``row * K + order`` into (M, K) arrays."""
    n, kb = beta_dist.shape
    if k == 0 or kb == 0:
        zeros = np.zeros((n, k), dtype=np.int64)
        return zeros, zeros, np.zeros((n, k), dtype=bool)
    order = beta_dist.argsort(axis=1, kind="stable")[:, :k]
    flat = order + _row_starts(n, kb)
    mask = beta_dist.take(flat) <= r_beta
    if order.shape[1] < k:
        pad = ((0, 0), (0, k - order.shape[1]))
        order, flat, mask = np.pad(order, pad), np.pad(flat, pad), np.pad(mask, pad)
    return order, flat, mask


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
                   obstacles: np.ndarray, target: np.ndarray | None, d_l: float, dense: bool) -> Geometry:
    """The :class:`Geometry` of the robots ``x`` (B * N, n) of B whole swarms of ``n_agents`` robots.

    ``dense``: neighbours from dense distances (:func:`dense_neighbours`, small N) or from a kd-tree per
    swarm (:func:`kdtree_neighbours`); ``obstacles`` (K, 3) rows (x, y, r); ``target`` (2,) or None.
    """
    q = model.position(x)
    qs = q.reshape(-1, n_agents, 2)
    nbrs = dense_neighbours(qs, r_c, max_neighbours) if dense else kdtree_neighbours(qs, r_c, max_neighbours)
    if len(obstacles):
        beta_points, beta_dist = beta_agents(q, obstacles)  # eqs. (21)-(22)
    else:
        beta_points, beta_dist = np.zeros((len(x), 0, 2)), np.zeros((len(x), 0))
    if target is not None:
        look, target_dist = lookahead_reference(q, target, d_l, return_distance=True)  # eq. (17)
    else:
        look, target_dist = None, _zeros(len(x))
    heading = model.heading(x)
    return Geometry(q=q, velocity=model.velocity(x), cos=np.cos(heading), sin=np.sin(heading), nbrs=nbrs,
                    beta_points=beta_points, beta_dist=beta_dist, look=look, target_dist=target_dist)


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

    Built feature-major, (feature, robot), and transposed once at the end: every numpy call then runs
    over all M robots in its inner loop, which is what makes it fast for large M (row-major arrays with
    a few features per row would make numpy iterate in loops of 2-6 elements).
    """
    sc = scenario
    q = geo.q
    nb_idx, nb_dist = geo.nbrs.nb_idx, geo.nbrs.nb_dist
    m, k, ko = len(x), nb_idx.shape[1], max_obstacles
    with_beta = ko > 0 and geo.beta_dist.shape[1] > 0
    with_target = geo.look is not None
    # every world-frame vector of the observation, as (component, vector, robot): K relative positions,
    # K relative velocities, K_o beta-agents, the look-ahead vector; rotated into the body frame at once
    n_vec = 2 * k + (ko if with_beta else 0) + with_target
    world = np.empty((2, n_vec, m))
    if k:
        nb_mask = nb_idx >= 0
        own = _own_rows(m, k)
        safe = np.where(nb_mask, nb_idx, own).T  # a missing neighbour is the robot itself: relative vectors 0
        qv = np.empty((4, m))  # qx, vx, qy, vy
        qv[0::2] = q.T
        qv[1::2] = geo.velocity.T
        gathered = qv.take(safe, axis=1).reshape(2, 2, k, m)  # (component, q or v, neighbour, robot)
        np.subtract(gathered, qv.reshape(2, 2, 1, m), out=world[:, :2 * k].reshape(2, 2, k, m))
    if with_beta:
        _, ob_flat, ob_mask = _nearest_beta(geo.beta_dist, ko, sc.r_beta)
        points = geo.beta_points.reshape(-1, 2).take(ob_flat.T, axis=0)  # (K_o, M, 2)
        rel = world[:, 2 * k:2 * k + ko]
        np.subtract(points.transpose(2, 0, 1), q.T[:, None, :], out=rel)
        rel *= ob_mask.T  # undetected obstacles are zero
    if with_target:
        np.subtract(geo.look.T, q.T, out=world[:, -1])
    c, s = geo.cos, geo.sin
    body = np.empty_like(world)  # [c s; -s c] w: the body frame is rotated by the heading psi
    np.multiply(world[0], c, out=body[0])
    tmp = world[1] * s
    body[0] += tmp
    np.multiply(world[1], c, out=body[1])
    np.multiply(world[0], s, out=tmp)
    body[1] -= tmp
    out = np.empty((observation_size(k, ko), m), dtype=np.float32)  # transposed; float64 values rounded
    out[0:2] = model.body_features(x).T
    end = 2 + NEIGHBOUR_FEATURES * k
    if k:
        nb = out[2:end].reshape(k, NEIGHBOUR_FEATURES, m)
        nb[:, 0] = body[0, :k]  # relative position, body frame
        nb[:, 1] = body[1, :k]
        nb[:, 2] = body[0, k:2 * k]  # relative velocity, body frame
        nb[:, 3] = body[1, k:2 * k]
        dist_t = nb_dist.T
        nb[:, 4] = np.where(nb_mask.T, (dist_t - sc.d) / sc.d, 0.0)
        nb[:, 5] = nb_mask.T
    if ko:
        ob = out[end:end + OBSTACLE_FEATURES * ko].reshape(ko, OBSTACLE_FEATURES, m)
        if with_beta:
            ob[:, 0] = body[0, 2 * k:2 * k + ko]
            ob[:, 1] = body[1, 2 * k:2 * k + ko]
            mask_t = ob_mask.T
            ob[:, 2] = (geo.beta_dist.take(ob_flat.T) - sc.d_beta) / max(sc.d_beta, 1e-9) * mask_t
            ob[:, 3] = mask_t
        else:
            ob[...] = 0.0
    tg = out[out.shape[0] - TARGET_FEATURES:]
    if with_target:
        tg[0] = body[0, -1]
        tg[1] = body[1, -1]
        tg[2] = geo.target_dist / 100.0
        tg[3] = 1.0
    else:
        tg[...] = 0.0
    return np.ascontiguousarray(out.T)


# ------------------------------------------------------------------ rewards


def reward_terms(model: Dynamics, x: np.ndarray, u: np.ndarray, geo: Geometry, target_dist_prev: np.ndarray,
                 scenario: Scenario, weights: RewardConfig, sigma_d: float, sigma_d_beta: float
                 ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Every reward term (M,) of :class:`~flockenv.rewards.RewardConfig` and the collision count (M,).

    ``u`` (M, m) are the applied (saturated) inputs, ``geo`` the :class:`Geometry` after the step,
    ``target_dist_prev`` the distances to the target before it, ``sigma_d = sigma_eps(d)`` and
    ``sigma_d_beta = sigma_eps(d_beta)`` (eq. 8). The reward is ``sum(terms.values())``, in
    :data:`~flockenv.rewards.TERM_NAMES` order; switched-off terms (weight 0) are a shared zero vector.
    """
    sc, w = scenario, weights
    n = len(x)
    nbrs = geo.nbrs
    i, j, dist = nbrs.pair_i, nbrs.pair_j, nbrs.pair_dist
    count = np.bincount(i, minlength=n)
    denom = np.maximum(count, 1)
    eps = sc.epsilon
    terms = dict.fromkeys(TERM_NAMES, _zeros(n))
    if w.lattice:
        # sigma_eps(q_ij) - sigma_eps(d), eqs. (8)-(9): sigma_eps of a vector depends on its length |q_ij| only
        dev = (np.sqrt(1.0 + (eps * eps) * (dist * dist)) - 1.0) / eps - sigma_d
        terms["lattice"] = -w.lattice * np.bincount(i, dev * dev, minlength=n) / denom
    if w.isolation:
        terms["isolation"] = -w.isolation * (count == 0)
    if geo.look is not None:
        if w.goal:
            rel = geo.look - geo.q
            terms["goal"] = -w.goal * np.add.reduce(rel * rel, axis=1)  # eq. (20), position part
        if w.progress:
            terms["progress"] = w.progress * (target_dist_prev - geo.target_dist)
    if w.alignment:
        feat = model.body_features(x)  # (v, omega) of the unicycle, the velocity of the double integrator
        dv = feat.take(i, axis=0) - feat.take(j, axis=0)
        terms["alignment"] = -w.alignment * np.bincount(i, np.add.reduce(dv * dv, axis=1), minlength=n) / denom
    collided = np.bincount(i, dist < w.collision_radius, minlength=n)
    bd = geo.beta_dist
    if bd.shape[1]:
        if w.obstacle:
            # sigma_eps(q - q_beta) by its length |q - q_beta| = |beta_dist|, eqs. (24), (26)
            sig = (np.sqrt(1.0 + (eps * eps) * (bd * bd)) - 1.0) / eps
            short = np.maximum(sigma_d_beta - sig, 0.0)
            short[bd > sc.r_beta] = 0.0  # only detected obstacles (eq. 21)
            terms["obstacle"] = -w.obstacle * np.add.reduce(short * short, axis=1)
        collided = collided + np.add.reduce(bd < w.collision_radius, axis=1)
    if w.effort:
        terms["effort"] = -w.effort * ((u * u) @ INPUT_WEIGHTS)
    if w.collision:
        terms["collision"] = -w.collision * collided
    return terms, collided
