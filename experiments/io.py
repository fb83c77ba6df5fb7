"""Result files: output folders claimed by one run each (never shared, never overwritten unasked), atomic
writes with the usual file mode (0644 under umask 022; the writers live in :mod:`flockenv._atomic`, which the
library's own file writers share)."""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path
from typing import Any

from flockenv._atomic import (  # noqa: F401 - the writers' one home; experiments import them from here
    atomic_write,
    file_mode,
    jsonable,
    replaced_atomically,
    write_json,
    write_npz,
)

CLAIM_FILE = ".flockenv-output"
"""The file that marks a folder as the output of one run of an experiment (created exclusively)."""


def output_dir(path: str | os.PathLike, force: bool = False, resume: bool = False) -> Path:
    """The output folder of one run of an experiment, claimed for it alone.

    By default ``path``, or ``path_2``, ``path_3``, ... if it already holds files or another run claimed it
    (a marker file created with ``O_EXCL``: two runs started together never share a folder). ``resume``:
    ``path`` itself, to continue an interrupted sweep there (:mod:`experiments.sweep` checks the settings).
    ``force``: ``path`` itself, emptied first (no stale file of an earlier run is left); only a folder that
    holds a claim file (made by this function) or nothing is emptied.
    """
    if force and resume:
        raise ValueError("--force starts over and --resume continues: choose one")
    base = Path(path)
    if resume or force:
        base.mkdir(parents=True, exist_ok=True)
        if force:
            children = list(base.iterdir())
            if children and not (base / CLAIM_FILE).exists():  # never empty a folder this project did not make
                raise ValueError(f"--force empties an output folder of an earlier run; {base} is not one (no "
                                 f"{CLAIM_FILE} in it): remove it yourself or choose another --out")
            for child in children:
                shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
        _claim(base, exclusive=False)
        return base
    candidate, k = base, 1
    while True:
        candidate.mkdir(parents=True, exist_ok=True)
        if not any(c.name != CLAIM_FILE for c in candidate.iterdir()) and _claim(candidate, exclusive=True):
            break
        k += 1
        candidate = base.with_name(f"{base.name}_{k}")
    if candidate != base:
        print(f"{base} already holds results; writing to {candidate} instead (--resume continues it, "
              "--force starts over)")
    return candidate


def _claim(folder: Path, exclusive: bool) -> bool:
    """Create the folder's claim file; False if ``exclusive`` and another run holds it."""
    try:
        fd = os.open(folder / CLAIM_FILE, os.O_CREAT | os.O_WRONLY | (os.O_EXCL if exclusive else 0), file_mode())
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(f"{os.getpid()}\n")
    return True


def json_float(value: Any) -> float:
    """A number as :func:`jsonable` stored it, back as a float: null is NaN, "inf" and "-inf" are infinities."""
    return float("nan") if value is None else float(value)


def write_csv(path: str | os.PathLike, rows: list[dict[str, Any]]) -> Path:
    """Write a list of dicts as CSV atomically (columns from the first row)."""
    path = Path(path)
    columns = list(rows[0]) if rows else []

    def write(fh):
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)

    atomic_write(path, write)
    return path


def save_figure(fig: Any, path: str | os.PathLike, **kwargs: Any) -> Path:
    """``fig.savefig`` atomically (a temp file of the same suffix, then rename): a killed run never leaves a
    truncated PNG."""
    path = Path(path)
    with replaced_atomically(path, path.suffix) as tmp:
        fig.savefig(tmp, **kwargs)
    return path
