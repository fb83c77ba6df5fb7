"""Hostile command lines for every script of experiments/ (issue 26, item 7): each row is one command line that
must end the script at once, before anything runs or any folder is made, the way argparse ends it: exit status 2
and one line ``PROG: error: ...`` on stderr (the last line, no traceback) that names the option at fault.

Rows: compare 33, robustness 19, sqp_iterations 13, distill 32, train_rl 53, animate 10, learning_curves 8,
benchmark 22: 190 cases (tests/experiments/test_output_folders.py, test_distill.py and test_benchmark.py have the
earlier ones, not repeated here). Every row calls the script's ``main(argv)`` in this process with ``--out`` in a
temporary folder, and asserts that the folder (or the animation file) was not created.
"""

from __future__ import annotations

import json
from importlib import import_module, resources

import numpy as np
import pytest

STUDENT = str(resources.files("policies").joinpath("data", "distilled_free_flocking.npz"))
HUGE = str(10**31)


def rows(module: str, cases: list[tuple[list[str], str | tuple[str, ...]]]) -> list:
    return [pytest.param(module, argv, (names,) if isinstance(names, str) else names,
                         id=f"{module}:{' '.join(argv)}"[:90]) for argv, names in cases]


COMPARE = rows("compare", [
    (["--seeds", "-1"], "--seeds"), (["--seeds", "2", "--perturb", "0.1"], "--perturb"),
    (["--duration", "0"], "--duration"), (["--duration", "nan"], "--duration"), (["--duration", "inf"], "--duration"),
    (["--transient-skip", "-1"], "--transient-skip"), (["--transient-skip", "nan"], "--transient-skip"),
    (["--min-separation", "nan", "--initial-states", "random"], "--min-separation"),
    (["--min-separation", "-1", "--seeds", "2"], "--min-separation"),
    (["--perturb", "0"], "--perturb"), (["--perturb", "nan"], "--perturb"),
    (["--perturb", "0.1", "--perturb-seeds", "0"], "--perturb-seeds"),
    (["--perturb-seeds", "3"], "--perturb-seeds"),  # ignored without --perturb: a full paper run
    (["--perturb", "0.1", "--initial-states", "paper"], "--initial-states"),
    (["--policies", "nope"], "nope"), (["--policies", "x.npz"], "x.npz"), (["--policies", "=olfati-saber"], "policy"),
    (["--policies", "{file}"], "--policies"),  # not a model: it failed after the folder was claimed
    (["--policies", "a b=olfati-saber", "a_b=olfati-saber"], "--policies"),  # one trajectory file: after the claim
    (["--seeds", "2", "--policies", "a b=olfati-saber", "a_b=olfati-saber"], "--policies"),
    (["--seeds", "2", "--policies", "x=olfati-saber", "x=nldmpf"], "--policies"),
    (["--workers", "0", "--seeds", "2"], "--workers"), (["--address", "127.0.0.1:1"], "--address"),
    (["--nldmpf-workers", "0"], "--nldmpf-workers"), (["--nldmpf-workers", "2"], "--nldmpf-workers"),
    (["--resume", "--force", "--seeds", "2"], "--resume"), (["--resume"], "--resume"),
    (["--animate", "--seeds", "2"], "--animate"), (["--out", "{file}"], "--out"),
    (["--seeds", "1", "--resume", "--out", "{file}"], "--out"), (["--scenario", "x"], "--scenario"),
    (["--seeds", "x"], "--seeds"), (["--solver", "x"], "--solver"),
])
ROBUSTNESS = rows("robustness", [
    (["--loss", "1"], "--loss"), (["--loss", "-0.1"], "--loss"), (["--loss", "nan"], "--loss"),
    (["--delay", "-1"], "--delay"), (["--delay", "1.5"], "--delay"), (["--duration", "0"], "--duration"),
    (["--safety-radius", "0"], "--safety-radius"), (["--safety-radius", "nan"], "--safety-radius"),
    (["--seed", "-1"], "--seed"), (["--quick", "--loss", "0.1"], "--quick"), (["--workers", "0"], "--workers"),
    (["--resume", "--force"], "--resume"), (["--policies", "x"], "--policies"),
    (["--nldmpf-workers", "0"], "--nldmpf-workers"), (["--out", "{file}"], "--out"),
    (["--loss", "0.1", "0.1"], "--loss"), (["--delay", "1", "1"], "--delay"),  # one run file twice: after the claim
    (["--policies", "nldmpf", "nldmpf"], "--policies"), (["--delay", HUGE], "--delay"),
])
SQP_ITERATIONS = rows("sqp_iterations", [
    (["--n-sqp", "2"], "--n-sqp"), (["--n-sqp", "1", "1"], "--n-sqp"), (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"), (["--tol", "nan"], "--tol"), (["--tol", "inf"], "--tol"),
    (["--workers", "0"], "--workers"), (["--resume", "--force"], "--resume"), (["--out", "{file}"], "--out"),
    (["--solver", "x"], "--solver"), (["--startup", "x"], "--startup"),
    (["--nldmpf-workers", "0"], "--nldmpf-workers"), (["--nldmpf-workers", "2"], "--nldmpf-workers"),
])
DISTILL = rows("distill", [
    (["--rounds", "0"], "--rounds"), (["--rounds", str(10**7)], "--rounds"), (["--episodes", "0"], "--episodes"),
    (["--duration", "0"], "--duration"), (["--duration", "nan"], "--duration"),
    (["--short-episodes", "-1"], "--short-episodes"), (["--short-duration", "0"], "--short-duration"),
    (["--agents", "1", "3"], "--agents"), (["--agents", "3"], "--agents"), (["--agents", "2", HUGE], "--agents"),
    (["--min-separation", "-1"], "--min-separation"),
    (["--min-separation", "1000"], "--min-separation"),  # no swarm fits: it failed in the first episode
    (["--obstacle-jitter", "nan"], "--obstacle-jitter"), (["--beta0", "-0.1"], "--beta0"),
    (["--net-arch", "0"], "--net-arch"), (["--net-arch", "100000", "100000"], "--net-arch"),
    (["--gradient-steps", "0"], "--gradient-steps"), (["--batch-size", "0"], "--batch-size"),
    (["--learning-rate", "0"], "--learning-rate"), (["--learning-rate", "nan"], "--learning-rate"),
    (["--safety-steps", "-1"], "--safety-steps"), (["--safety-weight", "-1"], "--safety-weight"),
    (["--safety-radius", "nan"], "--safety-radius"), (["--safety-learning-rate", "-1"], "--safety-learning-rate"),
    (["--safety-horizon", "0"], "--safety-horizon"), (["--workers", "0"], "--workers"),
    (["--resume", "--force"], "--resume"), (["--out", "{file}"], "--out"),
    (["--nldmpf-workers", "0"], "--nldmpf-workers"), (["--nldmpf-workers", "2"], "--nldmpf-workers"),
    (["--safety-loss", "x"], "--safety-loss"), (["--scenario", "x"], "--scenario"),
])
TRAIN_RL = rows("train_rl", [
    *[([flag, value], flag) for flag, value in (
        ("--total-timesteps", "0"), ("--algo", "x"), ("--seed", "-1"), ("--n-agents", "-1"),
        ("--initial-states", "x"), ("--episode-steps", "0"), ("--dt", "nan"), ("--dt", "1e400"), ("--dynamics", "x"),
        ("--max-neighbours", "-1"), ("--max-neighbours", "1000"), ("--max-obstacles", "-1"),
        ("--scenario-options", "foo"), ("--scenario-options", "d=-1"), ("--scenario-options", "=1"),
        ("--reward", "lattice=-1"), ("--reward", "lattice"), ("--reward", "lattice=[1]"),
        ("--curriculum-agents", "0"), ("--curriculum-fraction", "1"), ("--curriculum-fraction", "nan"),
        ("--learning-rate", "nan"), ("--learning-rate", "0"), ("--lr-schedule", "x"), ("--n-steps", "0"),
        ("--n-epochs", "0"), ("--gae-lambda", "2"), ("--clip-range", "0"), ("--ent-coef", "-1"),
        ("--log-std-init", "nan"), ("--log-std-init", "100"), ("--buffer-size", "0"), ("--learning-starts", "-1"),
        ("--gradient-steps", "0"), ("--eval-freq", "-1"), ("--eval-episodes", "0"), ("--checkpoint-freq", "-1"),
        ("--final-eval-episodes", "-1"), ("--torch-threads", "0"), ("--verbose", "-1"),
        ("--init-student", "{dir}/missing.npz"), ("--init-student", "{file}"), ("--critic-warmup", "-1"),
        ("--scenario", "x"), ("--name", ""))],
    (["--init-student", STUDENT, "--algo", "sac"], "--init-student"),
    (["--init-student", STUDENT, "--max-neighbours", "3"], "--init-student"),  # another observation layout
    (["--critic-warmup", "5", "--algo", "sac"], "--critic-warmup"), (["--seeds", "-1"], "--seeds"),
    (["--seeds", "1", "1"], "--seeds"), (["--workers", "2"], "--workers"), (["--resume"], "--resume"),
    (["--out", "{file}"], "--out"),
])
ANIMATE = rows("animate", [
    (["{traj}", "--fps", "nan"], "--fps"), (["{traj}", "--trail", "-1"], "--trail"),
    (["{traj}", "--panel-px", "0"], "--panel-px"), (["{traj}", "--out", "{file}"], "--out"),
    (["{traj}", "--out", "{dir}"], "--out"), (["{traj}", "--out", "{dir}/a.txt"], "--out"),
    (["{file}"], "trajectory"), (["{npy}"], "trajectory"), (["{dir}/missing.npz"], "trajectory"),
    (["{traj}", "{traj2}"], "durations"),
])
LEARNING_CURVES = rows("learning_curves", [
    (["x={dir}/missing"], "missing"), (["noequals"], "LABEL=FOLDER"), (["=x"], "LABEL=FOLDER"),
    (["a={file}"], "runs/seed_"), (["a={dir}"], "runs/seed_"), (["a={sweep}", "--out", "{file}"], "--out"),
    (["a={sweep}", "a={sweep}"], "label"), (["a={badsweep}"], "evaluations"),
])
BENCHMARK = rows("benchmark", [
    (["nope"], "section"), (["env", "--repeats", "0"], "--repeats"), (["env", "--repeats", "x"], "--repeats"),
    (["env", "--scenario", "x"], "--scenario"), (["student", "--student", "{dir}/missing.npz"], "--student"),
    (["student", "--student", "nldmpf"], "--student"), (["compare", "--torch-threads", "-1"], "--torch-threads"),
    (["nldmpf", "--n-sqp", "2"], "--n-sqp"),  # it ran the 1000 steps, then died without a paper time for 2
    (["sweep", "--sweep-policies", "x"], "--sweep-policies"), (["env", "--out", "{file}"], "--out"),
    (["nldmpf-scale", "--nldmpf-sizes", "0"], "--nldmpf-sizes"), (["nldmpf", "--nldmpf-steps", "0"], "--nldmpf-steps"),
    (["vector", "--batch-sizes", "0"], "--batch-sizes"), (["sweep", "--sweep-duration", "nan"], "--sweep-duration"),
    (["sweep", "--sweep-workers", "0"], "--sweep-workers"), (["compare", "--python", "{dir}/nopython"], "--python"),
    (["compare", "--vmas-batch-sizes", "0"], "--vmas-batch-sizes"),
    (["nldmpf-scale", "--nldmpf-workers", "0"], "--nldmpf-workers"), (["scale", "--scale-sizes", "0"], "--scale-sizes"),
    (["sweep", "--sweep-seeds", "0"], "--sweep-seeds"), (["vector", "--robots-per-swarm", "0"], "--robots-per-swarm"),
    (["compare", "--min-time", "-1"], "--min-time"),
])
ALL = COMPARE + ROBUSTNESS + SQP_ITERATIONS + DISTILL + TRAIN_RL + ANIMATE + LEARNING_CURVES + BENCHMARK
MODULES = {"benchmark": "experiments.benchmark.cli"}
PROGRESS = {"compare", "robustness", "sqp_iterations", "distill", "train_rl"}
"""The scripts with ``--no-progress``."""


@pytest.fixture
def files(tmp_path):
    """The paths a row's placeholders stand for: a plain file, an empty folder, trajectories, sweeps."""
    (tmp_path / "afile").write_text("not a model, a trajectory nor a folder")
    (tmp_path / "folder").mkdir()
    np.save(tmp_path / "array.npy", np.zeros(3))
    for name, steps in (("trajectory_a.npz", 10), ("trajectory_b.npz", 40)):
        t = np.arange(steps) * 0.3
        states = np.zeros((steps, 3, 5))
        states[:, :, 0] = np.arange(3) * 5.0
        np.savez(tmp_path / name, t=t, states=states, actions=np.zeros((steps, 3, 2)), final_state=states[-1],
                 obstacles=np.zeros((0, 3)), target=np.array([np.nan, np.nan]))
    evaluation = {"timesteps": 100.0, "mean_reward": -1.0, "J_q_final": 1.0, "min_d_a": 5.0, "min_d_o": 1e9,
                  "t_o": 1.0, "rms_input": 0.1}
    for sweep, counts in (("sweep", (1,)), ("badsweep", (1, 2))):
        (tmp_path / sweep / "runs").mkdir(parents=True)
        for seed, count in enumerate(counts):
            (tmp_path / sweep / "runs" / f"seed_{seed}.json").write_text(
                json.dumps({"settings": {}, "result": {"eval": [evaluation] * count}}))
    return {"file": tmp_path / "afile", "dir": tmp_path / "folder", "traj": tmp_path / "trajectory_a.npz",
            "traj2": tmp_path / "trajectory_b.npz", "npy": tmp_path / "array.npy", "sweep": tmp_path / "sweep",
            "badsweep": tmp_path / "badsweep"}


@pytest.mark.parametrize(("module", "argv", "names"), ALL)
def test_a_hostile_command_line_ends_at_once_with_one_line_naming_the_option(module, argv, names, files, tmp_path,
                                                                             capsys):
    if module in ("train_rl", "distill") or (module == "compare" and any("student" in a for a in argv)):
        pytest.importorskip("stable_baselines3")
    argv = [a.format(**files) for a in argv]
    out = tmp_path / ("animation.gif" if module == "animate" else "out")
    if "--out" not in argv:
        argv += ["--out", str(out)]
    if module in PROGRESS:
        argv.append("--no-progress")
    main = import_module(MODULES.get(module, f"experiments.{module}")).main
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert ": error: " in last and sum(": error: " in line for line in err.splitlines()) == 1, err
    spellings = {n for name in names for n in (name, name.lstrip("-").replace("-", "_"))}
    assert any(n in last for n in spellings), f"{last!r} does not name {names}"
    assert not out.exists()
