"""The ``student`` section: a distilled student's cost per agent-step beside NLDMPF's, in the same states."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, section


class ExpertBesideStudent:
    """NLDMPF (``expert``) as the policy of :func:`policies.rollout.run_episode`; in every state, before the expert
    acts on its local observations, the student acts on the flat observations of the same state, each timed."""

    name = "nldmpf"

    def __init__(self, expert: Any, student: Any, flat_env: Any) -> None:
        self.expert, self.student, self.flat_env = expert, student, flat_env
        self.slots = (student.env_kwargs.get("max_neighbours", 6), student.env_kwargs.get("max_obstacles", 2))
        self.expert_s: list[float] = []
        self.student_s: list[float] = []

    def reset(self, env: Any) -> None:
        self.env = env
        self.flat_env.reset(seed=0)
        self.expert.reset(env)
        self.student.reset(self.flat_env)  # binds the student to the agents and checks its layout

    def act(self, observations: dict[str, Any]) -> dict[str, Any]:
        flat = self.env.flat_observations(*self.slots)
        t0 = time.perf_counter()
        self.student.act(flat)
        t1 = time.perf_counter()
        actions = self.expert.act(observations)
        self.student_s.append(t1 - t0)
        self.expert_s.append(time.perf_counter() - t1)
        return actions


def time_student_and_nldmpf(student: Any, steps: int) -> dict[str, Any]:
    """NLDMPF flies the paper's obstacle run for ``steps`` control steps; at every step both NLDMPF's ``act`` (on
    the local observations) and the student's (on the flat observations of the same state) are timed."""
    import flockenv
    from policies import NLDMPF
    from policies.rollout import run_episode

    expert = NLDMPF.from_paper("obstacles")
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **expert.env_kwargs)
    pair = ExpertBesideStudent(expert, student, flockenv.parallel_env(scenario="obstacles", **student.env_kwargs))
    run_episode(env, pair, seed=0, progress=False)
    n = env.scenario.n_agents
    expert_ms = 1e3 * float(np.median(pair.expert_s)) / n
    student_ms = 1e3 * float(np.median(pair.student_s)) / n
    return {"steps": steps, "n_agents": n, "nldmpf_ms_per_agent_step": expert_ms,
            "student_ms_per_agent_step": student_ms, "ratio": expert_ms / student_ms}


@section("student")
def bench_student(args: argparse.Namespace) -> dict[str, Any]:
    """The shipped obstacle student (or ``--student PATH``) against NLDMPF (exact solver, N_SQP = 10), per agent-step,
    timed in the same states, the median of each."""
    from policies.student import load_student, pretrained

    student = load_student(args.student) if args.student else pretrained("obstacles")
    row = time_student_and_nldmpf(student, args.student_steps)
    table = format_table([row], [("n_agents", "N", "d"), ("steps", "steps", "d"),
                                 ("nldmpf_ms_per_agent_step", "NLDMPF ms/agent-step", ".3f"),
                                 ("student_ms_per_agent_step", "student ms/agent-step", ".4f"),
                                 ("ratio", "NLDMPF / student", ".0f")])
    return {"rows": [row], "table": table, "student": str(student.path)}
