"""Animate saved trajectories (``trajectory_<policy>.npz`` of ``experiments.compare``), side by side.

    python -m experiments.animate results/compare/trajectory_nldmpf.npz results/compare/trajectory_olfati-saber.npz \\
        --out flock.mp4 --fps 15 --speedup 15

Writes an MP4 (``.mp4``, imageio-ffmpeg) or a GIF (``.gif``, Pillow); ``--speedup`` simulated
seconds per second of video. The README's GIF is ``--out docs/flock.gif --fps 10 --speedup 20
--panel-px 320`` over the default ``compare`` run.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from flockenv.animation import AnimationResult, Trajectory, check_compatible, write_animation


def main(argv: list[str] | None = None) -> AnimationResult:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trajectories", nargs="+", type=Path, help="trajectory .npz files (one panel each)")
    parser.add_argument("--out", type=Path, default=Path("animation.mp4"), help="output .mp4 or .gif")
    parser.add_argument("--fps", type=float, default=15.0, help="frames per second of the video")
    parser.add_argument("--speedup", type=float, default=15.0, help="simulated seconds per second of video")
    parser.add_argument("--trail", type=float, default=6.0, help="trail length [s]")
    parser.add_argument("--panel-px", type=int, default=480, help="size of each panel [px]")
    parser.add_argument("--force", action="store_true", help="overwrite an existing file")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    for name in ("fps", "speedup"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            parser.error(f"--{name} must be a positive, finite number, got {getattr(args, name)}")
    if not (math.isfinite(args.trail) and args.trail >= 0) or args.panel_px < 16:
        parser.error(f"--trail must be a finite number of seconds >= 0 and --panel-px >= 16, got {args.trail}, "
                     f"{args.panel_px}")
    for path in args.trajectories:
        if not path.is_file():
            parser.error(f"no trajectory file {path}")
    if args.out.suffix.lower() not in (".mp4", ".gif"):
        parser.error(f"--out must end in .mp4 or .gif, got {args.out.name!r}")
    if args.out.is_dir() or (args.out.exists() and not args.force):
        parser.error(f"--out {args.out} exists; pass --force to overwrite it" if not args.out.is_dir() else
                     f"--out {args.out} is a folder; give the path of an .mp4 or .gif")
    if args.out.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            parser.error("--out .mp4 needs imageio-ffmpeg (pip install -e '.[animation]'); or write a .gif")
    try:
        runs = [Trajectory.from_npz(p) for p in args.trajectories]
        check_compatible(runs)
    except (ValueError, KeyError) as err:
        parser.error(str(err))
    result = write_animation(runs, args.out, fps=args.fps, speedup=args.speedup, trail_s=args.trail,
                             panel_px=args.panel_px, progress=not args.no_progress)
    print(f"{result.frames} frames ({result.size[0]} x {result.size[1]} px) in {result.seconds:.1f} s "
          f"({result.frames / result.seconds:.0f} frames/s); animation written to {result.path.resolve()}")
    return result


if __name__ == "__main__":
    main()
