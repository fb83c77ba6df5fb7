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
from typing import NamedTuple

import numpy as np

from flockenv import _kernels
from flockenv._kernels import NEIGHBOUR_FEATURES, OBSTACLE_FEATURES, OWN_FEATURES, TARGET_FEATURES
from flockenv.dynamics import Dynamics
from flockenv.scenarios import Scenario

_NO_TARGET = np.zeros(2)  # what the kernels get for "no target" (they ignore it)


@dataclass(frozen=True)
class FlatLayout:
    """Where each part of the flat observation (:func:`flat_observations`, ``obs_mode="flat"``) lies: the own
    body features (:data:`OWN_FEATURES`), K neighbours of :data:`NEIGHBOUR_FEATURES`, K_o beta-agents of
    :data:`OBSTACLE_FEATURES` and the target's :data:`TARGET_FEATURES`, in that order. Within a neighbour's row:
    relative position (``NB_POSITION``), relative velocity (``NB_VELOCITY``), spacing ``NB_SPACING``, mask
    ``NB_MASK``; within a beta-agent's (``OB_*``) and the target's (``TG_*``): relative position, scaled
    distance, mask; all in the robot's body frame. Its numbers are the layout constants of :mod:`flockenv._kernels`,
    which the compiled kernel writes by. Works on numpy arrays and torch tensors alike (slices and reshapes)."""

    max_neighbours: int
    max_obstacles: int

    OWN = slice(0, OWN_FEATURES)
    NB_POSITION = slice(_kernels.NB_POSITION, _kernels.NB_POSITION + 2)
    NB_VELOCITY = slice(_kernels.NB_VELOCITY, _kernels.NB_VELOCITY + 2)
    NB_SPACING = _kernels.NB_SPACING
    NB_MASK = _kernels.NB_MASK
    OB_POSITION = slice(_kernels.OB_POSITION, _kernels.OB_POSITION + 2)
    OB_SPACING = _kernels.OB_SPACING
    OB_MASK = _kernels.OB_MASK
    TG_POSITION = slice(_kernels.TG_POSITION, _kernels.TG_POSITION + 2)
    TG_DISTANCE = _kernels.TG_DISTANCE
    TG_MASK = _kernels.TG_MASK

    @property
    def neighbours(self) -> slice:
        return slice(self.OWN.stop, self.OWN.stop + NEIGHBOUR_FEATURES * self.max_neighbours)

    @property
    def obstacles(self) -> slice:
        start = self.neighbours.stop
        return slice(start, start + OBSTACLE_FEATURES * self.max_obstacles)

    @property
    def target(self) -> slice:
        return slice(self.obstacles.stop, self.obstacles.stop + TARGET_FEATURES)

    @property
    def size(self) -> int:
        return self.target.stop

    def neighbour_rows(self, obs):
        """The neighbours' part of flat observations ``obs`` (..., D) as (..., K, NEIGHBOUR_FEATURES)."""
        return obs[..., self.neighbours].reshape(*obs.shape[:-1], self.max_neighbours, NEIGHBOUR_FEATURES)

    def obstacle_rows(self, obs):
        """The beta-agents' part of flat observations ``obs`` (..., D) as (..., K_o, OBSTACLE_FEATURES)."""
        return obs[..., self.obstacles].reshape(*obs.shape[:-1], self.max_obstacles, OBSTACLE_FEATURES)


