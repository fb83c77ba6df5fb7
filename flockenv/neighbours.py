"""Neighbour search: the proximity graph E(q) and each robot's K nearest neighbours (Sec. 2.2).

One place for every way of finding neighbours, all with the same result (edges sorted by (i, j),
distances ``sqrt(dx^2 + dy^2)``, nearest first with ties by index):

* :func:`neighbour_pairs` -- the edges of one swarm from a kd-tree (scipy), O(N log N);
* :func:`dense_neighbours` -- :class:`Neighbours` of B swarms, every pair compared (compiled, O(B N^2)),
  the fastest up to :data:`DENSE_MAX_AGENTS` robots;
* :func:`grid_neighbours` -- the same from a grid of cells of side r_c (compiled, O(B N));
* :func:`kdtree_neighbours` -- the same from a kd-tree per swarm (the reference of the compiled two);
* :func:`choose_neighbour_search` -- which of the three a swarm of N robots uses.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from flockenv import _kernels

DENSE_MAX_AGENTS = 32
"""``neighbour_search="auto"`` compares all pairs of a swarm up to this size and uses a grid of cells above."""
GRID_MAX_CELLS_PER_ROBOT = 16
"""The grid search falls back to kd-trees when the swarms are spread over more cells than this per robot."""
NEIGHBOUR_SEARCHES = ("dense", "grid", "kdtree")
PADDED_SORT_MAX_ELEMENTS = 1 << 22
""":func:`nearest_from_pairs` sorts a padded (n, max degree) matrix up to this size, else all edges at once."""


@functools.lru_cache(maxsize=64)
def _row_starts(m: int, width: int) -> np.ndarray:
    """``arange(m)[:, None] * width`` (read-only, cached): flat index of each row's first entry."""
    col = np.arange(m)[:, None] * width
    col.flags.writeable = False
    return col


@dataclass
class Neighbours:
    """Proximity graph and nearest neighbours of M = B * N robots, with global row indices.

    ``pair_i``, ``pair_j``: every edge of E(q) (centre distance < r_c, Sec. 2.2) in both
    directions, sorted by (i, j) -- the order of :func:`neighbour_pairs`;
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

    Same edges, distances and neighbour order as :func:`kdtree_neighbours` (a distance is ``sqrt(dx^2 + dy^2)``,
    bit for bit what ``np.linalg.norm`` gives).
    """
    q = np.asarray(q, dtype=float)
    B, N, _ = q.shape
    return Neighbours(*_kernels.dense_graph(q.reshape(B * N, 2), N, float(r_c), int(k)))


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
    return Neighbours(*_kernels.grid_graph(flat, N, float(r_c), int(k)))


def kdtree_neighbours(q: np.ndarray, r_c: float, k: int) -> Neighbours:
    """:class:`Neighbours` of swarms ``q`` (B, N, 2) from a kd-tree per swarm: O(N log N) each.

    The edges are :func:`neighbour_pairs`' (what :mod:`flockenv.metrics` uses); the K nearest
    neighbours are taken from those edges (:func:`nearest_from_pairs`), which saves a second tree and its
    k-NN query and gives the same lists.
    """
    q = np.asarray(q, dtype=float)
    B, N, _ = q.shape
    parts = []
    for b in range(B):
        i, j, dist = neighbour_pairs(q[b], r_c, return_distance=True)
        nb_idx, nb_dist = nearest_from_pairs(N, i, j, dist, k)
        parts.append(Neighbours(i, j, dist, nb_idx, nb_dist, np.array([dist.min() if len(dist) else np.inf]),
                                np.bincount(i, minlength=N)))
    return concat_neighbours(parts, [b * N for b in range(B)])


def nearest_from_pairs(n: int, i: np.ndarray, j: np.ndarray, dist: np.ndarray, k: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest neighbours (n, k) of each agent, nearest first, from all edges (i, j) with distances ``dist``.

    The edges must be sorted by (i, j), as :func:`neighbour_pairs` gives them. The lists of a k-NN query
    restricted to those edges (equal distances are ordered by j); -1 and inf pad.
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


def concat_neighbours(parts: list[Neighbours], offsets: list[int]) -> Neighbours:
    """The :class:`Neighbours` of consecutive groups of robots as one, row indices of part k shifted by
    ``offsets[k]`` (the row of its first robot)."""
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


def neighbour_pairs(q: np.ndarray, r_c: float, return_distance: bool = False):
    """Ordered pairs (i, j), i != j, with ``|q_i - q_j| < r_c`` (edge set E(q), Sec. 2.2).

    Returns index arrays ``(i, j)`` holding every edge in both directions, sorted by (i, j), and
    with ``return_distance=True`` also their distances ``|q_j - q_i|`` (what ``np.linalg.norm`` gives).
    """
    q = np.asarray(q, dtype=float)
    n = len(q)
    if n < 2:
        empty = np.zeros(0, dtype=np.int64)
        return (empty, empty, np.zeros(0)) if return_distance else (empty, empty)
    pairs = cKDTree(q).query_pairs(r_c, output_type="ndarray")  # each edge once, a < b
    a, b = pairs[:, 0], pairs[:, 1]
    key = np.concatenate([a * n + b, b * n + a])  # both directions, sorted by (i, j) through one key
    key.sort()
    i, j = np.divmod(key, n)
    qx, qy = q[:, 0].copy(), q[:, 1].copy()
    dx = qx.take(j) - qx.take(i)
    dy = qy.take(j) - qy.take(i)
    dist = np.sqrt(dx * dx + dy * dy)  # = np.linalg.norm(q[j] - q[i], axis=-1), bit for bit
    keep = dist < r_c  # query_pairs includes r_c itself; E(q) is strict
    if not keep.all():
        i, j, dist = i[keep], j[keep], dist[keep]
    return (i, j, dist) if return_distance else (i, j)


def choose_neighbour_search(n_agents: int, choice: str = "auto") -> str:
    """The neighbour search for swarms of ``n_agents``: ``choice`` itself, or for ``"auto"`` all pairs up to
    :data:`DENSE_MAX_AGENTS` robots and the grid above (both measured the faster there, experiments/benchmark)."""
    if choice == "auto":
        return "dense" if n_agents <= DENSE_MAX_AGENTS else "grid"
    if choice not in NEIGHBOUR_SEARCHES:
        raise ValueError(f"neighbour_search must be 'auto' or one of {NEIGHBOUR_SEARCHES}, got {choice!r}")
    return choice


SEARCHES = {"dense": dense_neighbours, "grid": grid_neighbours, "kdtree": kdtree_neighbours}
"""The neighbour searches by name: each maps positions (B, N, 2), r_c and K to :class:`Neighbours`."""
