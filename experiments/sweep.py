"""A sweep: the independent runs of an experiment, in this process or on Ray, each kept the moment it ends.

Every run is a :class:`Run`: a key (its file name) and the complete settings that produce it, the
keyword arguments of the sweep's function. :func:`run_sweep` calls the function once per run and
writes ``{"settings": ..., "result": ...}`` atomically to ``FOLDER/KEY.json`` as soon as that run
finishes, so an interrupted sweep keeps every finished run:

* ``resume=True`` reuses a run file only if its settings are identical to the run's, and refuses a
  file whose settings differ (naming the first difference) or that cannot be read (naming the file);
  without ``resume`` a folder that already holds run files is refused;
* ``workers=1`` (and no ``address``) runs in this process and never imports Ray; ``workers > 1``
  starts a local Ray with that many CPUs (``ray.init(address="local", num_cpus=workers)``: never a
  cluster named by ``RAY_ADDRESS``) and ``address`` joins an existing cluster (docs/sweeps.md: with
  Ray 2.60's token authentication its nodes and this driver need the head's token);
  :func:`check_address` checks the address first and fails in seconds with one line naming the cause;
  a run whose node dies is run again elsewhere (Ray's task retries); Ray is the optional ``ray`` extra;
* each run file also records where the run ran (``ran_on``: host name and process id; on Ray the node's
  id and IP), which no result and no summary depends on;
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
import logging
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from experiments.io import jsonable, usage_error, write_json

RUN_FILE_FORMAT = 1
"""Version of the run files' layout, stored in each (``ran_on``, added later, is read by nothing)."""
CONNECT_TIMEOUT_S = 5.0
"""How long :func:`check_address` waits for the head [s], for the TCP connection and for Ray's answer each."""
TASK_RETRIES = 3
"""How often Ray runs a run again whose node or worker process died (Ray's ``max_retries``, its default)."""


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

    def keep(run: Run, result: Any, ran_on: dict[str, Any]) -> None:
        write_json(folder / f"{run.key}.json", {"format": RUN_FILE_FORMAT, "settings": run.settings,
                                                "result": result, "ran_on": ran_on})
        results[run.key] = json.loads(json.dumps(jsonable(result)))  # as the file holds it, as a resumed run
        bar.update(1)

    try:
        if todo and (workers > 1 or address is not None):
            _run_on_ray(fn, todo, workers, address, keep)
        else:
            for run in todo:
                keep(run, *_call(fn, run.settings))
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
                        help="run on the Ray cluster whose head is at HOST:PORT (e.g. 10.0.0.5:6379); with Ray's token "
                             "authentication, export RAY_AUTH_MODE=token and the head's token first (docs/sweeps.md)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the sweep in --out: reuse the runs made with the same settings")
    parser.add_argument("--force", action="store_true", help="empty --out (an earlier run's folder) and start over")


def check_sweep_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``parser.error`` for bad sweep options (before any run starts); with ``--address``, :func:`check_address`
    (a cluster that cannot be used ends the script with one line ``PROG: error: --address: ...``, exit status 2)."""
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.resume and args.force:
        parser.error("--resume continues a sweep and --force starts it over: choose one")
    if args.address is not None:  # before the script claims its output folder
        try:
            check_address(args.address)
        except RayAddressError as err:
            usage_error(f"--address: {err}")


def _call(fn: Callable[..., Any], settings: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """``fn(**settings)`` and where it ran (:func:`ran_on`)."""
    return fn(**settings), ran_on()


def ran_on() -> dict[str, Any]:
    """Where this process runs: ``hostname`` and ``pid``; in a Ray process also ``node_id`` and ``node_ip``."""
    where: dict[str, Any] = {"hostname": socket.gethostname(), "pid": os.getpid()}
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        where["node_id"] = ray.get_runtime_context().get_node_id()
        where["node_ip"] = ray.util.get_node_ip_address()
    return where


def _run_on_ray(fn: Callable[..., Any], todo: Sequence[Run], workers: int, address: str | None,
                keep: Callable[[Run, Any, dict[str, Any]], None]) -> None:
    """The runs as Ray tasks of one CPU each (retried :data:`TASK_RETRIES` times if their node dies); ``keep``
    gets each result and where it ran as soon as it is there."""
    try:
        import ray
    except ImportError:
        raise SystemExit("--workers > 1 and --address run on Ray: pip install -e '.[ray]'") from None
    started = not ray.is_initialized()
    if started:
        if address is not None:
            connect_ray(address)
        else:  # "local": a new Ray of its own, whatever RAY_ADDRESS or a `ray start` on this machine says
            ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, max_retries=TASK_RETRIES)(_call)
        pending = {task.remote(fn, run.settings): run for run in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                keep(pending.pop(ref), *ray.get(ref))
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------- a Ray cluster's address


class RayAddressError(ConnectionError):
    """A Ray cluster this process cannot use: the message, one line, names the address and the likely cause."""


_CHECKED: dict[str, dict[str, str]] = {}
"""The addresses :func:`check_address` found usable in this process (address -> what it found)."""

_PROBE = r"""
import json, platform, sys, threading
import ray
from ray._common.usage.usage_lib import get_cluster_metadata
from ray._private.services import canonicalize_bootstrap_address
from ray._raylet import AuthenticationMode, GcsClient, get_authentication_mode

