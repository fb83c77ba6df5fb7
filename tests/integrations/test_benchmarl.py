"""BenchMARL integration: the flockenv task's specs, and IPPO and MAPPO (critic on the global state) train."""

import math

import pytest

pytest.importorskip("benchmarl")

import torch  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from experiments.integrations import benchmarl_task  # noqa: E402
from experiments.integrations.benchmarl_task import FlockingTask  # noqa: E402

N = 3
OBS_DIM = 2 + 6 * 6 + 4 * 2 + 4  # flat observation with the default K = 6, K_o = 2


@pytest.mark.parametrize("task_enum", list(FlockingTask))
def test_task_specs(task_enum):
    task = task_enum.get_task({"n_agents": N, "max_steps": 20})
    assert task.config == {"n_agents": N, "max_steps": 20, "initial_states": "random"}
    env = task.get_env_fun(num_envs=1, continuous_actions=True, seed=0, device="cpu")()
    check_env_specs(env)
    assert env.scenario.name == task_enum.name.lower()  # attribute access falls through to the flockenv env
    assert task.group_map(env) == {"robot": [f"robot_{i}" for i in range(N)]}
    assert list(task.observation_spec(env).keys(True, True)) == [("robot", "observation")]
    assert task.observation_spec(env)["robot", "observation"].shape == (N, OBS_DIM)
    info = task.info_spec(env)
    assert {k[:2] for k in info.keys(True, True)} == {("robot", "info")} and ("robot", "info", "J_q") in info.keys(True)
    state = task.state_spec(env)
    assert list(state.keys()) == ["state"] and state["state"].shape == (N * 5,)
    assert state["state"].dtype == torch.float32
    assert task.action_spec(env)["robot", "action"].shape == (N, 2)
    assert task.action_mask_spec(env) is None
    assert task.max_steps(env) == 20 and task.env_name() == "flockenv"
    assert task.supports_continuous_actions() and not task.supports_discrete_actions() and not task.has_render(env)


class LossRecorder(benchmarl_task.Callback):
    """Keeps every training step's loss values."""

    def __init__(self):
        super().__init__()
        self.losses = []

    def on_train_end(self, training_td, group):
        self.losses.append({k: v for k, v in training_td.items() if k.startswith("loss_")})


@pytest.mark.parametrize("algorithm", ["ippo", "mappo"])
def test_experiment_trains(algorithm, tmp_path):
    task = FlockingTask.FREE_FLOCKING.get_task({"n_agents": N, "max_steps": 25})
    recorder = LossRecorder()
    experiment = benchmarl_task.Experiment(  # the same setup as run_experiment, to look at the policy before run()
        task=task, algorithm_config=(benchmarl_task.IppoConfig if algorithm == "ippo"
                                     else benchmarl_task.MappoConfig).get_from_yaml(),
        model_config=benchmarl_task.MlpConfig(num_cells=[32], layer_class=torch.nn.Linear,
                                              activation_class=torch.nn.Tanh),
        seed=0, config=benchmarl_task.experiment_config(tmp_path, iterations=2, frames_per_batch=100,
                                                        minibatch_size=50), callbacks=[recorder])
    critic_in = experiment.losses["robot"].critic_network.in_keys
    assert ("state" in critic_in) == (algorithm == "mappo"), critic_in  # MAPPO: the global state; IPPO: own obs
    before = [p.detach().clone() for p in experiment.policy.parameters()]
    experiment.run()
    assert experiment.n_iters_performed == 2 and experiment.total_frames == 200
    assert len(recorder.losses) == 2
    for losses in recorder.losses:
        assert {"loss_objective", "loss_critic", "loss_entropy"} <= set(losses)
        assert all(torch.isfinite(v).all() for v in losses.values()), losses
    assert math.isfinite(experiment.mean_return)
    after = list(experiment.policy.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
    scalars = next(experiment.folder_name.rglob("scalars"))  # the csv logger's files
    assert (scalars / "train_robot_loss_critic.csv").read_text().count("\n") == 2
    assert (scalars / "collection_robot_info_J_q.csv").exists()  # flockenv's infos are logged


def test_main_runs_both_algorithms(tmp_path, capsys):
    out = benchmarl_task.main(["--iterations", "1", "--frames-per-batch", "100", "--n-agents", "2",
                               "--max-steps", "20", "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert f"results: {out}" in printed and "ippo: 1 iterations, 100 frames" in printed
    assert sorted(p.name.split("_")[0] for p in out.iterdir()) == ["ippo", "mappo"]
