"""RL baselines: SB3 on the batched env (flockenv/vector.py), training (experiments/train_rl.py), SB3Policy."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from stable_baselines3 import PPO, SAC  # noqa: E402
from stable_baselines3.common.vec_env import VecCheckNan, VecMonitor, VecNormalize  # noqa: E402

import flockenv  # noqa: E402
from experiments import compare, train_rl  # noqa: E402
from flockenv.vector import BatchedFlockingEnv  # noqa: E402
from policies.learned import RandomPolicy, SB3Policy, ZeroPolicy  # noqa: E402
from policies.learning import rl  # noqa: E402

SMALL = {"scenario": "free_flocking", "n_agents": 4, "initial_states": "random"}


def small_venv(n_envs: int = 2, seed: int | None = 0, **kwargs) -> BatchedFlockingEnv:
    return BatchedFlockingEnv(n_envs=n_envs, seed=seed, infos="full", **{**SMALL, **kwargs})


def zero_actions(venv: BatchedFlockingEnv) -> np.ndarray:
    return np.zeros((venv.num_envs, 2), dtype=np.float32)


# ---------------------------------------------------------------------- the SB3 adapter under SB3


def test_sb3_algorithms_accept_seed_and_learn_reproducibly():
    params = []
    for _ in range(2):
        venv = VecNormalize(VecCheckNan(small_venv(n_envs=2, seed=None, max_steps=8), raise_exception=True))
        model = PPO("MlpPolicy", venv, n_steps=16, batch_size=64, n_epochs=1, seed=3, device="cpu")
        model.learn(256)
        params.append(np.concatenate([p.detach().numpy().ravel() for p in model.policy.parameters()]))
        assert len(model.ep_info_buffer) > 0 and {"r", "l"} <= set(model.ep_info_buffer[0])
    assert np.array_equal(params[0], params[1])
    sac = SAC("MlpPolicy", small_venv(n_envs=1, seed=None, max_steps=8), learning_starts=16, batch_size=16,
              seed=0, device="cpu")
    sac.learn(64)
    assert sac.num_timesteps >= 64


def test_vec_monitor_on_top_agrees():
    venv = VecMonitor(small_venv(n_envs=2, seed=1, max_steps=3))
    venv.reset()
    for _ in range(3):
        _, _, dones, infos = venv.step(zero_actions(venv.venv))
    assert dones.all()
    assert all(set(info["episode"]) == {"r", "l", "t"} and info["episode"]["l"] == 3 for info in infos)
    assert all("J_q_final" in info["episode_summary"] for info in infos)


# ---------------------------------------------------------------------- training and the learned policy


def tiny_config(**kwargs) -> train_rl.TrainConfig:
    base = dict(scenario="free_flocking", n_agents=4, episode_steps=20, n_envs=2, total_timesteps=512, n_steps=32,
                batch_size=64, n_epochs=1, eval_freq=256, eval_episodes=1, checkpoint_freq=256,
                final_eval_episodes=1, progress=False)
    return train_rl.TrainConfig(**{**base, **kwargs})


def test_train_writes_model_stats_config_and_logs(tmp_path, capsys):
    path = train_rl.main(["--scenario", "free_flocking", "--n-agents", "4", "--episode-steps", "20", "--n-envs", "2",
                          "--total-timesteps", "512", "--n-steps", "32", "--batch-size", "64", "--n-epochs", "1",
                          "--eval-freq", "256", "--eval-episodes", "1", "--checkpoint-freq", "256",
                          "--final-eval-episodes", "1", "--max-neighbours", "4", "--no-progress",
                          "--out", str(tmp_path / "run")])
    out = path.parent
    assert path.name == "model.zip" and str(path.resolve()) in capsys.readouterr().out
    for name in ("model.zip", "vecnormalize.pkl", "config.json", "progress.csv", "eval.csv", "best_model.zip",
                 "best_model_vecnormalize.pkl"):
        assert (out / name).exists(), name
    assert list((out / "checkpoints").glob("rl_model_*_steps.zip"))
    config = json.loads((out / "config.json").read_text())
    assert config["env_kwargs"]["max_neighbours"] == 4 and config["env_kwargs"]["initial_states"] == "random"
    assert config["dt"] == 0.3 and config["obs_shape"] == [2 + 6 * 4 + 4 * 2 + 4]
    assert set(config["final_comparison"]) == {"learned", "zero", "random"}
    header = (out / "eval.csv").read_text().splitlines()[0].split(",")
    assert {"timesteps", "mean_reward", "J_q_mean", "d_a_min", "d_o_min", "J_q_final", "min_d_a"} <= set(header)
    progress = (out / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"eval/J_q_final", "flocking/J_q_final", "rollout/ep_rew_mean"} <= set(progress)

    # the saved policy: batched, normalised, clipped; compare.py builds a matching env
    policy = compare.make_policy(str(path), "free_flocking")
    assert isinstance(policy, SB3Policy) and policy.name == "ppo" and policy.dt == 0.3
    assert policy.obs_mode == "flat" and policy.env_kwargs == {"max_neighbours": 4, "max_obstacles": 2,
                                                              "dynamics": "unicycle"}
    env = compare.make_env(policy, "free_flocking", "paper", 3.0, 5.0)
    observations, _ = env.reset(seed=0)
    policy.reset(env)
    calls = []
    predict = policy.sb3_model.predict
    policy.sb3_model.predict = lambda obs, **kw: calls.append(obs.shape) or predict(obs, **kw)
    actions = policy.act(observations)
    assert calls == [(10, 38)] and set(actions) == set(env.agents)
    assert all(np.all(np.abs(a) <= 1.0) and a.shape == (2,) for a in actions.values())
    mismatched = flockenv.parallel_env(scenario="free_flocking")  # default max_neighbours=6
    with pytest.raises(ValueError, match="max_neighbours"):
        policy.reset(mismatched)
    table = compare.main(["--scenario", "free_flocking", "--policies", str(path), "--duration", "3",
                          "--out", str(tmp_path / "cmp"), "--no-progress"])
    rows = json.loads((table / "summary.json").read_text())
    assert rows[0]["policy"] == "ppo" and rows[0]["d_a_final"] > 0

    # only the model's own folder is read: a copy elsewhere never picks up this run's (or another's) files
    (out / "elsewhere").mkdir()
    shutil.copy(path, out / "elsewhere" / "model.zip")
    stray = SB3Policy.load(out / "elsewhere" / "model.zip")
    assert stray.obs_rms is None and stray.config == {}
    checkpoint = sorted((out / "checkpoints").glob("rl_model_*_steps.zip"))[0]
    restored = SB3Policy.load(checkpoint)  # a checkpoint: its run's config.json, its own statistics
    assert restored.name == "ppo" and restored.obs_rms is not None


def test_curriculum_keeps_rows_and_trains(tmp_path):
    cfg = tiny_config(n_agents=6, curriculum=True, total_timesteps=768)
    stages = cfg.stages()
    assert [n * copies for n, copies, _ in stages] == [12, 12] and stages[0][0] == 3
    assert sum(steps for *_, steps in stages) == 768
    kwargs = cfg.env_kwargs(3)
    assert np.allclose(kwargs["init_high"], 12.5 + 12.5 * np.sqrt(0.5))
    with pytest.raises(ValueError, match="divide"):
        tiny_config(n_agents=6, curriculum=True, curriculum_agents=[5]).stages()
    path = train_rl.train(tiny_config(n_agents=6, curriculum=True, total_timesteps=768, final_eval_episodes=0),
                          tmp_path)
    assert SB3Policy.load(path).obs_shape == (50,)


# Acceptance: 48k robot-steps of PPO (default TrainConfig hyperparameters, 4 copies x 4 robots) on a small
# free-flocking task (robots start at rest in a 12 m x 12 m box, 40-step = 12 s episodes) beat zero and uniform
# random inputs on the mean episode reward per robot, on 20 fixed evaluation initial states (seeds 1000..1019).
# Measured on this (shared 2-core) machine over 8 training seeds, zero = -391.4 and random = -368.3:
#   seed     0      1      2      3      4      5      6      7
#   learned -236.7 -215.3 -236.7 -231.0 -220.4 -253.5 -183.8 -228.3
#   margin   131.6  153.0  131.6  137.3  147.9  114.8  184.5  140.0   (learned - max(zero, random))
# (With 24k steps the smallest margin over 6 seeds was 17.7; with the scenario's initial speeds in [-1, 1] the
# zero-input baseline is much luckier and 40-96k steps lost to it on 1 seed in 3 or 4.)
# Training takes 20-25 s here when the machine is otherwise idle, 40-90 s with other jobs running.
ACCEPTANCE = dict(n_agents=4, episode_steps=40, n_envs=4, total_timesteps=48_000,
                  scenario_options={"init_high": [12, 12], "init_speed": 0.0},
                  eval_freq=0, checkpoint_freq=0, final_eval_episodes=0, progress=False)
MARGIN = 50.0
"""Required lead over the better baseline: well below the smallest measured margin (114.8)."""


@pytest.mark.slow
def test_learned_policy_beats_zero_and_random(tmp_path):
    cfg = train_rl.TrainConfig(seed=0, **ACCEPTANCE)
    path = train_rl.train(cfg, tmp_path)
    env_kwargs = cfg.env_kwargs()
    learned = np.mean(rl.baseline_returns(SB3Policy.load(path), env_kwargs, 20, seed=1000))
    zero = np.mean(rl.baseline_returns(ZeroPolicy(), env_kwargs, 20, seed=1000))
    random = np.mean(rl.baseline_returns(RandomPolicy(0), env_kwargs, 20, seed=1000))
    assert learned > max(zero, random) + MARGIN, (learned, zero, random)


def test_training_venv_is_the_batched_env_with_every_option():
    cfg = train_rl.TrainConfig(scenario="free_flocking", n_envs=2, n_agents=6, episode_steps=30,
                               scenario_options={"position_noise": 0.1, "actuator_noise": 0.2})
    venv = rl.make_venv(cfg, 6, 2, seed=11)
    assert isinstance(venv.venv, BatchedFlockingEnv) and venv.num_envs == 12
    assert venv.venv.settings.position_noise == 0.1 and venv.venv.settings.actuator_noise == 0.2
    with pytest.raises(TypeError):
        train_rl.TrainConfig(vec_env="swarm")  # the option is gone: one VecEnv for every setting


def test_cli_has_one_option_per_config_field():
    parser = argparse.ArgumentParser()
    train_rl.add_config_arguments(parser)
    assert train_rl.config_from_args(parser.parse_args([])) == train_rl.TrainConfig()
    dests = {action.dest for action in parser._actions}
    assert {f.name for f in dataclasses.fields(train_rl.TrainConfig)} <= dests
    args = parser.parse_args(["--no-normalize-obs", "--gae-lambda", "0.9", "--clip-range", "0.1", "--buffer-size",
                              "1000", "--scenario-option", "init_high=[12,12]", "--reward", "goal=0.5",
                              "--net-arch", "32", "32", "--n-agents", "5", "--curriculum", "--algo", "sac"])
    cfg = train_rl.config_from_args(args)
    assert (cfg.normalize_obs, cfg.gae_lambda, cfg.clip_range, cfg.buffer_size) == (False, 0.9, 0.1, 1000)
    assert cfg.scenario_options == {"init_high": [12, 12]} and cfg.reward == {"goal": 0.5}
    assert (cfg.net_arch, cfg.n_agents, cfg.curriculum, cfg.algo) == ([32, 32], 5, True, "sac")
    with pytest.raises(SystemExit):
        parser.parse_args(["--algo", "dqn"])
    assert "Robot-steps" in parser.format_help() and ":class:" not in parser.format_help()


def test_ppo_from_a_student_starts_with_its_actions(tmp_path):
    """--init-student: PPO's actor is the student's (same inputs for the same observations, through the
    VecNormalize statistics it starts from), its critic fresh; a layout other than the student's is refused."""
    from policies.student import ObsStats, StudentSpec, load_student, make_student, save_student

    spec = StudentSpec(obs_dim=2 + 6 * 4 + 4 * 2 + 4, net_arch=(32, 32))
    stats = ObsStats(np.linspace(-1, 1, spec.obs_dim), np.linspace(0.5, 2.0, spec.obs_dim))
    layout = {"max_neighbours": 4, "max_obstacles": 2, "dynamics": "unicycle"}
    path = save_student(tmp_path / "student", make_student(spec), spec, stats, {"name": "s", "dt": 0.3,
                                                                                "env_kwargs": layout})
    cfg = tiny_config(max_neighbours=4, init_student=str(path))
    assert cfg.net_arch == [32, 32]  # the student's shape
    venv = rl.make_venv(cfg, 4, 2, seed=0)
    model = rl.make_model(cfg, venv, None)
    obs = np.random.default_rng(0).normal(size=(5, spec.obs_dim)).astype(np.float32)
    actions, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    np.testing.assert_allclose(actions, load_student(path).act_batch(obs), rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="layout"):
        tiny_config(max_neighbours=6, init_student=str(path))
    with pytest.raises(ValueError, match="algo 'ppo'"):
        tiny_config(max_neighbours=4, algo="sac", init_student=str(path))


