"""``hjgym verify-rocket VF.npz``: the rocket value function's verification report (and shipping it)."""

from __future__ import annotations

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("verify-rocket", help="verify a trained rocket value function and write its report",
                       description="Scenario verification of a rocket value function saved by hjgym train-value "
                                   "rocket, at several violation rates, with the error analysis of its learned set and "
                                   "the paper's (y, z) slice; writes README.md and verification.json into --out-dir "
                                   "and, with --ship, the weights the package ships "
                                   "(hjgym/problems/weights/rocket.npz). For the shipped network, `hjgym leaderboard "
                                   "rocket_verification` runs the same from its manifest.")
    p.add_argument("value_function", help="a rocket value function saved by hjgym train-value (.npz)")
    p.add_argument("--samples", type=int, default=None, help="scenario states N (default: the report's 50,000)")
    p.add_argument("--command", required=True, help="the training command, for the record")
    p.add_argument("--machine", required=True, help="the training machine, for the record")
    p.add_argument("--previous", default=None, help="the previous verification.json, for a comparison")
    p.add_argument("--conditional-rounds", type=int, default=None,
                   help="rounds of the conditional certificate, each 36,825 in-set rollouts (default: the report's 3)")
    p.add_argument("--out-dir", default="leaderboards/rocket_verification",
                   help="where the report (README.md) and its record (verification.json) go")
    p.add_argument("--ship", action="store_true", help="also write hjgym/problems/weights/rocket.npz")
    p.add_argument("--record", default=None,
                   help="a verification.json this command wrote for the same file: reuse its scenarios' results "
                        "instead of rolling out again (to ship a report already looked at)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hjgym.boards.rocket import verify_and_report
    from hjgym.cli._common import fail

    try:
        given = {"samples": args.samples, "conditional_rounds": args.conditional_rounds}  # None: the report's
        verify_and_report(args.value_function, command=args.command, machine=args.machine, previous=args.previous,
                          out_dir=args.out_dir, ship=args.ship, record=args.record,
                          **{k: v for k, v in given.items() if v is not None})
    except (OSError, ValueError, KeyError) as exc:
        return fail("verify-rocket", exc)
    return 0