def observation_size(max_neighbours: int, max_obstacles: int) -> int:
    """Length of the flat observation: own state (2), K neighbours, K_o beta-agents, target (:class:`FlatLayout`)."""
    return FlatLayout(max_neighbours, max_obstacles).size


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the Gaussian noise on sensed states: positions [m] and the other states
    (psi [rad], v [m/s], omega [rad/s]; the double integrator's velocity [m/s])."""

    position: float = 0.0
    state: float = 0.0


class Sensed(NamedTuple):
    """What M robots sense: their own states ``x`` (M, n), their K nearest neighbours ``nb_idx`` (M, K)
    (rows of ``x``, -1 pads) and, with noise, their measurements ``x_nb`` (M, K, n) of those neighbours
    (padding slots hold a measurement of robot 0, unused). ``noisy``: whether ``x`` and ``x_nb`` are
    measurements (without noise ``x_nb`` is None: the true states ``x[nb_idx]``)."""

    x: np.ndarray
    x_nb: np.ndarray | None
    nb_idx: np.ndarray
    noisy: bool


def sense(x: np.ndarray, nb_idx: np.ndarray, noise: SensorNoise, generators: list[np.random.Generator],
          n_agents: int) -> Sensed:
    """What robots ``x`` (M, n) of ``len(generators)`` whole swarms sense of themselves and of their
    neighbours ``nb_idx`` (M, K) (rows of ``x``, -1 pads). With noise, swarm b's generator draws its robots'
    own noise (N, n), then their neighbours' (N, K, n): every robot measures each neighbour independently."""
    if not (noise.position > 0 or noise.state > 0):
        return Sensed(x, None, nb_idx, False)
    x_nb = x[np.where(nb_idx >= 0, nb_idx, 0)]
    own_noise, nb_noise = np.empty_like(x), np.empty_like(x_nb)
    N = n_agents
    for k, rng in enumerate(generators):
        own_noise[k * N:(k + 1) * N] = rng.normal(0.0, 1.0, (N, x.shape[1]))
        nb_noise[k * N:(k + 1) * N] = rng.normal(0.0, 1.0, x_nb[k * N:(k + 1) * N].shape)
    for values in (own_noise, nb_noise):
        values[..., :2] *= noise.position
        values[..., 2:] *= noise.state
    return Sensed(x + own_noise, x_nb + nb_noise, nb_idx, True)


def observation_world(scenario: Scenario, max_obstacles: int) -> _kernels.World:
    """The constants of :func:`flat_observations`: obstacles, target, d, d_beta, d_l, r_beta and K_o."""
    target = scenario.target_array
    return _kernels.World(scenario.obstacle_array, target if target is not None else _NO_TARGET, target is not None,
                          float(scenario.d), float(scenario.d_beta), float(scenario.d_l), float(scenario.r_beta),
                          int(max_obstacles))


def flat_observations(model: Dynamics, sensed: Sensed, beta_dist: np.ndarray, world: _kernels.World) -> np.ndarray:
    """The flat egocentric observation (M, 2 + 6K + 4K_o + 4) float32 of every robot (``FlockingEnv``'s table).

    :param sensed: what the robots sense (:func:`sense`).
    :param beta_dist: (M, K_all) true beta-agent distances (eq. 21): which obstacles are detected.
    :param world: the scenario's constants (:func:`observation_world`).
    """
    x = sensed.x
    q = model.position(x)
    frame_rows = getattr(model, "frame_rows", None)  # the compiled twin of the three lines below, where there is one
    if frame_rows is not None:
        velocity, cos, sin = frame_rows(x)
    else:
        velocity, heading = model.velocity(x), model.heading(x)
        cos, sin = np.cos(heading), np.sin(heading)
    if sensed.noisy:
        M, K, n = sensed.x_nb.shape
        x_nb = sensed.x_nb.reshape(M * K, n)
        nb_q, nb_velocity = model.position(x_nb), model.velocity(x_nb)
        nb_src = np.where(sensed.nb_idx >= 0, np.arange(M * K).reshape(M, K), -1)
    else:
        nb_q, nb_velocity, nb_src = q, velocity, sensed.nb_idx
    return _kernels.flat_observations(q, velocity, cos, sin, model.body_features(x), nb_q,
                                      nb_velocity, nb_src, beta_dist, *world)  # the fields of Sensing, World


def local_observations(model: Dynamics, sensed: Sensed, beta_dist: np.ndarray, world: _kernels.World, n_agents: int,
                       dtype: np.dtype) -> dict[str, np.ndarray]:
    """What each robot of Algorithm 1 senses, as whole-swarm columns (M, ...) (``FlockingEnv``'s ``Dict``):
    ``state``, ``neighbour_ids`` (within the swarm, -1 pads), ``neighbour_states``, ``neighbour_mask``,
    ``beta_points`` (eqs. 21-22, from the own sensed position), ``beta_mask``, ``target``, ``target_mask``.
    Every array is new (never a view of the env's)."""
    x, nb_idx = sensed.x, sensed.nb_idx
    nb_mask = nb_idx >= 0
    M = len(x)
    x_nb = sensed.x_nb if sensed.noisy else x[np.where(nb_mask, nb_idx, 0)]
    ob_idx, ob_mask = _kernels.nearest_beta_rows(beta_dist, world.max_obstacles, world.r_beta)  # eq. 21
    if M == n_agents:  # one swarm: rows are robot indices
        ids = nb_idx.copy()
    else:
        ids = np.where(nb_mask, nb_idx - (np.arange(M) // n_agents * n_agents)[:, None], -1)
    has_target = world.with_target
    target = np.empty((M, 2), dtype=dtype)
    target[:] = world.target  # zeros without a target (a cast copy per row, as broadcast_to(...).astype)
    return {
        "state": x.astype(dtype),
        "neighbour_ids": ids,
        "neighbour_states": np.where(nb_mask[..., None], x_nb, 0.0).astype(dtype, copy=False),
        "neighbour_mask": nb_mask.astype(np.int8),
        "beta_points": _kernels.selected_beta_agents(model.position(x), world.obstacles, ob_idx, ob_mask)
        .astype(dtype, copy=False),
        "beta_mask": ob_mask.astype(np.int8),
        "target": target,
        "target_mask": np.full((M, 1), has_target, dtype=np.int8),
    }
