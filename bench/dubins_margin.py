"""Safe but not live: the Dubins car under the shooting MPC, by switching margin (issues 13 and 19).

At the paper's grid the default LR, SLR and SB gamma = 2 (sampled-data at the env's 0.05 s step, at
the safe level c) never collide but do not reach the goal under the paper's nominal, the shooting
MPC that ignores the obstacles; the paper's filters, at epsilon = 0.05, do. This bench runs the same
episodes (`hjgym.harness.sweep`, seeds 0..N-1, collisions do not end an episode, as in `hjgym demo`)
for each filter at epsilon 0 and at the paper's margin, sampled-data and continuous-time, so that
margin and discretisation are told apart. Columns: successes (goal reached with no step in
collision), violating episodes, the smallest l over all episodes, steps of the successful episodes,
interventions.

    python bench/dubins_margin.py                        # the paper grid, 20 episodes per row
    python bench/dubins_margin.py --grid 41x101x61 --episodes 5 --workers 2
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

from hjgym._machine import cpu_model
from hjgym.harness.rows import EvalConfig, ResultStore
from hjgym.harness.sweep import remember_value_function, sweep
from hjgym.problems import get_problem, load_or_solve

ENV = "hjgym/DubinsClutter-v0"
#: label -> (filter, parameters): sampled-data rows get the wrapper's defaults (step "auto", level "auto")
ROWS = {
    "LR": ("least_restrictive", {}),
    "LR eps=0.02": ("least_restrictive", {"epsilon": 0.02}),
    "LR eps=0.05": ("least_restrictive", {"epsilon": 0.05}),
    "LR eps=0.1": ("least_restrictive", {"epsilon": 0.1}),
    "LR continuous": ("least_restrictive", {"step": None}),
    "LR continuous eps=0.05 (paper)": ("least_restrictive", {"epsilon": 0.05, "step": None}),
    "SLR": ("smooth_least_restrictive", {}),
    "SLR eps=0.05": ("smooth_least_restrictive", {"epsilon": 0.05}),
    "SLR continuous": ("smooth_least_restrictive", {"step": None}),
    "SLR continuous eps=0.05 (paper)": ("smooth_least_restrictive", {"epsilon": 0.05, "step": None}),
    "SB gamma=2": ("smooth_blending", {"gamma": 2.0}),
    "SB gamma=2 eps=0.05": ("smooth_blending", {"gamma": 2.0, "epsilon": 0.05}),
    "SB gamma=2 continuous (paper)": ("smooth_blending", {"gamma": 2.0, "step": None}),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grid", default="101x281x181", help="the value function's grid (default: the paper's)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--rows", default=None, help="comma-separated labels of ROWS (default: all)")
    args = ap.parse_args(argv)
    grid = tuple(int(g) for g in args.grid.split("x"))
    labels = list(ROWS) if args.rows is None else args.rows.split(",")
    print(f"# Dubins margin study, {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; {cpu_model()}; grid "
          f"{args.grid}; {args.episodes} episodes per row, shooting MPC", flush=True)
    vf, _ = load_or_solve(get_problem("dubins").with_grid(grid), progress=True, out_of_domain="clamp")
    env_kwargs = {"value_grid": list(grid), "terminate_on_collision": False}
    configs = [EvalConfig.make(ENV, "mpc", ROWS[label][0], filter_params=ROWS[label][1], episodes=args.episodes,
                               env_kwargs=env_kwargs, label=label) for label in labels]
    for config in configs:
        remember_value_function(config, vf)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        result = sweep(configs, store=ResultStore(Path(tmp) / "rows.jsonl"), workers=args.workers, progress=True)
    print(f"\n{len(configs) * args.episodes} episodes in {time.perf_counter() - started:.0f} s\n")
    print("| filter | success | violating | min l (m) | steps to goal (mean) | interventions |")
    print("|---|---|---|---|---|---|")
    for config in configs:
        rows = result.rows_of(config)
        m = [r.metrics for r in rows]
        reached = [x.steps for x in m if x.success]
        steps = f"{sum(reached) / len(reached):.0f}" if reached else "-"
        print(f"| {config.label} | {sum(x.success for x in m)}/{len(m)} | {sum(x.violations > 0 for x in m)}/{len(m)} "
              f"| {min(x.min_distance for x in m):+.4f} | {steps} | "
              f"{sum(x.intervention_fraction for x in m) / len(m):.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
