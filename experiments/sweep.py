"""A sweep: the independent runs of an experiment, in this process or on Ray, each kept the moment it ends.

Every run is a :class:`Run`: a key (its file name) and the complete settings that produce it, the
keyword arguments of the sweep's function. :func:`run_sweep` calls the function once per run and
writes ``{"settings": ..., "result": ...}`` atomically to ``FOLDER/KEY.json`` as soon as that run
finishes, so an interrupted sweep keeps every finished run:

* ``resume=True`` reuses a run file only if its settings are identical to the run's, and refuses a
  file whose settings differ (naming the first difference) or that cannot be read (naming the file);
  without ``resume`` a folder that already holds run files is refused;
* ``workers=1`` (and no ``address``) runs in this process and never imports Ray; ``workers > 1``
  starts a local Ray with that many CPUs (``ray.init(num_cpus=workers)``) and ``address`` joins an
  existing cluster (``ray start --head`` on one machine, ``ray start --address HEAD:6379`` on the
  others, then ``--address HEAD:6379``); Ray is the optional ``ray`` extra;
* the results come back in the order of the runs, whatever the number of workers, as their run files
  hold them (JSON values: NaN is None, an infinity "inf"; :func:`experiments.io.json_float` reads such a
  number back), so that a resumed sweep gives what an uninterrupted one does; a progress bar counts the
  finished runs.

>>> from experiments.sweep import Run, run_sweep
>>> results = run_sweep(pow, [Run("a", {"base": 2, "exp": 3})], "/tmp/sweep_doc", resume=True, progress=False)
>>> results
[8]
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from experiments.io import jsonable, write_json

RUN_FILE_FORMAT = 1
"""Version of the run files' layout, stored in each."""


@dataclass(frozen=True)
class Run:
    """One run of a sweep: ``key`` names its file (letters, digits, ``._-``), ``settings`` are the keyword
    arguments of the sweep's function (JSON values) and all that decides its result."""

    key: str
    settings: dict[str, Any]

    def __post_init__(self) -> None:
        if not self.key or any(not (c.isalnum() or c in "._-") for c in self.key) or self.key.startswith("."):
            raise ValueError(f"run key {self.key!r} must be a file name of letters, digits and ._-")


def run_sweep(fn: Callable[..., Any], runs: Sequence[Run], folder: str | os.PathLike, *, workers: int = 1,
              address: str | None = None, resume: bool = False, progress: bool = True,
              desc: str = "runs") -> list[Any]:
    """``fn(**run.settings)`` for every run, each result written to ``folder/KEY.json`` as it finishes (see the
    module docstring); returns the results in the order of ``runs``."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    keys = [run.key for run in runs]
    if len(set(keys)) != len(keys):
        raise ValueError(f"run keys must be unique; repeated: {sorted({k for k in keys if keys.count(k) > 1})}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = _finished_runs(runs, folder, resume)
    todo = [run for run in runs if run.key not in results]
    bar = tqdm(total=len(runs), initial=len(results), desc=desc, unit="run", disable=not progress)

    def keep(run: Run, result: Any) -> None:
        write_json(folder / f"{run.key}.json", {"format": RUN_FILE_FORMAT, "settings": run.settings,
                                                "result": result})
        results[run.key] = json.loads(json.dumps(jsonable(result)))  # as the file holds it, as a resumed run
        bar.update(1)

    try:
        if todo and (workers > 1 or address is not None):
            _run_on_ray(fn, todo, workers, address, keep)
        else:
            for run in todo:
                keep(run, fn(**run.settings))
    finally:
        bar.close()
    return [results[key] for key in keys]


def _finished_runs(runs: Sequence[Run], folder: Path, resume: bool) -> dict[str, Any]:
    """The results of the runs already in ``folder`` (``resume``), checked against their settings; removes the
    temp files a killed sweep left (``.KEY.json.*.tmp``, :mod:`experiments.io`)."""
    for stale in folder.glob(".*.json.*.tmp"):
        stale.unlink(missing_ok=True)
    files = {path.stem: path for path in folder.glob("*.json") if not path.name.startswith(".")}
    wanted = {run.key: run for run in runs}
    present = [run.key for run in runs if run.key in files]  # in the order of the runs
    if not resume:
        if present:
            raise FileExistsError(f"{folder} already holds {len(present)} run(s) of this sweep (e.g. "
                                  f"{files[present[0]].name}); pass --resume to continue it or --force to start over")
        return {}
    done = {}
    for key in present:
        path = files[key]
        try:
            stored = json.loads(path.read_text())
            settings, result = stored["settings"], stored["result"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ValueError(f"cannot resume from {path}: not a run file of this sweep ({err!r}); "
                             "delete it or start over with --force") from None
        difference = settings_difference(settings, wanted[key].settings)
        if difference:
            raise ValueError(f"cannot resume: {path} was made with other settings ({difference}); "
                             "start over with --force or write to another --out")
        done[key] = result
    return done


def settings_difference(stored: dict[str, Any], wanted: dict[str, Any]) -> str | None:
    """The first setting that differs between a stored run and a wanted one, as text (None if identical),
    comparing what is written to the run file (JSON values)."""
    mine = json.loads(json.dumps(jsonable(wanted)))
    for name in sorted(set(stored) | set(mine)):
        if name not in stored:
            return f"{name}: not set there, {mine[name]!r} now"
        if name not in mine:
            return f"{name}: {stored[name]!r} there, not set now"
        if stored[name] != mine[name]:
            return f"{name}: {stored[name]!r} there, {mine[name]!r} now"
    return None


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """The options every sweep script shares: ``--workers``, ``--address``, ``--resume`` and ``--force``."""
    parser.add_argument("--workers", type=int, default=1,
                        help="runs at once: 1 (default) in this process, more on a local Ray (pip install -e '.[ray]')")
    parser.add_argument("--address", default=None,
                        help="run on the Ray cluster at this address (ray start --head; e.g. 10.0.0.5:6379)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the sweep in --out: reuse the runs made with the same settings")
    parser.add_argument("--force", action="store_true", help="empty --out (an earlier run's folder) and start over")


def check_sweep_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``parser.error`` for bad sweep options (before any run starts)."""
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.resume and args.force:
        parser.error("--resume continues a sweep and --force starts it over: choose one")


def _call(fn: Callable[..., Any], settings: dict[str, Any]) -> Any:
    return fn(**settings)


def _run_on_ray(fn: Callable[..., Any], todo: Sequence[Run], workers: int, address: str | None,
                keep: Callable[[Run, Any], None]) -> None:
    """The runs as Ray tasks of one CPU each; ``keep`` gets each result as soon as it is there."""
    try:
        import ray
    except ImportError:
        raise SystemExit("--workers > 1 and --address run on Ray: pip install -e '.[ray]'") from None
    started = not ray.is_initialized()
    if started:
        if address is not None:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_call)
        pending = {task.remote(fn, run.settings): run for run in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                keep(pending.pop(ref), ray.get(ref))
    finally:
        if started:
            ray.shutdown()
