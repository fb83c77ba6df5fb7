"""policies.student: the distilled student's files (plain weights and JSON, no pickle) and how it plays."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import flockenv
from experiments import compare
from policies.learned import SB3Policy
from policies.student import ObsStats, StudentSpec, load_student, make_student, read_student, save_student

META = {"name": "student", "dt": 0.3, "env_kwargs": {"max_neighbours": 6, "max_obstacles": 2, "dynamics": "unicycle"}}


def saved_student(tmp_path, name="student"):
    spec = StudentSpec(obs_dim=50, net_arch=(16, 16))
    policy = make_student(spec)
    stats = ObsStats(np.linspace(-1, 1, 50), np.linspace(0.5, 2.0, 50))
    return policy, stats, save_student(tmp_path / "student", policy, spec, stats, {**META, "name": name})


def test_a_student_loads_without_pickle_and_acts_as_saved(tmp_path):
    policy, stats, path = saved_student(tmp_path)
    assert path.name == "student.npz" and (tmp_path / "student.json").exists()
    with np.load(path, allow_pickle=False) as data:  # plain arrays only
        assert {"obs_mean", "obs_var"} <= set(data.files) and all(data[k].dtype != object for k in data.files)
    loaded = load_student(path)
    x = np.random.default_rng(0).normal(size=(7, 50)).astype(np.float32)
    np.testing.assert_array_equal(loaded.act_batch(x), SB3Policy(policy, stats, META).act_batch(x))
    assert loaded.name == "student" and loaded.dt == 0.3 and loaded.obs_mode == "flat"
    assert np.all(np.abs(loaded.act_batch(100 * x)) <= 1.0)  # inputs within u_max
    env = flockenv.parallel_env(scenario="obstacles", duration=0.6)
    observations, _ = env.reset(seed=0)
    loaded.reset(env)
    actions = loaded.act(observations)
    assert set(actions) == set(env.agents)
    batch = np.stack([observations[a] for a in env.agents])
    np.testing.assert_array_equal(np.stack([actions[a] for a in env.agents]), loaded.act_batch(batch))


def test_broken_student_files_are_refused_by_name(tmp_path):
    _, _, path = saved_student(tmp_path)
    meta = json.loads(path.with_suffix(".json").read_text())
    path.with_suffix(".json").write_text(json.dumps({**meta, "format": 99}))
    with pytest.raises(ValueError, match="student format 99"):
        read_student(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(FileNotFoundError, match="student.json is missing"):
        load_student(path)
    with pytest.raises(ValueError, match="STEM.npz with STEM.json"):
        compare.check_spec(str(path))


def test_compare_plays_a_student_and_keeps_its_files_in_the_output_folder(tmp_path, capsys):
    _, _, path = saved_student(tmp_path, name="../escape/me")  # a hostile name from a config
    out = compare.main(["--policies", str(path), "olfati-saber", "--duration", "0.9", "--no-progress",
                        "--out", str(tmp_path / "cmp")])
    rows = json.loads((out / "summary.json").read_text())
    assert [r["policy"] for r in rows] == ["../escape/me", "olfati-saber"]
    assert {"collisions", "obstacle_entries"} <= set(rows[0])
    assert (out / "trajectory__escape_me.npz").exists() and not (tmp_path / "escape").exists()


def test_compare_names_two_copies_of_one_policy_apart(tmp_path, capsys):
    _, _, path = saved_student(tmp_path)
    assert compare.split_spec(f"early={path}") == ("early", str(path))
    assert compare.split_spec("runs/a=b/model.zip") == (None, "runs/a=b/model.zip")  # a path stays a path
    assert compare.make_policy(f"early={path}", "obstacles").name == "early"
    base = ["--duration", "0.6", "--seeds", "1", "--no-progress"]
    out = compare.main(["--policies", f"early={path}", f"late={path}", *base, "--out", str(tmp_path / "mc")])
    rows = json.loads((out / "montecarlo.json").read_text())
    assert {r["policy"] for r in rows} == {"early", "late"}
    (tmp_path / "other").mkdir()
    _, _, other = saved_student(tmp_path / "other")  # another run's student of the same name
    with pytest.raises(SystemExit):  # before the folder is claimed
        compare.main(["--policies", str(path), str(other), *base, "--out", str(tmp_path / "twice")])
    assert "['student'] appear more than once" in capsys.readouterr().err
    assert not (tmp_path / "twice").exists()


def test_the_shipped_students_meet_their_targets_from_the_paper_starts():
    """The README's rows of ``distilled`` against issue 15's targets from the paper's starts (measured:
    obstacles 5.78 / 4.60 / 88.2 s, free flocking J_q,final 0.001); each run takes a few seconds."""
    from policies.rollout import run_episode
    from policies.student import PRETRAINED, pretrained

    assert PRETRAINED == ("obstacles", "free_flocking")
    for scenario in PRETRAINED:
        policy = pretrained(scenario)
        assert policy.name == "distilled" and policy.obs_mode == "flat"
        env = compare.make_env(policy, scenario, "paper", None, 5.0)
        record = run_episode(env, policy, seed=0, progress=False)
        s = record.summary
        assert s["collisions"] == 0 and s["obstacle_entries"] == 0, (scenario, s)
        if scenario == "obstacles":
            assert s["min_d_a"] >= 5.5 and s["min_d_o"] >= 4.0 and s["t_o"] <= 110.0, s
        else:
            final = record.states[-1][:, :2]
            assert s["J_q_final"] <= 0.05 and flockenv.metrics.is_connected(final, env.scenario.r_c), s
    with pytest.raises(ValueError, match="no pretrained policy"):
        pretrained("racetrack")


def test_a_student_refuses_an_env_it_was_not_trained_for():
    import flockenv
    from policies.student import pretrained

    student = pretrained("free_flocking")
    base = {"scenario": "free_flocking", **student.env_kwargs}
    for overrides, message in (({"dt": 0.02}, r"runs at dt=0.3 s but the env at dt=0.02 s"),
                               ({"dynamics": "double_integrator"}, "dynamics='unicycle'"),
                               ({"u_max": (2.0, 1.0)}, "input bounds")):
        env = flockenv.parallel_env(**{**base, **overrides})
        with pytest.raises(ValueError, match=message):
            student.reset(env)
    student.reset(flockenv.parallel_env(**base, dt=student.dt))  # the env it was made for


def test_a_damaged_student_file_names_the_file_and_what_is_wrong(tmp_path):
    import shutil
    from importlib import resources

    shipped = resources.files("policies").joinpath("data")

    def copy(name):
        for suffix in (".npz", ".json"):
            shutil.copyfile(shipped / f"distilled_free_flocking{suffix}", tmp_path / f"{name}{suffix}")
        return tmp_path / f"{name}.npz"

    meta = json.loads((shipped / "distilled_free_flocking.json").read_text())
    cases = []
    path = copy("no_spec")
    path.with_suffix(".json").write_text(json.dumps({k: v for k, v in meta.items() if k != "spec"}))
    cases.append((path, "no_spec.json: a missing or malformed field"))
    path = copy("bad_width")
    path.with_suffix(".json").write_text(json.dumps({**meta, "spec": {**meta["spec"], "net_arch": ["wide"]}}))
    cases.append((path, "bad_width.json: a missing or malformed field"))
    path = copy("not_json")
    path.with_suffix(".json").write_text("{not json")
    cases.append((path, "not_json.json: not a student's JSON"))
    path = copy("nan_weights")
    arrays = dict(np.load(path))
    first = next(k for k in arrays if k.startswith("param/"))
    arrays[first] = np.full_like(arrays[first], np.nan)
    np.savez(path, **arrays)
    cases.append((path, rf"nan_weights.npz: \['{first}'\] hold non-finite"))
    path = copy("wrong_shape")
    arrays = dict(np.load(path))
    arrays[first] = arrays[first][:-1]
    np.savez(path, **arrays)
    cases.append((path, "wrong_shape.npz: weights do not fit"))
    for path, message in cases:
        with pytest.raises(ValueError, match=message):
            load_student(path)


def test_pretrained_moved_to_policies_student_with_deprecated_aliases_in_learned():
    import subprocess
    import sys

    from policies import learned, student

    for name in ("pretrained", "PRETRAINED"):
        with pytest.warns(DeprecationWarning, match=f"policies.student.{name}"):
            assert getattr(learned, name) is getattr(student, name)
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        learned.nothing  # noqa: B018
    # no import circle: each module imports first in a fresh interpreter, without the other importing it back
    for module in ("policies.learned", "policies.student"):
        code = f"import sys, {module}; print('policies.student' in sys.modules)"
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
        assert out.strip() == ("True" if module == "policies.student" else "False")


@pytest.mark.parametrize("scenario", ["obstacles", "free_flocking"])
def test_numpy_actor_plays_the_shipped_students_as_torch_does(scenario):
    """The numpy backend (no torch) against SB3's policy on the same rows: float32 rounding apart, the same inputs."""
    import flockenv
    from policies.student import pretrained

    by_torch, by_numpy = pretrained(scenario, backend="torch"), pretrained(scenario, backend="numpy")
    env = flockenv.parallel_env(scenario=scenario, **by_torch.env_kwargs)
    env.reset(seed=0)
    for policy in (by_torch, by_numpy):
        policy.reset(env)
    rows = np.random.default_rng(0).normal(0.0, 3.0, (500, by_torch.obs_shape[0])).astype(np.float32)
    for observations in (rows, env.observation_columns()):
        np.testing.assert_allclose(by_numpy.act_batch(observations), by_torch.act_batch(observations), atol=1e-5)
    assert type(by_numpy.sb3_model).__name__ == "NumpyActor"


