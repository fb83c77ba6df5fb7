"""Animations of recorded swarm trajectories: MP4 (imageio-ffmpeg) and GIF (Pillow).

Each frame shows, per policy in its own panel on one shared clock, the robots as oriented
unicycles (triangles pointing along psi) with short trails, the obstacles, the target, the
neighbour graph (edges with centre distance < r_c), the time and the running metrics d_a,
d_o (distance to the obstacle boundary) and J_q (eq. 31) of that sample.

>>> from flockenv.animation import Trajectory, write_animation
>>> runs = [Trajectory.from_npz("results/compare/trajectory_nldmpf.npz")]   # doctest: +SKIP
>>> write_animation(runs, "flock.mp4", fps=15, speedup=15)                  # doctest: +SKIP

matplotlib, imageio and Pillow are imported only when frames are written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from flockenv import metrics
from flockenv._atomic import register


@dataclass(frozen=True)
class Trajectory:
    """One recorded run: sample times (T,), states (T, N, n) with [x, y, psi, ...], the map."""

    name: str
    t: np.ndarray
    states: np.ndarray
    obstacles: np.ndarray
    """(K, 3) rows (x, y, r)."""
    target: np.ndarray | None = None

    def __post_init__(self) -> None:
        t, x = np.asarray(self.t, dtype=float), np.asarray(self.states, dtype=float)
        if t.ndim != 1 or x.ndim != 3 or len(t) != len(x) or len(t) < 1 or x.shape[2] < 3:
            raise ValueError(f"trajectory {self.name!r}: need t (T,) and states (T, N, >=3), got {t.shape} and "
                             f"{x.shape}")
        if np.any(np.diff(t) <= 0) or not np.all(np.isfinite(t)):
            raise ValueError(f"trajectory {self.name!r}: sample times must be finite and increasing")
        obstacles = np.asarray(self.obstacles, dtype=float).reshape(-1, 3) if np.size(self.obstacles) else \
            np.zeros((0, 3))
        target = None if self.target is None else np.asarray(self.target, dtype=float)
        if target is not None and not np.all(np.isfinite(target)):
            target = None  # compare.py stores NaN for "no target"
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "states", x)
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "target", target)

    @classmethod
    def from_npz(cls, path: str | Path, name: str | None = None) -> Trajectory:
        """A ``trajectory_<policy>.npz`` of ``experiments.compare`` (its final state appended)."""
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as err:  # not numpy's (a text file, a pickle, a truncated file)
            raise ValueError(f"{path}: not a trajectory file ({err})") from None
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError(f"{path}: not a trajectory file (a single array, not an .npz of t, states, obstacles)")
        with data:
            missing = {"t", "states", "obstacles"} - set(data.files)
            if missing:
                raise ValueError(f"{path}: not a trajectory file, missing {sorted(missing)}")
            t, states = data["t"], data["states"]
            if "final_state" in data.files and len(t) > 1:
                t = np.append(t, t[-1] + (t[-1] - t[-2]))
                states = np.concatenate([states, data["final_state"][None]])
            target = data["target"] if "target" in data.files else None
            obstacles = data["obstacles"]
        if name is None:
            name = path.stem.removeprefix("trajectory_")
        return cls(name, t, states, obstacles, target)

    @classmethod
    def from_env(cls, env: Any, name: str = "swarm") -> Trajectory:
        """The trajectory recorded by a :class:`flockenv.FlockingEnv` (after an episode)."""
        base = getattr(env, "unwrapped", env)
        t, states, _ = base.trajectory()
        sc = base.scenario
        return cls(name, t, states, sc.obstacle_array, None if sc.target is None else np.asarray(sc.target))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])


def check_compatible(runs: list[Trajectory], tolerance_s: float | None = None) -> None:
    """Trajectories shown side by side need the same obstacles, target and duration (ValueError otherwise)."""
    if not runs:
        raise ValueError("no trajectories to animate")
    first = runs[0]
    for run in runs[1:]:
        if run.obstacles.shape != first.obstacles.shape or not np.allclose(run.obstacles, first.obstacles):
            raise ValueError(f"trajectories {first.name!r} and {run.name!r} have different obstacles")
        if (run.target is None) != (first.target is None) or (
                run.target is not None and not np.allclose(run.target, first.target)):
            raise ValueError(f"trajectories {first.name!r} and {run.name!r} have different targets")
        step = max(np.diff(run.t).max(initial=0.0), np.diff(first.t).max(initial=0.0))
        tol = tolerance_s if tolerance_s is not None else step + 1e-9
        if abs(run.duration - first.duration) > tol:
            raise ValueError(f"trajectories {first.name!r} ({first.duration:g} s) and {run.name!r} "
                             f"({run.duration:g} s) have different durations")


@dataclass(frozen=True)
class AnimationResult:
    path: Path
    frames: int
    size: tuple[int, int]
    """(width, height) in pixels."""
    seconds: float
    """Wall time of writing."""


def frame_times(duration: float, fps: float, speedup: float) -> np.ndarray:
    """Simulated time of every frame: ``speedup`` simulated seconds per second of video."""
    if not (fps > 0 and speedup > 0 and np.isfinite(fps) and np.isfinite(speedup)):
        raise ValueError(f"fps and speedup must be positive and finite, got {fps} and {speedup}")
    n = int(np.floor(duration * fps / speedup + 1e-9)) + 1
    return np.arange(n) * speedup / fps


def write_animation(runs: list[Trajectory], path: str | Path, fps: float = 15.0, speedup: float = 15.0,
                    trail_s: float = 6.0, r_c: float = 8.4, d: float = 7.0, r_beta: float = 8.4,
                    panel_px: int = 480, progress: bool = True) -> AnimationResult:
    """Write the runs side by side on one clock to ``path`` (``.mp4`` or ``.gif``).

    ``speedup`` simulated seconds per second of video (300 s at 15x: 20 s; a GIF's frame rate is
    rounded to a whole-centisecond delay, e.g. 15 -> 14.3 frames/s, so that the speed-up holds); ``trail_s`` seconds
    of trail; ``r_c`` the neighbour range of the drawn graph, ``d`` and ``r_beta`` those of the
    metrics (eq. 31, d_o). Returns the frame count, the size and the wall time.
    """
    import time

    path = Path(path)
    kind = path.suffix.lower()
    if kind not in (".mp4", ".gif"):
        raise ValueError(f"animation path must end in .mp4 or .gif, got {path.name!r}")
    check_compatible(runs)
    panel_px = int(16 * max(4, round(panel_px / 16)))  # MP4 blocks are 16 px
    start = time.perf_counter()
    if kind == ".gif":  # GIF delays are whole centiseconds: keep the speed-up exact at the nearest such rate
        delay_cs = max(2, round(100.0 / fps))
        fps = 100.0 / delay_cs
    times = frame_times(max(r.duration for r in runs), fps, speedup)
    painter = _Painter(runs, trail_s, r_c, d, r_beta, panel_px)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    writer = _mp4_writer(tmp, fps) if kind == ".mp4" else None
    frames = []
    try:
        try:
            for tf in tqdm(times, desc=f"frames -> {path.name}", unit="frame", disable=not progress, leave=False):
                image = painter.draw(tf)
                if writer is not None:
                    writer.append_data(image)
                else:
                    frames.append(image)
        finally:
            if writer is not None:
                writer.close()
        if kind == ".gif":
            _save_gif(frames, tmp, delay_cs)
        tmp.replace(path)
        register(path)  # listed in its output folder's manifest, if it is in one
    except BaseException:
        tmp.unlink(missing_ok=True)  # never leave a partial file behind
        raise
    painter.close()
    return AnimationResult(path, len(times), (painter.width, painter.height), time.perf_counter() - start)


def _mp4_writer(path: Path, fps: float) -> Any:
    """An imageio FFMPEG writer of H.264 at ``fps`` (imageio and imageio-ffmpeg, the ``animation`` extra)."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (ships the ffmpeg binary)
    except ImportError as err:
        raise ImportError("MP4 animations need imageio and imageio-ffmpeg: pip install 'flockenv[animation]' "
                          "(GIFs need only Pillow)") from err
    return imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", quality=7, macro_block_size=16,
                              ffmpeg_log_level="error")


