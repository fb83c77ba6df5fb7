"""policies.shield: the barrier certificate (docs/safety.md (S1)-(S8)) by hand, against Clarabel, in closed loop."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings
from pathlib import Path

import clarabel
import numpy as np
import pytest
from scipy import sparse

import flockenv
from flockenv.dynamics import Unicycle
from policies.base import FlockingPolicy
from policies.learned import RandomPolicy, ZeroPolicy
from policies.registry import check_spec, make_env, make_policy, shielded_spec
from policies.shield import (
    BACKENDS,
    ENV_INFO_KEYS,
    PENALTY_INFO_KEY,
    SafetyShield,
    ShieldConfig,
    ShieldedEnv,
    ShieldModel,
    braking_speed,
    constraint_rows,
    filter_inputs,
    sensed_columns,
    stopping_distance,
)

PLANT = ShieldModel(dt=0.3, mass=1.0, u_max=(1.0, 1.0), r_c=8.4, r_beta=8.4)
NO_NEIGHBOURS = (np.zeros((1, 0, 5)), np.zeros((1, 0), dtype=bool))
NO_OBSTACLES = (np.zeros((1, 0, 2)), np.zeros((1, 0), dtype=bool))


def test_stopping_distance_is_the_path_of_the_braking_robot():
    for dt in (0.3, 0.02):
        model = Unicycle(dt=dt)
        for speed in (0.0, 0.1, 0.3, 0.31, 1.0, 2.7):
            for sign in (1.0, -1.0):
                x, path = np.array([1.0, 2.0, 0.4, sign * speed, 0.7]), 0.0
                while x[3] != 0.0:  # brake at F_max, the last step stops exactly; any torque
                    force = -np.sign(x[3]) * min(abs(x[3]), dt * 1.0) / dt
                    nxt = model.step(x, np.array([force, 0.5]))
                    path += np.linalg.norm(nxt[:2] - x[:2])
                    x = nxt
                assert stopping_distance(speed, dt, 1.0) == pytest.approx(path, abs=1e-9)
                assert braking_speed(stopping_distance(speed, dt, 1.0), dt, 1.0) == pytest.approx(speed, abs=1e-9)
    s = np.linspace(0.0, 20.0, 2001)
    w = braking_speed(s, 0.3, 0.5)
    assert np.all(np.diff(w) > 0) and np.allclose(stopping_distance(w, 0.3, 0.5), s, atol=1e-9)
    assert braking_speed(-1.0, 0.3, 1.0) == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_robot_heading_into_an_obstacle_brakes_as_the_closed_form_says(backend):
    # centre (0, 0), heading +x at v = 2 m/s; obstacle centre (4, 0), radius 1: beta-point (3, 0), distance 3 m.
    # S(2) = 0.3 (2 + 1.7 + 1.4 + 1.1 + 0.8 + 0.5 + 0.2) = 2.31 (S1); D_o = 0.05: h = 3 - 0.05 - 2.31 = 0.64 (S4).
    # next centre (0.6, 0): n . (q1 - b) = 2.4. gamma = 1 - exp(-0.3): beta = 2.4 - 0.05 - exp(-0.3) 0.64 (S6)
    #   = 1.875883...; reach R = (8.4 - 1.05) / 2 = 3.675, R - 0.6 = 3.075 does not bind.
    # S^{-1}: knots 0.045 N (N + 1): 1.89 at N = 6 > beta, so N = 6, w = (beta + 0.045 * 30) / 1.8 (S2);
    # F = (w - 2) / 0.3 (S7), tau as proposed.
    x = np.array([[0.0, 0.0, 0.0, 2.0, 0.3]])
    beta = 2.4 - 0.05 - math.exp(-0.3) * 0.64
    force = ((beta + 1.35) / 1.8 - 2.0) / 0.3
    result = filter_inputs(x, *NO_NEIGHBOURS, np.array([[[3.0, 0.0]]]), np.ones((1, 1), bool),
                           np.array([[1.0, 0.4]]), PLANT, ShieldConfig(decay_rate=1.0), backend=backend)
    assert result.u[0, 0] == pytest.approx(force, abs=1e-12) and force == pytest.approx(-0.692822, abs=1e-6)
    assert result.u[0, 1] == 0.4 and result.active[0] and not result.infeasible[0]
    assert result.barrier[0] == pytest.approx(0.64, abs=1e-12)
    # with gamma = 1 (decay_rate inf): beta = 2.35, N = 7: w = (2.35 + 0.045 * 42) / 2.1
    result = filter_inputs(x, *NO_NEIGHBOURS, np.array([[[3.0, 0.0]]]), np.ones((1, 1), bool),
                           np.array([[1.0, 0.4]]), PLANT, ShieldConfig(decay_rate=math.inf), backend=backend)
    assert result.u[0, 0] == pytest.approx(((2.35 + 1.89) / 2.1 - 2.0) / 0.3, abs=1e-12)
    # the condition (S5) holds with equality one step later (the obstacle's true distance, eq. 30's plant)
    nxt = Unicycle(dt=0.3).step(x[0], result.u[0])
    h_next = np.hypot(nxt[0] - 4.0, nxt[1]) - 1.0 - 0.05 - stopping_distance(abs(nxt[3]), 0.3, 1.0)
    assert h_next == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_two_robots_head_on_share_the_barrier(backend):
    # (0, 0) heading +x and (5, 0) heading -x, both at 1.5 m/s: S(1.5) = 0.3 (1.5 + 1.2 + 0.9 + 0.6 + 0.3) = 1.35,
    # h = 5 - 1.05 - 2.7 = 1.25 (S4); next centres 0.45 and 4.55 (eq. 30): 4.1 apart. gamma = 1:
    # c = 4.1 - 1.05 = 3.05, braked S(1.2) = 0.9 each, share = 0.9 + (3.05 - 1.8) / 2 = 1.525 (S6);
    # N = 6 (1.35 < 1.525 <= 1.89): w = (1.525 + 1.35) / 1.8, F = (w - 1.5) / 0.3 each (S7).
    x = np.array([[0.0, 0.0, 0.0, 1.5, 0.0], [5.0, 0.0, math.pi, 1.5, 0.0]])
    nb_x = x[::-1][:, None, :]
    result = filter_inputs(x, nb_x, np.ones((2, 1), bool), np.zeros((2, 0, 2)), np.zeros((2, 0), bool),
                           np.array([[1.0, -0.2], [0.9, 0.3]]), PLANT, ShieldConfig(decay_rate=math.inf),
                           backend=backend)
    force = ((1.525 + 1.35) / 1.8 - 1.5) / 0.3
    np.testing.assert_allclose(result.u, [[force, -0.2], [force, 0.3]], atol=1e-12)
    assert force == pytest.approx(0.324074, abs=1e-6) and result.barrier == pytest.approx([1.25, 1.25])
    model = Unicycle(dt=0.3)
    a, b = model.step(x[0], result.u[0]), model.step(x[1], result.u[1])
    h_next = np.hypot(*(a[:2] - b[:2])) - 1.05 - stopping_distance(abs(a[3]), 0.3, 1.0) \
        - stopping_distance(abs(b[3]), 0.3, 1.0)
    assert h_next == pytest.approx(0.0, abs=1e-9)  # the pair's condition (S5) with equality, half each


def test_a_safe_proposal_is_returned_unchanged():
    x = np.array([[0.0, 0.0, 0.3, 0.5, 0.1], [7.0, 1.0, 2.0, -0.4, 0.0], [3.0, 6.0, -1.0, 0.2, 0.3]])
    nb = np.stack([x[[1, 2]], x[[0, 2]], x[[0, 1]]])
    proposal = np.array([[0.3, -0.7], [-0.25, 0.9], [0.99, -1.0]])
    result = filter_inputs(x, nb, np.ones((3, 2), bool), np.array([[[20.0, 0.0]]] * 3), np.ones((3, 1), bool),
                           proposal, PLANT, ShieldConfig())
    np.testing.assert_allclose(result.u, proposal, rtol=0, atol=1e-9)
    assert not result.active.any() and not result.infeasible.any()
    clipped = filter_inputs(x[:1], *NO_NEIGHBOURS, *NO_OBSTACLES, np.array([[3.0, -2.0]]), PLANT, ShieldConfig())
    assert clipped.u.tolist() == [[1.0, -1.0]] and not clipped.active[0]  # the box alone is not the shield's doing


def _clarabel_qp(A: np.ndarray, b: np.ndarray, u_nominal: np.ndarray) -> tuple[str, np.ndarray | None]:
    """min 1/2 |u - u_nom|^2 s.t. A u <= b with Clarabel (the finite rows)."""
    keep = np.isfinite(b)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-10
    solver = clarabel.DefaultSolver(sparse.csc_matrix(np.eye(2)), -u_nominal, sparse.csc_matrix(A[keep]), b[keep],
                                    [clarabel.NonnegativeConeT(int(keep.sum()))], settings)
    solution = solver.solve()
    return str(solution.status), np.asarray(solution.x)


def test_the_closed_form_is_the_qp_solution_clarabel_finds():
    rng = np.random.default_rng(7)
    n, k, ko = 300, 4, 2
    x = np.column_stack([rng.uniform(-6, 6, (n, 2)), rng.uniform(-np.pi, np.pi, n), rng.uniform(-2.5, 2.5, n),
                         rng.uniform(-1, 1, n)])
    nb_x = np.concatenate([x[:, None, :2] + rng.uniform(-7, 7, (n, k, 2)), rng.uniform(-np.pi, np.pi, (n, k, 1)),
                           rng.uniform(-2.5, 2.5, (n, k, 1)), rng.uniform(-1, 1, (n, k, 1))], axis=-1)
    nb_mask = rng.random((n, k)) < 0.7
    angle = rng.uniform(-np.pi, np.pi, (n, ko))
    beta = x[:, None, :2] + rng.uniform(1.0, 8.0, (n, ko, 1)) * np.stack([np.cos(angle), np.sin(angle)], -1)
    beta_mask = rng.random((n, ko)) < 0.6
    proposal = rng.uniform(-1.5, 1.5, (n, 2))
    for cfg, plant in ((ShieldConfig(), PLANT), (ShieldConfig(decay_rate=3.0, braking=0.6, margin=0.0),
                                                  ShieldModel(0.02, 1.3, (2.0, 0.5), 8.4, 6.0))):
        result = filter_inputs(x, nb_x, nb_mask, beta, beta_mask, proposal, plant, cfg)
        reference = filter_inputs(x, nb_x, nb_mask, beta, beta_mask, proposal, plant, cfg, backend="numpy")
        for got, want in zip(result, reference, strict=True):  # the compiled loop computes the numpy formulas
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        A, b = constraint_rows(x, nb_x, nb_mask, beta, beta_mask, plant, cfg)
        solved = 0
        for i in range(n):
            status, u = _clarabel_qp(A[i], b[i], proposal[i])
            if status == "Solved":
                solved += 1
                assert not result.infeasible[i]
                np.testing.assert_allclose(result.u[i], u, atol=1e-6)
            else:
                assert status == "PrimalInfeasible" and result.infeasible[i], (i, status)
                slowest = max(abs(x[i, 3]) - plant.dt * plant.u_max[0] / plant.mass, 0.0)  # (S8): maximal braking
                assert abs(x[i, 3] + plant.dt * result.u[i, 0] / plant.mass) == pytest.approx(slowest, abs=1e-12)
        assert 0.2 * n < solved < n  # both kinds of instance were checked


class FullThrottle(FlockingPolicy):
    """An adversary: full force ahead, a random torque (flat observations)."""

    obs_mode = "flat"
    name = "full-throttle"

    def reset(self, env):
        super().reset(env)
        self.rng = np.random.default_rng(0)

    def act_batch(self, observations, agents=None):
        rng = self.rng
        return np.column_stack([np.ones(len(observations)), rng.uniform(-1, 1, len(observations))])


def _crowded_env(policy, steps: int):
    """24 robots at rest 1.2 m apart among three obstacles (a start in the safe set, docs/safety.md)."""
    xs, ys = np.meshgrid(np.arange(6) * 1.2, np.arange(4) * 1.2)
    q = np.column_stack([xs.ravel(), ys.ravel()]) + [3.0, 3.0]
    heading = np.random.default_rng(1).uniform(-np.pi, np.pi, len(q))
    start = np.column_stack([q, heading, np.zeros((len(q), 2))])
    return make_env(policy, "obstacles", n_agents=len(q), initial_states=start, max_steps=steps,
                    obstacles=((5.0, 12.0, 2.0), (14.0, 6.0, 3.0), (1.0, -3.0, 1.5)), target=(30.0, 30.0))


@pytest.mark.parametrize("inner", [FullThrottle, lambda: RandomPolicy(3)])
def test_the_closed_loop_stays_safe_from_a_safe_start(inner):
    from policies.rollout import run_episode

    shield = SafetyShield(inner())
    record = run_episode(_crowded_env(shield, 250), shield, seed=0, progress=False, safety_radius=1.0)
    stats = shield.stats()
    assert record.summary["collisions"] == 0 and record.summary["obstacle_entries"] == 0
    assert stats["shield_infeasible"] == 0 and stats["shield_min_barrier"] >= -1e-9
    assert stats["shield_active"] > 100  # it had work to do
    q = record.states[..., :2]
    gaps = np.linalg.norm(q[:, :, None] - q[:, None], axis=-1) + np.eye(q.shape[1]) * 99
    assert gaps.min() >= 1.05 - 1e-9  # D + margin, at every sample (the pair barrier (S4))
    unshielded = inner()
    bare = run_episode(_crowded_env(unshielded, 250), unshielded, seed=0, progress=False, safety_radius=1.0)
    assert bare.summary["collisions"] + bare.summary["obstacle_entries"] > 0  # the test could fail


def test_infeasible_steps_brake_and_are_counted():
    # 1.2 m apart, closing at 1.5 m/s each: h = 1.2 - 1.05 - 2.7 < 0, no input meets (S5): maximal braking (S8)
    start = np.array([[0.0, 0.0, 0.0, 1.5, 0.0], [1.2, 0.0, math.pi, 1.5, 0.0]])
    shield = SafetyShield(ZeroPolicy())
    env = make_env(shield, "free_flocking", n_agents=2, initial_states=start, max_steps=3)
    observations, _ = env.reset(seed=0)
    shield.reset(env)
    actions = shield.act(observations)
    assert [actions[a][0] for a in env.agents] == [-1.0, -1.0]
    assert all(shield.info[a]["shield_infeasible"] for a in env.agents)
    assert shield.stats()["shield_infeasible"] == 2 and shield.stats()["shield_agent_steps"] == 2


def test_the_shield_reads_the_local_observation_and_feeds_a_flat_policy_its_own():
    student = make_policy("distilled")
    shield = make_policy("shielded:distilled")
    assert shield.name == "shielded:distilled" and shield.obs_mode == "local" and shield.dt == student.dt
    env = make_env(shield, "obstacles", initial_states="paper", max_steps=2)
    flat = make_env(student, "obstacles", initial_states="paper", max_steps=2)
    observations, _ = env.reset(seed=0)
    flat_obs, _ = flat.reset(seed=0)
    shield.reset(env)
    student.reset(flat)
    for _ in range(2):  # inactive here: the student's own inputs, bit for bit
        mine, theirs = shield.act(observations), student.act(flat_obs)
        assert not shield.last_result.active.any()
        for a in env.agents:
            np.testing.assert_array_equal(mine[a], theirs[a])
        observations = env.step(mine)[0]
        flat_obs = flat.step(theirs)[0]
    # the true-state sensing of ShieldedEnv gives what the local observation gives
    env = make_env(shield, "obstacles", initial_states="random", min_separation=2.0, max_steps=5)
    env.reset(seed=3)
    cols, sensed = env.observation_columns(), sensed_columns(env.states, env.settings)
    proposal = np.random.default_rng(0).uniform(-1, 1, (20, 2))
    plant = ShieldModel.of(env.settings)
    a = filter_inputs(cols["state"], cols["neighbour_states"], cols["neighbour_mask"], cols["beta_points"],
                      cols["beta_mask"], proposal, plant, ShieldConfig())
    b = filter_inputs(sensed["state"], sensed["neighbour_states"], sensed["neighbour_mask"], sensed["beta_points"],
                      sensed["beta_mask"], proposal, plant, ShieldConfig())
    np.testing.assert_allclose(a.u, b.u, atol=1e-12)
    assert a.active.any()


def test_shielded_env_applies_the_filter_and_reports_proposal_and_correction():
    env = ShieldedEnv(flockenv.parallel_env(scenario="obstacles", initial_states="random", min_separation=2.0,
                                            max_steps=40))
    observations, infos = env.reset(seed=2)
    assert all(set(ENV_INFO_KEYS) <= set(info) for info in infos.values())
    rng = np.random.default_rng(0)
    active = 0
    while env.agents:
        proposed = {a: rng.uniform(-1, 1, 2) for a in env.agents}
        observations, _, _, _, infos = env.step(proposed)
        for r, a in enumerate(env.possible_agents):
            info = infos[a]
            assert info["shield_proposed_force"] == proposed[a][0]
            applied = env.unwrapped.trajectory()[2][-1][r]
            assert applied[0] == pytest.approx(proposed[a][0] + info["shield_correction_force"], abs=1e-12)
            assert applied[1] == pytest.approx(proposed[a][1] + info["shield_correction_torque"], abs=1e-12)
            active += info["shield_active"]
    assert observations["robot_0"].shape == env.observation_space("robot_0").shape  # the flat env's own
    assert active == env.stats()["shield_active"] > 0 and env.stats()["shield_agent_steps"] == 40 * 20
    with pytest.raises(ValueError, match="no action"):
        env.reset(seed=0)
        env.step({"robot_0": np.zeros(2)})
    with pytest.raises(ValueError, match="robot_1"):
        env.step({a: (np.zeros(2) if a != "robot_1" else np.array([np.nan, 0.0])) for a in env.agents})
    from pettingzoo.test import parallel_api_test

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the API test probes an unknown reset option
        parallel_api_test(ShieldedEnv(flockenv.parallel_env(scenario="free_flocking", max_steps=30)), num_cycles=40)


def test_the_benchmark_times_the_shield_beside_nldmpf():
    from experiments.benchmark.shield import time_shield_and_nldmpf

    row = time_shield_and_nldmpf(3, "clarabel")
    assert row["steps"] == 3 and row["n_agents"] == 20
    assert 0 < row["shield_ms_per_agent_step"] < row["nldmpf_ms_per_agent_step"]
    assert row["shield_over_nldmpf"] == pytest.approx(row["shield_ms_per_agent_step"] / row["nldmpf_ms_per_agent_step"])


def test_specs_and_bad_input_are_refused_clearly():
    check_spec("shielded:distilled")
    check_spec("mine=shielded:os")
    assert make_policy("mine=shielded:os").name == "mine"
    assert shielded_spec("distilled") == "shielded:distilled"
    assert shielded_spec("bc=runs/a/bc.npz") == "shielded:bc=shielded:runs/a/bc.npz"
    assert shielded_spec("shielded:zero") == "shielded:zero"
    for spec, match in (("shielded:", "needs the spec"), ("shielded:shielded:zero", "shielded once"),
                        ("shielded:nonsense", "unknown policy")):
        with pytest.raises(ValueError, match=match):
            check_spec(spec)
    for field, value in (("safety_distance", -1.0), ("braking", 0.0), ("braking", 1.5), ("decay_rate", float("nan")),
                         ("margin", "0.1"), ("obstacle_clearance", -0.1)):
        with pytest.raises(ValueError, match=field):
            ShieldConfig(**{field: value})
    with pytest.raises(TypeError, match="FlockingPolicy"):
        SafetyShield(object())
    with pytest.raises(ValueError, match="shielded already"):
        SafetyShield(SafetyShield(ZeroPolicy()))
    with pytest.raises(TypeError, match="ShieldConfig"):
        SafetyShield(ZeroPolicy(), {"margin": 0.1})
    with pytest.raises(ValueError, match="nb_x must have shape"):
        filter_inputs(np.zeros((2, 5)), np.zeros((3, 1, 5)), np.zeros((3, 1)), np.zeros((2, 0, 2)),
                      np.zeros((2, 0)), np.zeros((2, 2)), PLANT, ShieldConfig())
    with pytest.raises(ValueError, match="finite"):
        filter_inputs(np.zeros((1, 5)), *NO_NEIGHBOURS, *NO_OBSTACLES, np.array([[np.nan, 0.0]]), PLANT,
                      ShieldConfig())
    for backend in BACKENDS:
        with pytest.raises(ValueError, match="finite sensed"):
            filter_inputs(np.zeros((1, 5)), np.full((1, 1, 5), np.inf), np.ones((1, 1)), *NO_OBSTACLES,
                          np.zeros((1, 2)), PLANT, ShieldConfig(), backend=backend)
    with pytest.raises(ValueError, match="backend"):
        filter_inputs(np.zeros((1, 5)), *NO_NEIGHBOURS, *NO_OBSTACLES, np.zeros((1, 2)), PLANT, ShieldConfig(),
                      backend="gpu")
    with pytest.raises(ValueError, match="unicycle"):
        ShieldedEnv(flockenv.parallel_env(scenario="free_flocking", dynamics="double_integrator"))
    with pytest.raises(ValueError, match="no room"):
        ShieldedEnv(flockenv.parallel_env(scenario="free_flocking", r_c=1.0, d=0.5), ShieldConfig())
    shield = SafetyShield(ZeroPolicy())
    with pytest.raises(ValueError, match="obs_mode='local'"):
        shield.reset(flockenv.parallel_env(scenario="free_flocking"))
    env = make_env(shield, "free_flocking", position_noise=0.1)
    with pytest.raises(ValueError, match="noise-free"):
        shield.reset(env)


# ---------------------------------------------------------------- the VecEnv wrapper (training inside the shield)

VEC_KWARGS = {"scenario": "obstacles", "initial_states": "random", "min_separation": 2.0, "max_steps": 25}


@pytest.mark.parametrize(("swarms", "penalty"), [(1, 0.0), (3, 0.0), (3, 0.7)])
def test_shielded_vec_env_is_shielded_env_swarm_by_swarm(swarms, penalty):
    """ShieldedVecEnv around B swarms = B ShieldedEnvs around the FlockingEnvs the swarms equal (seeds s + b, the
    same proposals): applied inputs and states bit for bit, every info entry, the (penalised) rewards, through an
    auto-reset; the episode's shield counts are the ShieldedEnv's sums."""
    pytest.importorskip("stable_baselines3")
    from flockenv.vector import BatchedFlockingEnv
    from policies.shield import ShieldedVecEnv

    n = 20
    venv = ShieldedVecEnv(BatchedFlockingEnv(n_envs=swarms, seed=7, **VEC_KWARGS), correction_penalty=penalty)
    envs = [ShieldedEnv(flockenv.parallel_env(**VEC_KWARGS), correction_penalty=penalty) for _ in range(swarms)]
    venv.reset()
    assert all(set(ENV_INFO_KEYS) <= set(info) for info in venv.reset_infos)
    for b, env in enumerate(envs):
        env.reset(seed=7 + b)
    rng = np.random.default_rng(1)
    active = np.zeros(swarms * n, dtype=int)
    episode_ends = 0
    for _ in range(30):  # 25-step episodes: one auto-reset
        proposed = rng.uniform(-1.0, 1.0, (swarms * n, 2)).astype(np.float32)
        _, rewards, dones, infos = venv.step(proposed)
        for b, env in enumerate(envs):
            rows = slice(b * n, (b + 1) * n)
            _, env_rewards, _, _, env_infos = env.step({f"robot_{i}": proposed[b * n + i] for i in range(n)})
            assert np.array_equal(venv.last_applied[rows], env.unwrapped.trajectory()[2][-1])
            assert np.array_equal(venv.last_proposed[rows], env.last_proposed)
            assert np.array_equal(venv.last_correction[rows], env.last_correction)
            for i in range(n):
                agent, r = f"robot_{i}", b * n + i
                keys = ENV_INFO_KEYS + ((PENALTY_INFO_KEY,) if penalty else ())
                assert {k: infos[r][k] for k in keys} == {k: env_infos[agent][k] for k in keys}
                assert rewards[r] == np.float32(env_rewards[agent])
                active[r] += env_infos[agent]["shield_active"]
            if not env.agents:  # the batched swarm reset itself: the same generator goes on
                assert dones[rows].all()
                for i in range(n):
                    episode = infos[b * n + i]["episode"]
                    assert episode["shield_active"] == active[b * n + i]
                    assert episode["shield_correction_sq"] >= 0.0
                active[rows] = 0
                episode_ends += 1
                env.reset()
            else:
                assert np.array_equal(venv.venv.states[b], env.unwrapped.states)
    assert episode_ends == swarms and venv.stats()["shield_active"] > 0
    assert venv.stats()["shield_agent_steps"] == 30 * swarms * n
    if penalty == 0:  # the rewards are the batched env's own
        assert np.array_equal(rewards, venv.venv.last_rewards.astype(np.float32))
    else:
        assert PENALTY_INFO_KEY not in ShieldedEnv(flockenv.parallel_env(**VEC_KWARGS)).reset(seed=0)[1]["robot_0"]


def test_shielded_vec_env_trains_under_sb3_and_refuses_bad_input():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from flockenv.vector import BatchedFlockingEnv
    from policies.shield import ShieldedVecEnv

    small = {"scenario": "free_flocking", "n_agents": 4, "initial_states": "random", "max_steps": 8}
    venv = ShieldedVecEnv(BatchedFlockingEnv(n_envs=2, **small), correction_penalty=0.1)
    model = PPO("MlpPolicy", VecNormalize(venv), n_steps=16, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(128)
    assert venv.stats()["shield_agent_steps"] >= 128 and np.all(np.abs(venv.last_applied) <= 1.0)
    with pytest.raises(ValueError, match=r"swarm 1, robot_2"):
        bad = np.zeros((8, 2))
        bad[6, 0] = np.nan
        venv.step(bad)
    with pytest.raises(ValueError, match="one row per robot"):
        venv.step(np.zeros((3, 2)))
    with pytest.raises(RuntimeError, match="before reset"):
        ShieldedVecEnv(BatchedFlockingEnv(n_envs=1, **small)).step(np.zeros((4, 2)))
    with pytest.raises(TypeError, match="BatchedFlockingEnv"):
        ShieldedVecEnv(flockenv.parallel_env(scenario="free_flocking"))
    with pytest.raises(TypeError, match="ShieldConfig"):
        ShieldedVecEnv(BatchedFlockingEnv(**small), {"margin": 0.1})
    for penalty in (-1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="correction_penalty"):
            ShieldedVecEnv(BatchedFlockingEnv(**small), correction_penalty=penalty)
        with pytest.raises(ValueError, match="correction_penalty"):
            ShieldedEnv(flockenv.parallel_env(scenario="free_flocking"), correction_penalty=penalty)
    with pytest.raises(ValueError, match="unicycle"):
        ShieldedVecEnv(BatchedFlockingEnv(**small, dynamics="double_integrator"))
    with pytest.warns(UserWarning, match="actuator noise"):
        ShieldedVecEnv(BatchedFlockingEnv(**small, actuator_noise=0.1))


def test_the_vec_env_wrapper_is_built_on_first_use():
    """policies.shield imports no stable-baselines3 (nor torch) until ShieldedVecEnv is asked for."""
    code = ("import sys, policies.shield as s\n"
            "assert 'stable_baselines3' not in sys.modules and 'torch' not in sys.modules\n"
            "from policies.shield import ShieldedVecEnv\n"
            "assert ShieldedVecEnv is s.ShieldedVecEnv and ShieldedVecEnv.__module__ == 'policies.shield'\n"
            "print(ShieldedVecEnv.__mro__[1].__name__)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=Path(__file__).parents[2])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "VecEnvWrapper"
    import policies.shield

    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        policies.shield.nothing  # noqa: B018
