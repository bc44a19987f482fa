"""Rocket liveness stress: from starts drawn inside the shipped network's verified reach set, does
each liveness filter land, and how often does smooth blending fall back?

Start states are drawn uniformly in the rocket problem's verification box (the paper's start
states: z >= 10 m) and kept where the shipped value function at the environment's default level
(the scenario-verified one, ``value_level="verified"``) is <= 0 at t = 0, until ``--episodes`` are
found. Each filter then runs one episode (the horizon, 1 s at the paper's 0.0005 s step) from every
start on a native vector environment, under nominals that do not land by themselves: ``zero``
(no thrust: the rocket falls, which is what the paper's MPC cost does at this step) and
``random`` (uniform thrust, new every step). A liveness filter's claim is that every episode
lands. Also reported: the share of RocketLanding-v0's own start states (|y|, z uniform in
[40, 100] m, at rest) inside the verified set.

    python bench/rocket_liveness.py                         # 1000 starts, reach, lr, slr, sb1; zero, random
    python bench/rocket_liveness.py --episodes 200 --filters lr,sb1 --nominals zero

The guarantee it checks holds under the model (Rocket6D, no disturbance) at the simulation step,
and only as far as the scenario verification's (epsilon, beta) says the verified set is right.
"""

from __future__ import annotations

import argparse
import time
from datetime import datetime, timezone

import gymnasium as gym
import numpy as np

import hjgym  # noqa: F401 - registers the environments
from hjgym._machine import cpu_model
from hjgym.problems import get_problem
from hjgym.problems.shipped import shipped_value_function

FILTERS = {"reach": ("reach", {}), "lr": ("least_restrictive", {}), "slr": ("smooth_least_restrictive", {}),
           "sb1": ("smooth_blending", {"gamma": 1.0}),
           # a liveness margin: hand over to pi* while V is still epsilon below the level (the paper's -0.1)
           "lr-eps-1": ("least_restrictive", {"epsilon": -1.0}), "lr-eps-3": ("least_restrictive", {"epsilon": -3.0}),
           "slr-eps-1": ("smooth_least_restrictive", {"epsilon": -1.0})}
DEFAULT_FILTERS = ("reach", "lr", "slr", "sb1")
NOMINALS = ("zero", "random")


def verified_starts(vf, n: int, seed: int = 0, batch: int = 200_000,
                    max_batches: int = 200) -> tuple[np.ndarray, float]:
    """``n`` states uniform in the verification box with V(x, 0) <= 0 (``vf`` at its level), and
    the share of the box they were drawn from that qualified."""
    lo, hi = (np.asarray(b, np.float32) for b in get_problem("rocket").verification_box)
    rng = np.random.default_rng(seed)
    found, drawn = [], 0
    for _ in range(max_batches):
        x = (lo + (hi - lo) * rng.uniform(size=(batch, 6))).astype(np.float32)
        inside = np.asarray(vf.value(x, 0.0)) <= 0.0
        found.append(x[inside])
        drawn += batch
        if sum(map(len, found)) >= n:
            break
    x = np.concatenate(found)
    if len(x) < n:
        raise RuntimeError(f"only {len(x)} of {drawn:,} states lie inside the verified set; asked for {n}")
    return x[:n], len(np.concatenate(found)) / drawn


def env_start_share(vf, n: int = 20000, seed: int = 1) -> float:
    """The share of RocketLanding-v0's start distribution inside {V <= 0} of ``vf``."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 6), np.float32)
    x[:, 0] = rng.choice([-1.0, 1.0], n) * rng.uniform(40.0, 100.0, n)
    x[:, 1] = rng.uniform(40.0, 100.0, n)
    return float(np.mean(np.asarray(vf.value(x, 0.0)) <= 0.0))


def run_cell(starts: np.ndarray, filter_name: str, params: dict, nominal: str, seed: int = 0) -> dict:
    from hjgym.wrappers import VectorSafetyFilterWrapper

    n = len(starts)
    venv = gym.make_vec("hjgym/RocketLanding-v0", num_envs=n, vectorization_mode="vector_entry_point")
    env = VectorSafetyFilterWrapper(venv, filter_name, report_time=False, **params)
    rng = np.random.default_rng(seed)
    low, high = env.single_action_space.low, env.single_action_space.high
    obs, _ = env.reset(seed=seed, options={"state": starts})
    landed, over = np.zeros(n, bool), np.zeros(n, bool)
    steps = fallbacks = 0
    started = time.perf_counter()
    while not over.all():
        if nominal == "zero":
            u = np.zeros((n, 2), np.float32)
        else:
            u = rng.uniform(low, high, size=(n, 2)).astype(np.float32)
        obs, _, term, trunc, info = env.step(u)
        live = ~over
        landed |= live & np.asarray(info["is_success"], bool)
        steps += int(live.sum())
        fallbacks += int(np.asarray(info["safety_filter"]["fallback"])[live].sum())
        over |= term | trunc
    venv.close()
    return {"episodes": n, "landed": int(landed.sum()), "landing_rate": float(landed.mean()),
            "fallback_rate": fallbacks / max(steps, 1), "steps": steps, "seconds": time.perf_counter() - started}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1000, help="starts inside the verified set (one episode each)")
    p.add_argument("--filters", default=",".join(DEFAULT_FILTERS), help=f"comma-separated, of {list(FILTERS)}")
    p.add_argument("--nominals", default=",".join(NOMINALS), help=f"comma-separated, of {list(NOMINALS)}")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    vf = shipped_value_function("rocket")  # the environment's default: the verified level
    share = env_start_share(vf)
    starts, box_share = verified_starts(vf, args.episodes, args.seed)
    print(f"# rocket liveness stress, {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {cpu_model()}")
    print(f"verified level {float(vf.level):.3f}; verified set {100 * box_share:.2f}% of the verification box; "
          f"RocketLanding-v0 starts inside it: {100 * share:.1f}%")
    print("| filter | nominal | episodes | landed | fallback steps | s |\n|---|---|---|---|---|---|")
    worst = 1.0
    for f in args.filters.split(","):
        name, params = FILTERS[f]
        for nominal in args.nominals.split(","):
            r = run_cell(starts, name, params, nominal, args.seed)
            worst = min(worst, r["landing_rate"])
            print(f"| {f} | {nominal} | {r['episodes']} | {r['landed']} ({100 * r['landing_rate']:.1f}%) | "
                  f"{100 * r['fallback_rate']:.2f}% | {r['seconds']:.0f} |", flush=True)
    return 0 if worst >= 0.99 else 1


if __name__ == "__main__":
    raise SystemExit(main())
