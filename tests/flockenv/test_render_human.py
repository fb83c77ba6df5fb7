"""render_mode="human" in a real window: a virtual X display of its own (Xvfb), matplotlib's interactive TkAgg
backend, the env run for a few steps in a subprocess, screenshots of the display taken mid-run (xwd).

Skips, saying why, where Xvfb, Python's tkinter or (for the screenshots) xwd is missing: Debian's packages
``xvfb`` and ``x11-apps`` (``.ci/run`` installs them where apt-get exists). Without a display the env warns
instead (``test_animation.py``; here: an interactive backend that matplotlib replaced by Agg warns too).
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
SCREEN = (800, 700)
STEPS = 10
RENDER_SPEED = 1.5  # 0.3 s steps: a frame every 0.2 s

SCRIPT = textwrap.dedent(f"""
    import json, subprocess, sys, time, warnings

    warnings.simplefilter("error")  # no "needs a display" warning, nor any other
    import matplotlib.pyplot as plt
    from matplotlib._pylab_helpers import Gcf

    import flockenv

    out = sys.argv[1]
    report = {{"backend": plt.get_backend()}}
    env = flockenv.parallel_env(scenario="obstacles", render_mode="human", render_speed={RENDER_SPEED})
    env.reset(seed=0)                                   # human mode opens the window and draws at reset
    managers = Gcf.get_all_fig_managers()
    report["windows_after_reset"] = len(managers)
    manager = managers[0]
    draws = []
    manager.canvas.mpl_connect("draw_event", lambda event: draws.append(time.perf_counter()))
    report["title"] = manager.get_window_title()
    report["mapped"] = bool(manager.window.winfo_ismapped())
    report["size"] = [manager.window.winfo_width(), manager.window.winfo_height()]
    shots = []
    for k in range(1, {STEPS} + 1):
        env.step({{a: env.action_space(a).sample() for a in env.agents}})
        if k in (2, {STEPS}) and "--no-xwd" not in sys.argv:
            shots.append(f"{{out}}/step{{k}}.xwd")
            subprocess.run(["xwd", "-root", "-silent", "-out", shots[-1]], check=True, timeout=30)
    report["draws"] = len(draws)
    report["frame_gaps"] = [b - a for a, b in zip(draws[2:], draws[3:{STEPS} - 1])]  # steps 3 to 9: no shot between
    report["shots"] = shots
    plt.close(manager.canvas.figure)                    # what the window's close button does (Gcf.destroy)
    env.step({{a: env.action_space(a).sample() for a in env.agents}})
    report["windows_after_user_closed"] = len(Gcf.get_all_fig_managers())
    env.reset(seed=1)                                   # a new episode opens a new window
    managers = Gcf.get_all_fig_managers()
    report["windows_after_next_reset"] = len(managers)
    report["title_after_next_reset"] = managers[0].get_window_title() if managers else None
    env.close()
    report["windows_after_close"] = len(Gcf.get_all_fig_managers())
    with open(f"{{out}}/report.json", "w") as f:
        json.dump(report, f)
""")


def start_xvfb() -> tuple[subprocess.Popen, str]:
    """An Xvfb server on a display number it picks itself (``-displayfd``: free, no race); (process, DISPLAY)."""
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(write_fd), "-screen", "0", f"{SCREEN[0]}x{SCREEN[1]}x24",
                             "-nolisten", "tcp", "-br", "-noreset"], pass_fds=(write_fd,),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.close(write_fd)
    number = b""
    try:
        while not number.endswith(b"\n"):
            ready, _, _ = select.select([read_fd], [], [], 20)
            chunk = os.read(read_fd, 16) if ready else b""
            if not chunk:
                stop(proc)
                pytest.skip(f"Xvfb did not start: {proc.stderr.read().decode(errors='replace')[-500:]}")
            number += chunk
    finally:
        os.close(read_fd)
    return proc, f":{int(number)}"


def stop(proc: subprocess.Popen) -> None:
    """Stop the Xvfb this test started, by its pid."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(10)


def read_xwd(path: Path) -> np.ndarray:
    """The (H, W, 3) uint8 RGB image of an X window dump (``xwd``, 24/32 bits per pixel, TrueColor)."""
    data = path.read_bytes()
    header = np.frombuffer(data, ">u4", 25)  # XWDFileHeader: 25 big-endian CARD32
    header_size, width, height, byte_order, bits_per_pixel, bytes_per_line = (
        int(header[0]), int(header[4]), int(header[5]), int(header[7]), int(header[11]), int(header[12]))
    masks, ncolors = [int(m) for m in header[14:17]], int(header[19])
    assert bits_per_pixel == 32, f"xwd with {bits_per_pixel} bits per pixel"
    start = header_size + 12 * ncolors  # then the colormap (12 bytes a colour), then the pixels
    rows = np.frombuffer(data, np.uint8, height * bytes_per_line, start).reshape(height, bytes_per_line)
    pixels = rows[:, :4 * width].copy().view(">u4" if byte_order else "<u4").astype(np.uint32)
    channels = [(pixels & m) >> (m & -m).bit_length() - 1 for m in masks]
    return np.stack(channels, axis=-1).astype(np.uint8)


