"""Result integrity with real processes (issue 26, item 7): a sweep killed with SIGKILL and then resumed by two
runs at once (one finishes it to the table of an uninterrupted sweep, the other fails at once naming the lock and
its owner, never both writing), every refusal of a busy folder (``--resume``, ``--force``), and a full disk (a
200 KB tmpfs, where the machine lets us mount one) during a script's run and under every writer: a write that fails
leaves no file, no temp file and no manifest line of a file that is not there.

Cases: 1 kill + concurrent resume (4 checks), 1 busy folder (2 flags), 6 writers and the manifest on a full disk,
1 script on a full disk: 10 cases (tests/experiments/test_sweep.py has the plain kill -9 + --resume,
test_output_folders.py the lock held by a bare ``output_dir``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments import compare
from experiments.io import (
    CLAIM_FILE,
    LOCK_FILE,
    MANIFEST_FILE,
    output_dir,
    save_figure,
    write_csv,
    write_json,
    write_npz,
)
from flockenv._atomic import written_paths

ROOT = Path(__file__).resolve().parents[2]


def compare_argv(out: Path, seeds: int = 8, duration: str = "6") -> list[str]:
    return ["--policies", "olfati-saber", "--scenario", "free_flocking", "--seeds", str(seeds), "--duration",
            duration, "--no-progress", "--out", str(out)]


def script(argv: list[str], **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "experiments.compare", *argv], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


def wait_for(condition, timeout: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout
    while not condition():
        assert time.time() < deadline, "timed out"
        assert proc is None or proc.poll() is None, proc.communicate() if proc else None
        time.sleep(0.02)


def summary(out: Path) -> list[dict]:
    return [r for r in json.loads((out / "montecarlo.json").read_text()) if r["metric"] != "wall_time_s"]


def owner(folder: Path) -> str:
    try:
        return (folder / LOCK_FILE).read_text()
    except OSError:
        return ""


def test_kill_9_then_two_resumes_at_once_one_finishes_the_uninterrupted_table(tmp_path, capsys):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    done, first = script(compare_argv(whole)), script(compare_argv(cut))  # side by side (the same sweep)
    wait_for(lambda: len(list((cut / "seeds").glob("*.json"))) >= 2, proc=first)
    first.send_signal(signal.SIGKILL)
    first.wait()
    assert done.wait(timeout=120) == 0, done.communicate()
    kept = len(list((cut / "seeds").glob("*.json")))
    assert 2 <= kept < 8  # killed mid-sweep, its finished runs kept

    winner = script([*compare_argv(cut), "--resume"])
    wait_for(lambda: f"pid {winner.pid} " in owner(cut), proc=winner)  # it holds the lock
    start = time.perf_counter()
    with pytest.raises(SystemExit) as stop:  # a second resume meanwhile (in this process: no start-up delay)
        compare.main([*compare_argv(cut), "--resume"])
    assert stop.value.code == 2 and time.perf_counter() - start < 5  # at once, not after the runs
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and LOCK_FILE in err[0] and f"pid {winner.pid} " in err[0], err
    assert winner.wait(timeout=120) == 0, winner.communicate()
    assert summary(cut) == summary(whole)  # the same table as the uninterrupted sweep
    assert not [p for p in cut.rglob(".*") if p.name not in (CLAIM_FILE, MANIFEST_FILE, LOCK_FILE)]  # no temp file


def test_a_busy_folder_is_refused_at_once_to_resume_and_to_force(tmp_path):
    out = tmp_path / "busy"
    first = script(compare_argv(out, seeds=40))
    try:
        wait_for(lambda: f"pid {first.pid} " in owner(out) and any((out / "seeds").glob("*.json")), proc=first)
        for flag in ("--resume", "--force"):
            start = time.perf_counter()
            second = script([*compare_argv(out, seeds=40), flag])
            _, err = second.communicate(timeout=60)
            assert second.returncode == 2, err
            lines = err.strip().splitlines()
            assert len(lines) == 1 and "in use by a run that is still going" in lines[0] and LOCK_FILE in lines[0] \
                and f"pid {first.pid} " in lines[0], err
            assert first.poll() is None and time.perf_counter() - start < 30
        assert any((out / "seeds").glob("*.json"))  # --force removed nothing of the running sweep
    finally:
        first.kill()
        first.wait()


# ------------------------------------------------------------------ a full disk


@pytest.fixture
def full_disk(tmp_path):
    """A 200 KB tmpfs (skipped where mounting is not allowed: not root, or a container without the capability)."""
    mount = tmp_path / "small"
    mount.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mount)], capture_output=True,
                            text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {result.stderr.strip() or result.returncode}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def leftovers(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.name not in (CLAIM_FILE, MANIFEST_FILE, LOCK_FILE))


def big_figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(20, 20))
    ax.imshow(np.random.default_rng(0).random((400, 400)))
    return fig


def writers():
    noise = np.random.default_rng(0).random(100_000)  # 800 KB, incompressible

    def student(path):
        pytest.importorskip("stable_baselines3")
        from policies.student import ObsStats, StudentSpec, make_student, save_student

        spec = StudentSpec(obs_dim=50, net_arch=(256, 256))
        save_student(path, make_student(spec), spec, ObsStats(np.zeros(50), np.ones(50)), {"name": "x"})

    def model(path):
        pytest.importorskip("stable_baselines3")
        from stable_baselines3 import PPO

        from flockenv.vector import BatchedFlockingEnv
        from policies.learning.rl import save_model

        venv = BatchedFlockingEnv(scenario="free_flocking", n_agents=3, initial_states="random")
        save_model(PPO("MlpPolicy", venv, n_steps=8, batch_size=8, policy_kwargs={"net_arch": [256, 256]}), path)

    return [
        ("data.npz", lambda p: write_npz(p, x=noise)),
        ("data.json", lambda p: write_json(p, {"x": noise.tolist()})),
        ("table.csv", lambda p: write_csv(p, [{"k": k, "v": v} for k, v in enumerate(noise)])),
        ("figure.png", lambda p: save_figure(big_figure(), p, dpi=100)),
        ("student.npz", student),
        ("model.zip", model),
    ]


@pytest.mark.parametrize(("name", "write"), writers(), ids=[name for name, _ in writers()])
def test_a_write_onto_a_full_disk_leaves_nothing(name, write, full_disk):
    out = output_dir(full_disk / "run")
    write_json(out / "small.json", {"fits": True})
    with pytest.raises(OSError) as failure:
        write(out / name)
    assert failure.value.errno == 28  # ENOSPC
    assert leftovers(out) == ["small.json"]  # no partial file, no temp file
    assert written_paths(out) == ["small.json"]  # and the manifest lists what is there only


def test_a_full_disk_keeps_the_manifest_listing_only_complete_files(full_disk):
    out = output_dir(full_disk / "manifest")
    with pytest.raises(OSError):
        for k in range(10_000):  # small files until the disk is full: the last may fail in the manifest
            write_json(out / f"f{k}.json", {"k": k})
    listed = written_paths(out)
    assert set(listed) <= {p.name for p in out.iterdir()}  # never a line of a file that is not there
    for name in listed:
        assert json.loads((out / name).read_text())["k"] == int(name[1:-5])


def test_a_script_on_a_full_disk_leaves_only_complete_files(full_disk):
    out = full_disk / "cmp"
    run = script(["--policies", "olfati-saber", "--scenario", "free_flocking", "--duration", "30",
                  "--no-progress", "--out", str(out)], env={**os.environ, "MPLBACKEND": "Agg"})
    _, err = run.communicate(timeout=120)
    assert run.returncode != 0 and "No space left on device" in err
    for path in out.rglob("*"):
        assert not path.name.startswith(".") or path.name in (CLAIM_FILE, MANIFEST_FILE, LOCK_FILE), path
        if path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".npz":
            with np.load(path) as data:
                data.files  # noqa: B018 - readable
    assert set(written_paths(out)) <= {p.name for p in out.iterdir()}
