"""Time per filter decision: the filters' own arithmetic against the wrapper's call.

The paper orders computation time: pi* cheapest, LR the cheapest filter, SLR and SB above it.
Here, for each filter (continuous-time as in the paper, and sampled-data at the env's step),
per decision:

* compute, one state: the filter's own arithmetic for one state at a time, the call overhead
  amortised (`lax.map` over the states inside one jitted call);
* compute, batched: the same states in one vmapped call (what the vector wrappers run), per state;
* wrapper call: what a board's "filter ms/step" column measures, the jitted decision of
  `SafetyFilterWrapper` called from Python for one state, with its results brought to the host.

Jitted filters evaluate every branch (a `jnp.where` between the nominal action, the projection and
pi*), so a filter's compute does not depend on whether it intervenes. Taking only the branch that
runs with `lax.cond` was tried (bench/patches/filters_lax_cond.diff) and not adopted: under vmap a
cond with a batched predicate becomes a select whose operands are all broadcast to the batch,
the value function's arrays included (bench/RESULTS.md).

The states are drawn near the value function's zero level, where filters act (V in (0, 0.3)),
with random nominal actions in the control box; ``switched`` is the share of them on which LR
leaves the nominal action.

    python bench/filter_step_time.py [--envs dubins,blimp_walls] [--states 2000]
"""

from __future__ import annotations

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import hjgym
from hjgym._machine import cpu_model
from hjgym.filters import make_filter
from hjgym.problems import get_problem
from hjgym.wrappers.safety_filter import _compiled, _host_info

FILTERS = [("pi*", "reach", {}), ("LR", "least_restrictive", {}), ("SLR", "smooth_least_restrictive", {}),
           ("SB gamma=2", "smooth_blending", {"gamma": 2.0})]
ENV_STEP = {"dubins": 0.05, "blimp_walls": 0.05, "blimp": 0.05}


def _states(problem, vf, n, rng):
    lo, hi = np.asarray(problem.grid.lo), np.asarray(problem.grid.hi)
    out = []
    while sum(len(o) for o in out) < n:
        x = rng.uniform(lo, hi, (20 * n, len(lo))).astype(np.float32)
        v = np.asarray(vf.value(x))
        out.append(x[(v > 0.0) & (v < 0.3)])
    x = np.concatenate(out)[:n]
    pts = np.asarray(problem.dynamics.control_set.extreme_points())
    u = rng.uniform(pts.min(0), pts.max(0), (n, pts.shape[1])).astype(np.float32)
    return x, u


def _best(fn, repeats=5):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def _measure(flt, vf, xs, us, wrapper_calls: int):
    """(compute one state, compute batched, wrapper call) in seconds per decision."""
    n = len(xs)
    X, U, T = jnp.asarray(xs), jnp.asarray(us), jnp.zeros(n, jnp.float32)

    # the filter is an argument, not a closure: its arrays stay data (as constants, XLA would
    # fold the value function's arrays at compile time)
    @eqx.filter_jit
    def one_at_a_time(f, X, U, T):
        return jax.lax.map(lambda z: f(z[0], z[1], z[2])[0], (X, U, T))

    @eqx.filter_jit
    def batched(f, X, U, T):
        return f(X, U, T)[0]

    assert np.allclose(np.asarray(one_at_a_time(flt, X, U, T)), np.asarray(batched(flt, X, U, T)), atol=1e-5)
    c_one = _best(lambda: one_at_a_time(flt, X, U, T).block_until_ready()) / n
    c_batch = _best(lambda: batched(flt, X, U, T).block_until_ready()) / n
    decide = _compiled(flt)

    def calls():
        for i in range(wrapper_calls):
            u, info, _ = decide(xs[i % n], us[i % n], np.float32(0.0))
            np.asarray(u)
            _host_info(info)

    calls()  # compile
    return c_one, c_batch, _best(calls, 3) / wrapper_calls


def bench_env(name: str, n: int, wrapper_calls: int):
    problem = get_problem(name)
    vf = hjgym.value_function(name, progress=False, out_of_domain="clamp")
    xs, us = _states(problem, vf, n, np.random.default_rng(0))
    rows = []
    for step in (None, ENV_STEP[name]):
        for label, fname, kw in FILTERS:
            flt = make_filter(fname, problem.dynamics, vf, mode="safety", step=step, **kw)
            c_one, c_batch, wrapper = _measure(flt, vf, xs, us, wrapper_calls)
            switched = None
            if fname == "least_restrictive":
                _, info = flt(jnp.asarray(xs), jnp.asarray(us))
                switched = float(np.mean(np.asarray(info.branch) != 0))
            rows.append((name, "paper (continuous)" if step is None else f"sampled {step:g} s", label,
                         c_one * 1e6, c_batch * 1e6, wrapper * 1e6, switched))
            print(f"{name:12s} {rows[-1][1]:18s} {label:11s} compute {c_one * 1e6:6.2f} us (batched "
                  f"{c_batch * 1e6:5.2f})  wrapper call {wrapper * 1e6:6.1f} us", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", default="dubins,blimp_walls")
    ap.add_argument("--states", type=int, default=2000)
    ap.add_argument("--wrapper-calls", type=int, default=2000)
    args = ap.parse_args()
    rows = []
    for name in args.envs.split(","):
        rows += bench_env(name, args.states, args.wrapper_calls)
    print(f"\n{cpu_model()}, {jax.__version__=}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n")
    print("| problem | filter form | filter | compute, one state (us) | compute, batched (us per state) | "
          "wrapper call (us) | LR switched |")
    print("|---|---|---|---:|---:|---:|---:|")
    for name, form, label, c1, cb, w, sw in rows:
        share = "" if sw is None else f"{100 * sw:.0f}%"
        print(f"| {name} | {form} | {label} | {c1:.2f} | {cb:.3f} | {w:.0f} | {share} |")


if __name__ == "__main__":
    main()
