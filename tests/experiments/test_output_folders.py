"""Output folders: claimed only when new or empty, resumed or forced only when the project made them, --force
removing only what the manifest lists, one run at a time (a lock naming its owner), every write atomic."""

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from experiments import compare
from experiments.io import CLAIM_FILE, LOCK_FILE, MANIFEST_FILE, output_dir, write_csv, write_json, write_npz
from flockenv._atomic import register, remove_written, written_paths


def test_resume_and_force_refuse_a_folder_the_project_did_not_make(tmp_path):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter.tex").write_text("precious")
    for flags in ({"resume": True}, {"force": True}):
        with pytest.raises(ValueError, match="is not one"):
            output_dir(mine, **flags)
        assert sorted(p.name for p in mine.iterdir()) == ["chapter.tex"]  # not even a marker written
    assert output_dir(mine) == tmp_path / "thesis_2"  # a new folder beside it instead
    with pytest.raises(ValueError, match="is a file"):
        output_dir(mine / "chapter.tex", resume=True)


def test_force_removes_only_what_the_manifest_lists(tmp_path):
    out = output_dir(tmp_path / "run")
    (out / "runs").mkdir()
    write_json(out / "summary.json", {"a": 1})
    write_csv(out / "table.csv", [{"a": 1}])
    write_npz(out / "runs" / "trajectory.npz", x=np.zeros(3))
    (out / "runs" / "my_notes.txt").write_text("mine")  # the user's, inside a folder of results
    (out / "plot_by_hand.png").write_bytes(b"mine too")
    assert written_paths(out) == ["summary.json", "table.csv", "runs/trajectory.npz"]
    assert output_dir(tmp_path / "run", force=True) == out
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.name not in (CLAIM_FILE, MANIFEST_FILE,
                                                                                     LOCK_FILE))
    assert left == ["plot_by_hand.png", "runs", "runs/my_notes.txt"]
    assert written_paths(out) == []
    write_json(out / "runs" / "new.json", {})
    assert remove_written(out, under="runs") == [out / "runs" / "new.json"]
    assert (out / "runs" / "my_notes.txt").exists()


def test_force_refuses_a_folder_without_a_manifest(tmp_path):
    old = tmp_path / "old"
    old.mkdir()
    (old / CLAIM_FILE).write_text("123\n")  # an output folder of an older version: no manifest
    (old / "summary.json").write_text("{}")
    with pytest.raises(ValueError, match="manifest"):
        output_dir(old, force=True)
    assert (old / "summary.json").exists()
    assert output_dir(old, resume=True) == old  # resuming it is fine (nothing is removed)


def test_nothing_is_registered_outside_an_output_folder(tmp_path):
    write_json(tmp_path / "loose.json", {})
    register(tmp_path / "loose.json")
    assert not (tmp_path / MANIFEST_FILE).exists()


def test_a_second_run_on_a_locked_folder_fails_at_once_naming_the_first(tmp_path):
    folder = tmp_path / "busy"
    holder = textwrap.dedent(f"""
        import sys, time
        from experiments.io import output_dir
        output_dir({str(folder)!r}, resume=True)
        print("locked", flush=True)
        time.sleep(30)
    """)
    proc = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        start = time.perf_counter()
        with pytest.raises(ValueError, match=rf"in use by a run that is still going \(pid {proc.pid} "):
            output_dir(folder, resume=True)
        assert time.perf_counter() - start < 5
    finally:
        proc.kill()
        proc.wait()
    assert output_dir(folder, resume=True) == folder  # the lock died with its holder
    assert output_dir(folder, resume=True) == folder  # and this process may claim it again


def test_a_failed_model_save_leaves_no_file(tmp_path):
    pytest.importorskip("stable_baselines3")
    from policies.learning.rl import save_model

    class Breaks:
        def save(self, path):
            with open(path, "wb") as fh:
                fh.write(b"half a model")
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError, match="No space"):
        save_model(Breaks(), tmp_path / "model.zip")
    assert list(tmp_path.iterdir()) == []


