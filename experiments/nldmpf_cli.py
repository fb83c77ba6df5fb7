"""The scripts' policy options: NLDMPF's backend (``--qp-solver``, ``--nldmpf-workers``) and the policy specs of
``--policies``; the rollout itself is :func:`policies.rollout.run_episode`."""

from __future__ import annotations

from typing import Any


def add_nldmpf_arguments(parser: Any) -> None:
    """``--qp-solver`` and ``--nldmpf-workers`` of every script that runs NLDMPF (``NLDMPFConfig.qp_solver``,
    ``.workers``); :func:`nldmpf_options` reads them."""
    from policies.sqp import QP_SOLVERS

    parser.add_argument("--qp-solver", default="clarabel", choices=QP_SOLVERS,
                        help="how NLDMPF solves its QPs: clarabel (default; each agent's QP as written in cvxpy, by "
                             "Clarabel) or batched (every agent's QP condensed and solved in one compiled call, 6-10x "
                             "faster end to end); the original solver's rows always use clarabel")
    parser.add_argument("--nldmpf-workers", type=int, default=1, metavar="N",
                        help="threads of the batched backend's compiled kernels (default 1; the same results with any "
                             "N; worth it for hundreds of robots, not in a sweep that already uses every core)")


def nldmpf_options(args: Any) -> dict[str, Any]:
    """The NLDMPF backend options (``policies.nldmpf.BACKEND_OPTIONS``) the command line chose, the defaults left out
    (so that the settings of runs and sweeps from before these options existed stay the same); checked."""
    from policies.nldmpf import backend_for

    options = {"qp_solver": args.qp_solver, "workers": args.nldmpf_workers}
    options = {k: v for k, v in options.items() if v != {"qp_solver": "clarabel", "workers": 1}[k]}
    return backend_for("exact", options)


def check_nldmpf_arguments(parser: Any, args: Any) -> None:
    """``parser.error`` naming the problem if ``--qp-solver`` and ``--nldmpf-workers`` do not go together."""
    if args.nldmpf_workers < 1:
        parser.error(f"--nldmpf-workers must be >= 1, got {args.nldmpf_workers}")
    try:
        nldmpf_options(args)
    except ValueError as err:
        parser.error(str(err).replace("workers=", "--nldmpf-workers ").replace("qp_solver=", "--qp-solver "))


def check_policy_specs(parser: Any, specs: list[str], option: str | None = None) -> None:
    """``parser.error`` naming the first spec of ``specs`` that :func:`policies.registry.check_spec` refuses (its
    message, after ``OPTION: `` when ``option`` is given)."""
    from policies.registry import check_spec

    for spec in specs:
        try:
            check_spec(spec)
        except ValueError as err:
            parser.error(f"{option}: {err}" if option else str(err))