address, timeout_s = sys.argv[1], float(sys.argv[2])
out = {"token_mode": get_authentication_mode() == AuthenticationMode.TOKEN,
       "here": [ray.__version__, platform.python_version()]}
try:
    out["address"] = canonicalize_bootstrap_address(address)  # 'auto': RAY_ADDRESS or this machine's cluster
except Exception as err:
    out.update(error=type(err).__name__, message=str(err))
if "error" not in out:
    def ask():
        try:
            out["cluster"] = get_cluster_metadata(GcsClient(address=out["address"]))
        except Exception as err:
            out.update(error=type(err).__name__, message=str(err))
    thread = threading.Thread(target=ask, daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        out.update(error="timeout")
print(json.dumps(out, default=str), flush=True)
"""
"""Run by :func:`check_address` in a child process (Ray's C++ client logs its retries to stderr and can wait
40 s): resolve the address, open a GCS client (its token checked) and read the cluster's versions."""


def check_address(address: str, timeout_s: float = CONNECT_TIMEOUT_S, *, quiet: bool = False) -> dict[str, str]:
    """Check, without joining it, that the Ray cluster at ``address`` (its head's ``HOST:PORT``, ``auto``, or a Ray
    Client's ``ray://HOST:PORT``) accepts this process: the port answers within ``timeout_s``, Ray's GCS accepts this
    process's token and runs this Ray on this Python. Returns what it found (``address``, ``ray_version``,
    ``python_version``); ``RayAddressError`` naming the address and the likely cause (token, firewall, version)
    otherwise, in seconds. Says on stderr what it does unless ``quiet``; an address found usable is not checked
    again in this process."""
    if address in _CHECKED:
        return _CHECKED[address]
    if not quiet:
        print(f"checking the Ray cluster at {address} ...", file=sys.stderr, flush=True)
    client = address.startswith("ray://")
    if address != "auto":
        _check_port(address, *_host_port(address, 10001 if client else None), timeout_s)
    if client:  # a Ray Client server: Ray checks it when it connects
        found = {"address": address}
    else:
        found = _probe(address, timeout_s)
    if not quiet:
        versions = f" (Ray {found['ray_version']}, Python {found['python_version']})" if len(found) > 1 else ""
        print(f"the Ray cluster at {address} accepts this process{versions}", file=sys.stderr, flush=True)
    _CHECKED[address] = found
    return found


def connect_ray(address: str, log_to_driver: bool = False, logging_level: int = logging.WARNING) -> None:
    """``ray.init(address=address)`` after :func:`check_address`, saying on stderr what it does and what it joined
    (nodes, CPUs); ``RayAddressError`` (one line) if Ray cannot join it. ``log_to_driver``: the workers' output
    printed here too; ``logging_level``: of Ray's logger here (its INFO lines say what these lines do)."""
    import ray

    check_address(address)
    tqdm.write(f"joining the Ray cluster at {address} ...", file=sys.stderr)
    t0 = time.perf_counter()
    try:
        ray.init(address=address, log_to_driver=log_to_driver, logging_level=logging_level)
    except Exception as err:  # ConnectionError, RuntimeError, Ray's own errors: all end here
        raise RayAddressError(f"cannot join the Ray cluster at {address}: {_one_line(err)}") from None
    nodes = sum(1 for node in ray.nodes() if node.get("Alive"))
    tqdm.write(f"joined {address} in {time.perf_counter() - t0:.1f} s: {nodes} node(s), "
               f"{ray.cluster_resources().get('CPU', 0):g} CPU(s)", file=sys.stderr)


def _host_port(address: str, default_port: int | None) -> tuple[str, int]:
    """``(host, port)`` of ``[ray://]HOST:PORT`` (``[::1]:6379`` for IPv6); ``RayAddressError`` if it is none."""
    rest = address.removeprefix("ray://")
    host, colon, port = rest.rpartition(":")
    if not colon and default_port is not None:
        host, port = rest, str(default_port)
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayAddressError(f"{address!r} is not HOST:PORT (the head's address, e.g. 10.0.0.5:6379), 'auto' or "
                              "ray://HOST:PORT")
    return host, int(port)


def _check_port(address: str, host: str, port: int, timeout_s: float) -> None:
    """``RayAddressError`` unless a TCP connection to ``host:port`` opens within ``timeout_s``."""
    cannot = f"cannot reach the Ray cluster at {address}"
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except socket.gaierror:
        raise RayAddressError(f"{cannot}: the host name {host!r} does not resolve (a typo, or unknown to this "
                              "machine's DNS)") from None
    except ConnectionRefusedError:
        raise RayAddressError(f"{cannot}: nothing listens on port {port} there (no head started with `ray start "
                              f"--head --port {port}`, another port, or a firewall rejecting it)") from None
    except TimeoutError:
        raise RayAddressError(f"{cannot}: no answer within {timeout_s:g} s (a firewall dropping port {port}, "
                              "a wrong IP, or the machine is down)") from None
    except OSError as err:
        raise RayAddressError(f"{cannot}: {err.strerror or err} (a wrong IP, no route to it, or a "
                              "firewall)") from None


def _probe(address: str, timeout_s: float) -> dict[str, str]:
    """Run :data:`_PROBE` for ``address``; what it found, or ``RayAddressError`` naming the cause."""
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE, address, str(timeout_s)], capture_output=True,
                              text=True, timeout=timeout_s + 60.0)  # + the import of Ray on a busy machine
    except subprocess.TimeoutExpired:
        raise RayAddressError(f"cannot check the Ray cluster at {address}: the check took over {timeout_s + 60:g} s "
                              "(an overloaded machine?)") from None
    try:
        out = json.loads(done.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise RayAddressError(f"cannot check the Ray cluster at {address}: the check failed ({_one_line(last)}; "
                              "is Ray installed? pip install -e '.[ray]')") from None
    error, message = out.get("error"), _one_line(out.get("message", ""))
    if error is None:
        cluster = out.get("cluster") or {}
        found = {"address": out["address"], "ray_version": str(cluster.get("ray_version", "?")),
                 "python_version": str(cluster.get("python_version", "?"))}
        mismatch = _version_mismatch((found["ray_version"], found["python_version"]), tuple(out["here"]))
        if mismatch:
            raise RayAddressError(f"the Ray cluster at {address} {mismatch}")
        return found
    if error == "AuthenticationError":
        raise RayAddressError(f"the Ray cluster at {address} refused this process: {_token_problem(out['token_mode'])}")
    if "address" not in out:  # 'auto' found nothing
        raise RayAddressError("no running Ray cluster found for 'auto' (RAY_ADDRESS unset and no `ray start` on this "
                              "machine)")
    if error == "timeout":
        raise RayAddressError(f"{address} accepts connections but gave no answer as a Ray head within {timeout_s:g} s "
                              "(another service on that port, or another Ray version)")
    raise RayAddressError(f"{address} answers, but not as a Ray head ({message}): another service on that port "
                          "(the head's GCS port is 6379 by default), or another Ray version")


def _token_problem(token_mode: bool) -> str:
    """Why a cluster with token authentication refused this process, and what to do."""
    hand_over = ("the head's token (`ray get-auth-token` on the head prints it) in RAY_AUTH_TOKEN, in a file named by "
                 "RAY_AUTH_TOKEN_PATH or in ~/.ray/auth_token")
    if not token_mode:
        return (f"it has token authentication on and this process sends no token (RAY_AUTH_MODE="
                f"{os.environ.get('RAY_AUTH_MODE', 'unset')}); export RAY_AUTH_MODE=token and {hand_over}")
    source = ("RAY_AUTH_TOKEN" if os.environ.get("RAY_AUTH_TOKEN") else
              os.environ["RAY_AUTH_TOKEN_PATH"] if os.environ.get("RAY_AUTH_TOKEN_PATH") else "~/.ray/auth_token")
    return f"its token is not the one this process sends (from {source}); give it {hand_over}"


def _version_mismatch(cluster: tuple[str, str], here: tuple[str, str]) -> str | None:
    """What differs between a cluster's (Ray, Python) versions and this process's (Ray requires both equal, Python
    to the patch level), as the end of a sentence; None if nothing differs or the cluster's are unknown ('?')."""
    if "?" in cluster or tuple(cluster) == tuple(here):
        return None
    return (f"runs Ray {cluster[0]} on Python {cluster[1]}, this machine Ray {here[0]} on Python {here[1]}: "
            "every node and the driver need the same Ray and Python versions")


def _one_line(err: BaseException | str) -> str:
    """``err`` as one line: its first line, whitespace collapsed (an exception without a message: its type)."""
    text = str(err).strip().splitlines()
    return " ".join(text[0].split()) if text else "" if isinstance(err, str) else type(err).__name__
