"""experiments.sweep and experiments.io: runs kept as they finish, resumed only with the same settings, the
same results on Ray as in one process; output folders claimed by one run each."""

import json
import os
import socket
import stat

import pytest

from experiments import compare, robustness
from experiments.io import PROJECT_FILES, output_dir, write_json
from experiments.sweep import Run, run_sweep, settings_difference

CALLS = []


def square(x, label="a"):
    CALLS.append(x)
    return {"x": x, "square": x * x, "label": label}


def failing_at_three(x):
    if x == 3:
        raise KeyboardInterrupt  # as Ctrl-C in the middle of a sweep
    return {"x": x}


def runs(n, **extra):
    return [Run(f"run{x}", {"x": x, **extra}) for x in range(n)]


def test_results_in_order_each_kept_with_its_settings(tmp_path):
    results = run_sweep(square, runs(4), tmp_path, progress=False)
    assert [r["square"] for r in results] == [0, 1, 4, 9]
    stored = json.loads((tmp_path / "run2.json").read_text())
    assert stored["settings"] == {"x": 2} and stored["result"]["square"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"run{x}.json" for x in range(4)]  # no temp files
    assert stat.S_IMODE(os.stat(tmp_path / "run0.json").st_mode) == 0o666 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_resume_reuses_identical_runs_only(tmp_path):
    run_sweep(square, runs(3), tmp_path, progress=False)
    CALLS.clear()
    assert [r["x"] for r in run_sweep(square, runs(5), tmp_path, resume=True, progress=False)] == list(range(5))
    assert CALLS == [3, 4]  # the three finished runs are reused
    with pytest.raises(FileExistsError, match="--resume"):
        run_sweep(square, runs(5), tmp_path, progress=False)  # not asked to resume
    with pytest.raises(ValueError, match=r"run0.json was made with other settings \(label: not set there"):
        run_sweep(square, runs(5, label="b"), tmp_path, resume=True, progress=False)
    (tmp_path / "run1.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot resume from .*run1.json"):
        run_sweep(square, runs(5), tmp_path, resume=True, progress=False)


