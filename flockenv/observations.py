"""What each robot senses and observes: sensor noise, the flat observation and the local one.

Both observation modes start from the same sensing step (:func:`sense`): the true geometry decides
who is sensed (the K nearest neighbours within r_c, the K_o nearest beta-agents within r_beta,
eq. 21); with sensor noise every robot measures itself and each neighbour with independent Gaussian
noise, and projects beta-agents (eqs. 21-22) and the look-ahead reference (eq. 17) from its own
noisy position. :func:`flat_observations` (the egocentric table of :class:`~flockenv.env.FlockingEnv`,
one compiled kernel for noisy and noiseless sensing) and :func:`local_observations` (Algorithm 1's
absolute world-frame values) are built from that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flockenv import _kernels
from flockenv.dynamics import Dynamics

NEIGHBOUR_FEATURES = 6
"""Per neighbour in the flat observation: relative position (2), relative velocity (2), (|q_ij| - d)/d, mask."""
OBSTACLE_FEATURES = 4
"""Per beta-agent in the flat observation: relative position (2), (|q_io| - d_beta)/d_beta, mask."""
TARGET_FEATURES = 4
"""Target part of the flat observation: look-ahead vector (eq. 17) (2), distance / 100 [m], mask."""
_NO_TARGET = np.zeros(2)  # what the kernels get for "no target" (they ignore it)


def observation_size(max_neighbours: int, max_obstacles: int) -> int:
    """Length of the flat observation: own state (2), K neighbours, K_o beta-agents, target."""
    return 2 + NEIGHBOUR_FEATURES * max_neighbours + OBSTACLE_FEATURES * max_obstacles + TARGET_FEATURES


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the Gaussian noise on sensed states: positions [m] and the other states
    (psi [rad], v [m/s], omega [rad/s]; the double integrator's velocity [m/s])."""

    position: float = 0.0
    state: float = 0.0

    def __bool__(self) -> bool:
        return self.position > 0 or self.state > 0


@dataclass
class Sensed:
    """What M robots sense: their own states ``x`` (M, n) and their K nearest neighbours' ``x_nb``
    (M, K, n) (rows of padding slots hold robot 0 of the array; ``nb_mask`` says which are real), the
    neighbour indices within each swarm ``neighbour_ids`` (M, K) (-1 pads) and the K_o nearest detected
    obstacles ``ob_idx``, ``ob_mask`` (M, K_o) (eq. 21). ``noisy``: whether ``x``, ``x_nb`` are measurements."""

    x: np.ndarray
    x_nb: np.ndarray | None
    nb_idx: np.ndarray
    nb_mask: np.ndarray
    noisy: bool


def sense(x: np.ndarray, nb_idx: np.ndarray, noise: SensorNoise, generators: list[np.random.Generator],
          n_agents: int) -> Sensed:
    """What robots ``x`` (M, n) of ``len(generators)`` whole swarms sense of themselves and of their
    neighbours ``nb_idx`` (M, K) (rows of ``x``, -1 pads). With noise, swarm b's generator draws its robots'
    own noise (N, n), then their neighbours' (N, K, n): every robot measures each neighbour independently."""
    nb_mask = nb_idx >= 0
    if not noise:
        return Sensed(x, None, nb_idx, nb_mask, noisy=False)
    x_nb = x[np.where(nb_mask, nb_idx, 0)]
    own_noise, nb_noise = np.empty_like(x), np.empty_like(x_nb)
    N = n_agents
    for k, rng in enumerate(generators):
        own_noise[k * N:(k + 1) * N] = rng.normal(0.0, 1.0, (N, x.shape[1]))
        nb_noise[k * N:(k + 1) * N] = rng.normal(0.0, 1.0, x_nb[k * N:(k + 1) * N].shape)
    for values in (own_noise, nb_noise):
        values[..., :2] *= noise.position
        values[..., 2:] *= noise.state
    return Sensed(x + own_noise, x_nb + nb_noise, nb_idx, nb_mask, noisy=True)


def flat_observations(model: Dynamics, sensed: Sensed, beta_dist: np.ndarray, obstacles: np.ndarray,
                      target: np.ndarray | None, scenario, max_obstacles: int) -> np.ndarray:
    """The flat egocentric observation (M, 2 + 6K + 4K_o + 4) float32 of every robot (``FlockingEnv``'s table).

    :param sensed: what the robots sense (:func:`sense`).
    :param beta_dist: (M, K_all) true beta-agent distances (eq. 21): which obstacles are detected.
    :param obstacles: (K_all, 3) rows (x, y, r); ``target`` (2,) or None.
    :param max_obstacles: K_o, the number of nearest detected beta-agents observed.
    """
    x = sensed.x
    q, velocity, heading = model.position(x), model.velocity(x), model.heading(x)
    if sensed.noisy:
        M, K, n = sensed.x_nb.shape
        x_nb = sensed.x_nb.reshape(M * K, n)
        nb_q, nb_velocity = model.position(x_nb), model.velocity(x_nb)
        nb_src = np.where(sensed.nb_mask, np.arange(M * K).reshape(M, K), -1)
    else:
        nb_q, nb_velocity, nb_src = q, velocity, sensed.nb_idx
    with_target = target is not None
    sc = scenario
    return _kernels.flat_observations(
        _kernels.Sensing(q, velocity, np.cos(heading), np.sin(heading), model.body_features(x), nb_q, nb_velocity,
                         nb_src, beta_dist),
        _kernels.World(obstacles, target if with_target else _NO_TARGET, with_target, float(sc.d),
                       float(sc.d_beta), float(sc.d_l), float(sc.r_beta), int(max_obstacles)))


def local_observations(model: Dynamics, sensed: Sensed, beta_dist: np.ndarray, obstacles: np.ndarray,
                       target: np.ndarray | None, r_beta: float, max_obstacles: int, n_agents: int,
                       dtype: np.dtype) -> dict[str, np.ndarray]:
    """What each robot of Algorithm 1 senses, as whole-swarm columns (M, ...) (``FlockingEnv``'s ``Dict``):
    ``state``, ``neighbour_ids`` (within the swarm, -1 pads), ``neighbour_states``, ``neighbour_mask``,
    ``beta_points`` (eqs. 21-22, from the own sensed position), ``beta_mask``, ``target``, ``target_mask``.
    Every array is new (never a view of the env's)."""
    x, nb_idx, nb_mask = sensed.x, sensed.nb_idx, sensed.nb_mask
    M = len(x)
    x_nb = sensed.x_nb if sensed.noisy else x[np.where(nb_mask, nb_idx, 0)]
    ob_idx, ob_mask = _kernels.nearest_beta_rows(beta_dist, int(max_obstacles), float(r_beta))  # eq. 21
    base = (np.arange(M) // n_agents * n_agents)[:, None]
    has_target = target is not None
    return {
        "state": x.astype(dtype),
        "neighbour_ids": np.where(nb_mask, nb_idx - base, -1),
        "neighbour_states": np.where(nb_mask[..., None], x_nb, 0.0).astype(dtype, copy=False),
        "neighbour_mask": nb_mask.astype(np.int8),
        "beta_points": _kernels.selected_beta_agents(model.position(x), obstacles, ob_idx, ob_mask)
        .astype(dtype, copy=False),
        "beta_mask": ob_mask.astype(np.int8),
        "target": np.tile(target if has_target else np.zeros(2), (M, 1)).astype(dtype, copy=False),
        "target_mask": np.full((M, 1), has_target, dtype=np.int8),
    }
