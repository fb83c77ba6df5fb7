"""RLlib (new API stack) trains PPO on flockenv through experiments/integrations/rllib_ppo.py.

Skipped where ray[rllib] is not installed. One local Ray (2 CPUs, no dashboard) serves the module.
"""

import csv
import json
import math
import os
import socket

import pytest

pytest.importorskip("ray.rllib")

import gymnasium  # noqa: E402
import ray  # noqa: E402

from experiments.integrations import rllib_ppo  # noqa: E402

N_AGENTS, MAX_STEPS, BATCH = 3, 30, 120  # 4 episodes of 30 steps per iteration


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray for the whole module (starting one takes seconds)."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def train(tmp_path, *extra: str) -> list[dict[str, float]]:
    """rllib_ppo.main for 2 iterations on a 3-robot swarm; checks the files it writes."""
    rows = rllib_ppo.main(["--iterations", "2", "--num-env-runners", "1", "--n-agents", str(N_AGENTS),
                           "--max-steps", str(MAX_STEPS), "--batch-size", str(BATCH), "--seed", "0",
                           "--out", str(tmp_path), *extra])
    assert [r["iteration"] for r in rows] == [1, 2]
    with open(tmp_path / "progress.csv") as fh:
        written = list(csv.DictReader(fh))
    assert [float(r["env_steps_sampled"]) for r in written] == [r["env_steps_sampled"] for r in rows]
    assert len(json.loads((tmp_path / "progress.json").read_text())) == 2
    assert json.loads((tmp_path / "config.json").read_text())["env_config"]["n_agents"] == N_AGENTS
    return rows


def check_training(rows: list[dict[str, float]]) -> None:
    """Both iterations sampled on the worker, finished episodes and took finite PPO updates."""
    steps = [r["env_steps_sampled"] for r in rows]
    assert steps[0] >= BATCH and steps[1] >= steps[0] + BATCH  # lifetime counters
    for r in rows:
        assert r["agent_steps_sampled"] == N_AGENTS * r["env_steps_sampled"]  # every robot -> "shared"
        assert r["episodes"] >= 1 and r["episode_len_mean"] == MAX_STEPS  # truncation ends episodes
        for key in ("episode_return_mean", "total_loss", "policy_loss", "vf_loss", "entropy"):
            assert math.isfinite(r[key]), (key, r)
        assert r["return_per_robot_mean"] == pytest.approx(r["episode_return_mean"] / N_AGENTS)
        # the env's last info reached the on_episode_end callback through RLlib's episode (the summary's
        # rms_input is > 0 for a stochastic policy); no metric is NaN once episodes ended: a mean of the finite
        # values, or inf where every episode had it inf (d_a_final when no two robots meet)
        assert math.isfinite(r["rms_input"]) and r["rms_input"] > 0 and r["rms_input_finite"] == 1.0, r
        for key in rllib_ppo.SUMMARY_KEYS:
            assert r[key] > 0 or (key == "t_o" and r[key] == 0.0), (key, r)
            assert 0.0 <= r[f"{key}_finite"] <= 1.0 and (r[f"{key}_finite"] > 0) == math.isfinite(r[key]), (key, r)


class _Episode:
    def __init__(self, summary):
        self.summary = summary

    def get_infos(self, index):
        return {"robot_0": {f"summary_{k}": v for k, v in self.summary.items()}}


class _Logger:
    def __init__(self):
        self.values = {}

    def log_value(self, key, value, reduce, window):
        assert reduce == "mean" and window == rllib_ppo.WINDOW
        self.values.setdefault("/".join(key), []).append(value)

    def reduced(self):
        return {k.split("/")[1]: sum(v) / len(v) for k, v in self.values.items()}


def test_flocking_metrics_are_finite_means_or_inf_never_nan_once_episodes_ended():
    """Why d_a_final and min_d_o read NaN through RLlib before: the callback left infinite values out, so a metric
    infinite in every episode (min_d_o without obstacles) was never logged and read as missing."""
    logger = _Logger()
    for d_a in (2.0, math.inf, 4.0):
        rllib_ppo.log_flocking_summary(episode=_Episode({"d_a_final": d_a, "min_d_o": math.inf, "t_o": 0.0}),
                                       metrics_logger=logger)
    flocking = logger.reduced()
    assert rllib_ppo.flocking_metric(flocking, "d_a_final") == 3.0 and flocking["d_a_final_finite"] == 2 / 3
    assert rllib_ppo.flocking_metric(flocking, "min_d_o") == math.inf and flocking["min_d_o_finite"] == 0.0
    assert rllib_ppo.flocking_metric(flocking, "t_o") == 0.0  # by definition, when no robot came near an obstacle
    assert math.isnan(rllib_ppo.flocking_metric({}, "d_a_final"))  # no episode has ended yet


def test_an_address_ray_cannot_use_is_one_line_before_any_folder(tmp_path, capsys):
    """--address is checked first: one line naming the cause (here nothing listens there), no results folder."""
    assert not ray.is_initialized()  # (runs before the module's local Ray)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(SystemExit) as exit_:
        rllib_ppo.main(["--address", f"127.0.0.1:{port}", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2 and not (tmp_path / "out").exists()
    assert f"cannot reach the Ray cluster at 127.0.0.1:{port}: nothing listens" in capsys.readouterr().err


def test_wrapped_env_follows_rllib_multi_agent_api():
    """The registered env: one Box action per robot, '__all__' truncation at max_steps (no Ray needed)."""
    env = rllib_ppo.make_env({"scenario": "free_flocking", "n_agents": N_AGENTS, "max_steps": 3})
    agents = {f"robot_{i}" for i in range(N_AGENTS)}
    assert set(env.observation_space.spaces) == set(env.action_space.spaces) == agents
    obs, infos = env.reset(seed=0)
    assert set(obs) == agents
    for step in range(3):
        actions = {a: env.action_space[a].sample() for a in obs}
        obs, rewards, terminateds, truncateds, infos = env.step(actions)
        assert set(rewards) == agents and all(math.isfinite(r) for r in rewards.values())
        assert truncateds["__all__"] is (step == 2) and terminateds["__all__"] is False
        assert all(env.observation_space[a].contains(o) for a, o in obs.items())


def test_ppo_flat_observations(local_ray, tmp_path, capsys):
    """Default flat Box observations: PPO, one shared policy, sampling on one Ray worker; free flocking has no
    obstacle, so min_d_o is inf in every episode (no NaN) and t_o 0; the setup says what it does."""
    rows = train(tmp_path)
    check_training(rows)
    assert all(r["min_d_o"] == math.inf and r["min_d_o_finite"] == 0.0 and r["t_o"] == 0.0 for r in rows)
    assert json.loads((tmp_path / "progress.json").read_text())[0]["min_d_o"] == "inf"
    out = capsys.readouterr().out
    assert "building PPO: 1 env runner(s)" in out and "PPO built in" in out


@pytest.mark.parametrize("scenario", ["free_flocking", "obstacles"])
def test_ppo_local_dict_observations(local_ray, tmp_path, scenario):
    """obs_mode='local' (a Dict; free flocking has no obstacles) flattened by the env-to-module connector."""
    env = rllib_ppo.make_env({"scenario": scenario, "n_agents": N_AGENTS, "obs_mode": "local"})
    assert isinstance(env.observation_space["robot_0"], gymnasium.spaces.Dict)
    check_training(train(tmp_path, "--obs-mode", "local", "--scenario", scenario))
