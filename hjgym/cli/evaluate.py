"""``hjgym evaluate ENV``: episodes of a nominal controller through a filter, scored and tabled."""

from __future__ import annotations

import json

from hjgym.cli._common import executor_args, fail, grid_shape
from hjgym.cli._options import MergeOptions

__all__ = ["add_parser", "config_from_args", "run"]


def add_parser(sub) -> None:
    p = sub.add_parser("evaluate", help="score a nominal controller through a filter on an environment",
                       description="Run episodes of a nominal controller through a safety filter and print the "
                                   "metrics (hjgym.metrics, run by hjgym.harness). Controllers and filters are names "
                                   "or import paths 'package.module:attribute'.",
                       epilog="Your own controller: an import path to a class or function taking env= (called "
                              "with the environment and the --nominal-arg values), another class (called with "
                              "them), or a function of the observation. It is called with one observation and "
                              "returns one action inside the action space (outside it is an error, not clipped); "
                              "its reset(seed=...), if any, runs before every episode. Example: examples/"
                              "my_policy.py; PYTHONPATH=examples hjgym evaluate dubins --nominal my_policy:GoToGoal "
                              "--filter lr --episodes 3 --value-grid 41,101,61")
    p.add_argument("env", help="an environment id (hjgym/DubinsClutter-v0) or dubins, dubins_physics, blimp, rocket")
    p.add_argument("--nominal", default="mpc", help="mpc (the default nominal), zero, mppi, shooting, agent, ... or "
                                                    "pkg.mod:Policy")
    p.add_argument("--nominal-arg", action=MergeOptions, metavar="KEY=VALUE",
                   help="an argument of the nominal controller, KEY=VALUE or a JSON object (repeatable; agent: "
                        "path=FOLDER)")
    p.add_argument("--filter", default="none", help="none, least_restrictive (lr), smooth_least_restrictive (slr), "
                                                    "smooth_blending (sb), cbf, reach (pi*), or pkg.mod:make_filter")
    p.add_argument("--gamma", type=float, default=None, help="smooth blending's gamma")
    p.add_argument("--epsilon", type=float, default=None, help="the filter's margin epsilon (on top of its level)")
    p.add_argument("--gain", type=float, default=None, help="the CBF's class-K gain")
    p.add_argument("--order", type=int, default=None, help="the CBF's relative degree (1 or 2)")
    p.add_argument("--param", action=MergeOptions, metavar="KEY=VALUE",
                   help="another filter parameter, KEY=VALUE or a JSON object (repeatable): step (seconds, "
                        "default the env's step; step=null: the paper's continuous-time filter), level (a "
                        "number, default auto: the safe level)")
    p.add_argument("--episodes", type=int, default=None, help="episodes (default 10, or one per start state)")
    p.add_argument("--start-states", default=None, metavar="FILE", help="a JSON list of start states")
    p.add_argument("--seed", type=int, default=0, help="episode i resets with seed + i")
    p.add_argument("--env-arg", action=MergeOptions, metavar="KEY=VALUE",
                   help="a gym.make argument, KEY=VALUE or a JSON object (repeatable), e.g. "
                        "terminate_on_collision=false")
    p.add_argument("--value-grid", type=grid_shape, default=None, help="the value function's grid, e.g. 41,101,61")
    p.add_argument("--max-steps", type=int, default=None, help="cut every episode after this many steps")
    p.add_argument("--label", default=None, help="the entry's name in the table (default: from the filter)")
    p.add_argument("--out", default=None, metavar="FILE", help="keep the rows here and resume from them: JSON lines "
                                                              "(FILE.jsonl) or parquet (FILE.parquet)")
    p.add_argument("--format", choices=["jsonl", "parquet"], default=None,
                   help="the format of --out (default: by its suffix; parquet needs pyarrow, hjgym[parquet])")
    p.add_argument("--chunk-size", type=int, default=5, help="consecutive episodes per task")
    p.add_argument("--per-episode", action="store_true", help="print one line per episode")
    executor_args(p)
    p.set_defaults(func=run)


def config_from_args(args):
    """The `EvalConfig` that ``args`` (this command's parsed arguments) name; raises the spec's
    errors. `EvalConfig.command` writes the inverse: a command line that parses back to an equal
    config."""
    from hjgym.envs import resolve_env_id
    from hjgym.harness.rows import EvalConfig

    params = dict(args.param)
    for name in ("gamma", "epsilon", "gain", "order"):
        if getattr(args, name) is not None:
            params[name] = getattr(args, name)
    env_kwargs = dict(args.env_arg)
    if args.value_grid is not None:
        env_kwargs["value_grid"] = list(args.value_grid)
    starts = None
    if args.start_states:
        with open(args.start_states) as fh:
            starts = json.load(fh)
    return EvalConfig.make(resolve_env_id(args.env), args.nominal, args.filter,
                           filter_params=params, nominal_kwargs=dict(args.nominal_arg),
                           episodes=None if starts is not None and args.episodes is None else args.episodes,
                           start_states=starts, seed=args.seed, env_kwargs=env_kwargs,
                           max_steps=args.max_steps, label=args.label or "")


def run(args) -> int:
    from hjgym.boards.tables import summarize, text_table
    from hjgym.harness.rows import ResultStore
    from hjgym.harness.specs import SpecError
    from hjgym.harness.sweep import Blocked, sweep

    try:
        config = config_from_args(args)
        if args.format is not None and args.out is None:
            raise ValueError(f"--format {args.format} needs --out FILE (where the rows go)")
        store = None if args.out is None else ResultStore(args.out, format=args.format)
        result = sweep([config], store=store, workers=args.workers, backend=args.backend, address=args.address,
                       chunk_size=args.chunk_size, progress=not args.quiet)
    except (SpecError, Blocked, OSError, ValueError, ImportError) as exc:
        return fail("evaluate", exc)
    rows = result.rows
    if args.per_episode:
        for r in rows:
            m = r.metrics
            print(f"episode {r.episode} (seed {r.reset_seed}): {r.outcome}, {m.steps} steps, min l "
                  f"{m.min_distance:+.4f}, cost {m.total_cost:.4g}, violations {m.violations}")
    print(text_table([summarize(config.display_label, rows)], first="entry"))
    if args.out:
        print(f"rows in {args.out} ({result.computed} computed, {result.reused} reused)")
    return 0
