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

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock
    fcntl = None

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


@contextlib.contextmanager
def _locked_manifest(root: Path) -> Iterator[int]:
    """The manifest of the output folder ``root``, opened (created if missing) and held under an exclusive
    ``flock`` (where the OS has one): appends of concurrent workers and a rewrite never lose each other's lines."""
    fd = os.open(root / MANIFEST_FILE, os.O_RDWR | os.O_APPEND | os.O_CREAT, file_mode())
    try:
        if fcntl is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield fd
    finally:
        os.close(fd)  # (closing releases the lock)


def register(path: str | os.PathLike, folder: bool = False) -> None:
    """Record in its output folder's manifest that the project wrote ``path`` (``folder``: a folder the project
    made and fills, e.g. SB3's ``checkpoints/``: removed with all it holds); nothing outside an output folder."""
    path = Path(os.path.abspath(path))
    root = output_root(path)
    if root is None:
        return
    line = path.relative_to(root).as_posix() + ("/" if folder else "") + "\n"
    with _locked_manifest(root) as fd:
        os.write(fd, line.encode())


def written_paths(root: str | os.PathLike) -> list[str] | None:
    """The paths of ``root``'s manifest (relative, each once, in the order written); None without a manifest."""
    manifest = Path(root) / MANIFEST_FILE
    if not manifest.is_file():
        return None
    return list(dict.fromkeys(line for line in manifest.read_text().splitlines() if line))


def _inside(root: Path, rel: str) -> Path | None:
    """``root / rel`` if it lies inside ``root`` through no symlinked folder (a manifest line never reaches
    out of its folder: no absolute path, no "..", no link), else None."""
    parts = Path(rel.rstrip("/")).parts
    if not parts or Path(rel).is_absolute() or ".." in parts:
        return None
    target = root
    for part in parts[:-1]:
        target = target / part
        if target.is_symlink() or not target.is_dir():
            return None
    return target / parts[-1]


def remove_written(root: str | os.PathLike, under: str = "") -> list[Path]:
    """Remove what the manifest of the output folder ``root`` lists (only under the relative folder ``under``, if
    given; a listed folder with all it holds), then the folders this leaves empty; never anything the manifest
    does not list, nothing outside ``root`` and nothing behind a symlinked folder. The manifest keeps the other
    entries. Returns the removed paths."""
    import shutil

    root = Path(os.path.abspath(root))
    if not (root / MANIFEST_FILE).is_file():
        return []
    prefix = under.rstrip("/") + "/" if under else ""
    removed: list[Path] = []
    with _locked_manifest(root) as fd:
        os.lseek(fd, 0, os.SEEK_SET)
        chunks = []
        while chunk := os.read(fd, 1 << 16):
            chunks.append(chunk)
        kept = []
        for rel in dict.fromkeys(b"".join(chunks).decode().splitlines()):
            target = _inside(root, rel) if rel and rel.startswith(prefix) else None
            if target is None:
                if rel and not rel.startswith(prefix):
                    kept.append(rel)
                continue
            if target.is_symlink():  # the project writes no links: one here is not its own
                continue
            if target.is_file():
                target.unlink()
            elif rel.endswith("/") and target.is_dir():
                shutil.rmtree(target)
            else:
                continue
            removed.append(target)
        for folder in sorted({p.parent for p in removed}, key=lambda p: len(p.parts), reverse=True):
            while folder != root and folder.is_dir() and not folder.is_symlink() and not any(folder.iterdir()):
                folder.rmdir()  # emptied by the removal (always inside root: each target is)
                folder = folder.parent
        os.ftruncate(fd, 0)
        os.write(fd, "".join(f"{rel}\n" for rel in kept).encode())  # (O_APPEND: at the new end, 0)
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
