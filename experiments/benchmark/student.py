"""The ``student`` section: a distilled student's cost per agent-step beside NLDMPF's, in the same states."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, section


def time_student_and_nldmpf(student: Any, steps: int) -> dict[str, Any]:
    """NLDMPF flies the paper's obstacle run for ``steps`` control steps; at every step both NLDMPF's ``act`` (on
    the local observations) and the student's (on the flat observations of the same state) are timed."""
    import flockenv
    from policies import NLDMPF

    expert = NLDMPF.from_paper("obstacles")
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **expert.env_kwargs)
    flat_env = flockenv.parallel_env(scenario="obstacles", **student.env_kwargs)
    observations, _ = env.reset(seed=0)
    flat_env.reset(seed=0)
    expert.reset(env)
    student.reset(flat_env)  # binds the student to the agents and checks its layout
    slots = (student.env_kwargs.get("max_neighbours", 6), student.env_kwargs.get("max_obstacles", 2))
    expert_s, student_s = [], []
    while env.agents:
        flat = env.flat_observations(*slots)
        t0 = time.perf_counter()
        student.act(flat)
        t1 = time.perf_counter()
        actions = expert.act(observations)
        t2 = time.perf_counter()
        student_s.append(t1 - t0)
        expert_s.append(t2 - t1)
        observations, *_ = env.step(actions)
    n = env.scenario.n_agents
    expert_ms = 1e3 * float(np.median(expert_s)) / n
    student_ms = 1e3 * float(np.median(student_s)) / n
    return {"steps": steps, "n_agents": n, "nldmpf_ms_per_agent_step": expert_ms,
            "student_ms_per_agent_step": student_ms, "ratio": expert_ms / student_ms}


@section("student")
def bench_student(args: argparse.Namespace) -> dict[str, Any]:
    """The shipped obstacle student (or ``--student PATH``) against NLDMPF (exact solver, N_SQP = 10), per agent-step,
    timed in the same states, the median of each."""
    from policies.learned import pretrained
    from policies.student import load_student

    student = load_student(args.student) if args.student else pretrained("obstacles")
    row = time_student_and_nldmpf(student, args.student_steps)
    table = format_table([row], [("n_agents", "N", "d"), ("steps", "steps", "d"),
                                 ("nldmpf_ms_per_agent_step", "NLDMPF ms/agent-step", ".3f"),
                                 ("student_ms_per_agent_step", "student ms/agent-step", ".4f"),
                                 ("ratio", "NLDMPF / student", ".0f")])
    return {"rows": [row], "table": table, "student": str(student.path)}
