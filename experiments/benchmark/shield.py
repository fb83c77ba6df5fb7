"""The ``shield`` section: the safety shield's cost per agent-step beside NLDMPF's, in the same states."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from experiments.benchmark.common import format_table, section


class ExpertBesideShield:
    """NLDMPF (``expert``) as the policy of :func:`policies.rollout.run_episode`; in every state the expert acts on its
    local observations, then the shield's filter (:func:`policies.shield.filter_inputs`) runs on the same
    observations with the expert's inputs as the proposal, each timed. The expert's inputs are applied unfiltered, so
    that both see the states of the paper's NLDMPF run."""

    name = "nldmpf"

    def __init__(self, expert: Any, config: Any) -> None:
        self.expert, self.config = expert, config
        self.expert_s: list[float] = []
        self.shield_s: list[float] = []
        self.active = 0

    def reset(self, env: Any) -> None:
        from policies.shield import ShieldModel

        self.env = env
        self.plant = ShieldModel.of(env.settings)
        self.expert.reset(env)

    def act_batch(self, observations: dict[str, np.ndarray], agents: list[str]) -> np.ndarray:
        from policies.shield import filter_inputs

        t0 = time.perf_counter()
        u = self.expert.act_batch(observations, agents)
        t1 = time.perf_counter()
        result = filter_inputs(observations["state"], observations["neighbour_states"],
                               observations["neighbour_mask"], observations["beta_points"],
                               observations["beta_mask"], u, self.plant, self.config)
        self.shield_s.append(time.perf_counter() - t1)
        self.expert_s.append(t1 - t0)
        self.active += int(result.active.sum())
        return u


def time_shield_and_nldmpf(steps: int, qp_solver: str) -> dict[str, Any]:
    """NLDMPF (exact solver, N_SQP = 10, QPs by ``qp_solver``) flies the paper's obstacle run for ``steps`` control
    steps; at every step NLDMPF's ``act_batch`` and the shield's filter on the same local observations are timed."""
    import flockenv
    from policies import NLDMPF
    from policies.rollout import run_episode
    from policies.shield import ShieldConfig

    expert = NLDMPF.from_paper("obstacles", qp_solver=qp_solver)
    env = flockenv.parallel_env(scenario="obstacles", obs_mode="local", initial_states="paper", max_steps=steps,
                                **expert.env_kwargs)
    pair = ExpertBesideShield(expert, ShieldConfig())
    run_episode(env, pair, seed=0, progress=False)
    n = env.scenario.n_agents
    expert_ms = 1e3 * float(np.median(pair.expert_s)) / n
    shield_ms = 1e3 * float(np.median(pair.shield_s)) / n
    return {"qp_solver": qp_solver, "steps": steps, "n_agents": n, "nldmpf_ms_per_agent_step": expert_ms,
            "shield_ms_per_agent_step": shield_ms, "shield_over_nldmpf": shield_ms / expert_ms,
            "shield_mean_ms_per_agent_step": 1e3 * float(np.mean(pair.shield_s)) / n,
            "nldmpf_mean_ms_per_agent_step": 1e3 * float(np.mean(pair.expert_s)) / n,
            "shield_active_agent_steps": pair.active}


@section("shield")
def bench_shield(args: argparse.Namespace) -> dict[str, Any]:
    """The shield's filter against NLDMPF (exact solver, N_SQP = 10, each ``--qp-solver``) per agent-step, timed
    side by side in the same states of the paper's run (``--shield-steps`` control steps), the median of each."""
    rows = [time_shield_and_nldmpf(args.shield_steps, qp_solver) for qp_solver in dict.fromkeys(args.qp_solver)]
    table = format_table(rows, [("qp_solver", "NLDMPF QPs", "s"), ("n_agents", "N", "d"), ("steps", "steps", "d"),
                                ("nldmpf_ms_per_agent_step", "NLDMPF ms/agent-step", ".3f"),
                                ("shield_ms_per_agent_step", "shield ms/agent-step", ".4f"),
                                ("shield_over_nldmpf", "shield / NLDMPF", ".4f")])
    return {"rows": rows, "table": table}
