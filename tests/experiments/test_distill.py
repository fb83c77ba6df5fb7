"""experiments.distill: behaviour cloning and DAgger of NLDMPF, end to end on a small task."""

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import flockenv  # noqa: E402
from experiments import compare, distill, train_rl  # noqa: E402
from flockenv.dynamics import make_dynamics  # noqa: E402
from flockenv.observations import FlatLayout  # noqa: E402
from policies.learned import RandomPolicy, ZeroPolicy  # noqa: E402
from policies.learning import distillation  # noqa: E402
from policies.rollout import run_episode  # noqa: E402
from policies.student import load_student  # noqa: E402

SMALL = ["--scenario", "free_flocking", "--rounds", "4", "--episodes", "12", "--duration", "30", "--agents", "6", "10",
         "--gradient-steps", "1500", "--batch-size", "1024", "--qp-solver", "batched", "--no-progress"]
"""A small distillation: 4 rounds (behaviour cloning, 3 DAgger rounds) of 12 free-flocking episodes of 30 s, the
expert's QPs batched (about 2 minutes on 2 cores; with 8 episodes a round the student still collided now and then)."""


def evaluate(policy, seeds, duration=30.0):
    """J_q,final, min d_a and the collision counts of ``policy`` on free flocking from random starts."""
    rows = []
    for seed in seeds:
        env = compare.make_env(policy, "free_flocking", "random", duration, 5.0, min_separation=2.0)
        rows.append(run_episode(env, policy, seed=seed, progress=False).summary)
    return rows


def test_config_is_checked_before_any_episode(capsys):
    for argv, message in ((["--agents", "9", "3"], "agents"), (["--target", "x"], "invalid choice"),
                          (["--beta0", "2"], "beta0"), (["--seed", "-1"], "--seed")):
        with pytest.raises(SystemExit):
            distill.main([*argv, "--out", "/nonexistent/never"])
        assert message in capsys.readouterr().err
    rounds = distill.DistillConfig(scenario="obstacles", episodes=6)
    settings = rounds.episode_settings(1)
    assert settings == rounds.episode_settings(1) and settings != rounds.episode_settings(2)  # seeded by round
    assert settings[0]["initial_states"] == "paper" and settings[0]["scenario_options"] == {}
    assert all(s["seed"] >= distillation.EVAL_SEEDS_BELOW for s in settings)  # never compare's --seeds 0, 1, ...
    assert all(8 <= s["scenario_options"]["n_agents"] <= 40 for s in settings[1:])
    assert sum("obstacles" in s["scenario_options"] for s in settings) == 3  # every other random episode
    assert [rounds.beta(r) for r in range(4)] == [1.0, 0.5, 0.25, 0.125]
    with_short = distill.DistillConfig(scenario="obstacles", episodes=6, short_episodes=4, short_duration=15.0)
    short = with_short.episode_settings(1)
    assert short[:6] == settings  # the long episodes stay as they were: a run can --resume with short ones added
    assert [s["scenario_options"]["duration"] for s in short[6:]] == [15.0] * 4
    assert all(s["initial_states"] == "random" for s in short[6:]) and len({s["seed"] for s in short}) == 10
    with pytest.raises(ValueError, match="short_episodes"):
        distill.DistillConfig(short_episodes=-1)
    for bad in ({"safety_steps": -1}, {"safety_horizon": 0}, {"safety_weight": float("nan")}, {"safety_loss": "x"},
                {"safety_radius": -1.0}):
        with pytest.raises(ValueError, match="safety"):
            distill.DistillConfig(**bad)


def test_start_clearance_keeps_large_swarms_out_of_the_obstacles(tmp_path):
    args, cfg = distill.parse_args(["--agents", "200", "200", "--start-clearance", "1", "--episodes", "3",
                                    "--qp-solver", "batched", "--out", str(tmp_path / "never")])
    assert cfg.start_clearance == 1.0
    settings = cfg.episode_settings(0)
    assert "start_clearance" not in settings[0]  # the paper's start
    assert [s["start_clearance"] for s in settings[1:]] == [1.0, 1.0]
    assert all("start_clearance" not in s for s in distill.DistillConfig(episodes=3).episode_settings(0))
    episode = {**settings[1], "scenario_options": {**settings[1]["scenario_options"], "duration": 0.6}}
    plain = {k: v for k, v in episode.items() if k != "start_clearance"}
    common = {"beta": 1.0, "student_sha256": None, "max_neighbours": 6, "max_obstacles": 2,
              "data_dir": str(tmp_path)}
    with pytest.warns(UserWarning, match="robots start inside an obstacle"):
        inside = distillation.expert_episode(**plain, **common, key="plain")
    clear = distillation.expert_episode(**episode, **common, key="clear")
    assert inside["summary"]["obstacle_entries"] > 0  # 200 robots at the paper's density: some start inside one
    assert clear["summary"]["obstacle_entries"] == 0 and clear["samples"] == inside["samples"] == 400
    with pytest.raises(ValueError, match="start_clearance"):
        distill.DistillConfig(start_clearance=-1.0)


