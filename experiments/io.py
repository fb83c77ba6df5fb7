"""Result files: output folders claimed by one run each (never shared, never overwritten unasked), atomic
writes with the usual file mode (0644 under umask 022; the writers live in :mod:`flockenv._atomic`, which the
library's own file writers share)."""

from __future__ import annotations

import csv
import os
import socket
import sys
from pathlib import Path
from typing import Any, NoReturn

from flockenv._atomic import (  # noqa: F401 - the writers' one home; experiments import them from here
    CLAIM_FILE,
    MANIFEST_FILE,
    atomic_write,
    file_mode,
    jsonable,
    register,
    remove_written,
    replaced_atomically,
    write_json,
    write_npz,
    written_paths,
)

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no lock
    fcntl = None

LOCK_FILE = ".flockenv-lock"
"""The file an output folder's run holds an exclusive lock on (``flock``) for as long as it runs; it names its owner."""
PROJECT_FILES = (CLAIM_FILE, MANIFEST_FILE, LOCK_FILE)
"""The project's own marker files in an output folder (not results)."""
_LOCKS: dict[Path, int] = {}
"""The output folders this process holds the lock of (folder -> the lock file's descriptor, open until exit)."""


def output_dir(path: str | os.PathLike, force: bool = False, resume: bool = False) -> Path:
    """The output folder of one run of an experiment, claimed for it alone and locked while it runs.

    By default ``path``, or ``path_2``, ``path_3``, ... if it already holds files or another run claimed it
    (a marker file created with ``O_EXCL``: two runs started together never share a folder). ``resume``:
    ``path`` itself, to continue an interrupted sweep there (:mod:`experiments.sweep` checks the settings), if
    this project made it (it holds :data:`CLAIM_FILE`) or it is new or empty. ``force``: ``path`` itself, first
    removing every file an earlier run of the project wrote there (its manifest, :mod:`flockenv._atomic`), and
    nothing else: files a user added stay. Either way the run holds the folder's lock (:data:`LOCK_FILE`) until
    it exits: a second run on the same folder fails at once, naming the first. ``ValueError`` says why a folder
    cannot be used.
    """
    if force and resume:
        raise ValueError("--force starts over and --resume continues: choose one")
    base = Path(path)
    if base.exists() and not base.is_dir():
        raise ValueError(f"--out {base} is a file, not a folder: choose another --out")
    if resume or force:
        mine = (base / CLAIM_FILE).is_file()
        results = [c for c in base.iterdir() if c.name not in PROJECT_FILES] if base.exists() else []
        flag = "--force" if force else "--resume"
        if results and not mine:  # never write into (or empty) a folder this project did not make
            raise ValueError(f"{flag} works on an output folder of an earlier run; {base} is not one (no "
                             f"{CLAIM_FILE} in it): remove it yourself or choose another --out")
        base.mkdir(parents=True, exist_ok=True)
        _lock(base)
        if force and results:
            if written_paths(base) is None:
                raise ValueError(f"--force removes the files an earlier run wrote, as its manifest ({MANIFEST_FILE}) "
                                 f"lists them; {base} has none (an older version made it): remove it yourself or "
                                 "choose another --out")
            remove_written(base)
        _claim(base, exclusive=False)
        return base
    candidate, k = base, 1
    while True:
        candidate.mkdir(parents=True, exist_ok=True)
        if not any(c.name not in PROJECT_FILES for c in candidate.iterdir()) and _claim(candidate, exclusive=True):
            break
        k += 1
        candidate = base.with_name(f"{base.name}_{k}")
    _lock(candidate)
    if candidate != base:
        print(f"{base} already holds results; writing to {candidate} instead (--resume continues it, "
              "--force starts over)")
    return candidate


def claim_output_dir(path: str | os.PathLike, force: bool = False, resume: bool = False) -> Path:
    """:func:`output_dir` for a script: a folder that cannot be used ends the run with one line on stderr naming
    why (exit status 2, as the scripts' other argument errors), not a traceback."""
    try:
        return output_dir(path, force, resume)
    except ValueError as err:
        usage_error(str(err))


def usage_error(message: str) -> NoReturn:
    """End a script as ``argparse``'s ``parser.error`` does, for a problem found after parsing (a model file that
    does not load, a folder that cannot be used): ``PROG: error: MESSAGE`` on stderr, exit status 2."""
    print(f"{Path(sys.argv[0]).name}: error: {' '.join(str(message).split())}", file=sys.stderr)
    raise SystemExit(2) from None


def _claim(folder: Path, exclusive: bool) -> bool:
    """Create the folder's claim file; False if ``exclusive`` and another run holds it."""
    try:
        fd = os.open(folder / CLAIM_FILE, os.O_CREAT | os.O_WRONLY | (os.O_EXCL if exclusive else 0), file_mode())
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as fh:
        fh.write(f"{os.getpid()}\n")
    return True


def _lock(folder: Path) -> None:
    """Hold ``folder``'s lock until this process exits (again for a folder it holds already); ``ValueError``
    naming the owner if another process holds it."""
    key = folder.resolve()
    if key in _LOCKS or fcntl is None:
        return
    fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, file_mode())
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        owner = os.read(fd, 4096).decode(errors="replace").strip() or "another process"
        os.close(fd)
        raise ValueError(f"{folder} is in use by a run that is still going ({owner}; lock {folder / LOCK_FILE}): "
                         "wait for it to end or choose another --out") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}: {' '.join(sys.argv)}\n".encode())
    _LOCKS[key] = fd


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