def test_an_interrupted_sweep_keeps_its_finished_runs_and_resumes_to_the_same_result(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        run_sweep(failing_at_three, runs(6), tmp_path / "cut", progress=False)
    assert sorted(p.name for p in (tmp_path / "cut").iterdir()) == ["run0.json", "run1.json", "run2.json"]
    resumed = run_sweep(square, runs(6), tmp_path / "cut2", progress=False)
    for x in range(3):  # what the interrupted sweep kept, resumed with a function that works
        (tmp_path / "cut2" / f"run{x}.json").unlink()
        os.replace(tmp_path / "cut" / f"run{x}.json", tmp_path / "cut2" / f"run{x}.json")
    assert [r["x"] for r in run_sweep(square, runs(6), tmp_path / "cut2", resume=True, progress=False)] == \
        [r["x"] for r in resumed]


def test_settings_difference_names_the_setting():
    assert settings_difference({"a": 1, "b": None}, {"a": 1, "b": None}) is None
    assert settings_difference({"duration": 20.0}, {"duration": 5.0}) == "duration: 20.0 there, 5.0 now"
    assert settings_difference({"perturb_m": "inf"}, {"perturb_m": float("inf")}) is None  # as stored in JSON


def test_bad_sweeps_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unique"):
        run_sweep(square, [Run("a", {"x": 1}), Run("a", {"x": 2})], tmp_path, progress=False)
    with pytest.raises(ValueError, match="workers"):
        run_sweep(square, runs(1), tmp_path, workers=0, progress=False)
    with pytest.raises(ValueError, match="file name"):
        Run("../escape", {})


def test_on_ray_the_results_are_those_of_one_process(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    one = run_sweep(square, runs(6), tmp_path / "one", progress=False)
    monkeypatch.setenv("RAY_ADDRESS", "127.0.0.1:1")  # --workers never joins a cluster named there
    two = run_sweep(square, runs(6), tmp_path / "two", workers=2, progress=False)
    assert one == two
    for x in range(6):
        files = [json.loads((tmp_path / sweep / f"run{x}.json").read_text()) for sweep in ("one", "two")]
        same = [{k: v for k, v in f.items() if k != "ran_on"} for f in files]
        assert same[0] == same[1]  # the same settings and result
        assert files[0]["ran_on"] == {"hostname": socket.gethostname(), "pid": os.getpid()}  # in this process
        assert files[1]["ran_on"]["pid"] != os.getpid() and len(files[1]["ran_on"]["node_id"]) == 56  # a Ray worker


# ---------------------------------------------------------------------- output folders


def test_output_folders_are_claimed_by_one_run_each(tmp_path, capsys):
    first = output_dir(tmp_path / "out")
    second = output_dir(tmp_path / "out")  # started while the first one is still empty
    assert first == tmp_path / "out" and second == tmp_path / "out_2"
    write_json(first / "summary.json", {"a": 1})
    (first / "runs").mkdir()
    write_json(first / "runs" / "a.json", {"a": 2})
    (first / "notebook.ipynb").write_text("{}")  # a user's file, beside the results
    assert output_dir(tmp_path / "out", resume=True) == first and (first / "summary.json").exists()
    assert output_dir(tmp_path / "out", force=True) == first
    left = sorted(p.name for p in first.iterdir() if p.name not in PROJECT_FILES)
    assert left == ["notebook.ipynb"]  # every file the project wrote removed (runs/ too), the user's kept
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(ValueError, match="not one"):
        output_dir(foreign, force=True)  # never empty a folder this project did not make
    assert (foreign / "thesis.tex").exists()


# ---------------------------------------------------------------------- the scripts' arguments


@pytest.mark.parametrize("argv, message", [
    (["--policies", "bogus"], "invalid choice"),
    (["--quick", "--loss", "0.2"], "--quick sets its own"),
    (["--loss", "1.5"], "probabilities"),
    (["--loss", "nan"], "probabilities"),
    (["--delay", "-1"], "delay"),
    (["--seed", "-2"], "--seed"),
    (["--workers", "0"], "--workers"),
    (["--resume", "--force"], "choose one"),
])
def test_robustness_checks_its_arguments_before_any_run(argv, message, capsys):
    with pytest.raises(SystemExit):
        robustness.parse_args(argv)
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--policies", "bogus"], "unknown policy"),
    (["--seeds", "-2"], "--seeds"),
    (["--seeds", "2", "--transient-skip", "nan"], "--transient-skip"),
    (["--seeds", "2", "--duration", "-1"], "--duration"),
    (["--resume"], "--resume continues"),
])
def test_compare_checks_its_arguments_before_any_run(argv, message, capsys):
    with pytest.raises(SystemExit):
        compare.parse_args(argv)
    assert message in capsys.readouterr().err


def test_monte_carlo_resumes_only_with_the_same_settings(tmp_path, capsys):
    def argv(duration="1"):
        return ["--policies", "olfati-saber", "--scenario", "free_flocking", "--seeds", "2", "--duration", duration,
                "--no-progress", "--out", str(tmp_path / "mc")]

    out = compare.main(argv())
    summary = (out / "montecarlo.csv").read_text()
    assert sorted(p.name for p in (out / "seeds").iterdir()) == ["olfati-saber_seed0.json", "olfati-saber_seed1.json"]
    again = compare.main([*argv(), "--resume"])
    assert again == out and (out / "montecarlo.csv").read_text() == summary
    with pytest.raises(ValueError, match="duration: 1.0 there, 2.0 now"):
        compare.main([*argv("2"), "--resume"])


