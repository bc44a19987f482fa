"""``hjgym solve NAME``: compute (or load) and cache a named grid value function, optionally its
sampled-data safe level and a figure of a slice."""

from __future__ import annotations

import sys
import time

from hjgym.cli._common import grid_shape

__all__ = ["add_parser", "run"]


def add_parser(sub) -> None:
    from hjgym.problems import problem_names

    p = sub.add_parser("solve", help="compute (or load) and cache a named value function")
    p.add_argument("problem", choices=problem_names("grid"), help="a grid problem of hjgym.problems")
    p.add_argument("--grid", type=grid_shape, default=None, help="grid shape, e.g. 101,281,181")
    p.add_argument("--accuracy", choices=["low", "medium", "high", "very_high"], default=None,
                   help="the solver's scheme preset (default: the problem's own)")
    p.add_argument("--plot", metavar="FILE", default=None, help="save a figure of a BRT slice")
    p.add_argument("--recompute", action="store_true", help="ignore the cache")
    p.add_argument("--cache-dir", default=None, help="cache folder (default: $HJGYM_CACHE_DIR or the user cache)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--step", type=float, default=0.05, metavar="SECONDS",
                   help="also find (or load) the safe level of the sampled-data filters at this control step "
                        "(hjgym.filters.level: a safety or a reach-avoid level; default 0.05 s, the environments' "
                        "dt; 0: skip)")
    p.set_defaults(func=run)


def run(args) -> int:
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
    what = {"safety": "the unsafe BRT", "liveness": "the target reachable",
            "reach_avoid": "the target reachable unharmed"}[problem.mode]
    print(f"volume fraction of {{V <= 0}} ({what}{', at t = 0' if not vf.is_time_invariant else ''}): "
          f"{vf.brt_fraction():.4f}")
    from hjgym.filters.level import supports_level

    if args.step > 0 and not supports_level(vf, problem.mode):
        print(f"no safe level for a {problem.mode} problem with a time-varying value function (hjgym.filters.level "
              "checks time-invariant safety ones and reach-avoid ones): give the filters a margin epsilon")
    elif args.step > 0:
        from hjgym.filters.level import cached_safe_level

        started = time.perf_counter()
        found = cached_safe_level(problem.dynamics, vf.with_options(out_of_domain="clamp"), problem.target, args.step,
                                  args.cache_dir or cache_dir(),
                                  obstacle=problem.obstacle if problem.mode == "reach_avoid" else None)
        print(f"{found.summary()} [{time.perf_counter() - started:.1f} s]")
    print(f"cache folder: {args.cache_dir or cache_dir()}")
    if args.plot:
        _plot_slice(vf, problem, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _plot_slice(vf, problem, path) -> None:
    from hjgym.boards.figures import plot_value_slice

    fixed = {i: 0.0 for i in range(2, vf.grid.ndim)}
    if problem.name in ("blimp", "blimp_walls"):
        fixed = {2: 3.0, 3: 0.0}
    plot_value_slice(vf, problem.target, problem.dynamics, path, fixed, title=f"{problem.name} ({problem.mode})")


