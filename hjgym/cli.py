"""The ``hjgym`` command line."""

from __future__ import annotations

import argparse
import sys
import time

_DESCRIPTION = ("hjgym: Hamilton-Jacobi reachability safety and liveness filters for Gymnasium environments. "
                "Each command's --help gives its options.")


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default, where it has one the help does not already state."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if (default not in (None, False, argparse.SUPPRESS) and not isinstance(action, argparse._HelpAction)
                and "default" not in text and action.option_strings):
            text += " (default: %(default)s)"
        return text


def _grid_shape(text: str) -> tuple[int, ...]:
    try:
        shape = tuple(int(s) for s in text.lower().replace("x", ",").split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid must be integers like 101,281,181; got {text!r}") from None
    if not shape or any(s < 3 for s in shape):
        raise argparse.ArgumentTypeError(f"grid needs >= 3 nodes per dimension; got {text!r}")
    return shape


def _cmd_solve(args) -> int:
    from hjgym._extras import MissingExtra, require
    from hjgym.problems import cache_dir, cache_path, get_problem, load_or_solve

    if args.plot:
        try:
            require("plot", "hjgym solve --plot")
        except MissingExtra as exc:
            print(f"hjgym solve: {exc}", file=sys.stderr)
            return 2
    problem = get_problem(args.problem)
    if args.grid is not None:
        try:
            problem = problem.with_grid(args.grid)
        except ValueError as exc:
            print(f"hjgym solve: {exc}", file=sys.stderr)
            return 2
    if args.accuracy is not None:
        problem = problem.with_accuracy(args.accuracy)
    print(f"{problem.name}: {type(problem.dynamics).__name__}, grid {'x'.join(map(str, problem.grid.shape))} "
          f"({problem.grid.size:,} nodes), {problem.settings.scheme} + {problem.settings.integrator}, "
          f"{problem.mode}, horizon up to {problem.horizon} s")
    started = time.perf_counter()
    path = cache_path(problem, args.cache_dir)
    vf, loaded = load_or_solve(problem, recompute=args.recompute, directory=args.cache_dir, progress=not args.quiet)
    elapsed = time.perf_counter() - started
    print(f"{'loaded from' if loaded else 'solved and cached in'} {path}")
    stats = vf.metadata.get("stats", {})
    solved = stats.get("wall_time_s")
    conv = stats.get("converged_at")
    print(f"value function ready in {elapsed:.2f} s"
          + (f" (solve {solved:.2f} s, {stats.get('steps')} steps)" if solved is not None else ""))
    if conv is not None:
        print(f"converged at t = T - {conv:.2f} s (max |dV| {stats.get('last_change'):.2e} per window)")
    elif problem.convergence is not None:
        print(f"not converged by {problem.horizon} s (last max |dV| {stats.get('last_change')})")
    print(f"BRT volume fraction {{V <= 0}}: {vf.brt_fraction():.4f}")
    if args.step > 0:
        from hjgym.filters.level import cached_safe_level

        started = time.perf_counter()
        found = cached_safe_level(problem.dynamics, vf.with_options(out_of_domain="clamp"), problem.target, args.step,
                                  args.cache_dir or cache_dir())
        print(f"{found.summary()} [{time.perf_counter() - started:.1f} s]")
    print(f"cache folder: {args.cache_dir or cache_dir()}")
    if args.plot:
        _plot_slice(vf, problem, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _plot_slice(vf, problem, path) -> None:
    from hjgym.metrics.figures import plot_value_slice

    fixed = {i: 0.0 for i in range(2, vf.grid.ndim)}
    if problem.name in ("blimp", "blimp_walls"):
        fixed = {2: 3.0, 3: 0.0}
    plot_value_slice(vf, problem.target, problem.dynamics, path, fixed, title=f"{problem.name} ({problem.mode})")


def build_parser() -> argparse.ArgumentParser:
    from hjgym.problems import PROBLEMS

    parser = argparse.ArgumentParser(prog="hjgym", description=_DESCRIPTION, formatter_class=HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("solve", help="compute (or load) and cache a named value function")
    p.add_argument("problem", choices=sorted(PROBLEMS), help="a named problem of hjgym.problems")
    p.add_argument("--grid", type=_grid_shape, default=None, help="grid shape, e.g. 101,281,181")
    p.add_argument("--accuracy", choices=["low", "medium", "high", "very_high"], default=None,
                   help="the solver's scheme preset (default: the problem's own)")
    p.add_argument("--plot", metavar="FILE", default=None, help="save a figure of a BRT slice")
    p.add_argument("--recompute", action="store_true", help="ignore the cache")
    p.add_argument("--cache-dir", default=None, help="cache folder (default: $HJGYM_CACHE_DIR or the user cache)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--step", type=float, default=0.05, metavar="SECONDS",
                   help="also find (or load) the safe level of the sampled-data filters at this control step "
                        "(hjgym.filters.level; default 0.05 s, the environments' dt; 0: skip)")
    p.set_defaults(func=_cmd_solve)

    from hjgym.baselines.cli_train import add_train_parser  # argparse only: torch and SB3 load on use

    add_train_parser(sub)

    from hjgym.metrics.cli import add_metrics_parsers  # evaluate, leaderboard, demo (argparse only)

    add_metrics_parsers(sub)
    _add_train_value_parser(sub)
    for command in sub.choices.values():
        command.formatter_class = HelpFormatter
    return parser


def _cmd_train_value(args) -> int:
    from hjgym.reach.neural.command import run  # jax loads here, not for --help

    return run(args)


def _add_train_value_parser(sub) -> None:
    """``hjgym train-value NAME``: DeepReach training, resumable (hjgym.reach.neural.command)."""
    p = sub.add_parser("train-value", help="train a neural (DeepReach) value function; run again to resume")
    p.add_argument("problem", choices=["rocket", "dubins_disk"], help="a named problem of hjgym.reach.neural")
    for flag, kind, text in [("--width", int, "units per sine layer"), ("--depth", int, "sine layers"),
                             ("--batch", int, "states per step"), ("--steps", int, "total steps"),
                             ("--pretrain-steps", int, "steps on the boundary condition alone, first"),
                             ("--curriculum-steps", int, "steps over which the time horizon grows"),
                             ("--lr", float, "Adam learning rate"),
                             ("--lr-half-life", int, "halve the learning rate every this many steps"),
                             ("--seed", int, "the run's random seed"),
                             ("--chunk", int, "batch chunk (speed only)"),
                             ("--streams", int, "chunks computed side by side per device (speed only)"),
                             ("--devices", int, "local devices each batch is split across (speed only; "
                                                "default all, on a CPU at most one per 2048 states)"),
                             ("--cpu-devices", int, "CPU devices to create (default: one per core)"),
                             ("--time-limit", float, "stop after this many seconds with a checkpoint"),
                             ("--verify", int, "then verify with this many scenario samples")]:
        p.add_argument(flag, type=kind, default=None, help=text)
    p.add_argument("--backward-precision", choices=["float32", "bfloat16", "auto"], default=None,
                   help="operands of the backward pass's width x width matmuls (bfloat16: faster on AMX CPUs "
                        "and tensor-core GPUs; auto: bfloat16 there, else float32; part of the run's "
                        "fingerprint). Default: the rocket preset's (bfloat16, the shipped run), auto otherwise")
    p.add_argument("--epsilon", type=float, default=1e-3, help="verification violation rate")
    p.add_argument("--beta", type=float, default=1e-10, help="verification confidence 1 - beta")
    p.add_argument("--checkpoint-dir", default=None, help="default: <cache>/neural")
    p.add_argument("--no-resume", action="store_true", help="start over even if a checkpoint exists")
    p.add_argument("--out", default=None, help="where to save the trained value function (.npz)")
    p.add_argument("--report", default=None, help="write the run's record (JSON) here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train_value)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
