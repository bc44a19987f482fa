"""``hjgym demo``: every filter on the Dubins car in clutter under the shooting-MPC nominal.

The paper's hardware comparison (section VI) in simulation: the value function on the paper's
101 x 281 x 181 grid (solved once with a progress bar, then loaded from the cache), the MPC that
ignores the obstacles, and the filters LR, SLR, SB (gamma = 2 and 0.5) and pi* as
`SafetyFilterWrapper` builds them by default (sampled-data at the environment's 0.05 s control
step, at the safe level of `hjgym.filters.level`, computed once and cached), the same with the
paper's switching margin epsilon = 0.05 on top of that level, then the paper's continuous-time LR
and SLR (epsilon = 0.05) and SB (gamma = 2) at level 0, for comparison.

Safe is not the same as live: at the bare level (epsilon = 0) LR, SLR and SB gamma = 2 keep the
car at the edge of the safe set, where only the hardest turn stays safe, and under this MPC they
carry it around the second disk instead of through the gap beside the box. With the margin they
reach the goal as the paper's filters do (bench/RESULTS.md, "Safe but not live").
Collisions do not end the episode, so the unfiltered MPC drives through obstacles and its minimum
signed distance and violating steps show how far. It prints the metric table and writes the
figures (trajectories, control profiles, metrics) and the rows to a folder.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from hjgym.boards.tables import Summary, summarize, text_table
from hjgym.harness.rows import EvalConfig, ResultStore
from hjgym.harness.sweep import remember_value_function, sweep

__all__ = ["DEMO_ENV", "DEMO_FILTERS", "QUICK_GRID", "DemoResult", "demo_configs", "run_demo"]

DEMO_ENV = "hjgym/DubinsClutter-v0"
PAPER_GRID = (101, 281, 181)
QUICK_GRID = (41, 101, 61)
#: (label, filter, parameters): the rows of the demo table, in order. The filters at their defaults
#: (sampled-data at the environment's 0.05 s step, at the safe level of `hjgym.filters.level`), the
#: same with the paper's margin on top of the level, then the paper's continuous-time filters
#: (``step=None``, level 0) for comparison.
DEMO_FILTERS = (
    ("none (MPC)", "none", {}),
    ("LR", "least_restrictive", {}),
    ("SLR", "smooth_least_restrictive", {}),
    ("SB gamma=2", "smooth_blending", {"gamma": 2.0}),
    ("SB gamma=0.5", "smooth_blending", {"gamma": 0.5}),
    ("pi*", "reach", {}),
    ("LR eps=0.05", "least_restrictive", {"epsilon": 0.05}),
    ("SLR eps=0.05", "smooth_least_restrictive", {"epsilon": 0.05}),
    ("SB gamma=2 eps=0.05", "smooth_blending", {"gamma": 2.0, "epsilon": 0.05}),
    ("paper: LR eps=0.05", "least_restrictive", {"epsilon": 0.05, "step": None}),
    ("paper: SLR eps=0.05", "smooth_least_restrictive", {"epsilon": 0.05, "step": None}),
    ("paper: SB gamma=2", "smooth_blending", {"gamma": 2.0, "step": None}),
)


@dataclass
class DemoResult:
    summaries: list[Summary]
    out: Path
    files: list[Path] = field(default_factory=list)
    value_function_s: float = 0.0
    episodes_s: float = 0.0
    total_s: float = 0.0


def demo_configs(grid=PAPER_GRID, episodes: int = 5, seed: int = 0, nominal: str = "mpc") -> list[EvalConfig]:
    env_kwargs = {"value_grid": [int(g) for g in grid], "terminate_on_collision": False}
    return [EvalConfig.make(DEMO_ENV, nominal, name, filter_params=params, episodes=episodes, seed=seed,
                            env_kwargs=env_kwargs, label=label) for label, name, params in DEMO_FILTERS]


def run_demo(out="hjgym-demo", *, quick: bool = False, grid=None, episodes: int | None = None, seed: int = 0,
             workers: int = 1, resume: bool = False, figures: bool = True, progress: bool = True,
             echo=print) -> DemoResult:
    """Run the demo (see the module docstring); ``quick`` uses a 41 x 101 x 61 grid and 2 episodes."""
    from hjgym._extras import require

    if figures:
        require("plot", "the demo's figures (or run it with --no-figures)")
    started = time.perf_counter()
    grid = tuple(grid) if grid is not None else (QUICK_GRID if quick else PAPER_GRID)
    episodes = episodes if episodes is not None else (2 if quick else 5)
    out = Path(out)
    configs = demo_configs(grid, episodes, seed)
    echo(f"hjgym demo: {DEMO_ENV} (the paper's Turtlebot arena), nominal: shooting MPC ignoring the obstacles")
    echo(f"  {len(configs)} filters x {episodes} episodes (seeds {seed}..{seed + episodes - 1}); value function "
         f"on a {'x'.join(map(str, grid))} grid{' (--quick)' if quick else ''}")

    from hjgym.problems import cache_dir, get_problem, load_or_solve

    t0 = time.perf_counter()
    vf, loaded = load_or_solve(get_problem("dubins").with_grid(grid), progress=progress, out_of_domain="clamp")
    value_s = time.perf_counter() - t0
    echo(f"  value function {'loaded from the cache' if loaded else 'solved and cached'} in {value_s:.1f} s "
         f"({cache_dir()})")
    for config in configs:
        remember_value_function(config, vf)

    store_path = out / "results.jsonl"
    if not resume and store_path.exists():
        store_path.unlink()
    t0 = time.perf_counter()
    result = sweep(configs, store=ResultStore(store_path), workers=workers, record_traces=1, progress=progress,
                   chunk_size=episodes)
    episodes_s = time.perf_counter() - t0
    summaries = [summarize(c.label, result.rows_of(c)) for c in configs]
    echo("")
    echo(text_table(summaries))
    echo("  (collisions do not end an episode here: the unfiltered MPC reaches the goal through the\n"
         "  obstacles, which is no success. eps is a switching margin on top of the safe level: without\n"
         "  it, LR, SLR and SB gamma=2 hold the car at the edge of the safe set, where they keep it safe\n"
         "  but, at the paper's grid, carry it around the second disk instead of to the goal)")
    files = [store_path]
    if figures:
        try:
            files += _figures(result, configs, summaries, out, episodes, vf)
        except ImportError as exc:  # matplotlib is the `plot` extra
            echo(f"  no figures: {exc}")
    total = time.perf_counter() - started
    echo(f"  episodes in {episodes_s:.1f} s; total {total:.1f} s")
    echo(f"  wrote {', '.join(str(f) for f in files)}")
    return DemoResult(summaries, out, files, value_s, episodes_s, total)


def _figures(result, configs, summaries, out, episodes, vf) -> list[Path]:
    from hjgym.boards import figures as fig
    from hjgym.problems import get_problem

    traces = {c.label: result.traces[c.key(0)] for c in configs if c.key(0) in result.traces}
    title = "Dubins car in clutter, first episode of each filter"
    return [fig.plot_trajectories(traces, DEMO_ENV, out / "trajectories.png", title=title, value_function=vf,
                                  fixed={2: 0.0}, dynamics=get_problem("dubins").dynamics),
            fig.plot_controls(traces, out / "controls.png", control_names=["u [rad/s]"],
                              title="turn-rate profiles, first episode"),
            fig.plot_metrics(summaries, out / "metrics.png", title=f"means over {episodes} episodes")]
