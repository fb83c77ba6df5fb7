"""Learning curves over training seeds: the evaluations of each seed's run (``eval.csv`` of
:mod:`experiments.train_rl`), their mean and spread per evaluation step, as a CSV and a PNG.

Every seed's run evaluates at the same timesteps (the same ``eval_freq``); a curve point reports the
number of seeds, the mean, the sample standard deviation, the minimum and the maximum over the seeds
of each metric (non-finite values, e.g. t_o of a run that never reached the target, are left out and
counted in ``KEY_finite``).

``python -m experiments.learning_curves`` draws the curves of several ``train_rl --seeds`` sweeps in one figure,
e.g. PPO fine-tuned from a distilled student against PPO from scratch with the same budget::

    python -m experiments.learning_curves "PPO from the student=runs/ft" "PPO from scratch=runs/scratch" --out runs/cmp
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from experiments.compare import confidence_interval
from experiments.io import claim_output_dir, save_figure, write_csv

CURVE_METRICS = ("mean_reward", "J_q_final", "min_d_a", "min_d_o", "t_o", "rms_input")
"""The evaluation columns aggregated over seeds (those an evaluation row has)."""
PLOTTED = (("mean_reward", "mean episode reward per robot"), ("J_q_final", "$J_{q,final}$ [m$^2$]"),
           ("min_d_a", "min $d_a$ [m]"), ("min_d_o", "min $d_o$ [m]"))
"""The panels of the PNG: (metric, axis label)."""


def learning_curves(evaluations: Sequence[Sequence[dict[str, float]]]) -> list[dict[str, float]]:
    """One row per evaluation step: ``timesteps``, ``seeds`` and ``KEY_mean``/``_std``/``_min``/``_max``/
    ``_finite`` of each metric over the seeds' runs (``evaluations[s]``: run s's rows, in order)."""
    if not evaluations or any(len(rows) != len(evaluations[0]) for rows in evaluations):
        raise ValueError(f"every seed needs the same number of evaluations, got {[len(r) for r in evaluations]}")
    curves = []
    for step in zip(*evaluations, strict=True):
        timesteps = {row["timesteps"] for row in step}
        if len(timesteps) != 1:
            raise ValueError(f"the seeds' evaluations are at different timesteps: {sorted(timesteps)}")
        row: dict[str, float] = {"timesteps": float(timesteps.pop()), "seeds": float(len(step))}
        for key in (k for k in CURVE_METRICS if k in step[0]):
            values = np.array([r[key] for r in step], dtype=float)
            finite = values[np.isfinite(values)]
            row[f"{key}_mean"], row[f"{key}_std"], _, _ = confidence_interval(values)  # over the finite values
            row[f"{key}_min"] = float(finite.min()) if len(finite) else math.nan
            row[f"{key}_max"] = float(finite.max()) if len(finite) else math.nan
            row[f"{key}_finite"] = float(len(finite))
        curves.append(row)
    return curves


def write_learning_curves(curves_by_label: dict[str, list[dict[str, float]]], folder: str | os.PathLike,
                          title: str = "learning curves") -> tuple[Path, Path]:
    """``learning_curves.csv`` (a ``label`` column, then :func:`learning_curves`' columns) and
    ``learning_curves.png`` (mean with a band of one standard deviation, one colour per label) in ``folder``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(folder)
    csv_path = write_csv(folder / "learning_curves.csv",
                         [{"label": label, **row} for label, rows in curves_by_label.items() for row in rows])
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4.2 * len(PLOTTED), 3.4))
    for ax, (key, ylabel) in zip(axes, PLOTTED, strict=True):
        for k, (label, rows) in enumerate(curves_by_label.items()):
            if not rows or f"{key}_mean" not in rows[0]:
                continue
            t = np.array([r["timesteps"] for r in rows])
            mean = np.array([r[f"{key}_mean"] for r in rows])
            std = np.nan_to_num(np.array([r[f"{key}_std"] for r in rows]))
            seeds = int(rows[0]["seeds"])
            ax.plot(t, mean, color=f"C{k}", label=f"{label} ({seeds} seed{'s' * (seeds > 1)})")
            ax.fill_between(t, mean - std, mean + std, color=f"C{k}", alpha=0.2, linewidth=0)
        ax.set_xlabel("robot-steps")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title} (mean, band: one standard deviation over seeds)", fontsize=10)
    fig.tight_layout()
    png_path = save_figure(fig, folder / "learning_curves.png", dpi=130)
    plt.close(fig)
    return csv_path, png_path


def seed_table(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per seed: the final evaluation's metrics (empty without evaluations) and the final comparison's mean
    episode reward per robot of the learned, zero and random policies (if it ran)."""
    rows = []
    for result in results:
        row: dict[str, Any] = {"seed": result["seed"], "wall_time_s": result["training"]["wall_time_s"]}
        if result["eval"]:
            row.update({k: v for k, v in result["eval"][-1].items() if k in ("timesteps", *CURVE_METRICS)})
        for name, value in (result.get("final_comparison") or {}).items():
            row[f"{name}_reward"] = value["mean"]
        rows.append(row)
    return rows


def sweep_evaluations(folder: str | os.PathLike) -> list[list[dict[str, float]]]:
    """The evaluations of every seed of a ``train_rl --seeds`` sweep (its ``runs/seed_*.json``), in seed order."""
    files = sorted(Path(folder, "runs").glob("seed_*.json"), key=lambda p: int(p.stem.removeprefix("seed_")))
    if not files:
        raise FileNotFoundError(f"{folder} holds no runs/seed_*.json: not the folder of a train_rl --seeds sweep")
    return [json.loads(path.read_text())["result"]["eval"] for path in files]


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description="Learning curves of train_rl --seeds sweeps in one figure.")
    parser.add_argument("sweeps", nargs="+", metavar="LABEL=FOLDER", help="a label and a sweep's output folder")
    parser.add_argument("--out", default="results/learning_curves")
    parser.add_argument("--force", action="store_true", help="empty --out (an earlier run's folder) first")
    args = parser.parse_args(argv)
    pairs = [item.split("=", 1) for item in args.sweeps]
    if any(len(pair) != 2 or not pair[0] for pair in pairs):
        parser.error("each sweep is LABEL=FOLDER")
    labels = [label for label, _ in pairs]
    if len(set(labels)) != len(labels):  # one curve per label: a repeated one would drop a sweep
        parser.error(f"each sweep needs a label of its own, got {labels}")
    try:  # every sweep read before the folder is claimed
        curves = {label: learning_curves(sweep_evaluations(folder)) for label, folder in pairs}
    except (OSError, ValueError, KeyError, TypeError) as err:
        parser.error(str(err))
    out = claim_output_dir(args.out, args.force)
    csv_path, png_path = write_learning_curves(curves, out)
    for label, rows in curves.items():
        last = rows[-1]
        print(f"{label}: {int(last['seeds'])} seeds, at {last['timesteps']:.0f} robot-steps mean reward "
              f"{last['mean_reward_mean']:.2f} +- {last['mean_reward_std']:.2f}")
    print(f"results written to {out.resolve()} ({csv_path.name}, {png_path.name})")
    return out


if __name__ == "__main__":
    main()
