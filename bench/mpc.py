"""Milliseconds per control step of hjgym's sampling MPC (MPPI in JAX) against NumPy.

The NumPy reference is the same algorithm written with NumPy arrays: the same perturbations
(drawn once from NumPy's generator), projection onto the control box, rollouts vectorised over the
samples and looped over the horizon with the same integrator, the same costs and the softmin
average. Before timing, both are fed the same perturbations and must return the same plan
(to float32 round-off). A control step is one MPPI update of a warm-started plan from a state,
with the first action back on the host: ``jax.block_until_ready`` for JAX (compiled beforehand).
JAX is timed twice: with the rollouts' sin/cos as polynomials (``trig="polynomial"``, the default,
`hjgym.baselines.polytrig`) and as XLA's own (``trig="xla"``); the time of drawing the noise alone
is reported too. The shooting MPC of the Dubins car is timed as well (the demo's budget is 2 ms a
step). The machine is shared: the load averages before and after are printed with the table, and
the ratios (same process, interleaved) are the numbers to compare.

    python bench/mpc.py                 # blimp and rocket at (256, 20), (1024, 30), (4096, 50)
    python bench/mpc.py --quick         # the smallest size only
    python bench/mpc.py --write bench/_mpc_results.md
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from hjgym._machine import cpu_model
from hjgym._math import sincos
from hjgym.baselines import make_cost
from hjgym.baselines.factory import MPPI_PRESETS, SHOOTING_PRESETS
from hjgym.baselines.mppi import MPPIConfig, mppi_step, mppi_update, sample_noise
from hjgym.baselines.shooting import ShootingConfig, shooting_update
from hjgym.dynamics import Blimp4D, Dubins3D, Rocket6D

SIZES = ((256, 20), (1024, 30), (4096, 50))


# ---- the NumPy reference ------------------------------------------------------------------------
def blimp_f(x, u, v=2.0):
    return np.stack([v * np.cos(x[:, 3]), v * np.sin(x[:, 3]), u[:, 0], u[:, 1]], axis=1)


def rocket_f(x, u, alpha=0.3, g=9.81):
    c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
    return np.stack([x[:, 3], x[:, 4], x[:, 5], c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1] - g,
                     alpha * u[:, 0]], axis=1)


BLIMP_GOAL = np.array([7.0, 7.0, 3.0], np.float32)


def blimp_stage(x, u):
    return np.sqrt(np.sum((x[:, :3] - BLIMP_GOAL) ** 2, axis=1) + 1e-12)


def rocket_stage(x, u):
    return np.sqrt(np.sum(u * u, axis=1) + 1e-12) + np.sqrt((np.abs(x[:, 0]) - 20.0) ** 2
                                                            + (np.abs(x[:, 1]) - 20.0) ** 2)


def np_step(f, x, u, h, scheme):
    if scheme == "euler":
        return x + h * f(x, u)
    k1 = f(x, u)
    k2 = f(x + 0.5 * h * k1, u)
    k3 = f(x + 0.5 * h * k2, u)
    k4 = f(x + h * k3, u)
    return x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def numpy_mppi(f, stage, lo, hi, config: MPPIConfig, dt, x0, plan, eps):
    """The MPPI update in NumPy (float32), as `hjgym.baselines.mppi.mppi_step` computes it."""
    controls = np.clip(plan[None] + eps, lo, hi)
    k, h = controls.shape[:2]
    x = np.broadcast_to(x0, (k, x0.shape[0])).astype(np.float32)
    costs = np.zeros(k, np.float32)
    for i in range(h):
        x = np_step(f, x, controls[:, i], dt, config.integrator)
        costs += stage(x, controls[:, i])
    w = np.exp(-(costs - costs.min()) / config.temperature)
    w /= w.sum()
    return np.tensordot(w, controls, axes=1).astype(np.float32)


# ---- cases -----------------------------------------------------------------------------------
CASES = {
    "blimp": dict(dynamics=Blimp4D(), f=blimp_f, stage=blimp_stage, cost="blimp_goal", preset="hjgym/Blimp-v0",
                  x0=np.array([2.0, 2.0, 2.0, 0.7], np.float32), dt=0.05),
    "rocket": dict(dynamics=Rocket6D(), f=rocket_f, stage=rocket_stage, cost="rocket_landing",
                   preset="hjgym/RocketLanding-v0", x0=np.array([-70.0, 80.0, 0.0, 0.0, 0.0, 0.0], np.float32),
                   dt=0.01),
}


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_case(name: str, samples: int, horizon: int, repeats: int) -> dict:
    case = CASES[name]
    preset = {k: v for k, v in MPPI_PRESETS[case["preset"]].items() if k in MPPIConfig.__dataclass_fields__}
    config = MPPIConfig(**{**preset, "samples": samples, "horizon": horizon, "dt": case["dt"]})
    dyn, cost, x0, dt = case["dynamics"], make_cost(case["cost"]), case["x0"], case["dt"]
    lo, hi = np.asarray(dyn.control_set.lo), np.asarray(dyn.control_set.hi)
    m = dyn.control_dim
    rng = np.random.default_rng(0)
    plan = (rng.uniform(lo, hi, (horizon, m)) * 0.3).astype(np.float32)
    sigma = np.float32(config.noise) * (hi - lo) / 2
    eps = (sigma * rng.standard_normal((samples, horizon, m))).astype(np.float32)
    eps[0] = 0.0

    # the same perturbations: the same plan
    step = jax.jit(lambda x, p, e: mppi_step(dyn, cost, config, dt, x, p, e)[0])
    ref = numpy_mppi(case["f"], case["stage"], lo, hi, config, dt, x0, plan, eps)
    got = np.asarray(step(x0, plan, eps))
    scale = np.max(hi - lo)
    agree = float(np.max(np.abs(ref - got)) / scale)

    key = jax.random.key(0)
    jplan = jnp.asarray(plan)
    xla = config.replace(trig="xla")
    for c in (config, xla):
        jax.block_until_ready(mppi_update(dyn, cost, c, dt, x0, jplan, key))  # compile
    noise = jax.jit(lambda k: sample_noise(dyn.control_set, config, (horizon, m), k))
    jax.block_until_ready(noise(key))

    def jax_step(c=config):
        new, _ = mppi_update(dyn, cost, c, dt, x0, jplan, key)
        return np.asarray(new[0])

    def numpy_step():
        e = (sigma * rng.standard_normal((samples, horizon, m))).astype(np.float32)
        e[0] = 0.0
        return numpy_mppi(case["f"], case["stage"], lo, hi, config, dt, x0, plan, e)[0]

    np_repeats = max(3, repeats // 4) if samples * horizon > 100_000 else repeats
    jax_ms, xla_ms, numpy_ms = [], [], []
    for _ in range(3):  # interleaved rounds, so that a change of load hits all three alike
        jax_ms.append(_median_ms(jax_step, repeats))
        xla_ms.append(_median_ms(lambda: jax_step(xla), repeats))
        numpy_ms.append(_median_ms(numpy_step, np_repeats))
    jax_ms, xla_ms, numpy_ms = (statistics.median(v) for v in (jax_ms, xla_ms, numpy_ms))
    noise_ms = _median_ms(lambda: jax.block_until_ready(noise(key)), repeats)
    return {"system": name, "samples": samples, "horizon": horizon, "integrator": config.integrator,
            "jax_ms": jax_ms, "xla_trig_ms": xla_ms, "noise_ms": noise_ms, "numpy_ms": numpy_ms,
            "ratio": numpy_ms / jax_ms, "trig_ratio": xla_ms / jax_ms, "max_rel_diff": agree}


def bench_shooting(repeats: int) -> dict:
    preset = {k: v for k, v in SHOOTING_PRESETS["hjgym/DubinsClutter-v0"].items() if k != "cost"}
    config = ShootingConfig(**preset)
    dyn, cost = Dubins3D(), make_cost("dubins_goal")
    x0 = jnp.array([1.0, 0.6, 0.1], jnp.float32)
    plan = jnp.zeros((config.horizon, 1), jnp.float32)
    jax.block_until_ready(shooting_update(dyn, cost, config, config.dt, x0, plan))

    def run():
        new, _ = shooting_update(dyn, cost, config, config.dt, x0, plan)
        return np.asarray(new[0])

    return {"horizon": config.horizon, "iterations": config.iterations, "candidates": config.candidates,
            "ms": _median_ms(run, repeats)}


def bench_trig(repeats: int, k: int = 4096) -> dict:
    """cos + sin of k float32 numbers in XLA and in NumPy: the dynamics' dominant cost."""
    x = np.random.default_rng(0).uniform(-3, 3, k).astype(np.float32)
    f = jax.jit(lambda v: jnp.cos(v) + jnp.sin(v))
    xj = jnp.asarray(x)
    jax.block_until_ready(f(xj))
    g = jax.jit(lambda v: sum(sincos(v)))
    jax.block_until_ready(g(xj))
    jax_us = 1e3 * _median_ms(lambda: jax.block_until_ready(f(xj)), repeats * 10)
    poly_us = 1e3 * _median_ms(lambda: jax.block_until_ready(g(xj)), repeats * 10)
    numpy_us = 1e3 * _median_ms(lambda: np.cos(x) + np.sin(x), repeats * 10)
    return {"k": k, "jax_us": jax_us, "poly_us": poly_us, "numpy_us": numpy_us}