def test_ship_writes_only_into_a_source_checkout_over_shipped_students(tmp_path):
    checkout = tmp_path / "repo"
    (checkout / ".git").mkdir(parents=True)
    data = checkout / "policies" / "data"
    data.mkdir(parents=True)
    assert distill.ship_target("obstacles", data) == data.resolve() / "distilled_obstacles"
    (data / "distilled_obstacles.json").write_text(json.dumps({"format": 1, "name": distill.SHIPPED_NAME}))
    assert distill.ship_target("obstacles", data).name == "distilled_obstacles"  # the project's own: replaced
    (data / "distilled_obstacles.json").write_text(json.dumps({"format": 1, "name": "someone else's"}))
    (data / "distilled_free_flocking.npz").write_bytes(b"")  # weights without their JSON
    for scenario in ("obstacles", "free_flocking"):
        with pytest.raises(ValueError, match="not a shipped student"):
            distill.ship_target(scenario, data)
    installed = checkout / "lib" / "site-packages" / "policies" / "data"
    installed.mkdir(parents=True)
    for folder in (installed, tmp_path / "unpacked" / "policies" / "data"):  # an install; no git work tree
        folder.mkdir(parents=True, exist_ok=True)
        with pytest.raises(ValueError, match="source checkout"):
            distill.ship_target("obstacles", folder)


