"""Compiled loops (numba) of a step's geometry, flat observations and reward terms.

A step of a small swarm is a few dozen tiny arrays; as numpy calls it cost about a microsecond
a call whatever the array's size (some 170 calls a step at N = 8), so the calls' overhead, not
the arithmetic, was the cost of a step. These kernels do the same arithmetic as plain loops over
robots, compiled at their first call (about 5 s once; ``cache=True`` keeps the machine code in
``__pycache__`` for the next processes), so that a step costs what its arithmetic costs.
:mod:`flockenv.features` calls them for ``FlockingEnv`` and ``BatchedFlockingEnv`` alike; the
dynamics (eq. 30) stay in :mod:`flockenv.dynamics`, shared with the controllers.

Every value is computed with the same operations in the same order as the numpy formulas of
:mod:`flockenv.geometry` (bit for bit: ``tests/flockenv/test_kernels.py`` checks it), so the
environment's observations do not depend on which of the two computed them.

Robots are rows m = b * N + i of B swarms of N robots; neighbour indices are global rows.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
_inline = numba.njit(cache=True, nogil=True, inline="always")  # helpers of the kernels, inlined into them


@_jit
def dense_graph(q: np.ndarray, n_agents: int, r_c: float, k: int):
    """Proximity graph E(q) (Sec. 2.2) and the k nearest neighbours of B swarms, all pairs compared.

    ``q`` (M, 2) positions of B = M / N swarms of N robots. Returns ``pair_i``, ``pair_j`` (every edge,
    centre distance < r_c, both directions, sorted by (i, j)), ``pair_dist``, ``nb_idx`` (M, k) the k
    nearest neighbours, nearest first, equal distances by index, -1 pads, ``nb_dist`` (M, k) (inf pads),
    ``swarm_min`` (B,) each swarm's smallest edge length (inf without an edge) and ``degree`` (M,).
    A distance is ``sqrt(dx * dx + dy * dy)``, what ``np.linalg.norm`` gives.
    """
    M = q.shape[0]
    N = n_agents
    B = M // N
    degree = np.zeros(M, dtype=np.int64)
    for m in range(M):  # pass 1: degrees, to size the edge arrays
        base = (m // N) * N
        for j in range(N):
            if base + j != m:
                dx = q[base + j, 0] - q[m, 0]
                dy = q[base + j, 1] - q[m, 1]
                if np.sqrt(dx * dx + dy * dy) < r_c:
                    degree[m] += 1
    n_edges = 0
    for m in range(M):
        n_edges += degree[m]
    pair_i = np.empty(n_edges, dtype=np.int64)
    pair_j = np.empty(n_edges, dtype=np.int64)
    pair_dist = np.empty(n_edges)
    nb_idx = np.full((M, k), -1, dtype=np.int64)
    nb_dist = np.full((M, k), np.inf)
    swarm_min = np.full(B, np.inf)
    e = 0
    for m in range(M):  # pass 2: the edges in (i, j) order and an insertion sort of the k nearest
        b = m // N
        base = b * N
        count = 0
        for j in range(N):
            if base + j == m:
                continue
            dx = q[base + j, 0] - q[m, 0]
            dy = q[base + j, 1] - q[m, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d >= r_c:
                continue
            pair_i[e] = m
            pair_j[e] = base + j
            pair_dist[e] = d
            e += 1
            if d < swarm_min[b]:
                swarm_min[b] = d
            count = _insert_nearest(nb_idx, nb_dist, m, count, k, d, base + j)
    return pair_i, pair_j, pair_dist, nb_idx, nb_dist, swarm_min, degree


@_jit
def grid_graph(q: np.ndarray, n_agents: int, r_c: float, k: int):
    """:func:`dense_graph` from a uniform grid of cells of side r_c (a cell list): O(N) time and memory.

    A neighbour (distance < r_c) lies in the robot's cell or one of the eight around it. The cells of all
    swarms are numbered ``(b * nx + cx) * ny + cy`` and the robots sorted by cell (a counting sort), so
    each robot finds its nine cells' robots directly (three runs of consecutive cells). Same outputs as
    :func:`dense_graph`, bit for bit. Needs an array of B * nx * ny cell starts: the caller checks that
    the swarm is not spread too thin.
    """
    M = q.shape[0]
    N = n_agents
    cx = np.empty(M, dtype=np.int64)
    cy = np.empty(M, dtype=np.int64)
    for m in range(M):
        cx[m] = np.int64(np.floor(q[m, 0] / r_c))
        cy[m] = np.int64(np.floor(q[m, 1] / r_c))
    x0, y0 = cx.min(), cy.min()
    nx, ny = cx.max() - x0 + 1, cy.max() - y0 + 1
    cell = np.empty(M, dtype=np.int64)
    start = np.zeros((M // N) * nx * ny + 1, dtype=np.int64)  # robots of cell c: order[start[c]:start[c + 1]]
    for m in range(M):
        cx[m] -= x0
        cy[m] -= y0
        cell[m] = ((m // N) * nx + cx[m]) * ny + cy[m]
        start[cell[m] + 1] += 1
    for c in range(1, start.shape[0]):
        start[c] += start[c - 1]
    fill = start.copy()
    order = np.empty(M, dtype=np.int64)
    for m in range(M):
        order[fill[cell[m]]] = m
        fill[cell[m]] += 1
    capacity = 0  # robots in the nine cells around each robot: at least its neighbours, so room for the edges
    for m in range(M):
        for ox in range(max(cx[m] - 1, 0), min(cx[m] + 2, nx)):
            column = ((m // N) * nx + ox) * ny
            capacity += start[column + min(cy[m] + 2, ny)] - start[column + max(cy[m] - 1, 0)]
    pair_i = np.empty(capacity, dtype=np.int64)
    pair_j = np.empty(capacity, dtype=np.int64)
    pair_dist = np.empty(capacity)
    degree = np.zeros(M, dtype=np.int64)
    nb_idx = np.full((M, k), -1, dtype=np.int64)
    nb_dist = np.full((M, k), np.inf)
    swarm_min = np.full(M // N, np.inf)
    e = 0
    for m in range(M):
        first = e
        for ox in range(max(cx[m] - 1, 0), min(cx[m] + 2, nx)):  # the robots of the nine cells, column by column
            column = ((m // N) * nx + ox) * ny
            for t in range(start[column + max(cy[m] - 1, 0)], start[column + min(cy[m] + 2, ny)]):
                j = order[t]
                dx = q[j, 0] - q[m, 0]
                dy = q[j, 1] - q[m, 1]
                d = np.sqrt(dx * dx + dy * dy)
                if d < r_c and j != m:
                    pair_j[e], pair_dist[e] = j, d
                    e += 1
        for a in range(first + 1, e):  # insertion sort of m's neighbours by index (a few dozen)
            j, d = pair_j[a], pair_dist[a]
            pos = a
            while pos > first and pair_j[pos - 1] > j:
                pair_j[pos], pair_dist[pos] = pair_j[pos - 1], pair_dist[pos - 1]
                pos -= 1
            pair_j[pos], pair_dist[pos] = j, d
        degree[m] = e - first
        b = m // N
        count = 0
        for a in range(first, e):
            pair_i[a] = m
            if pair_dist[a] < swarm_min[b]:
                swarm_min[b] = pair_dist[a]
            count = _insert_nearest(nb_idx, nb_dist, m, count, k, pair_dist[a], pair_j[a])
    return pair_i[:e].copy(), pair_j[:e].copy(), pair_dist[:e].copy(), nb_idx, nb_dist, swarm_min, degree


@_inline
def _insert_nearest(nb_idx, nb_dist, m, count, k, d, j):
    """Insert neighbour j at distance d into robot m's sorted list of its k nearest (``count`` so far;
    neighbours arrive in index order, so an equal distance goes after those already there); the new count."""
    if k == 0 or (count == k and not d < nb_dist[m, k - 1]):
        return count
    pos = count if count < k else k - 1
    while pos > 0 and nb_dist[m, pos - 1] > d:
        nb_dist[m, pos] = nb_dist[m, pos - 1]
        nb_idx[m, pos] = nb_idx[m, pos - 1]
        pos -= 1
    nb_dist[m, pos] = d
    nb_idx[m, pos] = j
    return count + 1 if count < k else count


@_jit
def n_components(n: int, i: np.ndarray, j: np.ndarray) -> int:
    """Number of connected components of the graph on n nodes with edges (i, j), either direction (union-find)."""
    parent = np.arange(n)
    components = n
    for e in range(i.shape[0]):
        a, b = i[e], j[e]
        while parent[a] != a:  # find the roots, halving the paths on the way
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a != b:
            parent[max(a, b)] = min(a, b)
            components -= 1
    return components


@_jit
def beta_and_target(q: np.ndarray, obstacles: np.ndarray, target: np.ndarray, with_target: bool, d_l: float):
    """beta-agents (eqs. 21-22) of every robot on every obstacle and the look-ahead reference (eq. 17).

    ``obstacles`` (K, 3) rows (x, y, r); ``target`` (2,) (ignored unless ``with_target``). Returns the
    beta-agents ``q_o + r_o (q - q_o) / |q - q_o|`` (M, K, 2) (the +x boundary point for a robot at a centre),
    their distances ``|q - q_o| - r_o`` (M, K), the reference q^r (M, 2) (``q + d_l (q_r - q) / |q_r - q|``
    beyond d_l, else q_r) and ``|q_r - q|`` (M,); the formulas of :func:`flockenv.geometry.beta_agents`
    and :func:`flockenv.geometry.lookahead_reference`.
    """
    M = q.shape[0]
    K = obstacles.shape[0]
    points = np.empty((M, K, 2))
    beta_dist = np.empty((M, K))
    look = np.empty((M, 2))
    target_dist = np.zeros(M)
    for m in range(M):
        for o in range(K):
            cx, cy, r = obstacles[o, 0], obstacles[o, 1], obstacles[o, 2]
            rx = q[m, 0] - cx
            ry = q[m, 1] - cy
            dc = np.sqrt(rx * rx + ry * ry)
            if dc > 0:
                ux, uy = rx / dc, ry / dc
            else:
                ux, uy = 1.0, 0.0
            points[m, o, 0] = ux * r + cx
            points[m, o, 1] = uy * r + cy
            beta_dist[m, o] = dc - r
        if with_target:
            rx = target[0] - q[m, 0]
            ry = target[1] - q[m, 1]
            dist = np.sqrt(rx * rx + ry * ry)
            target_dist[m] = dist
            if dist > d_l:
                look[m, 0] = q[m, 0] + d_l * rx / dist
                look[m, 1] = q[m, 1] + d_l * ry / dist
            else:
                look[m, 0] = target[0]
                look[m, 1] = target[1]
    return points, beta_dist, look, target_dist


@_jit
def nearest_beta_rows(beta_dist: np.ndarray, ko: int, r_beta: float):
    """Indices (M, ko) of each robot's ko nearest obstacles (stable: equal distances by index) and a mask
    of those detected, distance <= r_beta (eq. 21); missing entries are index 0, mask False."""
    M, K = beta_dist.shape
    idx = np.zeros((M, ko), dtype=np.int64)
    mask = np.zeros((M, ko), dtype=np.bool_)
    kk = min(ko, K)
    if kk == 0:
        return idx, mask
    for m in range(M):
        count = 0
        for o in range(K):
            d = beta_dist[m, o]
            if count == kk and not d < beta_dist[m, idx[m, kk - 1]]:
                continue
            pos = count if count < kk else kk - 1
            while pos > 0 and beta_dist[m, idx[m, pos - 1]] > d:
                idx[m, pos] = idx[m, pos - 1]
                pos -= 1
            idx[m, pos] = o
            if count < kk:
                count += 1
        for n in range(kk):
            mask[m, n] = beta_dist[m, idx[m, n]] <= r_beta
    return idx, mask


@_jit
def flat_observations(q: np.ndarray, velocity: np.ndarray, cos: np.ndarray, sin: np.ndarray, own: np.ndarray,
                      nb_idx: np.ndarray, nb_dist: np.ndarray, beta_points: np.ndarray, beta_dist: np.ndarray,
                      look: np.ndarray, target_dist: np.ndarray, with_target: bool, d: float, d_beta: float,
                      r_beta: float, ko: int) -> np.ndarray:
    """The flat egocentric observation (M, 2 + 6k + 4ko + 4) float32 (``FlockingEnv``'s table).

    World-frame vectors w are turned into the body frame as ``(w_x c + w_y s, w_y c - w_x s)``,
    c, s the cosine and sine of the heading psi. ``own`` (M, 2) are the own-state features.
    """
    M, k = nb_idx.shape
    K = beta_dist.shape[1]
    out = np.zeros((M, 2 + 6 * k + 4 * ko + 4), dtype=np.float32)
    ob_idx, ob_mask = nearest_beta_rows(beta_dist, ko, r_beta)
    d_beta_scale = max(d_beta, 1e-9)
    for m in range(M):
        c, s = cos[m], sin[m]
        qx, qy = q[m, 0], q[m, 1]
        out[m, 0] = own[m, 0]
        out[m, 1] = own[m, 1]
        for n in range(k):
            j = nb_idx[m, n]
            if j < 0:
                continue  # a missing neighbour: zeros, mask 0
            col = 2 + 6 * n
            wx, wy = q[j, 0] - qx, q[j, 1] - qy
            out[m, col] = wx * c + wy * s
            out[m, col + 1] = wy * c - wx * s
            wx, wy = velocity[j, 0] - velocity[m, 0], velocity[j, 1] - velocity[m, 1]
            out[m, col + 2] = wx * c + wy * s
            out[m, col + 3] = wy * c - wx * s
            out[m, col + 4] = (nb_dist[m, n] - d) / d
            out[m, col + 5] = 1.0
        if K:
            for n in range(ko):
                if not ob_mask[m, n]:
                    continue  # undetected (or no such obstacle): zeros, mask 0
                o = ob_idx[m, n]
                col = 2 + 6 * k + 4 * n
                wx, wy = beta_points[m, o, 0] - qx, beta_points[m, o, 1] - qy
                out[m, col] = wx * c + wy * s
                out[m, col + 1] = wy * c - wx * s
                out[m, col + 2] = (beta_dist[m, o] - d_beta) / d_beta_scale
                out[m, col + 3] = 1.0
        if with_target:
            col = 2 + 6 * k + 4 * ko
            wx, wy = look[m, 0] - qx, look[m, 1] - qy
            out[m, col] = wx * c + wy * s
            out[m, col + 1] = wy * c - wx * s
            out[m, col + 2] = target_dist[m] / 100.0
            out[m, col + 3] = 1.0
    return out


@_jit
def reward_table(pair_i: np.ndarray, pair_j: np.ndarray, pair_dist: np.ndarray, degree: np.ndarray,
                 own: np.ndarray, u: np.ndarray, q: np.ndarray, look: np.ndarray, with_target: bool,
                 target_dist: np.ndarray, target_dist_prev: np.ndarray, beta_dist: np.ndarray, epsilon: float,
                 sigma_d: float, sigma_d_beta: float, r_beta: float, weights: np.ndarray, collision_radius: float,
                 input_weights: np.ndarray):
    """The reward terms (8, M) in :data:`~flockenv.rewards.TERM_NAMES` order and the collisions (M,).

    ``weights`` (8,) the weights of :class:`~flockenv.rewards.RewardConfig` in the same order; a term with
    weight 0 stays 0. ``own`` (M, 2) the own-state features (v, omega). sigma_eps(z) = (sqrt(1 + eps^2
    |z|^2) - 1) / eps (eq. 8), evaluated from the length |z|.
    """
    M = degree.shape[0]
    K = beta_dist.shape[1]
    w_lattice, w_isolation, w_goal, w_progress = weights[0], weights[1], weights[2], weights[3]
    w_alignment, w_obstacle, w_effort, w_collision = weights[4], weights[5], weights[6], weights[7]
    table = np.zeros((8, M))
    collided = np.zeros(M, dtype=np.int64)
    eps2 = epsilon * epsilon
    for e in range(pair_i.shape[0]):  # sums over neighbours, in edge order (as np.bincount adds them)
        i, j, dist = pair_i[e], pair_j[e], pair_dist[e]
        if w_lattice:
            dev = (np.sqrt(1.0 + eps2 * (dist * dist)) - 1.0) / epsilon - sigma_d  # eqs. 8-9
            table[0, i] += dev * dev
        if w_alignment:
            d0, d1 = own[i, 0] - own[j, 0], own[i, 1] - own[j, 1]
            table[4, i] += d0 * d0 + d1 * d1
        if dist < collision_radius:
            collided[i] += 1
    for m in range(M):
        denom = max(degree[m], 1)
        if w_lattice:
            table[0, m] = -w_lattice * table[0, m] / denom
        if w_isolation:
            table[1, m] = -w_isolation * (degree[m] == 0)
        if with_target:
            if w_goal:
                rx, ry = look[m, 0] - q[m, 0], look[m, 1] - q[m, 1]
                table[2, m] = -w_goal * (rx * rx + ry * ry)  # eq. 20, position part
            if w_progress:
                table[3, m] = w_progress * (target_dist_prev[m] - target_dist[m])
        if w_alignment:
            table[4, m] = -w_alignment * table[4, m] / denom
        short_sum = 0.0
        for o in range(K):
            bd = beta_dist[m, o]
            if bd < collision_radius:
                collided[m] += 1
            if w_obstacle and bd <= r_beta:  # detected obstacles only (eq. 21); eqs. 24, 26
                short = max(sigma_d_beta - (np.sqrt(1.0 + eps2 * (bd * bd)) - 1.0) / epsilon, 0.0)
                short_sum += short * short
        if w_obstacle and K:
            table[5, m] = -w_obstacle * short_sum
        if w_effort:
            table[6, m] = -w_effort * (u[m, 0] * u[m, 0] * input_weights[0] + u[m, 1] * u[m, 1] * input_weights[1])
        if w_collision:
            table[7, m] = -w_collision * collided[m]
    return table, collided