def report(rows, shooting, trig, args, loads) -> str:
    import importlib.metadata as md

    versions = ", ".join(f"{p} {md.version(p)}" for p in ("jax", "numpy", "equinox"))
    lines = [
        "## Sampling MPC: JAX MPPI against NumPy (`bench/mpc.py`)",
        "",
        f"Command: `python bench/mpc.py{' --quick' if args.quick else ''} --repeats {args.repeats}`; "
        f"{datetime.date.today().isoformat()}; CPU: {cpu_model()}, {os.cpu_count()} cores (shared); "
        f"JAX backend {jax.default_backend()}; {versions}; Python {platform.python_version()}; "
        f"load average (1 min) {loads[0]:.1f} before, {loads[1]:.1f} after.",
        "",
        "One control step = one MPPI update of a warm-started plan (samples x horizon rollouts, softmin "
        "average) with the first action on the host; per column the median of three interleaved rounds "
        "of medians of repeated calls after compilation. JAX: the default, rollouts with polynomial "
        "sin/cos (`hjgym.baselines.polytrig`); JAX, XLA trig: `MPPIConfig(trig=\"xla\")`; noise: "
        "drawing the perturbations alone (threefry, part of the JAX step). `max rel diff`: the largest "
        "difference between the default JAX plan and the NumPy one given the same perturbations, "
        "relative to the control range.",
        "",
        "| system | samples | horizon | integrator | JAX ms/step | JAX, XLA trig | of which noise | NumPy ms/step "
        "| NumPy / JAX | XLA trig / JAX | max rel diff |",
        "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r['system']} | {r['samples']} | {r['horizon']} | {r['integrator']} | {r['jax_ms']:.2f} | "
                     f"{r['xla_trig_ms']:.2f} | {r['noise_ms']:.2f} | {r['numpy_ms']:.2f} | {r['ratio']:.1f}x | "
                     f"{r['trig_ratio']:.1f}x | {r['max_rel_diff']:.1e} |")
    lines += ["", f"Shooting MPC (Dubins preset: horizon {shooting['horizon']}, {shooting['iterations']} "
              f"gradient iterations, {shooting['candidates']} candidates): {shooting['ms']:.2f} ms per control step.",
              "",
              f"For scale: cos + sin of {trig['k']} float32 numbers take {trig['jax_us']:.1f} us in XLA (one jitted "
              f"call, dispatch included), {trig['poly_us']:.1f} us as `hjgym._math.sincos` and "
              f"{trig['numpy_us']:.1f} us in NumPy; each RK4 step of the blimp evaluates them four times per sample.",
              ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="only (256, 20)")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--systems", nargs="+", default=sorted(CASES), choices=sorted(CASES))
    parser.add_argument("--write", metavar="FILE", default=None, help="write the markdown table to FILE")
    args = parser.parse_args(argv)
    sizes = SIZES[:1] if args.quick else SIZES
    loads = [os.getloadavg()[0]]
    rows = []
    for name in args.systems:
        for samples, horizon in sizes:
            r = bench_case(name, samples, horizon, args.repeats)
            rows.append(r)
            print(f"{name:7s} K={samples:5d} H={horizon:3d}: JAX {r['jax_ms']:8.2f} ms "
                  f"(XLA trig {r['xla_trig_ms']:8.2f}, noise {r['noise_ms']:6.2f})  "
                  f"NumPy {r['numpy_ms']:8.2f} ms  ratio {r['ratio']:6.1f}x  "
                  f"(plans agree to {r['max_rel_diff']:.1e})", flush=True)
            if not r["max_rel_diff"] < 1e-3:
                raise SystemExit(f"{name}: JAX and NumPy plans differ by {r['max_rel_diff']:.2e} of the range")
    shooting = bench_shooting(max(args.repeats, 50))
    print(f"shooting MPC (Dubins preset): {shooting['ms']:.2f} ms per control step")
    trig = bench_trig(args.repeats)
    print(f"cos + sin of {trig['k']} float32: XLA {trig['jax_us']:.1f} us, polynomial {trig['poly_us']:.1f} us, "
          f"NumPy {trig['numpy_us']:.1f} us")
    loads.append(os.getloadavg()[0])
    text = report(rows, shooting, trig, args, loads)
    print()
    print(text)
    if args.write:
        with open(args.write, "w") as fh:
            fh.write(text)
    return 0 if all(math.isfinite(r["ratio"]) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
