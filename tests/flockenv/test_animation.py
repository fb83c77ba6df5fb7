"""flockenv.animation (MP4/GIF writer), experiments.animate, compare --animate, render_mode="human"."""

from __future__ import annotations

import numpy as np
import pytest

import flockenv
from flockenv.animation import Trajectory, check_compatible, frame_times, write_animation


def _run(steps: int = 20, **kwargs) -> Trajectory:
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                initial_states="paper", max_steps=steps,
                                **kwargs)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.array([0.5, 0.1]) for a in env.agents})
    return Trajectory.from_env(env, "constant")


def test_frame_times_follow_fps_and_speedup():
    assert np.allclose(frame_times(300.0, 15.0, 15.0), np.arange(301) * 1.0)  # 300 s in 20 s of video
    assert len(frame_times(6.0, 10.0, 2.0)) == 31
    with pytest.raises(ValueError, match="fps"):
        frame_times(10.0, 0.0, 1.0)


def test_mp4_of_one_run_has_the_expected_frames_and_size(tmp_path):
    iio = pytest.importorskip("imageio.v2")
    run = _run(20)  # 6 s at 0.3 s
    result = write_animation([run], tmp_path / "one.mp4", fps=10, speedup=2, panel_px=320, progress=False)
    assert result.frames == len(frame_times(6.0, 10, 2)) == 31 and result.size == (320, 320)
    reader = iio.get_reader(result.path)
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 31 and frames[0].shape == (320, 320, 3)
    assert not np.array_equal(frames[0], frames[-1])  # the robots moved
    assert not list(tmp_path.glob(".*partial*"))  # written atomically


def test_gif_side_by_side_and_npz_round_trip(tmp_path):
    from PIL import Image

    from experiments.compare import save_trajectory
    from policies.olfati_saber import OlfatiSaber
    from policies.rollout import run_episode

    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", dtype="float64",
                                dt=0.02, initial_states="paper",
                                max_steps=300)
    record = run_episode(env, OlfatiSaber.from_paper(), seed=0, progress=False)
    save_trajectory(tmp_path / "trajectory_olfati-saber.npz", record, env)
    loaded = Trajectory.from_npz(tmp_path / "trajectory_olfati-saber.npz")
    assert loaded.name == "olfati-saber" and np.array_equal(loaded.states, record.states)
    assert np.allclose(loaded.t, record.t) and np.allclose(loaded.target, (85, 85))
    other = _run(20)  # 6 s at dt = 0.3 beside 6 s at dt = 0.02, one clock
    result = write_animation([loaded, other], tmp_path / "two.gif", fps=5, speedup=3, panel_px=160, progress=False)
    with Image.open(result.path) as gif:
        assert gif.n_frames == result.frames == 11 and gif.size == (320, 160)
        assert gif.info["duration"] == 200  # 5 frames/s
    odd = write_animation([other], tmp_path / "odd.gif", fps=15, speedup=1, panel_px=160, progress=False)
    with Image.open(odd.path) as gif:  # 15 frames/s is no whole-centisecond delay: 70 ms, 6 s in 6 s still
        total = 0
        for k in range(gif.n_frames):  # Pillow merges repeated frames and adds up their delays
            gif.seek(k)
            total += gif.info["duration"]
    assert odd.frames == len(frame_times(6.0, 100 / 7, 1.0)) and total == 70 * odd.frames


def test_mismatched_trajectories_are_refused(tmp_path):
    a = _run(20)
    with pytest.raises(ValueError, match="different durations"):
        check_compatible([a, _run(10)])
    with pytest.raises(ValueError, match="different obstacles"):
        write_animation([a, _run(20, obstacles=[(35.0, 35.0, 6.0)])], tmp_path / "x.mp4", progress=False)
    with pytest.raises(ValueError, match="mp4 or .gif"):
        write_animation([a], tmp_path / "x.avi", progress=False)
    with pytest.raises(ValueError, match="states"):
        Trajectory("bad", np.arange(3.0), np.zeros((2, 4, 5)), np.zeros((0, 3)))


def test_animate_cli_and_compare_animate(tmp_path):
    from experiments import animate, compare

    out = compare.main(["--policies", "olfati-saber", "--duration", "2", "--animate", "--out", str(tmp_path / "c"),
                        "--no-progress"])
    assert (out / "animation.mp4").stat().st_size > 1000 and (out / "animation.gif").stat().st_size > 1000
    target = tmp_path / "cli.gif"
    result = animate.main([str(out / "trajectory_olfati-saber.npz"), "--out", str(target), "--fps", "5",
                           "--speedup", "1", "--no-progress"])
    assert result.frames == 11 and target.exists()
    with pytest.raises(SystemExit):
        animate.main([str(out / "trajectory_olfati-saber.npz"), "--out", str(target), "--no-progress"])  # exists
    with pytest.raises(SystemExit):
        animate.main([str(tmp_path / "missing.npz"), "--out", str(tmp_path / "m.mp4"), "--no-progress"])
    with pytest.raises(SystemExit):
        compare.main(["--seeds", "2", "--animate", "--out", str(tmp_path / "bad"), "--no-progress"])


def test_human_render_mode_warns_without_a_display():
    env = flockenv.parallel_env(scenario="free_flocking", obs_mode="local", dtype="float64",
                                render_mode="human", max_steps=2)
    with pytest.warns(RuntimeWarning, match="display"):
        env.reset(seed=0)  # human mode draws at reset and every step
    env.step({a: np.zeros(2) for a in env.agents})  # warned once; no error
    env.close()
    with pytest.raises(ValueError, match="render_speed"):
        flockenv.parallel_env(render_mode="human", render_speed=0)
