"""``hjgym train-board MANIFEST``: the training-under-a-filter board (RL agents trained under each filter)."""

from __future__ import annotations

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("train-board", help="train the agents of a training-under-filter board, then summarise it",
                       description="Train every (environment, arm, seed) of a training manifest that is not finished "
                                   "(an interrupted board resumes), then write its results.json, README.md and "
                                   "training.png, and index the shipped agents. Hours on 2 cores for the shipped "
                                   "board (leaderboards/training_under_filter/manifest.json).")
    p.add_argument("manifest", help="a train-then-evaluate board: its name under leaderboards/ "
                                    "(training_under_filter) or its manifest (JSON)")
    p.add_argument("--root", default="leaderboards", help="the leaderboards folder (default ./leaderboards)")
    p.add_argument("--only", nargs="+", default=None, metavar="ENV", help="train only these environments")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="train only these seeds")
    p.add_argument("--summarize", action="store_true", help="train nothing: only summarise the finished runs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from hjgym._extras import MissingExtra
    from hjgym.boards.manifest import manifest_path
    from hjgym.boards.training import run_training_board
    from hjgym.cli._common import fail

    try:
        path = args.manifest if args.manifest.endswith(".json") else manifest_path(args.manifest, args.root)
        readme = run_training_board(path, only=args.only, seeds=args.seeds, summarize_only=args.summarize,
                                    progress=not args.quiet)
    except (MissingExtra, OSError, ValueError) as exc:
        return fail("train-board", exc)
    print(f"wrote {readme}")
    return 0
