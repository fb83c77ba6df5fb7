"""Policies by name, and the env each one reads: the one place that knows both.

A policy spec is a name of :data:`POLICY_NAMES` (the paper's controllers, the shipped student, the zero and random
baselines) or the path of a saved model (a stable-baselines3 ``.zip``, a student ``.npz``), optionally as
``NAME=SPEC`` to give its results a name of its own (two checkpoints of one run side by side). ``shielded:SPEC``
is the policy of SPEC inside the safety shield (:class:`policies.shield.SafetyShield`, docs/safety.md), named
``shielded:<its name>``::

    >>> from policies.registry import make_env, make_policy
    >>> policy = make_policy("olfati-saber")
    >>> env = make_env(policy, "obstacles", initial_states="paper", duration=20.0)

:func:`make_env` builds the :class:`~flockenv.env.FlockingEnv` a policy expects (its ``obs_mode``, its ``dt`` and
its ``env_kwargs``, e.g. a student's observation layout), with any other env argument on top. The experiment
scripts (``compare``, ``robustness``, ``distill``, the benchmarks) build their policies and envs here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import flockenv
from policies.base import FlockingPolicy
from policies.network import Network

NLDMPF_NAMES = {"nldmpf": "exact", "nldmpf-original": "original"}
"""The NLDMPF spec of each solver mode (:data:`policies.nldmpf.SOLVERS`): this project's exact SQP, or the
original's quasi-Newton SQP emulated."""
ALIASES = {"olfati_saber": "olfati-saber", "os": "olfati-saber"}
POLICY_NAMES = (*NLDMPF_NAMES, "olfati-saber", "distilled", "zero", "random")
"""The policies known by name: NLDMPF (both solver modes), Olfati-Saber, ``distilled`` (the shipped student of
the scenario, :func:`policies.student.pretrained`) and the baselines ``zero`` (zero input) and ``random`` (inputs
uniform in the box, seeded by ``make_policy``'s ``seed``; :mod:`policies.learned`)."""
SHIELD_PREFIX = "shielded:"
"""``shielded:SPEC``: the policy of SPEC inside the safety shield (:class:`policies.shield.SafetyShield`)."""


def shielded_spec(spec: str) -> str:
    """``spec`` inside the shield: ``SPEC`` -> ``shielded:SPEC``, ``NAME=SPEC`` -> ``shielded:NAME=shielded:SPEC``
    (the rows keep the user's name, marked); a shielded spec is returned as it is."""
    name, rest = split_spec(spec)
    if rest.startswith(SHIELD_PREFIX):
        return spec
    return f"{SHIELD_PREFIX}{name}={SHIELD_PREFIX}{rest}" if name is not None else f"{SHIELD_PREFIX}{rest}"


def split_spec(spec: str) -> tuple[str | None, str]:
    """``NAME=SPEC`` -> (NAME, SPEC); a plain SPEC -> (None, SPEC). A NAME holds no "/" (so a path with "=" in it
    stays a path)."""
    name, sep, rest = spec.partition("=")
    if sep and name and "/" not in name:
        return name, rest
    return None, spec


def check_spec(spec: str) -> None:
    """``ValueError`` for a spec :func:`make_policy` would not know (cheap: check every spec before a run starts)."""
    spec = split_spec(spec)[1]
    if spec.startswith(SHIELD_PREFIX):
        spec = spec[len(SHIELD_PREFIX):]
        if not spec:
            raise ValueError("shielded: needs the spec of the policy to shield, e.g. shielded:distilled")
        if spec.startswith(SHIELD_PREFIX):
            raise ValueError(f"'{SHIELD_PREFIX}{spec}': a policy is shielded once")
    if spec in POLICY_NAMES or spec in ALIASES:
        return
    if spec.endswith((".npz", ".json")):
        if not (Path(spec).with_suffix(".npz").exists() and Path(spec).with_suffix(".json").exists()):
            raise ValueError(f"a student is STEM.npz with STEM.json beside it; {spec!r} is not one")
    elif spec.endswith(".zip") and not Path(spec).is_file():
        raise ValueError(f"no saved model at {spec!r} (an SB3 .zip)")
    elif not Path(spec).exists():
        raise ValueError(f"unknown policy {spec!r}: use one of {POLICY_NAMES} or the path of a saved model "
                         f"(an SB3 .zip or a student .npz), optionally as {SHIELD_PREFIX}SPEC")


def make_policy(spec: str, scenario: str = "obstacles", nldmpf: dict[str, Any] | None = None,
                network: Network | None = None, seed: int = 0) -> FlockingPolicy:
    """The policy of ``spec`` (see the module docstring) with the original run's settings for ``scenario``.

    :param nldmpf: the exact NLDMPF's backend options (``qp_solver``, ``workers``:
        :func:`policies.nldmpf.backend_for`); the original solver's row always runs on Clarabel.
    :param network: the communication network of NLDMPF and Olfati-Saber (default ideal), ``seed`` its randomness
        (and the ``random`` baseline's inputs').
    """
    name, spec = split_spec(spec)
    if spec.startswith(SHIELD_PREFIX):
        check_spec(spec)
        from policies.shield import SafetyShield

        inner = spec[len(SHIELD_PREFIX):]
        policy = SafetyShield(_make(ALIASES.get(inner, inner), scenario, nldmpf, network, seed))
    else:
        spec = ALIASES.get(spec, spec)
        policy = _make(spec, scenario, nldmpf, network, seed)
    if name is not None:
        policy.name = name
    return policy


def _make(spec: str, scenario: str, nldmpf: dict[str, Any] | None, network: Network | None,
          seed: int) -> FlockingPolicy:
    if spec in NLDMPF_NAMES:
        from policies.nldmpf import NLDMPF, backend_for

        solver = NLDMPF_NAMES[spec]
        policy = NLDMPF.from_paper(scenario, network=network, seed=seed, solver=solver, **backend_for(solver, nldmpf))
        policy.name = spec
        return policy
    if spec == "olfati-saber":
        from policies.olfati_saber import OlfatiSaber

        return OlfatiSaber.from_paper(network=network, seed=seed)
    check_spec(spec)
    if spec in ("zero", "random"):
        from policies.learned import RandomPolicy, ZeroPolicy

        return ZeroPolicy() if spec == "zero" else RandomPolicy(seed)
    if spec == "distilled":
        from policies.student import pretrained

        return pretrained(scenario)
    if spec.endswith((".npz", ".json")):
        from policies.student import load_student

        return load_student(spec)
    from policies.learned import SB3Policy

    return SB3Policy.load(spec)


def make_env(policy: FlockingPolicy, scenario: str = "obstacles", **overrides: Any) -> flockenv.FlockingEnv:
    """The :class:`~flockenv.env.FlockingEnv` that ``policy`` reads: its ``obs_mode``, its ``dt`` (when it has one)
    and its ``env_kwargs``; ``overrides`` (any other env argument: ``initial_states``, ``duration``,
    ``transient_skip``, ``min_separation``, ...) on top."""
    options = dict(getattr(policy, "env_kwargs", {}))
    if policy.dt is not None:
        options["dt"] = policy.dt
    options.update(overrides)
    return flockenv.parallel_env(scenario=scenario, obs_mode=policy.obs_mode, **options)