def test_critic_warmup_trains_the_critic_only(tmp_path):
    import torch

    cfg = tiny_config(total_timesteps=256, critic_warmup=256, eval_freq=0, checkpoint_freq=0, final_eval_episodes=0)
    initial = rl.make_model(cfg, rl.make_venv(cfg, 4, 2, seed=0), None).policy.state_dict()
    trained = PPO.load(train_rl.train(cfg, tmp_path)).policy.state_dict()
    actor = [k for k in initial if k.startswith(("mlp_extractor.policy_net", "action_net", "log_std"))]
    critic = [k for k in initial if k.startswith(("mlp_extractor.value_net", "value_net"))]
    assert actor and critic
    assert all(torch.equal(initial[k], trained[k]) for k in actor)  # frozen throughout
    assert not all(torch.equal(initial[k], trained[k]) for k in critic)  # while the critic learned
    with pytest.raises(ValueError, match="critic_warmup"):
        tiny_config(algo="sac", critic_warmup=10)


# ---------------------------------------------------------------------- training inside the safety shield


def test_training_inside_the_shield_evaluates_what_it_trained(tmp_path):
    """--shield: PPO learns in ShieldedVecEnv (the penalty on the correction in its rewards), eval.csv and the final
    comparison run it inside the shield (and once without), config.json records the settings; the model plays inside
    the shield by the registry's shielded:PATH."""
    from policies.registry import make_env, make_policy
    from policies.rollout import run_episode
    from policies.shield import ShieldedVecEnv

    path = train_rl.main(["--scenario", "free_flocking", "--n-agents", "4", "--episode-steps", "20", "--n-envs", "2",
                          "--total-timesteps", "512", "--n-steps", "32", "--batch-size", "64", "--n-epochs", "1",
                          "--eval-freq", "256", "--eval-episodes", "1", "--checkpoint-freq", "0",
                          "--final-eval-episodes", "1", "--no-progress", "--shield", "--shield-penalty", "0.5",
                          "--out", str(tmp_path / "run")])
    out = path.parent
    config = json.loads((out / "config.json").read_text())
    assert config["shield"] is True and config["shield_penalty"] == 0.5
    final, unshielded = config["training"]["final_eval"], config["training"]["final_eval_unshielded"]
    assert {"shield_active_share", "shield_correction_rms", "shield_infeasible"} <= set(final)
    assert 0.0 <= final["shield_active_share"] <= 1.0 and "shield_active_share" not in unshielded
    assert set(unshielded) == set(final) - {"timesteps", "shield_active_share", "shield_correction_rms",
                                            "shield_infeasible"}
    assert set(config["final_comparison"]) == {"learned", "zero", "random", "learned_unshielded"}
    header = (out / "eval.csv").read_text().splitlines()[0].split(",")
    assert {"shield_active_share", "shield_correction_rms", "J_q_final"} <= set(header)
    progress = (out / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"shield/active", "shield/infeasible", "shield/correction_rms", "eval/shield_active_share"} <= set(progress)

    cfg = train_rl.TrainConfig(**{k: v for k, v in config.items() if k in {f.name for f in
                                                                            dataclasses.fields(train_rl.TrainConfig)}})
    venv = rl.make_venv(cfg, 4, 2, seed=0)
    assert isinstance(venv.venv, ShieldedVecEnv) and venv.venv.correction_penalty == 0.5
    venv.reset()
    _, _, _, infos = venv.step(np.ones((8, 2), dtype=np.float32))
    assert {"shield_proposed_force", "shield_correction_force", "shield_penalty"} <= set(infos[0])

    policy = make_policy(f"shielded:{path}", "free_flocking")
    assert policy.name == "shielded:ppo"
    record = run_episode(make_env(policy, "free_flocking", duration=3.0), policy, seed=0, progress=False)
    assert record.policy_stats["shield_agent_steps"] == 10 * 10