@pytest.mark.filterwarnings("ignore:robots start inside an obstacle")  # (some random starts of the obstacle term's)
def test_predicted_intrusion_by_hand_and_against_eq30():
    import torch

    model = make_dynamics("unicycle", 0.3)
    cfg = distill.DistillConfig()
    obs = np.zeros((2, 50), dtype=np.float32)
    obs[:, 0] = 1.0  # v = 1 m/s, omega = 0
    obs[:, 2:8] = [3.0, 0.0, -1.0, 0.0, (3.0 - 7.0) / 7.0, 1.0]  # a standing neighbour 3 m straight ahead
    u = torch.tensor([[0.0, 0.0], [-1.0, 0.0]])  # coast, or brake at F_max
    got = distillation.predicted_intrusion(torch.from_numpy(obs), u, model, 6, 2.0, 5)
    # coasting: |p - q(k)| = 3 - 0.3 k = 2.7, 2.4, 2.1, 1.8, 1.5 -> 0.2^2 + 0.5^2; braking: q(k) = 0.3, 0.51, 0.63,
    # 0.66, 0.60 (eq. 30: q+ = q + T v, v+ = v + T F / M), never within 2 m
    np.testing.assert_allclose(got.numpy(), [0.29, 0.0], atol=1e-5)
    excess = distillation.intrusion_excess(torch.from_numpy(obs), u, u.flip(0), model, cfg)
    np.testing.assert_allclose(excess.numpy(), [0.29, 0.0], atol=1e-5)  # only where the student is less safe
    beyond = torch.tensor([[3.0, 0.0]], requires_grad=True)  # saturated to F_max = 1 (speeding up) ...
    loss = distillation.predicted_intrusion(torch.from_numpy(obs[:1]), beyond, model, 6, 2.0, 5).sum()
    loss.backward()
    assert loss.item() > 0.29 and beyond.grad[0, 0] > 0  # ... its gradient still says: less force is safer

    # The obstacle term by hand: beta-agents 2 m straight ahead (sensed), 2 m behind (sensed) and 1 m to the left
    # (not sensed): coasting at 1 m/s, q(k) = (0.3 k, 0) -> the gap to the first one's tangent 2 - 0.3 k
    ahead = np.zeros((2, 50), dtype=np.float32)
    ahead[:, 0] = 1.0
    layout = FlatLayout(6, 2)
    rows = layout.obstacle_rows(ahead)  # (a view: the beta-agent slots of ``ahead``)
    rows[:, 0, layout.OB_POSITION], rows[:, 0, layout.OB_MASK] = [2.0, 0.0], 1.0
    rows[1, 1, layout.OB_POSITION], rows[1, 1, layout.OB_MASK] = [-2.0, 0.0], 1.0
    left = ahead.copy()
    layout.obstacle_rows(left)[:, 0, layout.OB_POSITION], layout.obstacle_rows(left)[:, 0, layout.OB_MASK] = \
        [0.0, 1.0], 0.0
    coast = torch.zeros((2, 2))
    obstacle = distillation.predicted_intrusion(torch.from_numpy(ahead), coast, model, 6, 2.0, 3, 2, 2.0)
    np.testing.assert_allclose(obstacle.numpy(), [0.3**2 + 0.6**2 + 0.9**2] * 2, atol=1e-5)  # behind: no cost
    none = distillation.predicted_intrusion(torch.from_numpy(left), coast, model, 6, 2.0, 3, 2, 2.0)
    np.testing.assert_allclose(none.numpy(), [0.0, 0.0], atol=1e-6)
    off = distillation.predicted_intrusion(torch.from_numpy(ahead), coast, model, 6, 2.0, 3, 2, 0.0)
    np.testing.assert_allclose(off.numpy(), [0.0, 0.0], atol=1e-6)  # r_o = 0: neighbours only
    inside = ahead[:1].copy()  # the robot 0.5 m inside an obstacle whose boundary point is 0.5 m behind it
    rows = layout.obstacle_rows(inside)
    rows[0, 0, layout.OB_POSITION], rows[0, 0, layout.OB_SPACING], rows[0, 0, layout.OB_MASK] = [-0.5, 0.0], -1.1, 1
    stay = distillation.predicted_intrusion(torch.from_numpy(inside), coast[:1], model, 6, 2.0, 2, 2, 1.0)
    # gap -(0.5 + 0.3 k) (inside, moving further in): (1 + 0.5 + 0.3)^2 + (1 + 0.5 + 0.6)^2
    np.testing.assert_allclose(stay.numpy(), [1.8**2 + 2.1**2], atol=1e-5)
    # ... and against eq. 30 in the world frame (flockenv.dynamics): the tangent's gap is at most the distance to a
    # circular obstacle, the same for a robot heading at its centre
    rng, costs = np.random.default_rng(0), []
    for heading_at_centre in (True, False, False, False, False):
        psi = np.pi / 2 if heading_at_centre else rng.uniform(-3, 3)
        x0 = np.array([[3.0, -2.6, psi, rng.uniform(0.5, 1.0), 0.0]]) if heading_at_centre else \
            np.array([[rng.uniform(-3, 3), rng.uniform(-3, 3), psi, rng.uniform(-1, 1), rng.uniform(-0.3, 0.3)]])
        env = flockenv.parallel_env(scenario="obstacles", n_agents=1, initial_states=x0, obstacles=[[3.0, 0.0, 2.0]],
                                    init_low=[-5, -5], init_high=[5, 5])
        env.reset(seed=0)
        flat = env.flat_observations(6, 2)[env.agents[0]][None]
        ui = np.zeros(2) if heading_at_centre else rng.uniform(-1, 1, 2)
        x, true = x0.copy(), 0.0
        for _ in range(4):
            x = model.step(x, ui[None])
            true += max(0.0, 1.0 - (np.hypot(x[0, 0] - 3.0, x[0, 1]) - 2.0)) ** 2
        got = distillation.predicted_intrusion(torch.from_numpy(flat), torch.tensor(ui[None], dtype=torch.float32),
                                               model, 6, 2.0, 4, 2, 1.0).item()
        if heading_at_centre:
            assert true > 0 and got == pytest.approx(true, rel=1e-4)
        assert got >= true - 1e-5
        costs.append(true)
    assert sum(c > 0 for c in costs) >= 3  # not a comparison of zeros

    # Against flockenv.dynamics (eq. 30) in the world frame: robot 0 holds u, robot 1 coasts (omega = 0, u = 0)
    rng, hits = np.random.default_rng(3), 0
    for _ in range(5):
        x0 = np.array([[0.0, 0.0, rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(-0.5, 0.5)],
                       [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-2, 2), 0.0]])
        env = flockenv.parallel_env(scenario="free_flocking", n_agents=2, initial_states=x0)
        env.reset(seed=0)
        flat = env.flat_observations()[env.agents[0]][None]
        ui = rng.uniform(-1.5, 1.5, 2)  # beyond u_max: saturated as the env does
        x, want = x0.copy(), 0.0
        for _ in range(4):
            x = model.step(x, np.stack([np.clip(ui, -1, 1), np.zeros(2)]))
            want += max(0.0, 4.0 - np.linalg.norm(x[1, :2] - x[0, :2])) ** 2
        got = distillation.predicted_intrusion(torch.from_numpy(flat), torch.tensor(ui[None], dtype=torch.float32),
                                               model, 6, 4.0, 4)
        np.testing.assert_allclose(got.numpy(), [want], rtol=1e-4, atol=1e-5)
        hits += want > 0
    assert hits >= 3  # most of these starts pass within 4 m: the comparison is not of zeros


