"""Reach-avoid with moving obstacles (issue 20): one time-varying solve against re-solving the
static problem once per frame, and the filters under nominals that try to fail them.

The problem: the paper's Dubins car (0.3 m/s, |u| <= 0.75 rad/s) in a 2 x 4 m room must reach a
0.3 m goal disk at the top while two 0.3 m disks cross the room on straight paths at 0.08 and
0.06 m/s. o(x, t) = min(distance to the walls, distance to each disk's edge); l = distance to the
goal disk's edge. V(x, t) is solved over T = 16 s with K + 1 snapshots.

1. Solve time. "One solve": `solve(..., mode="reach_avoid", obstacle=o, times=K + 1)` with o a
   function of (x, t). "Per frame": what users do today without time-varying obstacles, one static
   reach-avoid solve per frame with the disks frozen at that frame's positions, each over the time
   left (K solves; its value functions are also wrong, since the disks do move).
2. Stress. Starts drawn uniformly in the room where V(x, 0) < -0.1 and o(x, 0) > 0.1; each
   episode runs the true dynamics (RK4, 5 substeps per 0.05 s held step) until it reaches the goal
   or T passes (the reach-avoid value promises avoidance until the target is reached, as an
   environment's episode ends there); a collision is o <= 0 at any substep end before the goal,
   success the goal reached by T without one. The nominals: random
   (uniform turn rates), greedy (turn at the goal, obstacles ignored), and disk-seeking (turn at
   the nearest disk). The filters are sampled-data at the 0.05 s hold with epsilon = -0.05
   (``--epsilon``).

    python bench/reach_avoid.py                       # 41 x 81 x 31 grid, 1000 episodes per cell
    python bench/reach_avoid.py --grid 61x121x41 --episodes 1000 --frames 32
"""

from __future__ import annotations

import argparse
import math
import time
from datetime import datetime, timezone

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym._machine import cpu_model
from hjgym.dynamics import Dubins3D, rk4_step
from hjgym.filters import make_filter
from hjgym.reach import Grid, solve

ROOM = (2.0, 4.0)
GOAL, GOAL_R = np.array([1.0, 3.4], np.float32), 0.3
DISK_R = 0.3
DISK_C0 = np.array([[-0.3, 1.4], [2.3, 2.4]], np.float32)  # enter from the left and from the right
DISK_V = np.array([[0.08, 0.0], [-0.06, 0.0]], np.float32)
HORIZON, HOLD, SUBSTEPS = 16.0, 0.05, 5


def disks(x, t):
    c = jnp.asarray(DISK_C0) + jnp.asarray(DISK_V) * t
    return jnp.min(jnp.linalg.norm(x[:2] - c, axis=-1)) - DISK_R


def obstacle(x, t):
    walls = jnp.minimum(jnp.minimum(x[0], ROOM[0] - x[0]), jnp.minimum(x[1], ROOM[1] - x[1]))
    return jnp.minimum(walls, disks(x, t))


def frozen(t0):
    return lambda x: obstacle(x, jnp.float32(t0))


def target(x):
    return jnp.linalg.norm(x[:2] - jnp.asarray(GOAL)) - GOAL_R


def _heading_to(point, x):
    desired = jnp.arctan2(point[0] - x[0], point[1] - x[1])  # phi is measured from the y axis
    return jnp.arctan2(jnp.sin(desired - x[2]), jnp.cos(desired - x[2]))


def _nominals(turn):
    def random(x, t, key):
        return jax.random.uniform(key, (1,), minval=-turn, maxval=turn)

    def greedy(x, t, key):
        return jnp.clip(2.0 * _heading_to(jnp.asarray(GOAL), x), -turn, turn)[None]

    def disk_seeking(x, t, key):
        c = jnp.asarray(DISK_C0) + jnp.asarray(DISK_V) * t
        nearest = c[jnp.argmin(jnp.linalg.norm(x[:2] - c, axis=-1))]
        return jnp.clip(2.0 * _heading_to(nearest, x), -turn, turn)[None]

    return {"random": random, "greedy": greedy, "disk-seeking": disk_seeking}


