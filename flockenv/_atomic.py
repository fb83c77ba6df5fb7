"""Atomic file writes (a temp file beside the target, then one rename), with the usual file mode (0644 under
umask 022): a killed or failing write never leaves a partial file. Private: the library's file writers
(:func:`policies.student.save_student`, :mod:`policies.learning`) and :mod:`experiments.io` use it."""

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
