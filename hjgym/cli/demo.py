"""``hjgym demo``: every filter on the Dubins car in clutter, a table and figures."""

from __future__ import annotations

from hjgym.cli._common import fail, grid_shape

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="every filter on the Dubins car in clutter: metric table and figures",
                       description="The paper's Turtlebot comparison in simulation: the shooting MPC through every "
                                   "filter, on the value function of the paper's grid (solved once and cached, with "
                                   "a progress bar). Prints the metric table and writes figures to --out.")
    p.add_argument("--quick", action="store_true", help="a 41 x 101 x 61 grid and 2 episodes per filter (for CI)")
    p.add_argument("--grid", type=lambda t: grid_shape(t, 3), default=None,
                   help="the value function's grid (default 101,281,181)")
    p.add_argument("--episodes", type=int, default=None, help="episodes per filter (default 5; --quick 2)")
    p.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i")
    p.add_argument("--out", default="hjgym-demo", help="folder for the figures and rows (default ./hjgym-demo)")
    p.add_argument("--resume", action="store_true", help="reuse the rows already in --out")
    p.add_argument("--no-figures", action="store_true", help="write no figures (no matplotlib needed)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (1: in this process)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    from hjgym._extras import MissingExtra
    from hjgym.boards.demo import run_demo

    try:
        run_demo(args.out, quick=args.quick, grid=args.grid, episodes=args.episodes, seed=args.seed,
                 workers=args.workers, resume=args.resume, figures=not args.no_figures, progress=not args.quiet)
    except MissingExtra as exc:
        return fail("demo", exc)
    return 0