def test_robustness_grid_is_the_same_on_ray_and_resumes(tmp_path, capsys):
    pytest.importorskip("ray")
    argv = ["--quick", "--duration", "0.6", "--no-progress"]
    one = robustness.main([*argv, "--out", str(tmp_path / "one")])
    two = robustness.main([*argv, "--out", str(tmp_path / "two"), "--workers", "2"])
    rows = [json.loads((out / "robustness.json").read_text()) for out in (one, two)]
    assert len(rows[0]) == 8 and [r["policy"] for r in rows[0]].count("nldmpf") == 4
    strip = [[{k: v for k, v in r.items() if k != "wall_time_s"} for r in rs] for rs in rows]
    assert strip[0] == strip[1]  # the same numbers whatever the number of workers
    before = (one / "robustness.json").read_text()
    assert robustness.main([*argv, "--out", str(one), "--resume"]) == one
    assert (one / "robustness.json").read_text() == before  # every case reused, the same file
    assert (one / "robustness.png").stat().st_size > 0


def test_kill_9_then_resume_gives_the_uninterrupted_summary(tmp_path):
    """A sweep killed with SIGKILL keeps every finished run; --resume completes it to the summary of an
    uninterrupted sweep (wall times aside)."""
    import signal
    import subprocess
    import sys
    import time

    def argv(out):
        return [sys.executable, "-m", "experiments.compare", "--policies", "olfati-saber", "--scenario",
                "free_flocking", "--seeds", "6", "--duration", "8", "--no-progress", "--out", str(out)]

    whole = tmp_path / "whole"
    subprocess.run(argv(whole), check=True, capture_output=True)
    cut = tmp_path / "cut"
    proc = subprocess.Popen(argv(cut), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and len(list((cut / "seeds").glob("*.json"))) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = sorted(p.name for p in (cut / "seeds").glob("*.json"))
    assert kept  # the finished runs are there
    subprocess.run([*argv(cut), "--resume"], check=True, capture_output=True)
    assert not list((cut / "seeds").glob(".*"))  # a temp file the kill left is gone

    def summary(out):
        rows = json.loads((out / "montecarlo.json").read_text())
        return [r for r in rows if r["metric"] != "wall_time_s"]

    assert summary(cut) == summary(whole)


def test_sqp_iterations_is_a_sweep_that_resumes_only_with_the_same_settings(tmp_path, capsys):
    from experiments import sqp_iterations

    def argv(duration="0.9"):
        return ["--n-sqp", "1", "3", "--solver", "exact", "--duration", duration, "--no-progress",
                "--out", str(tmp_path / "fig2")]

    out = sqp_iterations.main(argv())
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["exact_nsqp1.json", "exact_nsqp3.json"]
    series = (out / "jq_series.csv").read_text()
    (out / "runs" / "exact_nsqp3.json").unlink()  # as if killed before the second run ended
    assert sqp_iterations.main([*argv(), "--resume"]) == out
    assert (out / "jq_series.csv").read_text() == series
    with pytest.raises(ValueError, match="duration: 0.9 there, 1.2 now"):
        sqp_iterations.main([*argv("1.2"), "--resume"])
    for bad, message in ((["--n-sqp", "1", "1"], "distinct"), (["--tol", "nan"], "--tol"),
                         (["--duration", "inf"], "--duration")):
        with pytest.raises(SystemExit):
            sqp_iterations.main([*bad, "--out", str(tmp_path / "bad"), "--no-progress"])
        assert message in capsys.readouterr().err


TINY_RL = ["--scenario", "free_flocking", "--n-agents", "3", "--episode-steps", "10", "--n-envs", "2",
           "--total-timesteps", "240", "--n-steps", "20", "--batch-size", "60", "--n-epochs", "1", "--eval-freq",
           "120", "--eval-episodes", "1", "--checkpoint-freq", "0", "--final-eval-episodes", "1", "--no-progress"]


def test_rl_seeds_are_a_sweep_the_same_on_ray_with_learning_curves(tmp_path, capsys):
    pytest.importorskip("ray")
    from experiments import train_rl

    one = train_rl.main([*TINY_RL, "--seeds", "0", "1", "--out", str(tmp_path / "one")])
    two = train_rl.main([*TINY_RL, "--seeds", "0", "1", "--workers", "2", "--out", str(tmp_path / "two")])
    results = [[json.loads((out / "runs" / f"seed_{s}.json").read_text())["result"] for s in (0, 1)]
               for out in (one, two)]
    assert [r["eval"] for r in results[0]] == [r["eval"] for r in results[1]]  # the same training on Ray
    assert results[0][0]["eval"] != results[0][1]["eval"]  # and the seeds differ
    assert [[e["timesteps"] for e in r["eval"]] for r in results[0]] == [[0, 120, 240, 240]] * 2  # start, ..., end
    for s in (0, 1):
        assert (one / f"seed_{s}" / "model.zip").exists() and (one / f"seed_{s}" / "eval.csv").exists()
    curves = (one / "learning_curves.csv").read_text().splitlines()
    assert curves[0].startswith("label,timesteps,seeds,mean_reward_mean,mean_reward_std") and len(curves) == 5
    assert (one / "learning_curves.png").stat().st_size > 0 and (one / "seeds.csv").exists()
    (one / "runs" / "seed_1.json").unlink()  # seed 1 was cut off: its folder is trained again from scratch
    write_json(one / "seed_1" / "stale.json", {"from": "the interrupted attempt"})  # the project's: removed
    (one / "seed_1" / "notes.txt").write_text("a user's")  # not the project's: kept
    assert train_rl.main([*TINY_RL, "--seeds", "0", "1", "--resume", "--out", str(one)]) == one
    again = json.loads((one / "runs" / "seed_1.json").read_text())["result"]
    assert again["eval"] == results[0][1]["eval"] and not (one / "seed_1" / "stale.json").exists()
    assert (one / "seed_1" / "notes.txt").exists()
    assert len((one / "seed_1" / "eval.csv").read_text().splitlines()) == 1 + 4  # no row of the first attempt
    with pytest.raises(SystemExit):
        train_rl.main([*TINY_RL, "--workers", "2", "--out", str(tmp_path / "bad")])
    assert "give --seeds" in capsys.readouterr().err


def test_learning_curves_of_sweeps_in_one_figure(tmp_path, capsys):
    from experiments import learning_curves

    def evaluations(offset):
        return [[{"timesteps": 100.0 * k, "mean_reward": offset + seed + k, "min_d_a": float("inf") if seed else 2.0}
                 for k in (1, 2)] for seed in range(3)]

    curves = learning_curves.learning_curves(evaluations(0.0))
    assert [r["timesteps"] for r in curves] == [100.0, 200.0] and curves[0]["seeds"] == 3
    assert curves[1]["mean_reward_mean"] == 3.0 and curves[1]["mean_reward_std"] == 1.0  # 2, 3, 4
    assert (curves[0]["min_d_a_mean"], curves[0]["min_d_a_finite"]) == (2.0, 1.0)  # inf left out, counted
    for label, offset in (("a", 0.0), ("b", 10.0)):
        (tmp_path / label / "runs").mkdir(parents=True)
        for seed, rows in enumerate(evaluations(offset)):
            write_json(tmp_path / label / "runs" / f"seed_{seed}.json", {"result": {"eval": rows}})
    out = learning_curves.main([f"first={tmp_path / 'a'}", f"second={tmp_path / 'b'}", "--out",
                                str(tmp_path / "cmp")])
    lines = (out / "learning_curves.csv").read_text().splitlines()
    assert len(lines) == 5 and lines[1].startswith("first,100.0,3.0") and lines[3].startswith("second,100.0")
    assert (out / "learning_curves.png").stat().st_size > 0
    with pytest.raises(ValueError, match="different timesteps"):
        learning_curves.learning_curves([[{"timesteps": 1.0}], [{"timesteps": 2.0}]])
    with pytest.raises(FileNotFoundError, match="not the folder"):
        learning_curves.sweep_evaluations(tmp_path)
