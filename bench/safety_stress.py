"""Safety stress test: many filtered episodes under nominals that try to make the filter fail.

For each environment x nominal x filter cell it runs ``--episodes`` episodes on a native vector
environment of ``--num-envs`` copies with `hjgym.harness.stress.stress_cell` and reports, per cell:
violating episodes (an episode with any step of cost > 0, i.e. l <= 0 at a step's end, pymunk's
clearance on the Dubins cars), the smallest signed distance seen, the level the filter used, the
intervention rate (steps where the applied action differs from the nominal one) and the success
rate (episodes that reach the goal). Nominals: ``random`` (uniform, new every step), ``greedy``
(straight for the goal, ignoring the obstacles), ``seek`` (straight for the nearest obstacle) and
``ppo`` (the shipped PPO agent of the system trained without a filter, deterministic; needs the
``rl`` extra).

Filters: the wrapper's defaults (``lr``, ``slr``, ``sb`` with gamma in {0.25, 1, 4, 16}: sampled-data
at the environment's dt, at the safe level of hjgym.filters.level), the paper's continuous-time
filters beside them (``lr-ct``, ``slr-ct``, ``sb4-ct``: ``step=None, level=0``; not for the
reach-avoid ``dubins-moving``, where a level 0 is refused), ``pi*`` (the sampled-data
reachability controller alone) and ``none``.

    python bench/safety_stress.py                                   # the default matrix
    python bench/safety_stress.py --envs dubins --nominals greedy --filters lr,sb4 --episodes 200
    python bench/safety_stress.py --out bench/stress.jsonl          # also write JSON lines

The value functions are the environments' defaults (the paper grids), solved once into the cache
folder, as are the safe levels. The table is printed in markdown at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import datetime, timezone

import hjgym  # noqa: F401 - registers the environments
from hjgym._machine import cpu_model
from hjgym.envs import (
    BlimpVectorEnv,
    BlimpWallsVectorEnv,
    DubinsClutterPhysicsVectorEnv,
    DubinsClutterVectorEnv,
    DubinsMovingObstaclesVectorEnv,
)
from hjgym.harness.stress import NOMINALS, stress_cell

ENVS = {
    "dubins": (DubinsClutterVectorEnv, {}),
    "dubins-physics": (DubinsClutterPhysicsVectorEnv, {}),
    "blimp": (BlimpVectorEnv, {"disturbance": "none"}),
    "blimp-random": (BlimpVectorEnv, {"disturbance": "random"}),
    "blimp-adversarial": (BlimpVectorEnv, {"disturbance": "adversarial"}),
    "blimp-walls-adversarial": (BlimpWallsVectorEnv, {"disturbance": "adversarial"}),
    "dubins-moving": (DubinsMovingObstaclesVectorEnv, {}),  # reach-avoid: seek chases the nearest moving disk
    "dubins-moving-wobbling": (DubinsMovingObstaclesVectorEnv, {"disks": "wobbling"}),
}
FILTERS = {
    "none": ("none", {}),
    "lr": ("least_restrictive", {}),
    "slr": ("smooth_least_restrictive", {}),
    "sb0.25": ("smooth_blending", {"gamma": 0.25}),
    "sb1": ("smooth_blending", {"gamma": 1.0}),
    "sb4": ("smooth_blending", {"gamma": 4.0}),
    "sb16": ("smooth_blending", {"gamma": 16.0}),
    "pi*": ("reach", {}),
    "lr-ct": ("least_restrictive", {"step": None, "level": 0}),
    "slr-ct": ("smooth_least_restrictive", {"step": None, "level": 0}),
    "sb4-ct": ("smooth_blending", {"gamma": 4.0, "step": None, "level": 0}),
}
#: the ``ppo`` nominal: a shipped agent trained without a filter (hjgym/baselines/agents), per system
PPO_AGENTS = {"dubins": "dubins-ppo-none", "blimp": "blimp-ppo-none"}


def nominal_of(env_name: str, nominal: str, venv):
    """A `NOMINALS` name as it is, or ``"ppo"``: the shipped unfiltered PPO agent of the system (a
    batched, deterministic controller of the raw observations)."""
    if nominal != "ppo":
        return nominal, nominal
    from hjgym.baselines import load_agent

    agent = PPO_AGENTS[env_name.split("-")[0]]
    return load_agent(agent), f"ppo ({agent})"


def run_cell(env_name: str, nominal: str, filter_key: str, episodes: int, num_envs: int, seed: int) -> dict:
    cls, kwargs = ENVS[env_name]
    name, params = FILTERS[filter_key]
    started = time.perf_counter()
    venv = cls(num_envs=num_envs, **kwargs)
    policy, label = nominal_of(env_name, nominal, venv)
    result = stress_cell(venv, name, policy, episodes, seed=seed, **params)
    return {"env": env_name, "nominal": label, "filter": filter_key, **result.to_dict(),
            "setup_seconds": time.perf_counter() - started - result.seconds}




def table(rows) -> str:
    out = ["| env | nominal | filter | violating / episodes | min signed distance (m) | level | interventions | "
           "success |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lvl = "-" if r["level"] is None else f"{r['level']:.3f}"
        out.append(f"| {r['env']} | {r['nominal']} | {r['filter']} | {r['violating']}/{r['episodes']} | "
                   f"{r['min_signed_distance']:+.4f} | {lvl} | {100 * r['intervention_rate']:.1f}% | "
                   f"{100 * r['success_rate']:.1f}% |")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", default="dubins,blimp-adversarial", help=f"comma-separated, of {sorted(ENVS)}")
    p.add_argument("--nominals", default="greedy,random,seek,ppo",
                   help=f"comma-separated, of {[*NOMINALS, 'ppo']} (ppo: the shipped unfiltered agent)")
    p.add_argument("--filters", default="lr,slr,sb0.25,sb1,sb4,sb16,lr-ct,sb4-ct",
                   help=f"comma-separated, of {list(FILTERS)}")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="append the rows to this JSON lines file")
    args = p.parse_args(argv)
    for group, table_ in (("envs", ENVS), ("filters", FILTERS)):
        bad = sorted(set(getattr(args, group).split(",")) - set(table_))
        if bad:
            p.error(f"unknown {group} {bad}; expected some of {sorted(table_)}")
    print(f"# safety stress, {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; {cpu_model()}, {os.cpu_count()} cores; "
          f"python {sys.version.split()[0]}; {args.episodes} episodes per cell, {args.num_envs} vector copies",
          flush=True)
    rows = []
    for env_name in args.envs.split(","):
        for nominal in args.nominals.split(","):
            for key in args.filters.split(","):
                row = run_cell(env_name, nominal, key, args.episodes, args.num_envs, args.seed)
                rows.append(row)
                print(json.dumps(row), flush=True)
                if args.out:
                    with open(args.out, "a") as f:
                        f.write(json.dumps(row) + "\n")
    print(table(rows))


if __name__ == "__main__":
    main()
