"""Result files: output folders claimed by one run each (never shared, never overwritten unasked), atomic
writes with the usual file mode (0644 under umask 022)."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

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
        fd = os.open(folder / CLAIM_FILE, os.O_CREAT | os.O_WRONLY | (os.O_EXCL if exclusive else 0), _file_mode())
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(f"{os.getpid()}\n")
    return True


def _file_mode() -> int:
    """The mode a new file gets (0o666 less the umask, e.g. 0o644), which a temp file does not (0o600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def _replaced_atomically(path: Path, suffix: str) -> Iterator[str]:
    """A temp file beside ``path`` (``.NAME.XXXX<suffix>``) to write; on success it gets the usual mode and
    replaces ``path`` in one rename, on any failure it is removed (never a partial ``path``)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _file_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _atomic_write(path: Path, write) -> None:
    with _replaced_atomically(path, ".tmp") as tmp, open(tmp, "w", newline="") as fh:
        write(fh)


def jsonable(value: Any) -> Any:
    """``value`` with numpy numbers and arrays as Python ones; NaN -> None, inf -> "inf" (what the JSON files hold)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    return value


def json_float(value: Any) -> float:
    """A number as :func:`jsonable` stored it, back as a float: null is NaN, "inf" and "-inf" are infinities."""
    return float("nan") if value is None else float(value)


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write JSON atomically (temp file, then rename); NaN -> null, inf -> "inf"."""
    path = Path(path)
    _atomic_write(path, lambda fh: json.dump(jsonable(data), fh, indent=1))
    return path


def write_csv(path: str | os.PathLike, rows: list[dict[str, Any]]) -> Path:
    """Write a list of dicts as CSV atomically (columns from the first row)."""
    path = Path(path)
    columns = list(rows[0]) if rows else []

    def write(fh):
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)

    _atomic_write(path, write)
    return path


def save_figure(fig: Any, path: str | os.PathLike, **kwargs: Any) -> Path:
    """``fig.savefig`` atomically (a temp file of the same suffix, then rename): a killed run never leaves a
    truncated PNG."""
    path = Path(path)
    with _replaced_atomically(path, path.suffix) as tmp:
        fig.savefig(tmp, **kwargs)
    return path


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """Write arrays to .npz atomically."""
    path = Path(path)
    with _replaced_atomically(path, ".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return path