def count_colour(image: np.ndarray, rgb: tuple[int, int, int], tol: int = 2) -> int:
    return int((np.abs(image.astype(int) - rgb) <= tol).all(axis=-1).sum())


@pytest.fixture(scope="module")
def human_run(tmp_path_factory):
    """Run SCRIPT under an Xvfb of its own with MPLBACKEND=TkAgg; its report (and screenshots, when xwd is there)."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (Debian: apt-get install xvfb x11-apps)")
    pytest.importorskip("tkinter", reason="matplotlib's TkAgg backend needs Python's tkinter")
    out = tmp_path_factory.mktemp("human")
    script = out / "run_human.py"
    script.write_text(SCRIPT)
    proc, display = start_xvfb()
    try:
        env = {**os.environ, "DISPLAY": display, "MPLBACKEND": "TkAgg",
               "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
        args = [sys.executable, str(script), str(out)] + ([] if shutil.which("xwd") else ["--no-xwd"])
        run = subprocess.run(args, cwd=out, env=env, capture_output=True, text=True, timeout=240)
    finally:
        stop(proc)
    assert run.returncode == 0, f"the human-mode run failed:\n{run.stdout}\n{run.stderr}"
    return json.loads((out / "report.json").read_text())


def test_human_mode_opens_one_titled_window_and_draws_every_step(human_run):
    assert human_run["backend"].lower() == "tkagg"
    assert human_run["windows_after_reset"] == 1
    assert human_run["title"] == "flockenv"  # not matplotlib's "Figure 1"
    assert human_run["mapped"]  # on the screen, not only created
    assert human_run["size"][0] >= 500 and human_run["size"][1] >= 500
    assert human_run["draws"] == STEPS  # one frame per step, into the same window


def test_human_mode_keeps_the_pace_of_render_speed(human_run):
    """A frame every 0.3 s / render_speed of wall-clock time, on average over six frames (each one's own
    drawing time varies with the machine's load); not twice that (a wait on top of the drawing)."""
    frame_s, gaps = 0.3 / RENDER_SPEED, human_run["frame_gaps"]
    assert len(gaps) == STEPS - 4
    assert 0.9 * frame_s <= np.mean(gaps) < 2 * frame_s, gaps


def test_a_window_closed_by_the_user_stays_closed_until_the_next_episode(human_run):
    assert human_run["windows_after_user_closed"] == 0  # stepping on draws nothing and raises nothing
    assert human_run["windows_after_next_reset"] == 1 and human_run["title_after_next_reset"] == "flockenv"
    assert human_run["windows_after_close"] == 0


def test_human_mode_screenshot_shows_the_swarm_mid_run(human_run):
    if not human_run["shots"]:
        pytest.skip("xwd is not installed (Debian: apt-get install x11-apps): no screenshot")
    first, last = (read_xwd(Path(path)) for path in human_run["shots"])
    assert first.shape == last.shape == (SCREEN[1], SCREEN[0], 3)
    for image in (first, last):
        assert count_colour(image, (255, 255, 255), 0) > 200_000  # the figure (the root window is black)
        assert count_colour(image, (214, 39, 40)) > 30  # the target, tab:red
        assert count_colour(image, (77, 77, 77)) > 300  # the obstacles, grey 0.3
        assert count_colour(image, (0, 0, 0), 10) < 0.7 * image.shape[0] * image.shape[1]
    assert (first != last).any(axis=-1).sum() > 100  # the window changed between step 2 and the last step


def test_an_interactive_backend_without_a_display_warns(tmp_path):
    """MPLBACKEND=TkAgg but no DISPLAY: pyplot falls back to Agg, and the env says so at the user's reset()."""
    script = tmp_path / "no_display.py"
    script.write_text(textwrap.dedent("""
        import warnings
        import flockenv
        env = flockenv.parallel_env(scenario="free_flocking", render_mode="human", max_steps=2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            env.reset(seed=0)
        [w] = [w for w in caught if "needs a display" in str(w.message)]
        print(w.filename, w.lineno, w.message, sep="|")
    """))
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(MPLBACKEND="TkAgg", PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])))
    run = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    filename, lineno, message = run.stdout.strip().splitlines()[-1].split("|")
    assert Path(filename) == script and lineno == "7"  # names the user's line, not the env's
    assert "fell back from 'TkAgg'" in message and "DISPLAY is not set" in message
