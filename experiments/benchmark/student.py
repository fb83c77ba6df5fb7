"""The ``student`` section: a distilled student's cost per agent-step beside NLDMPF's, in the same states."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, section


class ExpertBesideStudent:
    """NLDMPF (``expert``) as the policy of :func:`policies.rollout.run_episode`; in every state, before the expert
    acts on its local observations, each of ``students`` (the same student played by different backends, by name)
    acts on the flat observations of the same state, each timed."""

    name = "nldmpf"

    def __init__(self, expert: Any, students: dict[str, Any], flat_env: Any) -> None:
        self.expert, self.students, self.flat_env = expert, students, flat_env
        first = next(iter(students.values()))
        self.slots = (first.env_kwargs.get("max_neighbours", 6), first.env_kwargs.get("max_obstacles", 2))
        self.expert_s: list[float] = []
        self.student_s: dict[str, list[float]] = {name: [] for name in students}
        self.max_difference = 0.0
        """The largest difference between the backends' actions (all states, agents and inputs)."""

    def reset(self, env: Any) -> None:
        self.env = env
        self.flat_env.reset(seed=0)
        self.expert.reset(env)
        for student in self.students.values():
            student.reset(self.flat_env)  # binds the student to the agents and checks its layout

    def act(self, observations: dict[str, Any]) -> dict[str, Any]:
        flat = self.env.flat_observations(*self.slots)
        actions = []
        for name, student in self.students.items():
            t0 = time.perf_counter()
            acted = student.act(flat)
            self.student_s[name].append(time.perf_counter() - t0)
            actions.append(np.array([acted[a] for a in flat]))
        self.max_difference = max(self.max_difference, *(float(np.abs(a - actions[0]).max()) for a in actions))
        t1 = time.perf_counter()
        actions = self.expert.act(observations)
        self.expert_s.append(time.perf_counter() - t1)
        return actions


def time_student_and_nldmpf(students: dict[str, Any], steps: int) -> dict[str, Any]:
    """NLDMPF flies the paper's obstacle run for ``steps`` control steps; at every step both NLDMPF's ``act`` (on
    the local observations) and each student backend's (on the flat observations of the same state) are timed."""
    import flockenv
    from policies import NLDMPF
    from policies.rollout import run_episode

    expert = NLDMPF.from_paper("obstacles")
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **expert.env_kwargs)
    first = next(iter(students.values()))
    pair = ExpertBesideStudent(expert, students, flockenv.parallel_env(scenario="obstacles", **first.env_kwargs))
    run_episode(env, pair, seed=0, progress=False)
    n = env.scenario.n_agents
    expert_ms = 1e3 * float(np.median(pair.expert_s)) / n
    rows = []
    for name, times in pair.student_s.items():
        student_ms = 1e3 * float(np.median(times)) / n
        rows.append({"backend": name, "steps": steps, "n_agents": n, "nldmpf_ms_per_agent_step": expert_ms,
                     "student_ms_per_agent_step": student_ms, "ratio": expert_ms / student_ms,
                     "max_action_difference": pair.max_difference})
    return {"rows": rows}


@section("student")
def bench_student(args: argparse.Namespace) -> dict[str, Any]:
    """The shipped obstacle student (or ``--student PATH``) against NLDMPF (exact solver, N_SQP = 10), per agent-step,
    timed in the same states, the median of each; the student played by torch (SB3's policy, where installed) and
    by numpy (:class:`policies.student.NumpyActor`) side by side."""
    from policies.student import _has_torch, load_student, pretrained

    backends = ("torch", "numpy") if _has_torch() else ("numpy",)
    students = {b: load_student(args.student, backend=b) if args.student else pretrained("obstacles", backend=b)
                for b in backends}
    rows = time_student_and_nldmpf(students, args.student_steps)["rows"]
    table = format_table(rows, [("backend", "student", "s"), ("n_agents", "N", "d"), ("steps", "steps", "d"),
                                ("nldmpf_ms_per_agent_step", "NLDMPF ms/agent-step", ".3f"),
                                ("student_ms_per_agent_step", "student ms/agent-step", ".4f"),
                                ("ratio", "NLDMPF / student", ".0f")])
    if len(rows) == 2:
        speed = rows[1]["student_ms_per_agent_step"] / rows[0]["student_ms_per_agent_step"]
        table += f"\nnumpy / torch time: {speed:.2f} (largest action difference {rows[0]['max_action_difference']:.1e})"
    return {"rows": rows, "table": table, "student": str(next(iter(students.values())).path)}
