"""Compiled loops (numba) of a step's geometry, flat observations and reward terms.

A step of a small swarm is a few dozen tiny arrays; as numpy calls it cost about a microsecond
a call whatever the array's size (some 170 calls a step at N = 8), so the calls' overhead, not
the arithmetic, was the cost of a step. These kernels do the same arithmetic as plain loops over
robots, compiled at their first call (about 5 s once; ``cache=True`` keeps the machine code in
``__pycache__`` for the next processes), so that a step costs what its arithmetic costs.
They are private: :mod:`flockenv.neighbours`, :mod:`flockenv.observations`, :mod:`flockenv.rewards`,
:mod:`flockenv.metrics` and :mod:`flockenv.core` call them with plain arrays and numbers (a compiled
function called with a NamedTuple pays about a microsecond per call to type it): :class:`World` and
:class:`RewardWeights` hold a scenario's constants, unpacked into the calls by their callers, and
:class:`Sensing` names :func:`flat_observations`' arguments inside it. The
dynamics (eq. 30) are written in :mod:`flockenv.dynamics`, shared with the controllers; the loops here
(:func:`unicycle_step`, :func:`double_integrator_step`) are their twins for the env's (M, n) rows, and
:func:`actuate` is the core's saturation (eq. 16) with its counters.

Every value is computed with the same operations in the same order as the numpy formulas of
:mod:`flockenv.geometry` (bit for bit: ``tests/flockenv/test_kernels.py`` checks it), so the
environment's observations do not depend on which of the two computed them.

Robots are rows m = b * N + i of B swarms of N robots; neighbour indices are rows of the same arrays.
The beta-agent (eqs. 21-22) and the look-ahead reference (eq. 17) are written once each
(:func:`_beta_agent`, :func:`_lookahead`) and inlined where they are needed.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True)
_inline = numba.njit(cache=True, nogil=True, inline="always")  # helpers of the kernels, inlined into them

# The flat observation's layout, read by :class:`flockenv.observations.FlatLayout` (its one public home). The
# numbers live here because numba compiles a module's globals in as constants and its cache notices edits of
# this file only: defined elsewhere, a change would leave stale machine code in ``__pycache__``.
OWN_FEATURES = 2
"""The own body features at the start: (v, omega) (the double integrator's velocity)."""
NEIGHBOUR_FEATURES = 6
"""Per neighbour in the flat observation: relative position (2), relative velocity (2), (|q_ij| - d)/d, mask."""
NB_POSITION, NB_VELOCITY, NB_SPACING, NB_MASK = 0, 2, 4, 5
"""Offsets within a neighbour's features (body frame)."""
OBSTACLE_FEATURES = 4
"""Per beta-agent in the flat observation: relative position (2), (|q_io| - d_beta)/d_beta, mask."""
OB_POSITION, OB_SPACING, OB_MASK = 0, 2, 3
"""Offsets within a beta-agent's features."""
TARGET_FEATURES = 4
"""Target part of the flat observation: look-ahead vector (eq. 17) (2), distance / 100 [m], mask."""
TG_POSITION, TG_DISTANCE, TG_MASK = 0, 2, 3
"""Offsets within the target's features."""
TARGET_DISTANCE_SCALE = 100.0
"""The target's distance is observed in units of this many metres."""


@_jit
def actuate(u: np.ndarray, low: np.ndarray, high: np.ndarray, saturation_count: np.ndarray, u_sq_sum: np.ndarray):
    """The applied inputs ``min(max(u, low), high)`` (M, m) (the bounds of eq. 16) and which rows saturated (M,);
    adds 1 to ``saturation_count`` of those rows and each applied row's ``sum(u**2)`` to ``u_sq_sum`` (the RMS
    input's running sum, as :meth:`flockenv.metrics.RunningSummary.add_inputs`), in place."""
    M, m = u.shape
    applied = np.empty((M, m))
    saturated = np.zeros(M, dtype=np.bool_)
    for r in range(M):
        sq = 0.0
        for c in range(m):
            value = min(max(u[r, c], low[c]), high[c])
            applied[r, c] = value
            if value != u[r, c]:
                saturated[r] = True
            if c == 0:
                sq = value * value
            else:
                sq += value * value
        u_sq_sum[r] += sq
        if saturated[r]:
            saturation_count[r] += 1
    return applied, saturated


@_jit
def unicycle_step(x: np.ndarray, u: np.ndarray, dt: float, mass: float, inertia: float) -> np.ndarray:
    """:meth:`flockenv.dynamics.Unicycle.step` (eq. 30, forward Euler) of rows ``x`` (M, 5), ``u`` (M, 2)."""
    out = np.empty_like(x)
    for r in range(x.shape[0]):
        psi, v, omega = x[r, 2], x[r, 3], x[r, 4]
        out[r, 0] = x[r, 0] + dt * np.cos(psi) * v
        out[r, 1] = x[r, 1] + dt * np.sin(psi) * v
        out[r, 2] = psi + dt * omega
        out[r, 3] = v + dt * u[r, 0] / mass
        out[r, 4] = omega + dt * u[r, 1] / inertia
    return out


@_jit
def unicycle_frame(x: np.ndarray) -> np.ndarray:
    """The world-frame velocity of :meth:`flockenv.dynamics.Unicycle.velocity` and the cosine and sine of the
    heading of rows ``x`` (M, 5), as one array (M, 4): [v cos(psi), v sin(psi), cos(psi), sin(psi)] (one array
    to return, one cos and sin a row): what a flat observation needs of the own state."""
    M = x.shape[0]
    frame = np.empty((M, 4))
    for r in range(M):
        c, s = np.cos(x[r, 2]), np.sin(x[r, 2])
        frame[r, 0], frame[r, 1], frame[r, 2], frame[r, 3] = c * x[r, 3], s * x[r, 3], c, s
    return frame


@_jit
def finite_rows(values: np.ndarray):
    """``values`` (M, m) as a new float64 array and whether every entry is finite (NaN and inf are not)."""
    out = np.empty(values.shape)
    finite = True
    for r in range(values.shape[0]):
        for c in range(values.shape[1]):
            v = float(values[r, c])
            out[r, c] = v
            if not np.isfinite(v):
                finite = False
    return out, finite


@_jit
def all_finite(values: np.ndarray) -> bool:
    """Whether every entry of ``values`` (any shape) is finite (NaN and inf are not)."""
    for v in values.flat:
        if not np.isfinite(v):
            return False
    return True


@_jit
def first_non_finite(states: np.ndarray, rewards: np.ndarray, observations: np.ndarray) -> int:
    """0 if every state (M, n), reward (M,) and observation (M, D) is finite; else 1, 2 or 3: which of them is not
    (the first found, in that order). One pass: the guard that no NaN or inf leaves the env."""
    if not all_finite(states):
        return 1
    if not all_finite(rewards):
        return 2
    if not all_finite(observations):
        return 3
    return 0


@_jit
def first_non_finite_local(states: np.ndarray, rewards: np.ndarray, own: np.ndarray, neighbours: np.ndarray,
                           beta_points: np.ndarray, target: np.ndarray) -> int:
    """:func:`first_non_finite` with the local observation's measured parts (own state, neighbour states,
    beta-points, target) in place of one observation array (no concatenated copy)."""
    bad = first_non_finite(states, rewards, own)
    if bad:
        return bad
    if all_finite(neighbours) and all_finite(beta_points) and all_finite(target):
        return 0
    return 3


@_jit
def record_samples(swarms: np.ndarray, steps: np.ndarray, d_a: np.ndarray, beta_dist: np.ndarray, r_beta: float,
                   dt: float, transient_skip: float, safety_radius: float, d_a_now: np.ndarray, d_o_now: np.ndarray,
                   min_d_a: np.ndarray, min_d_o: np.ndarray, first_near: np.ndarray, last_near: np.ndarray,
                   obstacle_entries: np.ndarray, collisions: np.ndarray) -> np.ndarray:
    """One sample of the swarms ``swarms`` (indices; their ``steps`` and ``d_a``, one each; ``beta_dist``
    their robots' rows, one column per obstacle) into :class:`flockenv.metrics.RunningSummary`'s arrays, in place:
    d_o (eq. 21: the smallest distance within r_beta, inf if none), the last d_a and d_o, min d_a (samples at
    ``steps dt >= transient_skip`` only), min d_o, the first and last step near an obstacle, obstacle entries
    (a centre inside: d_o < 0) and collisions after the transient (d_a < ``safety_radius``). Returns which
    swarms are closer than ``safety_radius`` in the transient (their count needs the pairwise rule)."""
    nb = len(d_a)
    rows = beta_dist.shape[0] // nb if nb else 0
    in_transient = np.zeros(nb, dtype=np.bool_)
    for k in range(nb):
        b = swarms[k]
        d_o = np.inf
        for r in range(k * rows, (k + 1) * rows):
            for v in beta_dist[r]:
                if v <= r_beta and v < d_o:
                    d_o = v
        step, d = steps[k], d_a[k]
        after = step * dt >= transient_skip  # t >= t_0 + transient_skip, t_0 = 0
        d_a_now[b] = d
        d_o_now[b] = d_o
        if after and d < min_d_a[b]:
            min_d_a[b] = d
        if d_o < min_d_o[b]:
            min_d_o[b] = d_o
        if d_o < np.inf:
            if first_near[b] < 0:
                first_near[b] = step
            last_near[b] = step
        if d_o < 0.0:  # a centre inside an obstacle: |q_io| < 0 (eq. 21)
            obstacle_entries[b] += 1
        if d < safety_radius:
            if after:
                collisions[b] += 1
            else:
                in_transient[k] = True
    return in_transient


@_jit
def smallest(values: np.ndarray) -> float:
    """The smallest entry of ``values`` (any shape), inf when it is empty (as ``np.min``, NaN aside)."""
    out = np.inf
    for v in values.flat:
        if v < out:
            out = v
    return out


@_jit
def centroid(q: np.ndarray):
    """The mean (x, y) of the positions ``q`` (M, 2), summed row by row as ``np.add.reduce(q, axis=0) / M``."""
    sx, sy = q[0, 0], q[0, 1]
    for r in range(1, q.shape[0]):
        sx += q[r, 0]
        sy += q[r, 1]
    return sx / q.shape[0], sy / q.shape[0]


@_jit
def double_integrator_step(x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """:meth:`flockenv.dynamics.DoubleIntegrator.step` (forward Euler) of rows ``x`` (M, 4), ``u`` (M, 2)."""
    out = np.empty_like(x)
    for r in range(x.shape[0]):
        for c in range(2):
            out[r, c] = x[r, c] + dt * x[r, c + 2]
            out[r, c + 2] = x[r, c + 2] + dt * u[r, c]
    return out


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


@_inline
def _sort_into_cells(q, N, r_c):
    """The cell (cx, cy) of side r_c of every robot, from the swarms' lowest corner, the grid's size
    (nx, ny) and the robots sorted by cell ``(b * nx + cx) * ny + cy`` (a counting sort): the robots of
    cell c are ``order[start[c]:start[c + 1]]``."""
    M = q.shape[0]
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
    return cx, cy, nx, ny, start, order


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
    cx, cy, nx, ny, start, order = _sort_into_cells(q, N, r_c)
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


@_inline
def _beta_agent(qx, qy, cx, cy, r):
    """The beta-agent of a robot at (qx, qy) on the obstacle (cx, cy, r) and its distance |q - q_o| - r
    (eqs. 21-22): ``q_o + r (q - q_o) / |q - q_o|``, the +x boundary point for a robot at the centre."""
    rx = qx - cx
    ry = qy - cy
    dc = np.sqrt(rx * rx + ry * ry)
    if dc > 0:
        ux, uy = rx / dc, ry / dc
    else:
        ux, uy = 1.0, 0.0
    return ux * r + cx, uy * r + cy, dc - r


@_inline
def _lookahead(qx, qy, tx, ty, d_l):
    """The look-ahead reference q^r of a robot at (qx, qy) for the target (tx, ty) (eq. 17) and |q_t - q|:
    ``q + d_l (q_t - q) / |q_t - q|`` beyond d_l, else the target."""
    rx = tx - qx
    ry = ty - qy
    dist = np.sqrt(rx * rx + ry * ry)
    if dist > d_l:
        return qx + d_l * rx / dist, qy + d_l * ry / dist, dist
    return tx, ty, dist


@_jit
def beta_and_target(q: np.ndarray, obstacles: np.ndarray, target: np.ndarray, with_target: bool, d_l: float):
    """Distances of every robot to its beta-agent on every obstacle (eqs. 21-22) and the look-ahead
    reference (eq. 17).

    ``obstacles`` (K, 3) rows (x, y, r); ``target`` (2,) (ignored unless ``with_target``). Returns the
    distances ``|q - q_o| - r_o`` (M, K), the reference q^r (M, 2) and ``|q_t - q|`` (M,): the formulas of
    :func:`flockenv.geometry.beta_agents` and :func:`flockenv.geometry.lookahead_reference`.
    """
    M = q.shape[0]
    K = obstacles.shape[0]
    beta_dist = np.empty((M, K))
    look = np.empty((M, 2))
    target_dist = np.zeros(M)
    for m in range(M):
        for o in range(K):
            _, _, beta_dist[m, o] = _beta_agent(q[m, 0], q[m, 1], obstacles[o, 0], obstacles[o, 1], obstacles[o, 2])
        if with_target:
            look[m, 0], look[m, 1], target_dist[m] = _lookahead(q[m, 0], q[m, 1], target[0], target[1], d_l)
    return beta_dist, look, target_dist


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
def selected_beta_agents(q: np.ndarray, obstacles: np.ndarray, ob_idx: np.ndarray, ob_mask: np.ndarray) -> np.ndarray:
    """The beta-agents (M, K_o, 2) (eqs. 21-22) of robots at ``q`` (M, 2) on their obstacles ``ob_idx``
    (M, K_o) (:func:`nearest_beta_rows`), zeros where ``ob_mask`` is False."""
    M, ko = ob_idx.shape
    points = np.zeros((M, ko, 2))
    for m in range(M):
        for n in range(ko):
            if ob_mask[m, n]:
                o = ob_idx[m, n]
                points[m, n, 0], points[m, n, 1], _ = _beta_agent(q[m, 0], q[m, 1], obstacles[o, 0],
                                                                  obstacles[o, 1], obstacles[o, 2])
    return points


class Sensing(NamedTuple):
    """What every observer m of M senses (world frame): the arguments of :func:`flat_observations`.

    Without sensor noise the sensed values are the true ones and ``nb_q`` is ``q`` itself.
    """

    q: np.ndarray
    """(M, 2) own (sensed) positions."""
    velocity: np.ndarray
    """(M, 2) own world-frame velocities."""
    cos: np.ndarray
    """(M,) cosine of the own heading psi (the body frame)."""
    sin: np.ndarray
    """(M,) its sine."""
    own: np.ndarray
    """(M, 2) own-state features (v, omega; the double integrator's velocity)."""
    nb_q: np.ndarray
    """(S, 2) sensed positions of neighbours."""
    nb_velocity: np.ndarray
    """(S, 2) their sensed world-frame velocities."""
    nb_src: np.ndarray
    """(M, K) the row of ``nb_q`` of each observer's k-th nearest neighbour, -1 for none."""
    beta_dist: np.ndarray
    """(M, K_all) true beta-agent distances: which obstacles are sensed (eq. 21)."""


class World(NamedTuple):
    """The scenario's constants of an observation."""

    obstacles: np.ndarray
    """(K_all, 3) rows (x, y, r)."""
    target: np.ndarray
    """(2,) the gamma-agent (ignored without one)."""
    with_target: bool
    d: float
    d_beta: float
    d_l: float
    r_beta: float
    max_obstacles: int
    """K_o, the beta-agents observed."""


@_jit
def flat_observations(q, velocity, cos, sin, own, nb_q, nb_velocity, nb_src, beta_dist, obstacles, target,
                      with_target, d, d_beta, d_l, r_beta, max_obstacles) -> np.ndarray:
    """The flat egocentric observation (M, 2 + 6K + 4K_o + 4) float32 (``FlockingEnv``'s table, laid out as
    :class:`flockenv.observations.FlatLayout` says from this module's layout constants); the arguments are the
    fields of :class:`Sensing` and of :class:`World`, in their order: ``flat_observations(q, ..., beta_dist,
    *world)``.

    World-frame vectors w are turned into the body frame as ``(w_x c + w_y s, w_y c - w_x s)``. Neighbour
    distances are those of the sensed positions; the K_o nearest detected obstacles (by the true distances)
    give beta-agents (eqs. 21-22) and the target the look-ahead vector (eq. 17), both from the own sensed
    position.
    """
    s = Sensing(q, velocity, cos, sin, own, nb_q, nb_velocity, nb_src, beta_dist)
    world = World(obstacles, target, with_target, d, d_beta, d_l, r_beta, max_obstacles)
    M, k = s.nb_src.shape
    ko = world.max_obstacles
    ob_start = OWN_FEATURES + NEIGHBOUR_FEATURES * k
    tg_start = ob_start + OBSTACLE_FEATURES * ko
    out = np.zeros((M, tg_start + TARGET_FEATURES), dtype=np.float32)
    ob_idx, ob_mask = nearest_beta_rows(s.beta_dist, ko, world.r_beta)
    d, d_beta_scale = world.d, max(world.d_beta, 1e-9)
    obstacles = world.obstacles
    for m in range(M):
        c, sn = s.cos[m], s.sin[m]
        qx, qy = s.q[m, 0], s.q[m, 1]
        for f in range(OWN_FEATURES):
            out[m, f] = s.own[m, f]
        for n in range(k):
            j = s.nb_src[m, n]
            if j < 0:
                continue  # a missing neighbour: zeros, mask 0
            col = OWN_FEATURES + NEIGHBOUR_FEATURES * n
            wx, wy = s.nb_q[j, 0] - qx, s.nb_q[j, 1] - qy
            out[m, col + NB_POSITION] = wx * c + wy * sn
            out[m, col + NB_POSITION + 1] = wy * c - wx * sn
            out[m, col + NB_SPACING] = (np.sqrt(wx * wx + wy * wy) - d) / d
            wx, wy = s.nb_velocity[j, 0] - s.velocity[m, 0], s.nb_velocity[j, 1] - s.velocity[m, 1]
            out[m, col + NB_VELOCITY] = wx * c + wy * sn
            out[m, col + NB_VELOCITY + 1] = wy * c - wx * sn
            out[m, col + NB_MASK] = 1.0
        for n in range(ko):
            if not ob_mask[m, n]:
                continue  # undetected (or no such obstacle): zeros, mask 0
            o = ob_idx[m, n]
            px, py, dist = _beta_agent(qx, qy, obstacles[o, 0], obstacles[o, 1], obstacles[o, 2])
            col = ob_start + OBSTACLE_FEATURES * n
            wx, wy = px - qx, py - qy
            out[m, col + OB_POSITION] = wx * c + wy * sn
            out[m, col + OB_POSITION + 1] = wy * c - wx * sn
            out[m, col + OB_SPACING] = (dist - world.d_beta) / d_beta_scale
            out[m, col + OB_MASK] = 1.0
        if world.with_target:
            lx, ly, dist = _lookahead(qx, qy, world.target[0], world.target[1], world.d_l)
            wx, wy = lx - qx, ly - qy
            out[m, tg_start + TG_POSITION] = wx * c + wy * sn
            out[m, tg_start + TG_POSITION + 1] = wy * c - wx * sn
            out[m, tg_start + TG_DISTANCE] = dist / TARGET_DISTANCE_SCALE
            out[m, tg_start + TG_MASK] = 1.0
    return out


class RewardWeights(NamedTuple):
    """The constants of the reward: :class:`~flockenv.rewards.RewardConfig` and the scenario's."""

    weights: np.ndarray
    """(8,) the weights in :data:`~flockenv.rewards.TERM_NAMES` order (0: the term stays 0)."""
    input_weights: np.ndarray
    """(2,) diag(R) of the effort term."""
    collision_radius: float
    with_target: bool
    epsilon: float
    sigma_d: float
    """sigma_eps(d) (eq. 9)."""
    sigma_d_beta: float
    """sigma_eps(d_beta)."""
    r_beta: float


@_jit
def reward_table(pair_i, pair_j, pair_dist, degree, own, u, q, look, target_dist, target_dist_prev, beta_dist,
                 weights, input_weights, collision_radius, with_target, epsilon, sigma_d, sigma_d_beta, r_beta):
    """The reward terms (8, M) in :data:`~flockenv.rewards.TERM_NAMES` order and the collisions (M,).

    The proximity graph E(q) after the step: edges ``pair_i``, ``pair_j`` sorted by (i, j), their lengths
    ``pair_dist`` and the degrees (M,). The step, per robot: own-state features ``own`` (M, 2) after it (v,
    omega), applied inputs ``u`` (M, 2), positions ``q`` (M, 2) after it, look-ahead references ``look`` (M, 2)
    (eq. 17; ignored without a target), distances to the target after and before it (M,), beta-agent distances
    ``beta_dist`` (M, K) (eq. 21). Then the fields of :class:`RewardWeights`: ``reward_table(..., *weights)``.

    sigma_eps(z) = (sqrt(1 + eps^2 |z|^2) - 1) / eps (eq. 8), evaluated from the length |z|.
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