def test_compare_force_keeps_a_users_file_and_removes_the_old_results(tmp_path):
    argv = ["--policies", "olfati-saber", "--scenario", "free_flocking", "--duration", "2", "--no-progress",
            "--out", str(tmp_path / "cmp")]
    out = compare.main(argv)
    written = set(written_paths(out))
    assert {"summary.json", "table.csv", "fig3_distances.png", "fig4_trajectories.png"} <= written
    (out / "analysis.ipynb").write_text("{}")
    (out / "trajectory_olfati-saber.npz").unlink()  # a result the user removed: --force does not mind
    assert compare.main([*argv, "--force"]) == out
    assert (out / "analysis.ipynb").read_text() == "{}"
    assert set(written_paths(out)) == written


def test_row_names_never_repeat_a_chosen_name_nor_share_a_file():
    assert compare.unique_row_names(["a", "a", "a_2"]) == ["a", "a_3", "a_2"]
    assert compare.unique_row_names(["ppo", "ppo", "ppo"]) == ["ppo", "ppo_2", "ppo_3"]
    with pytest.raises(ValueError, match="would share the file name 'a_b'"):
        compare.unique_row_names(["a b", "a_b"])
    with pytest.raises(ValueError, match="share the file name"):
        compare.check_file_names(["x/y", "x_y"])


def test_a_resume_with_a_changed_model_file_is_refused(tmp_path):
    pytest.importorskip("stable_baselines3")
    import shutil
    from importlib import resources

    shipped = resources.files("policies").joinpath("data")
    for suffix in (".npz", ".json"):
        shutil.copyfile(shipped / f"distilled_free_flocking{suffix}", tmp_path / f"student{suffix}")
    student = str(tmp_path / "student.npz")
    argv = ["--policies", student, "--scenario", "free_flocking", "--seeds", "1", "--duration", "2",
            "--no-progress", "--out", str(tmp_path / "mc")]
    out = compare.main(argv)
    assert compare.main([*argv, "--resume"]) == out  # the same file: resumed
    weights = dict(np.load(tmp_path / "student.npz"))
    first = next(k for k in weights if k.startswith("param/"))
    weights[first] = weights[first] + 1e-3  # another model under the same name and path
    np.savez(tmp_path / "student.npz", **weights)
    with pytest.raises(ValueError, match="model_sha256"):
        compare.main([*argv, "--resume"])


@pytest.mark.parametrize("argv", [["--n-agents", "0"], ["--batch-size", "0"], ["--learning-rate", "-1"],
                                  ["--reward", "foo=1"], ["--scenario-options", "foo=1"], ["--dt", "-1"],
                                  ["--gamma", "2"], ["--net-arch", "0"], ["--n-envs", "0"]])
def test_train_rl_checks_every_value_before_claiming_a_folder(argv, tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from experiments import train_rl

    with pytest.raises(SystemExit):
        train_rl.main([*argv, "--out", str(tmp_path / "never")])
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_compare_refuses_a_missing_model_before_claiming_a_folder(tmp_path, capsys):
    with pytest.raises(SystemExit):
        compare.main(["--policies", "olfati-saber", str(tmp_path / "gone" / "model.zip"), "--out",
                      str(tmp_path / "never")])
    assert "no saved model at" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["--seeds", "2", "--seed", "3"], "--seed is for the single comparison"),
    (["--seeds", "2", "--initial-states", "paper"], "--initial-states is for the single comparison"),
    (["--perturb", "1e-3", "--initial-states", "random"], "--initial-states is for the single comparison"),
    (["--min-separation", "2"], "--min-separation spaces random starts"),
    (["--perturb", "1e-3", "--min-separation", "2"], "--min-separation spaces random starts"),
    (["--workers", "2"], "a single comparison is one run per policy"),
])
def test_compare_refuses_options_it_would_ignore(argv, message, capsys):
    with pytest.raises(SystemExit):
        compare.parse_args(argv)
    assert message in capsys.readouterr().err


