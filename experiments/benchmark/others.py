"""MPE2 and VMAS, timed in this interpreter or in a worker process of another one (``--python``)."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from experiments.benchmark.common import timed_rate

_CACHE: dict[tuple, Any] = {}
_TORCH_DEFAULT_THREADS: dict[str, int] = {}


def other_versions() -> dict[str, Any]:
    """Versions of mpe2, vmas and torch importable here (an entry is None when the package is missing)."""
    out: dict[str, Any] = {"python": sys.executable, "numpy": np.__version__}
    for name in ("mpe2", "vmas", "torch"):
        try:
            module = __import__(name)
            out[name] = getattr(module, "__version__", "?")
        except ImportError:
            out[name] = None
    if out["torch"] is not None:
        import torch

        out["torch_default_threads"] = torch.get_num_threads()
    return out


def mpe2_simple_spread():
    """MPE2's newest simple_spread module (mpe2 1.1 ships ``simple_spread_v3``, 1.2 ``simple_spread_v4``)."""
    import importlib
    import pkgutil

    import mpe2

    versions = sorted((int(m.name.rsplit("_v", 1)[1]), m.name) for m in pkgutil.iter_modules(mpe2.__path__)
                      if m.name.startswith("simple_spread_v"))
    if not versions:
        raise ImportError(f"mpe2 {getattr(mpe2, '__version__', '?')} has no simple_spread module")
    return importlib.import_module(f"mpe2.{versions[-1][1]}")


def mpe2_rate(n_agents: int, min_time: float, seed: int = 0) -> float:
    """ParallelEnv steps/s of MPE2's simple_spread with N agents (default discrete actions, random)."""
    key = ("mpe2", n_agents)
    if key not in _CACHE:
        simple_spread = mpe2_simple_spread()
        env = simple_spread.parallel_env(N=n_agents, max_cycles=10**7)
        env.reset(seed=seed)
        for agent in env.possible_agents:
            env.action_space(agent).seed(seed)
        pool = [{a: env.action_space(a).sample() for a in env.agents} for _ in range(8)]
        _CACHE[key] = (env, pool)
    env, pool = _CACHE[key]
    return timed_rate(lambda k: env.step(pool[k % len(pool)]), min_time)


def vmas_rate(n_envs: int, n_agents: int, min_time: float, torch_threads: int, seed: int = 0) -> float:
    """Batched steps/s of VMAS's flocking scenario (N agents, B envs, CPU, continuous random actions)
    with ``torch_threads`` intra-op threads."""
    key = ("vmas", n_envs, n_agents)
    if key not in _CACHE:
        _CACHE.clear()  # one VMAS batch at a time: the large ones hold much memory
        import torch
        import vmas

        env = vmas.make_env("flocking", num_envs=n_envs, device="cpu", continuous_actions=True, n_agents=n_agents,
                            seed=seed)
        env.reset()
        pool = [[env.get_random_action(agent) for agent in env.agents] for _ in range(4)]
        _CACHE[key] = (env, pool, torch)
    env, pool, torch = _CACHE[key]
    _TORCH_DEFAULT_THREADS.setdefault("n", torch.get_num_threads())  # before any set_num_threads
    torch.set_num_threads(torch_threads or _TORCH_DEFAULT_THREADS["n"])
    with torch.no_grad():
        return timed_rate(lambda k: env.step(pool[k % len(pool)]), min_time)


OTHER_FNS: dict[str, Callable[..., Any]] = {"versions": other_versions, "mpe2": mpe2_rate, "vmas": vmas_rate}
_WORKER_TAG = "@@bench-worker "


def worker_loop() -> None:
    """Serve :data:`OTHER_FNS` over stdin/stdout, one JSON request and one tagged JSON answer per line."""
    for line in sys.stdin:
        request = json.loads(line)
        try:
            answer = {"ok": OTHER_FNS[request["fn"]](**request.get("kwargs", {}))}
        except Exception as err:  # report it to the parent; the worker keeps serving
            answer = {"error": f"{type(err).__name__}: {err}"}
        sys.stdout.write(_WORKER_TAG + json.dumps(answer) + "\n")
        sys.stdout.flush()


class OtherSimulators:
    """Calls :data:`OTHER_FNS` here, or in a persistent worker process running ``python`` (``--python``)."""

    def __init__(self, python: str | None = None) -> None:
        self.proc = None
        if python is not None and os.path.abspath(python) != os.path.abspath(sys.executable):
            import subprocess

            root = Path(__file__).resolve().parents[2]  # the repository
            env = {**os.environ, "PYGAME_HIDE_SUPPORT_PROMPT": "1",
                   "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
            self.proc = subprocess.Popen([python, "-u", "-m", "experiments.benchmark", "--worker"], cwd=root,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)

    def __call__(self, fn: str, **kwargs: Any) -> Any:
        if self.proc is None:
            return OTHER_FNS[fn](**kwargs)
        self.proc.stdin.write(json.dumps({"fn": fn, "kwargs": kwargs}) + "\n")
        self.proc.stdin.flush()
        for line in self.proc.stdout:
            if line.startswith(_WORKER_TAG):
                answer = json.loads(line[len(_WORKER_TAG):])
                if "error" in answer:
                    raise RuntimeError(f"benchmark worker: {answer['error']}")
                return answer["ok"]
        raise RuntimeError("benchmark worker exited")

    def close(self) -> None:
        if self.proc is not None:
            self.proc.stdin.close()
            self.proc.wait(timeout=60)
            self.proc = None