def _save_gif(frames: list[np.ndarray], path: Path, delay_cs: int) -> None:
    """The frames as a looping GIF of 64 colours, ``delay_cs`` centiseconds a frame (Pillow)."""
    from PIL import Image

    pictures = [Image.fromarray(f).quantize(colors=64, method=Image.Quantize.MEDIANCUT) for f in frames]
    pictures[0].save(path, format="GIF", save_all=True, append_images=pictures[1:], duration=10 * delay_cs,
                     loop=0, optimize=True)


class _Painter:
    """One matplotlib (Agg) figure with a panel per run; artists are updated in place every frame."""

    def __init__(self, runs: list[Trajectory], trail_s: float, r_c: float, d: float, r_beta: float,
                 panel_px: int) -> None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        self.runs, self.trail_s, self.r_c = runs, trail_s, r_c
        self.width, self.height = panel_px * len(runs), panel_px
        self.fig = Figure(figsize=(self.width / 100, self.height / 100), dpi=100)
        FigureCanvasAgg(self.fig)
        self.series = [{"d_a": metrics.min_agent_distance_series(r.states, r_c),
                        "d_o": metrics.min_obstacle_distance_series(r.states, r.obstacles, r_beta),
                        "J_q": metrics.lattice_irregularity_series(r.states, d, r_c)} for r in runs]
        q_all = np.concatenate([r.states[..., :2].reshape(-1, 2) for r in runs]
                               + [runs[0].obstacles[:, :2]] + ([runs[0].target[None]] if runs[0].target is not None
                                                               else []))
        lo, hi = q_all.min(axis=0) - 6.0, q_all.max(axis=0) + 6.0
        span, mid = float(max(hi - lo)), (lo + hi) / 2
        self.size = span / 60.0  # robot triangle length [m]
        self.panels = []
        for k, run in enumerate(runs):
            ax = self.fig.add_axes((k / len(runs), 0.0, 1.0 / len(runs), 1.0))
            ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
            ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            for x, y, r in run.obstacles:
                ax.add_patch(Circle((x, y), r, color="0.35"))
            if run.target is not None:
                ax.plot(*run.target, marker="*", color="gold", markeredgecolor="k", markersize=14)
            trails = LineCollection([], colors="0.65", linewidths=0.8)
            edges = LineCollection([], colors="tab:blue", linewidths=0.6, alpha=0.6)
            robots = PolyCollection([], facecolors="tab:red", edgecolors="k", linewidths=0.4)
            for artist in (trails, edges, robots):
                ax.add_collection(artist)
            label = ax.text(0.02, 0.98, "", transform=ax.transAxes, va="top", ha="left", family="monospace",
                            fontsize=8, bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "0.7"})
            ax.text(0.98, 0.02, run.name, transform=ax.transAxes, va="bottom", ha="right", fontsize=10,
                    weight="bold")
            self.panels.append((trails, edges, robots, label))

    def draw(self, t: float) -> np.ndarray:
        for run, series, (trails, edges, robots, label) in zip(self.runs, self.series, self.panels, strict=True):
            k = int(np.clip(np.searchsorted(run.t, run.t[0] + t + 1e-9, side="right") - 1, 0, len(run.t) - 1))
            x = run.states[k]
            q, psi = x[:, :2], x[:, 2]
            k0 = int(np.searchsorted(run.t, run.t[k] - self.trail_s))
            stride = max(1, (k - k0) // 60)  # at most ~60 points per trail
            path = run.states[k0:k + 1:stride, :, :2]
            trails.set_segments(list(np.swapaxes(path, 0, 1)) if len(path) > 1 else [])
            dist = np.linalg.norm(q[:, None] - q[None], axis=-1)
            i, j = np.nonzero(np.triu(dist < self.r_c, 1))
            edges.set_segments(list(np.stack([q[i], q[j]], axis=1)))
            robots.set_verts(list(_triangles(q, psi, self.size)))
            d_o = series["d_o"][k]
            label.set_text(f"t   = {run.t[k]:6.1f} s\nd_a = {series['d_a'][k]:6.2f} m\n"
                           f"d_o = {d_o:6.2f} m\nJ_q = {series['J_q'][k]:6.3f}" if np.isfinite(d_o) else
                           f"t   = {run.t[k]:6.1f} s\nd_a = {series['d_a'][k]:6.2f} m\nd_o =      - \n"
                           f"J_q = {series['J_q'][k]:6.3f}")
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.fig.clear()


def _triangles(q: np.ndarray, psi: np.ndarray, size: float) -> np.ndarray:
    """(N, 3, 2) isosceles triangles centred at q, pointing along psi (an oriented unicycle)."""
    c, s = np.cos(psi), np.sin(psi)
    local = np.array([[1.0, 0.0], [-0.6, 0.5], [-0.6, -0.5]]) * size
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (N, 2, 2)
    return q[:, None, :] + np.einsum("nij,kj->nki", rot, local)
