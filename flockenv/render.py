"""Matplotlib rendering of a swarm: oriented robots, neighbour edges, obstacles, target, trails.

matplotlib is imported only when a frame is drawn.
"""

from __future__ import annotations

import os
import sys
import time
import warnings
from collections import deque

import numpy as np

_PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


def _stacklevel_outside_package() -> int:
    """The ``stacklevel`` for ``warnings.warn`` called by the caller of this function that names the first frame
    outside ``flockenv/`` (the user's ``env.reset()`` / ``env.step()``, not the env's own call of ``render``)."""
    frame, level = sys._getframe(1), 1  # the caller: stacklevel 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(_PACKAGE_DIR + os.sep):
        frame, level = frame.f_back, level + 1
    return level


class SwarmRenderer:
    """Draws frames of one env; ``mode`` is ``"rgb_array"`` (returns an image) or ``"human"``.

    ``"human"`` updates one matplotlib window (titled ``title``) in place, paced so that
    ``realtime_factor`` simulated seconds (steps of ``dt``) pass per wall-clock second, or as fast as it
    draws when that is slower; the window's events are handled while it waits. Without a display or an
    interactive backend it warns once and draws nothing. A window that the user closes stays closed until
    the next :meth:`reset`, which opens a new one; :meth:`close` closes it.
    """

    def __init__(self, mode: str, trail_length: int = 60, size_px: int = 600, dt: float = 0.3,
                 realtime_factor: float = 1.0, title: str = "flockenv") -> None:
        self.mode = mode
        self.frame_s = dt / realtime_factor
        self.title = title
        self._next_frame: float | None = None
        self._headless: bool | None = None
        self._window_closed = False
        self.trails: deque[np.ndarray] = deque(maxlen=trail_length)
        self.size_px = size_px
        self._fig = None
        self._ax = None

    def reset(self) -> None:
        self.trails.clear()
        self._next_frame = None
        if self._window_closed:  # closed by the user during the last episode: a new window for this one
            self._fig = self._ax = None
            self._window_closed = False

    def _figure(self):
        if self._fig is None:
            if self.mode == "human":
                import matplotlib.pyplot as plt

                self._fig, self._ax = plt.subplots(figsize=(6, 6))
                manager = self._fig.canvas.manager
                if manager is not None:
                    manager.set_window_title(self.title)
                self._fig.canvas.mpl_connect("close_event", self._on_close)
                plt.show(block=False)  # opens the window once; each frame then draws into it
            else:
                from matplotlib.backends.backend_agg import FigureCanvasAgg
                from matplotlib.figure import Figure

                self._fig = Figure(figsize=(self.size_px / 100, self.size_px / 100), dpi=100)
                FigureCanvasAgg(self._fig)
                self._ax = self._fig.add_subplot(111)
        return self._fig, self._ax

    def draw(self, q: np.ndarray, heading: np.ndarray, edges: tuple[np.ndarray, np.ndarray],
             obstacles: np.ndarray, target: np.ndarray | None, t: float) -> np.ndarray | None:
        from matplotlib.collections import LineCollection
        from matplotlib.patches import Circle

        self.trails.append(np.array(q, copy=True))
        if self.mode == "human" and (self._no_display() or self._window_closed):
            return None
        fig, ax = self._figure()
        ax.clear()
        trail = np.stack(self.trails)  # (L, N, 2)
        if len(trail) > 1:
            ax.add_collection(LineCollection(np.swapaxes(trail, 0, 1), colors="0.7", linewidths=0.8))
        i, j = edges
        upper = i < j
        if upper.any():
            ax.add_collection(LineCollection(np.stack([q[i[upper]], q[j[upper]]], axis=1),
                                             colors="tab:blue", linewidths=0.6, alpha=0.5))
        for x, y, r in obstacles:
            ax.add_patch(Circle((x, y), r, color="0.3"))
        if target is not None:
            ax.plot(*target, marker="*", color="tab:red", markersize=14)
        ax.quiver(q[:, 0], q[:, 1], np.cos(heading), np.sin(heading), color="tab:green",
                  angles="xy", scale_units="xy", scale=0.6, width=0.006)
        ax.plot(q[:, 0], q[:, 1], "o", color="k", markersize=3)
        points = [q] + ([obstacles[:, :2]] if len(obstacles) else []) + ([target[None]] if target is not None else [])
        allp = np.concatenate(points)
        lo, hi = allp.min(axis=0) - 8, allp.max(axis=0) + 8
        span = max(hi - lo)
        mid = (lo + hi) / 2
        ax.set_xlim(mid[0] - span / 2, mid[0] + span / 2)
        ax.set_ylim(mid[1] - span / 2, mid[1] + span / 2)
        ax.set_aspect("equal")
        ax.set_title(f"t = {t:.1f} s")
        if self.mode == "human":
            self._show(fig)
            return None
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def _show(self, fig) -> None:
        """Handle the window's events until this frame is due (``frame_s`` after the previous one; at once when
        the step and the drawing took longer, without catching up), then put the frame on the screen."""
        now = time.perf_counter()
        self._next_frame = now if self._next_frame is None else max(self._next_frame + self.frame_s, now)
        if self._next_frame > now:
            fig.canvas.start_event_loop(self._next_frame - now)
        if not self._window_closed:  # the user may close it while it waits
            fig.canvas.draw()
            fig.canvas.flush_events()

    def _on_close(self, _event) -> None:
        self._window_closed = True

    def _no_display(self) -> bool:
        """True (with one warning) when matplotlib cannot open a window: a non-interactive backend, or an
        interactive one that pyplot replaced by Agg because there is no display."""
        if self._headless is None:
            import matplotlib
            import matplotlib.pyplot  # noqa: F401  (resolves the backend: Agg when the chosen one has no display)
            from matplotlib.backends import BackendFilter, backend_registry

            backend = matplotlib.get_backend().lower()
            self._headless = backend in backend_registry.list_builtin(BackendFilter.NON_INTERACTIVE)
            if self._headless:
                requested = os.environ.get("MPLBACKEND", "")
                no_display = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                                  or sys.platform in ("win32", "darwin"))
                why = (f"matplotlib fell back from {requested!r} to {backend!r}" if requested
                       and requested.lower() != backend else f"the backend is {backend!r}")
                fix = ("run it where DISPLAY names a display, e.g. a virtual one of Xvfb" if no_display
                       else "set MPLBACKEND, e.g. to 'TkAgg' or 'QtAgg'")
                warnings.warn(f"render_mode='human' needs a display and an interactive matplotlib backend, but {why}"
                              f"{' and DISPLAY is not set' if no_display else ''}: nothing is shown ({fix}, or use "
                              "render_mode='rgb_array')", RuntimeWarning, stacklevel=_stacklevel_outside_package())
        return self._headless

    def close(self) -> None:
        if self._fig is not None and self.mode == "human":
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = self._ax = None
        self._next_frame = None
        self._window_closed = False
