"""Reference rollouts of both envs: observations, rewards, dones and numeric infos of short seeded runs.

``tests/data/reference_env_rollouts.npz`` was written by this module at commit c467ba4 (before the batched
core of issue 14): ``python -m tests.env_rollouts tests/data/reference_env_rollouts.npz``. The cases cover
flat and local observations, sensor and actuator noise, float32 and float64, the double integrator, the
dense and the grid neighbour search, and the batched env through auto-resets and collision terminations.
"""
import sys

import numpy as np

import flockenv
from flockenv.vector import BatchedFlockingEnv

NOISE = dict(position_noise=0.05, state_noise=0.02, actuator_noise=0.1)
FLOCKING = {
    "flat_obs": (dict(scenario="obstacles", n_agents=6, initial_states="random"), 15),
    "flat_ff_target": (dict(scenario="free_flocking", n_agents=5, initial_states="random", target=(20.0, 5.0)), 12),
    "flat_noisy": (dict(scenario="obstacles", n_agents=6, initial_states="random", **NOISE), 15),
    "local_noisy64": (dict(scenario="obstacles", n_agents=6, initial_states="random", obs_mode="local",
                           dtype="float64", **NOISE), 10),
    "local_paper32": (dict(scenario="obstacles", obs_mode="local"), 6),
    "local_paper_noisy32": (dict(scenario="obstacles", obs_mode="local", position_noise=0.1), 6),
    "double_integrator": (dict(scenario="obstacles", n_agents=6, initial_states="random",
                               dynamics="double_integrator", **NOISE), 10),
    "grid_n40": (dict(scenario="free_flocking", n_agents=40, initial_states="random"), 5),
    "grid_n40_noisy": (dict(scenario="free_flocking", n_agents=40, initial_states="random", position_noise=0.1), 5),
}
BATCHED = {
    "batched_b3": (dict(n_envs=3, seed=4, scenario="obstacles", n_agents=6, initial_states="random", max_steps=7), 16),
    "batched_grid": (dict(n_envs=2, seed=1, scenario="free_flocking", n_agents=40, initial_states="random",
                          max_steps=4, block_rows=50), 9),
    "batched_collide": (dict(n_envs=3, seed=2, scenario="free_flocking", n_agents=8, initial_states="random",
                             max_steps=30, init_low=(0.0, 0.0), init_high=(3.0, 3.0),
                             reward=flockenv.RewardConfig(terminate_on_collision=True, collision_radius=0.4)), 12),
}


SKIPPED_INFO_KEYS = ("TimeLimit.truncated",)
"""Left out of the recorded infos: the time-limit flag (at episode ends only); the batched env's also leave
out ``connected``, which they gained with issue 14."""
SAFETY_FIELDS = ("collisions", "obstacle_entries")
"""Left out of the recorded episode summaries: the collision counts, which they gained with issue 25 (their values
are checked against :func:`flockenv.metrics.collision_counts` in ``tests/flockenv/test_metrics.py``)."""


def numeric(info, skip=SKIPPED_INFO_KEYS):
    """The info's numbers in key order, but :data:`SKIPPED_INFO_KEYS`."""
    return [float(v) for k, v in sorted(info.items())
            if k not in skip and isinstance(v, (int, float, bool, np.floating, np.integer))]


def flocking(kwargs, steps, out, name):
    env = flockenv.parallel_env(**kwargs)
    rng = np.random.default_rng(7)
    obs, infos = env.reset(seed=3)
    rec = {"obs": [], "rew": [], "info": []}

    def push(obs, rew, infos):
        if isinstance(next(iter(obs.values())), dict):
            for key in next(iter(obs.values())):
                rec.setdefault("obs_" + key, []).append(np.stack([o[key] for o in obs.values()]))
        else:
            rec["obs"].append(np.stack(list(obs.values())))
        rec["rew"].append(np.array(list(rew.values())) if rew is not None else np.zeros(len(obs)))
        rec["info"].append(np.array([numeric(i) for i in infos.values()]))
    push(obs, None, infos)
    u_max = np.asarray(env.scenario.u_max)
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            push(obs, None, infos)
            continue
        acts = {a: rng.uniform(-1.3 * u_max, 1.3 * u_max) for a in env.agents}
        obs, rew, term, trunc, infos = env.step(acts)
        push(obs, rew, infos)
    rec["states"] = [env.states]
    for key, value in rec.items():
        if value:
            out[f"{name}/{key}"] = np.stack(value)


def batched(kwargs, steps, out, name):
    venv = BatchedFlockingEnv(infos="full", **kwargs)
    rng = np.random.default_rng(7)
    obs = venv.reset()
    rec = {"obs": [obs.copy()], "rew": [], "done": [], "info": [], "term": [], "summ": []}
    u_max = np.asarray(venv.scenario.u_max)
    for _ in range(steps):
        u = rng.uniform(-1.3 * u_max, 1.3 * u_max, (venv.num_envs, 2))
        obs, rew, dones, infos = venv.step(u)
        rec["obs"].append(obs.copy())
        rec["rew"].append(rew)
        rec["done"].append(dones)
        rec["info"].append(np.array([numeric(i, SKIPPED_INFO_KEYS + ("connected",)) for i in infos]))
        ends = [np.r_[i["terminal_observation"].ravel(), numeric(i["episode_summary"], SAFETY_FIELDS),
                      i["episode"]["r"], i["TimeLimit.truncated"]] for i in infos if "terminal_observation" in i]
        rec["term"].append(np.concatenate(ends) if ends else np.zeros(0))
        rec["summ"].append(np.array([[v for k, v in s.items() if k not in SAFETY_FIELDS]
                                     for s in venv.episode_summaries()]))
    for key, value in rec.items():
        if key == "term":
            out[f"{name}/{key}"] = np.concatenate(value)
        else:
            out[f"{name}/{key}"] = np.stack(value)
    out[f"{name}/states"] = venv.states


def record() -> dict[str, np.ndarray]:
    """Every case's arrays, keyed ``case/quantity``."""
    out = {}
    for name, (kw, steps) in FLOCKING.items():
        flocking(kw, steps, out, name)
    for name, (kw, steps) in BATCHED.items():
        batched(kw, steps, out, name)
    return out


if __name__ == "__main__":
    arrays = record()
    np.savez_compressed(sys.argv[1], **arrays)
    print(len(arrays), "arrays ->", sys.argv[1])
