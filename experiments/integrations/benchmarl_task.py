"""flockenv as a custom BenchMARL task, trained with IPPO and MAPPO (MAPPO's critic reads the global state).

    python -m experiments.integrations.benchmarl_task --iterations 2

BenchMARL's documented way to add an environment: a :class:`~benchmarl.environments.TaskClass` that says how
to build the TorchRL env and which of its entries are observations, infos, the global state and actions, and a
:class:`~benchmarl.environments.Task` enum that names the tasks. Here each task is a flockenv scenario;
``FlockingTask.FREE_FLOCKING.get_task({"n_agents": 4})`` gives a task with those ``flockenv.parallel_env``
keyword arguments (over :data:`DEFAULT_CONFIG`). The env is ``torchrl.envs.PettingZooWrapper`` around
``flockenv.parallel_env``, one group ``"robot"`` of all robots, with ``return_state=True``: ``state`` is the
env's ``state()`` (all robots' states, float32), which BenchMARL's MAPPO critic takes as its input when a task
has a ``state_spec``. Infos (flat numbers per robot) are logged by BenchMARL as ``collection/robot/info/*``.
"""

from __future__ import annotations

import argparse
import copy
import functools
import time
from pathlib import Path
from typing import Any

import torch
from benchmarl.algorithms import IppoConfig, MappoConfig
from benchmarl.environments import Task, TaskClass
from benchmarl.experiment import Callback, Experiment, ExperimentConfig
from benchmarl.models import MlpConfig
from torchrl.data import Composite
from torchrl.envs import EnvBase, PettingZooWrapper

import flockenv

GROUP = "robot"  # PettingZooWrapper groups "robot_0", "robot_1", ... into one group by their prefix
DEFAULT_CONFIG: dict[str, Any] = {"n_agents": 4, "max_steps": 100, "initial_states": "random"}


def _make_env(config: dict[str, Any], seed: int | None, device: Any) -> EnvBase:
    """The TorchRL env of one flockenv instance (a module-level function: picklable for parallel collection)."""
    env = flockenv.parallel_env(**{"record_trajectory": False, **config})  # no log: constant memory
    return PettingZooWrapper(env, return_state=True, seed=seed, device=device)


class FlockingClass(TaskClass):
    """How BenchMARL builds and reads a flockenv task; ``self.config`` holds ``flockenv.parallel_env`` kwargs."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any):
        # flockenv is not vectorised: BenchMARL runs num_envs copies in a SerialEnv (ParallelEnv on request)
        config = {"scenario": self.name.lower(), **copy.deepcopy(self.config)}
        return functools.partial(_make_env, config, seed, device)

    def supports_continuous_actions(self) -> bool:
        return True  # force and torque in a box

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return self.config.get("render_mode") == "rgb_array"  # env.render() returns an RGB array then

    def max_steps(self, env: EnvBase) -> int:
        return flockenv.parallel_env(**{"scenario": self.name.lower(), **self.config}).max_steps  # as get_env_fun

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._group_entry_spec(env, "observation")

    def info_spec(self, env: EnvBase) -> Composite | None:
        return self._group_entry_spec(env, "info")

    def _group_entry_spec(self, env: EnvBase, entry: str) -> Composite:
        """The env's observation spec with only ``entry`` left in each group (and no global state)."""
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for key in list(spec[group].keys()):
                if key != entry:
                    del spec[group][key]
        del spec["state"]
        return spec

    def state_spec(self, env: EnvBase) -> Composite | None:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None  # every action is always allowed

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "flockenv"


class FlockingTask(Task):
    """The flockenv tasks: one per scenario."""

    FREE_FLOCKING = None
    OBSTACLES = None

    @staticmethod
    def associated_class():
        return FlockingClass

    def get_task(self, config: dict[str, Any] | None = None) -> TaskClass:
        """The task with ``config`` over :data:`DEFAULT_CONFIG` (there is no yaml file to load it from)."""
        return super().get_task(config={**DEFAULT_CONFIG, **(config or {})})


def experiment_config(folder: Path, iterations: int = 2, frames_per_batch: int = 200, n_envs: int = 2,
                      minibatch_size: int = 100, epochs: int = 2) -> ExperimentConfig:
    """A tiny CPU configuration: ``iterations`` x ``frames_per_batch`` frames, csv logger, no evaluation or video."""
    config = ExperimentConfig.get_from_yaml()
    config.sampling_device = config.train_device = config.buffer_device = "cpu"
    config.max_n_iters, config.max_n_frames = iterations, None
    config.on_policy_collected_frames_per_batch = frames_per_batch
    config.on_policy_n_envs_per_worker = n_envs
    config.on_policy_minibatch_size = minibatch_size
    config.on_policy_n_minibatch_iters = epochs
    config.lr = 3e-4
    config.evaluation, config.render = False, False
    config.loggers, config.create_json = ["csv"], False
    config.checkpoint_interval, config.checkpoint_at_end = 0, False
    config.save_folder = str(folder)
    return config


def run_experiment(algorithm: str, task: TaskClass, folder: Path, seed: int = 0,
                   callbacks: list[Callback] | None = None, **config_kwargs: Any) -> Experiment:
    """Train ``algorithm`` ("ippo" or "mappo") on ``task`` with small MLPs; returns the finished Experiment."""
    algorithms = {"ippo": IppoConfig, "mappo": MappoConfig}
    if algorithm not in algorithms:
        raise ValueError(f"algorithm must be one of {sorted(algorithms)}, got {algorithm!r}")
    folder.mkdir(parents=True, exist_ok=True)
    model = MlpConfig(num_cells=[64, 64], layer_class=torch.nn.Linear, activation_class=torch.nn.Tanh)
    experiment = Experiment(task=task, algorithm_config=algorithms[algorithm].get_from_yaml(), model_config=model,
                            critic_model_config=copy.deepcopy(model), seed=seed,
                            config=experiment_config(folder, **config_kwargs), callbacks=callbacks)
    experiment.run()
    return experiment


def main(argv: list[str] | None = None) -> Path:
    """Command line: IPPO and MAPPO for a few iterations; prints and returns the results folder."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", choices=[t.name.lower() for t in FlockingTask], default="free_flocking")
    parser.add_argument("--n-agents", type=int, default=DEFAULT_CONFIG["n_agents"])
    parser.add_argument("--max-steps", type=int, default=DEFAULT_CONFIG["max_steps"])
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--frames-per-batch", type=int, default=200)
    parser.add_argument("--algorithms", nargs="+", choices=("ippo", "mappo"), default=["ippo", "mappo"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="default: results/benchmarl_<time>")
    args = parser.parse_args(argv)
    task = FlockingTask[args.scenario.upper()].get_task({"n_agents": args.n_agents, "max_steps": args.max_steps})
    out = (args.out or Path("results") / f"benchmarl_{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    for algorithm in args.algorithms:
        experiment = run_experiment(algorithm, task, out, seed=args.seed, iterations=args.iterations,
                                    frames_per_batch=args.frames_per_batch,
                                    minibatch_size=min(100, args.frames_per_batch))
        print(f"{algorithm}: {experiment.n_iters_performed} iterations, {experiment.total_frames} frames, "
              f"mean return {experiment.mean_return:.3f}, logs in {experiment.folder_name}")
    print(f"results: {out}")
    return out


if __name__ == "__main__":
    main()