def test_compare_policies_given_twice_are_both_kept():
    assert compare.parse_args(["--policies", "nldmpf", "--policies", "olfati-saber"]).policies == \
        ["nldmpf", "olfati-saber"]
    args = compare.parse_args(["--initial-states", "random", "--min-separation", "2", "--seed", "4"])
    assert (args.policies, args.initial_states, args.seed) == (["nldmpf", "olfati-saber"], "random", 4)


def test_force_never_reaches_out_of_its_folder(tmp_path):
    out = output_dir(tmp_path / "run")
    outside = tmp_path / "outside" / "sub"
    outside.mkdir(parents=True)
    (outside / "victim.txt").write_text("not the project's")
    (out / "link").symlink_to(tmp_path / "outside")
    with open(out / MANIFEST_FILE, "a") as fh:  # a manifest tampered with (or written by a buggy tool)
        fh.write(f"{outside / 'victim.txt'}\n../outside/sub/victim.txt\nlink/sub/victim.txt\nlink/\n")
    write_json(out / "summary.json", {})
    assert remove_written(out) == [out / "summary.json"]
    assert (outside / "victim.txt").read_text() == "not the project's" and (out / "link").is_symlink()


def test_concurrent_workers_never_lose_a_manifest_line(tmp_path):
    out = output_dir(tmp_path / "run")
    script = textwrap.dedent(f"""
        import sys
        from flockenv._atomic import write_json
        for k in range(200):
            write_json({str(out)!r} + f"/w{{sys.argv[1]}}_{{k}}.json", {{}})
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script, str(w)]) for w in range(3)]
    for _ in range(20):  # a rewrite of the manifest while they append
        write_json(out / "mine.json", {})
        remove_written(out, under="nothing_here")
    assert all(p.wait() == 0 for p in procs)
    listed = set(written_paths(out))
    assert {f"w{w}_{k}.json" for w in range(3) for k in range(200)} <= listed and "mine.json" in listed


def test_a_folder_that_cannot_be_used_ends_a_script_with_one_line(tmp_path, capsys):
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter.tex").write_text("precious")
    with pytest.raises(SystemExit) as stop:
        compare.main(["--seeds", "1", "--resume", "--out", str(mine)])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error: --resume works on an output folder of an earlier run" in err[0]
    assert sorted(p.name for p in mine.iterdir()) == ["chapter.tex"]


@pytest.mark.parametrize(("module", "argv", "message"), [
    ("benchmark", ["env", "--steps", "-5"], "--steps must be >= 0"),
    ("benchmark", ["env", "--sizes", "0"], "--sizes must all be >= 1"),
    ("benchmark", ["vector", "--min-time", "nan"], "--min-time must be a positive"),
    ("benchmark", ["student", "--student-steps", "0"], "--student-steps must be >= 1"),
    ("animate", ["x.npz", "--fps", "0"], "--fps must be a positive"),
    ("animate", ["x.npz", "--speedup", "inf"], "--speedup must be a positive"),
])
def test_script_values_are_checked_before_anything_runs(module, argv, message, capsys):
    from experiments import animate
    from experiments.benchmark import cli

    with pytest.raises(SystemExit):
        (cli.parse_args if module == "benchmark" else animate.main)(argv)
    assert message in capsys.readouterr().err


def test_sqp_iterations_reports_no_value_after_the_run_ended():
    from experiments.sqp_iterations import value_at

    t, jq = np.arange(4) * 0.3, np.array([4.0, 3.0, 2.0, 1.0])
    assert value_at(t, jq, 0.6) == 2.0 and value_at(t, jq, 0.9) == 1.0
    assert np.isnan(value_at(t, jq, 5.0))  # a 0.9 s run has no J_q at 5 s (it said 1.0)