@pytest.mark.slow
def test_a_small_distillation_beats_zero_random_and_same_budget_ppo(tmp_path, capsys):
    path = distill.main([*SMALL, "--out", str(tmp_path / "distill")])
    out = path.parent
    record = json.loads((out / "distill.json").read_text())
    rounds = record["rounds"]
    assert [r["beta"] for r in rounds] == [1.0, 0.5, 0.25, 0.125]
    samples = [r["samples"] for r in rounds]
    assert samples[0] < samples[1] < samples[2] < samples[3]  # the data set grows by every round's labelled states
    assert rounds[-1]["val_loss"] < 0.8 * rounds[-1]["label_variance"]  # better than the labels' mean
    student = load_student(path)
    seeds = [0, 1, 2]
    (tmp_path / "ppo").mkdir()
    ppo = train_rl.train(train_rl.TrainConfig(scenario="free_flocking", total_timesteps=samples[-1], n_envs=2,
                                              episode_steps=100, eval_freq=0, checkpoint_freq=0, final_eval_episodes=0,
                                              progress=False, scenario_options={"min_separation": 2.0}),
                         tmp_path / "ppo")
    from policies.learned import SB3Policy

    results = {name: evaluate(policy, seeds) for name, policy in
               (("student", student), ("zero", ZeroPolicy()), ("random", RandomPolicy(0)),
                ("ppo", SB3Policy.load(ppo)))}
    jq = {name: np.mean([r["J_q_final"] for r in rows]) for name, rows in results.items()}
    collisions = {name: sum(r["collisions"] for r in rows) for name, rows in results.items()}
    min_da = {name: np.mean([r["min_d_a"] for r in rows]) for name, rows in results.items()}
    print(jq, collisions, min_da)
    baselines = ("zero", "random", "ppo")
    assert all(jq["student"] < 0.5 * jq[name] for name in baselines), jq  # lattice: J_q (eq. 32)
    # Safety (measured: student 0 collisions, min d_a 3.78 m; zero 57 / 0.29, random 10 / 0.98, PPO 12 / 1.40)
    assert all(collisions["student"] < 0.5 * collisions[name] for name in baselines), collisions
    assert all(min_da["student"] > 1.5 * min_da[name] for name in baselines), min_da


def test_resume_reuses_episodes_and_refits_a_student_whose_data_changed(tmp_path):
    tiny = ["--scenario", "free_flocking", "--rounds", "1", "--episodes", "2", "--duration", "3", "--agents", "3", "4",
            "--quick-train", "--no-progress", "--out", str(tmp_path / "d")]
    path = distill.main(tiny)
    first = json.loads((path.parent / "distill.json").read_text())["rounds"][0]
    twin = distill.main([*tiny[:-1], str(tmp_path / "twin")])  # the same seed, another folder: the same student
    with np.load(path) as a, np.load(twin) as b:
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    episode = path.parent / "runs" / "round0_episode1.json"
    stamp = episode.stat().st_mtime_ns
    assert distill.main([*tiny, "--resume"]) == path  # nothing changed: the episodes and the student are reused
    again = json.loads((path.parent / "distill.json").read_text())["rounds"][0]
    assert again["train_loss"] == first["train_loss"] and episode.stat().st_mtime_ns == stamp
    distill.main([*tiny, "--resume", "--short-episodes", "1", "--short-duration", "1.5"])
    more = json.loads((path.parent / "distill.json").read_text())["rounds"][0]
    assert episode.stat().st_mtime_ns == stamp  # the long episodes are reused ...
    assert more["samples"] == first["samples"] + more["episodes"][2]["samples"]  # ... one more added
    assert more["data"] == ["round0_episode0", "round0_episode1", "round0_episode2"]  # ... and the student refitted
    safe = [*tiny, "--resume", "--short-episodes", "1", "--short-duration", "1.5", "--safety-steps", "20"]
    distill.main(safe)  # the safety fine-tuning after the reused round
    fine = json.loads((path.parent / "distill.json").read_text())["safety"]
    assert fine["data"] == more["data"] and fine["settings"]["safety_steps"] == 20
    tuned = path.parent / "students" / "safety.npz"
    stamp = tuned.stat().st_mtime_ns
    distill.main(safe)
    assert tuned.stat().st_mtime_ns == stamp  # the same data and settings: reused ...
    with np.load(tuned) as a, np.load(path) as b:  # ... and it is the result, not the round's student
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    assert json.loads((path.parent / "distill.json").read_text())["safety"] == fine
    distill.main([*safe, "--safety-weight", "10"])
    refit = json.loads((path.parent / "distill.json").read_text())["safety"]
    assert refit["settings"]["safety_weight"] == 10 and tuned.stat().st_mtime_ns != stamp  # other settings: refitted