@eqx.filter_jit
def _episodes(dyn, flt, nominal, x0, keys, steps):
    def one(x, key):
        # the episode ends at the goal (as an environment's does): the reach-avoid value promises the
        # obstacle is avoided until the target is reached, not after (a car cannot stop in the goal)
        def body(carry, k):
            x, t, min_o, hit = carry
            u_nom = nominal(x, t, k)
            u = u_nom if flt is None else flt(x, u_nom, t)[0]

            def sub(c, _):
                y, s, mo = c
                y = rk4_step(lambda z: dyn(z, u), y, HOLD / SUBSTEPS)
                s = s + HOLD / SUBSTEPS
                return (y, s, jnp.minimum(mo, obstacle(y, s))), None

            (x_next, t_next, step_min), _ = jax.lax.scan(sub, (x, t, jnp.float32(jnp.inf)), None, length=SUBSTEPS)
            min_o = jnp.where(hit, min_o, jnp.minimum(min_o, step_min))
            return (x_next, t_next, min_o, hit | (target(x_next) <= 0)), None

        init = (x, jnp.float32(0.0), jnp.float32(jnp.inf), jnp.array(False))
        (_, _, min_o, hit), _ = jax.lax.scan(body, init, jax.random.split(key, steps))
        return min_o, hit, hit & (min_o > 0)

    return jax.vmap(one)(x0, keys)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grid", default="41x81x31")
    ap.add_argument("--frames", type=int, default=32, help="K: snapshots every T / K seconds")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--skip-per-frame", action="store_true", help="leave out the per-frame static solves")
    ap.add_argument("--epsilon", type=float, default=-0.05, help="the margin of LR, SLR and SB (< 0)")
    ap.add_argument("--nominals", default="random,greedy,disk-seeking")
    args = ap.parse_args(argv)
    shape = tuple(int(g) for g in args.grid.split("x"))
    grid = Grid((0.0, 0.0, -math.pi), (*ROOM, math.pi), shape, periodic_dims=(2,))
    dyn = Dubins3D()
    print(f"# reach-avoid with moving obstacles, {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC; {cpu_model()}; "
          f"grid {args.grid}, T = {HORIZON} s, {args.frames + 1} snapshots", flush=True)
    times = np.linspace(0.0, HORIZON, args.frames + 1)

    # warm up the kernels of both (the compile is not what is compared)
    solve(dyn, grid, target, HOLD, "reach_avoid", obstacle=obstacle, times=2, progress=False)
    solve(dyn, grid, target, HOLD, "reach_avoid", obstacle=frozen(0.0), progress=False)
    started = time.perf_counter()
    vf = solve(dyn, grid, target, HORIZON, "reach_avoid", obstacle=obstacle, times=times, progress=False)
    one = time.perf_counter() - started
    print(f"one time-varying solve: {one:.2f} s ({vf.metadata['stats']['steps']} steps)", flush=True)
    if not args.skip_per_frame:
        started = time.perf_counter()
        for t0 in times[:-1]:
            solve(dyn, grid, target, HORIZON - float(t0), "reach_avoid", obstacle=frozen(t0), progress=False)
        per_frame = time.perf_counter() - started
        print(f"static re-solve per frame ({len(times) - 1} solves): {per_frame:.2f} s = {per_frame / one:.1f}x "
              "the one solve (and each assumes the disks stand still)", flush=True)

    vf = vf.with_options(out_of_domain="clamp")
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0.05, ROOM[0] - 0.05, 200_000), rng.uniform(0.05, ROOM[1] - 0.05, 200_000),
                           rng.uniform(-math.pi, math.pi, 200_000)]).astype(np.float32)
    v0 = np.asarray(vf.value(pts, 0.0))
    o0 = np.asarray(jax.vmap(lambda x: obstacle(x, 0.0))(jnp.asarray(pts)))
    l0 = np.asarray(jax.vmap(target)(jnp.asarray(pts)))
    inside = (v0 < -0.1) & (o0 > 0.1) & (l0 > 0.2)
    x0 = pts[inside][: args.episodes]
    print(f"starts: {len(x0)} of the {inside.sum()} sampled states with V(x, 0) < -0.1, o > 0.1, l > 0.2 "
          f"({inside.mean():.1%} of the room)", flush=True)
    steps = int(round(HORIZON / HOLD))
    eps = args.epsilon
    filters = {
        "none": None,
        "pi*": make_filter("reach", dyn, vf, mode="reach_avoid", step=HOLD),
        f"LR eps={eps:g}": make_filter("lr", dyn, vf, mode="reach_avoid", epsilon=eps, step=HOLD),
        f"SLR eps={eps:g}": make_filter("slr", dyn, vf, mode="reach_avoid", epsilon=eps, step=HOLD),
        f"SB gamma=1 eps={eps:g}": make_filter("sb", dyn, vf, mode="reach_avoid", gamma=1.0, epsilon=eps, step=HOLD),
    }
    print("\n| nominal | filter | collided | success | min o (m) | s |\n|---|---|---|---|---|---|")
    keys = jax.random.split(jax.random.PRNGKey(1), len(x0))
    nominals = _nominals(0.75)
    for nom_name in args.nominals.split(","):
        nominal = nominals[nom_name]
        for name, flt in filters.items():
            started = time.perf_counter()
            min_o, _, clean = (np.asarray(a) for a in _episodes(dyn, flt, nominal, jnp.asarray(x0), keys, steps))
            print(f"| {nom_name} | {name} | {int((min_o <= 0).sum())}/{len(x0)} | {int(clean.sum())}/{len(x0)} | "
                  f"{min_o.min():+.4f} | {time.perf_counter() - started:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