def test_a_student_runs_without_torch(tmp_path):
    """With torch and stable-baselines3 not importable, "auto" plays the shipped student with numpy, through the
    registry, for a whole (short) episode."""
    script = (
        "import sys\n"
        "sys.modules['torch'] = None; sys.modules['stable_baselines3'] = None\n"  # import torch -> ImportError
        "import importlib.util\n"
        "importlib.util.find_spec = (lambda f: lambda name, *a: None if name in ('torch', 'stable_baselines3')"
        " else f(name, *a))(importlib.util.find_spec)\n"
        "from policies.registry import make_env, make_policy\n"
        "from policies.rollout import run_episode\n"
        "policy = make_policy('distilled', 'obstacles')\n"
        "record = run_episode(make_env(policy, 'obstacles', duration=3.0), policy, seed=0, progress=False)\n"
        "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n"
        "print(type(policy.sb3_model).__name__, len(record.t))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path,
                          env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["NumpyActor", "11"]


def test_the_numpy_actor_runs_small_batches_on_one_blas_thread_and_restores_the_count():
    """Below ONE_THREAD_BELOW rows the numpy student runs BLAS on one thread (as the torch student runs torch on one),
    and leaves the process's BLAS thread count as it found it."""
    from threadpoolctl import threadpool_info, threadpool_limits

    from policies.student import _one_blas_thread

    def blas_threads():
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        with _one_blas_thread():
            assert set(blas_threads()) <= {1}
        assert blas_threads() == before
        with _one_blas_thread(active=False):
            assert blas_threads() == before
        with pytest.raises(RuntimeError), _one_blas_thread():
            raise RuntimeError("an error inside the block")
        assert blas_threads() == before