def test_without_the_shield_nothing_changes():
    cfg = train_rl.TrainConfig()
    record = cfg.record()
    assert "shield" not in record and "shield_penalty" not in record
    assert record == {k: v for k, v in dataclasses.asdict(cfg).items() if not k.startswith("shield")}
    assert cfg.shield_config() is None
    assert type(rl.make_venv(tiny_config(), 4, 2, seed=0).venv) is BatchedFlockingEnv  # no wrapper between
    shielded = train_rl.TrainConfig(shield=True, shield_penalty=0.2)
    assert shielded.record()["shield"] is True and shielded.record()["shield_penalty"] == 0.2
    with pytest.raises(ValueError, match="needs shield"):
        train_rl.TrainConfig(shield_penalty=0.1)
    with pytest.raises(ValueError, match="shield_penalty"):
        train_rl.TrainConfig(shield=True, shield_penalty=-1.0)
    with pytest.raises(ValueError, match="shield: .*unicycle"):
        train_rl.TrainConfig(shield=True, dynamics="double_integrator")
    parser = argparse.ArgumentParser()
    train_rl.add_config_arguments(parser)
    cfg = train_rl.config_from_args(parser.parse_args(["--shield", "--shield-penalty", "0.3"]))
    assert (cfg.shield, cfg.shield_penalty) == (True, 0.3)
