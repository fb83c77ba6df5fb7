"""Atomic file writes (a temp file beside the target, then one rename), with the usual file mode (0644 under
umask 022): a killed or failing write never leaves a partial file. Private: the library's file writers
(:func:`policies.student.save_student`, :mod:`policies.learning`) and :mod:`experiments.io` use it.

Every file written here inside an output folder (a folder holding :data:`CLAIM_FILE`, claimed by
:func:`experiments.io.output_dir`) is listed in that folder's :data:`MANIFEST_FILE`, one relative path a line
(:func:`register`; files another library writes, e.g. SB3's checkpoints, are registered by whoever starts it):
what ``--force`` may remove (:func:`remove_written`), and nothing else."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

CLAIM_FILE = ".flockenv-output"
"""The file that marks a folder as the output of one run of an experiment (created exclusively)."""
MANIFEST_FILE = ".flockenv-manifest"
"""The list of the paths the project wrote into an output folder, relative to it (a trailing "/": a folder)."""


def output_root(path: Path) -> Path | None:
    """The output folder (a parent holding :data:`CLAIM_FILE`) that ``path`` lies in, or None."""
    for parent in Path(os.path.abspath(path)).parents:
        if (parent / CLAIM_FILE).is_file():
            return parent
    return None


def register(path: str | os.PathLike, folder: bool = False) -> None:
    """Record in its output folder's manifest that the project wrote ``path`` (``folder``: a folder the project
    made and fills, e.g. SB3's ``checkpoints/``); nothing outside an output folder. One append of one line
    (``O_APPEND``): concurrent workers of a sweep do not mix their lines."""
    path = Path(os.path.abspath(path))
    root = output_root(path)
    if root is None:
        return
    line = path.relative_to(root).as_posix() + ("/" if folder else "") + "\n"
    fd = os.open(root / MANIFEST_FILE, os.O_WRONLY | os.O_APPEND | os.O_CREAT, file_mode())
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def written_paths(root: str | os.PathLike) -> list[str] | None:
    """The paths of ``root``'s manifest (relative, each once, in the order written); None without a manifest."""
    manifest = Path(root) / MANIFEST_FILE
    if not manifest.is_file():
        return None
    return list(dict.fromkeys(line for line in manifest.read_text().splitlines() if line))


def remove_written(root: str | os.PathLike, under: str = "") -> list[Path]:
    """Remove what the manifest of the output folder ``root`` lists (only under the relative folder ``under``, if
    given), then the folders that this leaves empty; never anything the manifest does not list. The manifest
    keeps the other entries. Returns the removed paths."""
    import shutil

    root = Path(root)
    paths = written_paths(root) or []
    prefix = under.rstrip("/") + "/" if under else ""
    removed, kept = [], []
    for rel in paths:
        if not rel.startswith(prefix) or ".." in Path(rel).parts:
            kept.append(rel)
            continue
        target = root / rel.rstrip("/")
        if target.is_symlink() or target.is_file():
            target.unlink()
        elif rel.endswith("/") and target.is_dir():
            shutil.rmtree(target)
        else:
            continue
        removed.append(target)
    for target in sorted({p.parent for p in removed}, key=lambda p: len(p.parts), reverse=True):
        while target != root and target.is_dir() and not any(target.iterdir()):  # emptied by the removal
            target.rmdir()
            target = target.parent
    manifest = root / MANIFEST_FILE
    if manifest.exists():
        atomic_write(manifest, lambda fh: fh.write("".join(f"{rel}\n" for rel in kept)))
    return removed


def file_mode() -> int:
    """The mode a new file gets (0o666 less the umask, e.g. 0o644), which a temp file does not (0o600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def replaced_atomically(path: Path, suffix: str) -> Iterator[str]:
    """A temp file beside ``path`` (``.NAME.XXXX<suffix>``) to write; on success it gets the usual mode and
    replaces ``path`` in one rename, on any failure it is removed (never a partial ``path``)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
        if path.name != MANIFEST_FILE:
            register(path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write(path: Path, write) -> None:
    """``write(fh)`` into a text file that replaces ``path`` atomically."""
    with replaced_atomically(path, ".tmp") as tmp, open(tmp, "w", newline="") as fh:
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


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write JSON atomically (temp file, then rename); NaN -> null, inf -> "inf"."""
    path = Path(path)
    atomic_write(path, lambda fh: json.dump(jsonable(data), fh, indent=1))
    return path


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> Path:
    """Write arrays to .npz atomically."""
    path = Path(path)
    with replaced_atomically(path, ".npz") as tmp:
        np.savez_compressed(tmp, **arrays)
    return path
