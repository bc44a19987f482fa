"""One-sided gradients at a kink of V (the paper's section VII-B).

The Dubins car (`Dubins3D`: 0.3 m/s, turn rate |u| <= 0.75 rad/s) drives straight at a disk (r = 0.5 m
at the origin) towards a goal behind it (a disk of 0.25 m at (0, 1.6)); the nominal controller, unaware
of the disk, turns towards the goal (3 x the heading error, clipped), so it first drives straight.
Where the safety filter engages, on the symmetry axis, a hard left and a hard right turn are equally
good: V has a kink in the heading there, and its central-difference gradient in phi is zero, so the
linear constraint of SLR (and SB) holds no information about the turn. The paper's remedy: a one-sided
(left or right) gradient. This library's other remedy: the sampled-data filter (``step``), whose pi*
compares the held step's end value of each candidate turn instead of reading the gradient's sign.

For each filter form, one episode of up to 20 s at a 0.05 s hold from (0, -1.5) heading +y: the
smallest l(x) (the distance to the disk, < 0 inside), whether it reached the goal, and at the step
where the filter first intervened, V, dV/dphi, the applied turn and whether the projection's set was
empty (the fallback to pi*). Last, the library's default form: sampled-data at its safe level.

    python bench/kink_gradients.py [--grid 61x61x41]
"""

from __future__ import annotations

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from hjgym._machine import cpu_model
from hjgym.dynamics import Dubins3D, rk4_step
from hjgym.filters import LeastRestrictive, SmoothBlending, SmoothLeastRestrictive
from hjgym.reach import Convergence, Grid, solve
from hjgym.sets import Sphere

DT, SECONDS = 0.05, 20.0
START = (0.0, -1.5, 0.0)
GOAL, GOAL_RADIUS = (0.0, 1.6), 0.25


def value_function(shape):
    dyn = Dubins3D()
    grid = Grid((-2.0, -2.0, -math.pi), (2.0, 2.0, math.pi), shape, periodic_dims=(2,))
    target = Sphere((0.0, 0.0), 0.5, dims=(0, 1))
    vf = solve(dyn, grid, target, 10.0, "safety", convergence=Convergence(tol=1e-4, window=0.2), progress=False)
    return dyn, target, vf.with_options(out_of_domain="clamp")


def _nominal(x):
    """Turn towards the goal (heading phi measured from the y axis), ignoring the disk."""
    desired = jnp.arctan2(GOAL[0] - x[0], GOAL[1] - x[1])
    err = jnp.arctan2(jnp.sin(desired - x[2]), jnp.cos(desired - x[2]))
    return jnp.clip(3.0 * err, -0.75, 0.75)[None]


def episode(dyn, target, flt):
    step = jax.jit(lambda x, u: rk4_step(lambda y: dyn(y, u), x, DT))
    decide = jax.jit(lambda x: flt(x, _nominal(x)))
    x = jnp.asarray(START, jnp.float32)
    min_l, first, reached = math.inf, None, False
    for _ in range(int(SECONDS / DT)):
        u, info = decide(x)
        if first is None and bool(info.intervened):
            grad = np.asarray(flt.value_function.gradient(x))
            first = (float(info.value), float(grad[2]), float(u[0]), bool(info.fallback))
        x = step(x, u)
        min_l = min(min_l, float(target(x)))
        if math.hypot(float(x[0]) - GOAL[0], float(x[1]) - GOAL[1]) <= GOAL_RADIUS:
            reached = True
            break
        if not (-2.0 < float(x[0]) < 2.0 and -2.0 < float(x[1]) < 2.0):
            break
    return min_l, reached, first


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="61x61x41")
    args = ap.parse_args()
    shape = tuple(int(v) for v in args.grid.split("x"))
    started = time.perf_counter()
    dyn, target, vf = value_function(shape)
    print(f"solved {shape} in {time.perf_counter() - started:.1f} s")
    rows = []
    from hjgym.filters.level import safe_level

    level = safe_level(dyn, vf, target, DT).level
    forms = [("SLR", dict(cls=SmoothLeastRestrictive)), ("SB gamma=2", dict(cls=SmoothBlending, gamma=2.0)),
             ("LR", dict(cls=LeastRestrictive)), ("SLR sampled", dict(cls=SmoothLeastRestrictive, step=DT)),
             ("SB gamma=2 sampled", dict(cls=SmoothBlending, gamma=2.0, step=DT))]
    for scheme in ("central", "left", "right"):
        v = vf.with_options(gradient_scheme=scheme)
        todo = forms + ([("SLR sampled, safe level", dict(cls=SmoothLeastRestrictive, step=DT, level=level)),
                         ("LR sampled, safe level", dict(cls=LeastRestrictive, step=DT, level=level))]
                        if scheme == "central" else [])
        for label, kw in todo:
            kw = dict(kw)
            flt = kw.pop("cls")(dyn, v, "safety", **kw)
            min_l, reached, first = episode(dyn, target, flt)
            rows.append((scheme, label, min_l, reached, first))
            print(f"{scheme:8s} {label:24s} min l {min_l:+.3f} goal {reached}  first intervention {first}", flush=True)
    print(f"\n{cpu_model()}, grid {args.grid}, safe level {level:.4f} at {DT} s, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n")
    print("| gradient | filter | min l (m) | goal | first intervention: V, dV/dphi, u | projection set empty there |")
    print("|---|---|---:|---|---|---|")
    for scheme, label, min_l, reached, first in rows:
        f = "none" if first is None else f"{first[0]:+.3f}, {first[1]:+.4f}, {first[2]:+.2f}"
        empty = "" if first is None or label.startswith("LR") else ("yes (pi*)" if first[3] else "no")
        print(f"| {scheme} | {label} | {min_l:+.3f} | {'reached' if reached else 'missed'} | {f} | {empty} |")


if __name__ == "__main__":
    main()
