"""Per-decision latency and batched throughput of hjgym's filters, against QP-solver peers.

On a Dubins value function (a small grid, solved once into a cache folder), for the filters built
with `hjgym.filters.make_filter` (smooth blending, smooth least-restrictive, least-restrictive and
the reachability controller pi*, and smooth blending and LR as sampled-data filters, `step=0.05`):

* latency: one state per call of a jitted ``flt(x, u)`` (value and gradient lookup, d*, pi*, the
  constraint and the exact projection included), after compilation, ``block_until_ready`` on
  the outputs; the median over many calls;
* throughput: jitted batched ``flt(xs, us)`` for batch sizes 1, 16, 256 and 4096, decisions/s;
* peers, per decision, on the smooth-blending projection (alpha, beta and V computed first):
  `hjgym.filters.qp.qp_project` with ProxQP and with DAQP (the KKT-checked qpsolvers path),
  the bare ``qpsolvers.solve_qp`` call each makes, and a CVXPY formulation as peer libraries
  write it (parameters, compiled once, re-solved per decision) when cvxpy is installed.

    python bench/filters.py               # the full run
    python bench/filters.py --quick       # fewer repetitions, a smoke run
    python bench/filters.py --grid 41,101,61 --cache /tmp/bench-cache

Every number is printed, then a markdown table.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from importlib import metadata

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import qpsolvers

import hjgym.problems as problems
from hjgym._machine import cpu_model
from hjgym.dynamics import Dubins3D
from hjgym.filters import make_filter
from hjgym.filters.projection import project_box
from hjgym.filters.qp import default_solver_options, qp_project

FILTER_NAMES = {
    "smooth_blending": "SmoothBlending (gamma=1)",
    "smooth_least_restrictive": "SmoothLeastRestrictive (eps=0)",
    "least_restrictive": "LeastRestrictive (eps=0)",
    "reach": "ReachabilityController (pi*)",
    "smooth_blending@step": "SmoothBlending (gamma=1), sampled-data (step=0.05 s)",
    "least_restrictive@step": "LeastRestrictive (eps=0), sampled-data (step=0.05 s)",
}
#: the sampled-data rows' control step (the Dubins environment's)
SAMPLED_STEP = 0.05
BATCHES = (1, 16, 256, 4096)
TARGET_LATENCY_US = 50.0
TARGET_THROUGHPUT = 1e6


# ---- timing helpers -----------------------------------------------------------------------------

def median_latency_us(fn, inputs, n_calls: int) -> float:
    """Median wall time of ``fn(*inputs[i])`` + block_until_ready, cycling through the inputs."""
    jax.block_until_ready(fn(*inputs[0]))
    times = []
    for i in range(n_calls):
        args = inputs[i % len(inputs)]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def throughput(fn, xs, us, min_time: float) -> float:
    """Decisions per second of the batched ``fn(xs, us)``: the best of a few timed loops."""
    jax.block_until_ready(fn(xs, us))
    best = 0.0
    for _ in range(5):
        calls, t0 = 0, time.perf_counter()
        while True:
            jax.block_until_ready(fn(xs, us))
            calls += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time / 5 and calls >= 3:
                break
        best = max(best, calls * xs.shape[0] / elapsed)
    return best


def per_call_us(fn, items, repeats: int = 1) -> float:
    """Mean wall time per ``fn(item)`` over the items (numpy work: no device sync needed)."""
    fn(items[0])
    t0 = time.perf_counter()
    for _ in range(repeats):
        for item in items:
            fn(item)
    return (time.perf_counter() - t0) / (repeats * len(items)) * 1e6


def version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "not installed"




# ---- the benchmark ------------------------------------------------------------------------------

def sample_inputs(grid, n: int, rng):
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    xs = rng.uniform(lo, hi, size=(n, len(lo))).astype(np.float32)
    us = rng.uniform(-0.75, 0.75, size=(n, 1)).astype(np.float32)
    return xs, us


def smooth_blending_qps(flt, xs, us):
    """(u_nom, a, c, V) of each smooth-blending projection, a . u <= c (safety, as _ValueFilter.project)."""
    def one(x, u):
        value, _, alpha, beta, _ = flt.linearise(x, jnp.zeros(()))
        return -beta, alpha + flt.gamma * (value - flt.epsilon), value

    a, c, v = jax.jit(jax.vmap(one))(xs, us)
    return np.asarray(us, np.float64), np.asarray(a, np.float64), np.asarray(c, np.float64), np.asarray(v)


def cvxpy_projector(box):
    """The projection as peer libraries write it: a CVXPY problem with parameters, compiled once."""
    import cvxpy as cp

    m = box.lo.shape[0]
    u = cp.Variable(m)
    u_nom, a, c = cp.Parameter(m), cp.Parameter(m), cp.Parameter()
    lo, hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(u - u_nom)), [a @ u <= c, u >= lo, u <= hi])

    def solve(item):
        u_nom.value, a.value, c.value = item[0], item[1], item[2]
        prob.solve()
        return u.value, prob.status

    return solve, prob


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--grid", default="41,101,61", help="Dubins grid shape, comma separated")
    parser.add_argument("--cache", default="/tmp/bench-cache", help="value-function cache folder")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (a smoke run)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    shape = tuple(int(s) for s in args.grid.split(","))
    n_latency = 500 if args.quick else 5000
    min_time = 0.3 if args.quick else 1.5
    n_qp = 200 if args.quick else 2000

    print(f"machine: {cpu_model()}, {__import__('os').cpu_count()} cores; python {sys.version.split()[0]}; "
          f"jax {jax.__version__} ({jax.default_backend()}), jaxlib {version('jaxlib')}, equinox {version('equinox')}, "
          f"numpy {np.__version__}, qpsolvers {version('qpsolvers')}, proxsuite {version('proxsuite')}, "
          f"daqp {version('daqp')}, cvxpy {version('cvxpy')}")
    t0 = time.perf_counter()
    vf = problems.value_function("dubins", grid_shape=shape, directory=args.cache, progress=False)
    print(f"load average at start: {__import__('os').getloadavg()}")
    print(f"value function: dubins on {shape} ({vf.grid.size} nodes), {time.perf_counter() - t0:.1f} s to load/solve, "
          f"BRT fraction {vf.brt_fraction():.3f}")
    dyn = Dubins3D()
    rng = np.random.default_rng(args.seed)
    xs_np, us_np = sample_inputs(vf.grid, 4096, rng)
    singles = [(jnp.asarray(x), jnp.asarray(u)) for x, u in zip(xs_np[:256], us_np[:256], strict=True)]
    singles_np = [(x, u) for x, u in zip(xs_np[:256], us_np[:256], strict=True)]

    # ---- latency and throughput of each filter, for both out-of-domain policies ----
    rows = {}
    for ood in ("error", "clamp"):
        v = vf.with_options(out_of_domain=ood)
        for name in FILTER_NAMES:
            base, _, sampled = name.partition("@")
            flt = make_filter(base, dyn, v, step=SAMPLED_STEP if sampled else None)
            step = jax.jit(lambda x, u, flt=flt: flt(x, u))
            lat = median_latency_us(step, singles, n_latency)
            lat_np = median_latency_us(step, singles_np, n_latency // 2)
            tp = {}
            for b in BATCHES:
                tp[b] = throughput(step, jnp.asarray(xs_np[:b]), jnp.asarray(us_np[:b]), min_time)
            rows[(name, ood)] = (lat, lat_np, tp)
            print(f"[{ood:5s}] {FILTER_NAMES[name]:52s} latency {lat:6.1f} us (numpy inputs {lat_np:6.1f} us); "
                  + ", ".join(f"B={b}: {tp[b]:.3g}/s" for b in BATCHES), flush=True)

    # equinox.filter_jit instead of a closure: the per-call pytree handling costs extra
    sb = make_filter("smooth_blending", dyn, vf)
    fj = eqx.filter_jit(lambda flt, x, u: flt(x, u))
    lat_fj = median_latency_us(lambda x, u: fj(sb, x, u), singles, n_latency // 2)
    print(f"SmoothBlending through eqx.filter_jit(flt, x, u): {lat_fj:.1f} us")

    # ---- where a single decision's time goes ----
    x0, u0 = singles[0]
    parts = {}
    parts["jit dispatch floor (jitted identity on u)"] = median_latency_us(jax.jit(lambda x, u: u), singles,
                                                                          n_latency)
    for ood in ("error", "clamp"):
        v = vf.with_options(out_of_domain=ood)
        parts[f"V(x) lookup [{ood}]"] = median_latency_us(jax.jit(lambda x, u, v=v: v.value(x)), singles, n_latency)
        parts[f"V(x), grad V(x) [{ood}]"] = median_latency_us(
            jax.jit(lambda x, u, v=v: (v.value(x), v.gradient(x))), singles, n_latency)
        flt = make_filter("smooth_blending", dyn, v)
        parts[f"linearise (V, pi*, alpha, beta) [{ood}]"] = median_latency_us(
            jax.jit(lambda x, u, flt=flt: flt.linearise(x, jnp.zeros(()))), singles, n_latency)
        parts[f"SB action only (no FilterInfo outputs) [{ood}]"] = median_latency_us(
            jax.jit(lambda x, u, flt=flt: flt(x, u)[0]), singles, n_latency)
    box = dyn.control_set
    proj = jax.jit(lambda u, a, c: project_box(u, a, c, box))
    parts["exact projection alone (project_box, m=1)"] = median_latency_us(
        proj, [(u, jnp.ones(1), jnp.asarray(0.1)) for _, u in singles], n_latency)
    for k, t in parts.items():
        print(f"  {k:48s} {t:6.1f} us")

    # ---- peers: the smooth-blending QP, one decision at a time ----
    sb = make_filter("smooth_blending", dyn, vf)
    u_nom, a, c, values = smooth_blending_qps(sb, jnp.asarray(xs_np[:n_qp]), jnp.asarray(us_np[:n_qp]))
    items = list(zip(u_nom, a, c, strict=True))
    ours_u, ours_info = jax.jit(lambda x, u: sb(x, u))(jnp.asarray(xs_np[:n_qp]), jnp.asarray(us_np[:n_qp]))
    ours_u = np.asarray(ours_u, np.float64)
    feasible_ours = ~np.asarray(ours_info.fallback)
    active = np.abs(ours_u - u_nom).max(axis=1) > 1e-6
    print(f"SB on {n_qp} random states: projection active in {active.mean():.1%}, set empty (fallback) in "
          f"{(~feasible_ours).mean():.1%}")
    lat_lin = parts["linearise (V, pi*, alpha, beta) [error]"]
    lo, hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
    methods = {}
    for solver in [s for s in ("proxqp", "daqp") if s in qpsolvers.available_solvers]:
        tuned = default_solver_options(solver)

        def checked(it, s=solver):
            r = qp_project(it[0], it[1], it[2], box, solver=s)
            return r.action, r.feasible

        def bare(it, s=solver, opts=tuned):
            x = qpsolvers.solve_qp(np.eye(1), -it[0], it[1][None], np.array([it[2]]), lb=lo, ub=hi, solver=s, **opts)
            return x, x is not None

        def bare_defaults(it, s=solver):
            x = qpsolvers.solve_qp(np.eye(1), -it[0], it[1][None], np.array([it[2]]), lb=lo, ub=hi, solver=s)
            return x, x is not None

        methods[f"qpsolvers + {solver}: qp_project (tuned, KKT-checked)"] = checked
        methods[f"qpsolvers + {solver}: bare solve_qp, tuned settings"] = bare
        methods[f"qpsolvers + {solver}: bare solve_qp, solver defaults"] = bare_defaults
    try:
        solve_cvx, prob = cvxpy_projector(box)
    except ImportError:
        print("cvxpy not installed: its row is skipped")
    else:
        solve_cvx(items[0])

        def cvx(it):
            u, status = solve_cvx(it)
            return u, status == "optimal"

        methods[f"cvxpy {version('cvxpy')} ({prob.solver_stats.solver_name}, parametrised, compiled once)"] = cvx

    feas_items = [it for it, f in zip(items, feasible_ours, strict=True) if f]
    empty_items = [it for it, f in zip(items, feasible_ours, strict=True) if not f]
    peers = {}
    for name, method in methods.items():
        out = [method(it) for it in items]
        ok = np.array([bool(o[1]) for o in out])
        us_peer = np.array([np.full(1, np.nan) if o[0] is None else np.asarray(o[0], np.float64).reshape(1)
                            for o in out])
        both = ok & feasible_ours
        err = float(np.max(np.abs(us_peer[both] - ours_u[both]))) if both.any() else float("nan")
        wrong = int(np.sum(np.abs(us_peer[both] - ours_u[both]).max(axis=1) > 1e-5)) if both.any() else 0
        disagree = int(np.sum(ok != feasible_ours))
        slow = "cvxpy" in name or "defaults" in name or "bare" in name
        cap = max(100, len(items) // (8 if slow else 1))
        t_feas = per_call_us(method, feas_items[:cap]) if feas_items else float("nan")
        t_empty = per_call_us(method, empty_items[: max(20, cap // 4)]) if empty_items else float("nan")
        peers[name] = (t_feas, t_empty, err, wrong, disagree)
        print(f"{name}: {t_feas:.1f} us/solve when feasible, {t_empty:.1f} us when empty; max |du| vs exact "
              f"{err:.2g} ({wrong} answers off by > 1e-5), feasibility verdicts differing {disagree}/{n_qp}",
              flush=True)

    # ---- summary ----
    lat_sb, lat_sb_np, tp_sb = rows[("smooth_blending", "error")]
    print("\n## Per-decision latency and throughput (Dubins 3D, grid " + "x".join(map(str, shape)) + ")\n")
    print("| filter | out_of_domain | latency, median (us) | numpy inputs (us) | "
          + " | ".join(f"B={b} (decisions/s)" for b in BATCHES) + " |")
    print("|---|---|---:|---:|" + "---:|" * len(BATCHES))
    for (name, ood), (lat, lat_np, tp) in rows.items():
        print(f"| {FILTER_NAMES[name]} | {ood} | {lat:.1f} | {lat_np:.1f} | "
              + " | ".join(f"{tp[b]:.3g}" for b in BATCHES) + " |")
    print("\n## Smooth-blending projection: ours against QP peers (per decision)\n")
    print(f"Peers' per decision = the jitted V/gradient/alpha/beta lookup ({lat_lin:.1f} us) + one QP solve of a "
          f"feasible problem. Errors against our float32 exact projection, on the {int(feasible_ours.sum())} of "
          f"{n_qp} random states where the set is non-empty.\n")
    print("| method | solve, feasible (us) | solve, empty set (us) | per decision (us) | ours faster by "
          "(single / batched 4096) | max abs du vs exact | answers off > 1e-5 | feasibility verdicts differing |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| hjgym SmoothBlending: exact projection, whole decision, one state | - | - | {lat_sb:.1f} | 1 "
          "| 0 | 0 | 0 |")
    print(f"| hjgym SmoothBlending: batch of 4096 | - | - | {1e6 / tp_sb[4096]:.3f} | - | 0 | 0 | 0 |")
    for name, (t_feas, t_empty, err, wrong, disagree) in peers.items():
        total = lat_lin + t_feas
        print(f"| {name} | {t_feas:.1f} | {t_empty:.1f} | {total:.1f} | {total / lat_sb:.1f}x / "
              f"{total * tp_sb[4096] / 1e6:.0f}x | {err:.1e} | {wrong} | {disagree} / {n_qp} |")
    print("\n## Where one decision's time goes\n")
    print("| part | median (us) |\n|---|---:|")
    for k, t in parts.items():
        print(f"| {k} | {t:.1f} |")
    print(f"| SmoothBlending via eqx.filter_jit(flt, x, u) | {lat_fj:.1f} |")
    print("\n## Targets\n")
    print(f"* one smooth-blending decision <= {TARGET_LATENCY_US:.0f} us: {lat_sb:.1f} us -> "
          f"{'met' if lat_sb <= TARGET_LATENCY_US else 'MISSED'}")
    print(f"* batched >= {TARGET_THROUGHPUT:.0e} decisions/s: {tp_sb[4096]:.3g}/s at B=4096 -> "
          f"{'met' if tp_sb[4096] >= TARGET_THROUGHPUT else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
