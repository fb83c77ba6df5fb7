"""The paper's geometry formulas, shared by the env, the controllers and the metrics (numpy).

The sigma-map and its derivatives (eq. 8), beta-agents on circular obstacles (eqs. 21-22), the
look-ahead reference (eq. 17) and the rotation into a robot's body frame. The proximity graph
(Sec. 2.2) is in :mod:`flockenv.neighbours`; the env's compiled loops (:mod:`flockenv._kernels`)
compute the same formulas bit for bit.
"""

from __future__ import annotations

import numpy as np


def sigma_map(z: np.ndarray, epsilon: float) -> np.ndarray:
    """sigma_eps(z) = (sqrt(1 + eps^2 |z|^2) - 1) / eps over the last axis (eq. 8)."""
    z = np.asarray(z, dtype=float)
    return (np.sqrt(1.0 + epsilon**2 * np.sum(z * z, axis=-1)) - 1.0) / epsilon


def sigma_map_scalar(r: float | np.ndarray, epsilon: float) -> np.ndarray:
    """sigma_eps of a vector of length ``r`` (eq. 8), e.g. sigma_eps(d) in eq. 9."""
    r = np.asarray(r, dtype=float)
    return (np.sqrt(1.0 + epsilon**2 * r * r) - 1.0) / epsilon


def sigma_map_gradient(z: np.ndarray, epsilon: float) -> np.ndarray:
    """d sigma_eps(z) / dz = eps z / sqrt(1 + eps^2 |z|^2) (derivative of eq. 8)."""
    z = np.asarray(z, dtype=float)
    return epsilon * z / np.sqrt(1.0 + epsilon**2 * np.sum(z * z, axis=-1, keepdims=True))


def beta_agents(q: np.ndarray, obstacles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """beta-agents of every agent on every circular obstacle (Sec. 3.3).

    The beta-agent is the point of the obstacle boundary closest to the agent,
    ``q_o + r_o (q - q_o) / |q - q_o|``. ``obstacles`` is (K, 3) rows ``(x, y, r)``.
    Returns the points (N, K, 2) and the centre-to-boundary distances (N, K), i.e.
    ``|q_io|`` of eq. 21.
    """
    q = np.asarray(q, dtype=float)
    obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    centres, radius = obstacles[None, :, :2], obstacles[:, 2]
    rel = q[:, None, :] - centres
    sq = rel * rel
    dist_centre = np.sqrt(sq[..., 0] + sq[..., 1])  # = np.linalg.norm(rel, axis=-1), bit for bit
    if dist_centre.all():
        points = rel / dist_centre[..., None]
    else:  # an agent exactly at a centre: any boundary point is nearest; take the one along +x
        safe = np.where(dist_centre > 0, dist_centre, 1.0)
        points = np.where(dist_centre[..., None] > 0, rel / safe[..., None], np.array([1.0, 0.0]))
    points *= radius[:, None]
    points += centres  # q_o + r_o (q - q_o) / |q - q_o|
    return points, dist_centre - radius


def lookahead_reference(q: np.ndarray, q_r: np.ndarray, d_l: float, return_distance: bool = False):
    """Virtual position reference of eq. 17: q_r if within d_l, else d_l towards it.

    With ``return_distance=True`` also returns ``|q_r - q|`` (...,).
    """
    q = np.asarray(q, dtype=float)
    rel = np.asarray(q_r, dtype=float) - q
    sq = rel * rel
    dist = np.sqrt(sq[..., 0:1] + sq[..., 1:2])  # = np.linalg.norm(rel, axis=-1, keepdims=True), bit for bit
    far = dist > d_l
    if far.all():
        ref = q + d_l * rel / dist
    else:
        ref = np.where(far, q + d_l * rel / np.where(far, dist, 1.0), np.broadcast_to(q_r, q.shape))
    return (ref, dist[..., 0]) if return_distance else ref


def rotate_to_body(vectors: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Express world-frame vectors (..., 2) in a body frame rotated by ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


def sigma_map_hessian(z: np.ndarray, epsilon: float) -> np.ndarray:
    """d^2 sigma_eps(z) / dz^2 = eps / r (I - eps^2 z z' / r^2), r = sqrt(1 + eps^2 |z|^2) (eq. 8). (..., 2, 2)"""
    z = np.asarray(z, dtype=float)
    r2 = 1.0 + epsilon**2 * np.sum(z * z, axis=-1)
    outer = z[..., :, None] * z[..., None, :]
    eye = np.eye(z.shape[-1])
    return (epsilon / np.sqrt(r2))[..., None, None] * (eye - epsilon**2 * outer / r2[..., None, None])
