"""Where the filters' jerk comes from on the Dubins board (issue 19: SLR's jerk above LR's).

The paper (section VI) has SLR improve on LR in energy, jerk and cost; on the Dubins board
(`leaderboards/dubins`, the kinematic group: the paper's continuous-time filters with epsilon =
0.05, the shooting-MPC nominal) SLR's energy and cost are below LR's but its jerk energy is above.
This bench reruns the board's own entries (the same `EvalConfig`s, so the same episodes as the
board's rows) with a per-step trace of every episode, and splits each episode's jerk energy,
sum_k ((u_k - u_{k-1}) / delta)^2 delta, by the kind of step it comes from:

* hand-over: the filter takes over from the nominal or hands back to it (intervened flips);
* filter: consecutive steps both filtered; nominal: consecutive steps both nominal.

It also counts the hand-overs per episode, their mean |du|, and V - epsilon at the first nominal
step after the filter hands back (how far inside the safe side the filter leaves the car).

    python bench/slr_jerk.py                       # the board's grid and 10 episodes
    python bench/slr_jerk.py --episodes 3 --quick  # the board's quick settings (coarse grid)
"""

from __future__ import annotations

import argparse
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from hjgym._machine import cpu_model
from hjgym.boards.leaderboard import load_manifest
from hjgym.harness.sweep import sweep

BOARD = Path(__file__).resolve().parents[1] / "leaderboards" / "dubins" / "manifest.json"
LABELS = ("LR eps=0.05", "SLR eps=0.05", "SB gamma=2 eps=0.05", "SB gamma=0.5")


def split_jerk(trace, dt: float) -> dict:
    """One episode's jerk energy by step kind, and its hand-overs."""
    u = np.asarray(trace.action, np.float64)
    filtered = np.asarray(trace.intervened, bool)
    value = np.asarray(trace.value, np.float64)
    jerk = np.sum((np.diff(u, axis=0) / dt) ** 2, axis=-1) * dt
    before, after = filtered[:-1], filtered[1:]
    handover = before != after
    back = np.flatnonzero(before & ~after) + 1  # the first nominal step after the filter
    return {"jerk": jerk.sum(), "handover": jerk[handover].sum(), "filter": jerk[before & after].sum(),
            "nominal": jerk[~before & ~after].sum(), "handovers": int(handover.sum()),
            "du_handover": np.abs(np.diff(u, axis=0))[handover].max(axis=-1).mean() if handover.any() else 0.0,
            "v_back": value[back], "filtered_steps": int(filtered.sum())}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=None, help="episodes per entry (default: the board's)")
    parser.add_argument("--quick", action="store_true", help="the board's quick settings (coarse grid)")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args(argv)

    board = load_manifest(BOARD, quick=args.quick)
    group = next(g for g in board.groups if g.name == "kinematic")
    entries = {e.label: e for e in group.entries if e.label in LABELS}
    configs = []
    for label in LABELS:
        config = entries[label].config
        if args.episodes is not None:
            config = type(config).make(config.env_id, config.nominal, config.filter, episodes=args.episodes,
                                       seed=config.seed, env_kwargs=config.env_kwargs, max_steps=config.max_steps,
                                       label=config.label)
        configs.append(config)
    started = time.perf_counter()
    result = sweep(configs, record_traces=max(c.episodes for c in configs), workers=args.workers)
    elapsed = time.perf_counter() - started

    print(f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {cpu_model()}, {elapsed:.0f} s; the dubins board's "
          f"kinematic entries{' (quick settings)' if args.quick else ''}, {configs[0].episodes} episodes each")
    print()
    print("| entry | jerk energy | from hand-overs | while filtering | while nominal | hand-overs/ep | "
          "mean abs du at a hand-over | V - eps where the nominal resumes (median) | filtered steps/ep |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for config in configs:
        rows = result.rows_of(config)
        dt = rows[0].dt
        parts = [split_jerk(result.traces[config.key(r.episode)], dt) for r in rows]
        board_jerk = np.mean([r.metrics.jerk_energy for r in rows])
        mean = {k: np.mean([p[k] for p in parts]) for k in ("jerk", "handover", "filter", "nominal", "handovers",
                                                             "du_handover", "filtered_steps")}
        assert abs(mean["jerk"] - board_jerk) <= 1e-6 * max(1.0, board_jerk), (mean["jerk"], board_jerk)
        eps = dict(config.filter.params).get("epsilon", 0.0)
        v_back = np.concatenate([p["v_back"] for p in parts]) - eps
        share = 100 * mean["handover"] / mean["jerk"]
        v_median = np.median(v_back) if v_back.size else float("nan")
        print(f"| {config.label} | {mean['jerk']:.0f} | {mean['handover']:.0f} ({share:.0f}%) | {mean['filter']:.1f} | "
              f"{mean['nominal']:.1f} | {mean['handovers']:.1f} | {mean['du_handover']:.2f} | {v_median:+.4f} | "
              f"{mean['filtered_steps']:.0f} |")


if __name__ == "__main__":
    main()
