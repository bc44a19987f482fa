"""hjgym's fused grid solver against hj_reachability, on the same problems.

For each case both libraries get the same grid, the same dynamics, the same target values l on
the grid (one array, computed once), the same scheme (WENO5, TVD-RK3, CFL 0.75, Lax-Friedrichs
with the per-node dissipation bound) and the same horizon, with hj_reachability's
``backwards_reachable_tube`` semantics (the numerical Hamiltonian clamped to <= 0) on both
sides. Each solver is compiled first (a warm-up with a very short horizon), then the full
solve is timed in one process, the order alternating between the two libraries.

    python bench/grid_solver.py                     # the three cases, once each
    python bench/grid_solver.py --quick             # small grids, a smoke run
    python bench/grid_solver.py --cases dubins3d_101 --repeats 3

Reported per case: points, RK3 steps, wall time of each, their ratio, ns per grid point per RK
stage (wall / (points * 3 * steps)), max |V_hjgym - V_hj| and the IoU of the BRTs {V <= 0}.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np

import hjgym.reach.grid.solver as grid_solver
from hjgym.dynamics import Blimp4D, ControlAffineDynamics, Dubins3D
from hjgym.problems import get_problem
from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.solver import SolverSettings, evaluate_target, solve
from hjgym.sets import Ball, Box, Sphere

# ---- hj_reachability versions of hjgym's systems ------------------------------------------------


def _hj_set(s):
    """An hjgym input set as an hj_reachability set."""
    if isinstance(s, Box):
        return hj.sets.Box(jnp.asarray(s.lo, jnp.float32), jnp.asarray(s.hi, jnp.float32))
    if isinstance(s, Ball):
        return hj.sets.Ball(jnp.asarray(s.center, jnp.float32), jnp.asarray(s.radius, jnp.float32))
    raise TypeError(f"no hj_reachability counterpart for {type(s).__name__}")


class HJDubins3D(hj.ControlAndDisturbanceAffineDynamics):
    """hjgym's Dubins3D: x' = V sin(phi), y' = V cos(phi), phi' = u (phi from the y axis)."""

    def __init__(self, system: Dubins3D, control_mode="max", disturbance_mode="min"):
        self.speed = jnp.asarray(system.speed, jnp.float32)
        no_disturbance = hj.sets.Box(jnp.zeros(1, jnp.float32), jnp.zeros(1, jnp.float32))
        super().__init__(control_mode, disturbance_mode, _hj_set(system.control_set), no_disturbance)

    def open_loop_dynamics(self, state, time):
        phi = state[2]
        return jnp.array([self.speed * jnp.sin(phi), self.speed * jnp.cos(phi), 0.0])

    def control_jacobian(self, state, time):
        return jnp.array([[0.0], [0.0], [1.0]])

    def disturbance_jacobian(self, state, time):
        return jnp.zeros((3, 1))


class HJBlimp4D(hj.ControlAndDisturbanceAffineDynamics):
    """hjgym's Blimp4D: x' = v cos(theta) + d1, y' = v sin(theta) + d2, z' = u1, theta' = u2."""

    def __init__(self, system: Blimp4D, control_mode="max", disturbance_mode="min"):
        self.speed = jnp.asarray(system.speed, jnp.float32)
        super().__init__(control_mode, disturbance_mode, _hj_set(system.control_set),
                         _hj_set(system.disturbance_set))

    def open_loop_dynamics(self, state, time):
        theta = state[3]
        return jnp.array([self.speed * jnp.cos(theta), self.speed * jnp.sin(theta), 0.0, 0.0])

    def control_jacobian(self, state, time):
        return jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])

    def disturbance_jacobian(self, state, time):
        return jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0]])


HJ_SYSTEMS = {Dubins3D: HJDubins3D, Blimp4D: HJBlimp4D}


def hj_grid(grid: Grid):
    """hjgym's grid in hj_reachability (periodic dims exclude the upper end on both sides)."""
    domain = hj.sets.Box(np.asarray(grid.lo, np.float32), np.asarray(grid.hi, np.float32))
    return hj.Grid.from_lattice_parameters_and_boundary_conditions(domain, grid.shape,
                                                                   periodic_dims=tuple(grid.periodic_dims))


# ---- cases ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Case:
    name: str
    description: str
    dynamics: ControlAffineDynamics
    grid: Grid
    target: Callable
    horizon: float


def make_cases(quick: bool) -> dict[str, Case]:
    dubins, blimp = get_problem("dubins"), get_problem("blimp")
    shapes = {"dubins3d_101": (101, 101, 101), "dubins_paper": dubins.grid.shape, "blimp_paper": blimp.grid.shape}
    if quick:
        shapes = {"dubins3d_101": (41, 41, 41), "dubins_paper": (41, 61, 41), "blimp_paper": (21, 21, 13, 11)}
    classic = Grid((-1.0, -1.0, -math.pi), (1.0, 1.0, math.pi), shapes["dubins3d_101"], periodic_dims=(2,))
    return {
        "dubins3d_101": Case("dubins3d_101", "Dubins avoid a disk r=0.5 at the origin, [-1,1]^2 x [-pi,pi), 2 s",
                             Dubins3D(), classic, Sphere((0.0, 0.0), 0.5, dims=(0, 1)), 2.0),
        "dubins_paper": Case("dubins_paper", "get_problem('dubins'): Turtlebot arena obstacles, 1 s",
                             dubins.dynamics, dubins.with_grid(shapes["dubins_paper"]).grid, dubins.target, 1.0),
        "blimp_paper": Case("blimp_paper", "get_problem('blimp'): sphere obstacles, 0.5 s",
                            blimp.dynamics, blimp.with_grid(shapes["blimp_paper"]).grid, blimp.target, 0.5),
    }


# ---- the two solvers -----------------------------------------------------------------------------

HJGYM_SETTINGS = SolverSettings(scheme="weno5", integrator="rk3", dissipation="local", cfl=0.75,
                                semantics="hj_reachability", boundary="extrapolate_away_from_zero")
HJ_SETTINGS = hj.SolverSettings.with_accuracy("very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)


def run_hjgym(case: Case, l_grid: np.ndarray, horizon: float):
    """(wall s, CPU s of this process, V(., 0), solver stats)."""
    cpu, started = time.process_time(), time.perf_counter()
    vf = solve(case.dynamics, case.grid, l_grid, horizon, "safety", settings=HJGYM_SETTINGS, progress=False)
    values = np.asarray(vf.values[0])  # V(., t = 0), already on the host
    return time.perf_counter() - started, time.process_time() - cpu, values, vf.metadata["stats"]


def run_hj(case: Case, hj_dyn, hjg, l_grid: np.ndarray, horizon: float):
    """(wall s, CPU s of this process, V(., 0))."""
    values = jnp.asarray(l_grid)
    jax.block_until_ready(values)
    cpu, started = time.process_time(), time.perf_counter()
    out = hj.step(HJ_SETTINGS, hj_dyn, hjg, 0.0, values, -horizon, progress_bar=False)
    out = jax.block_until_ready(out)
    elapsed, cpu = time.perf_counter() - started, time.process_time() - cpu
    return elapsed, cpu, np.asarray(out)


def hj_step_count(hj_dyn, hjg, horizon: float) -> tuple[int, float]:
    """The number of RK steps hj.step takes, replaying its float32 time loop.

    hj_reachability's step is CFL / max_x sum_i alpha_i(x) / dx_i with alpha from
    ``partial_max_magnitudes`` (state-dependent only for control-affine systems, so every step
    but the last has the same size), clipped to the time left; time is a float32.
    """
    states = hjg.states.reshape(-1, hjg.ndim)
    alpha = jax.vmap(lambda x: hj_dyn.partial_max_magnitudes(x, 0.0, 0.0, None))(states)
    bound = 1.0 / jnp.max(jnp.sum(alpha / jnp.array(hjg.spacings), -1))
    dt = np.float32(HJ_SETTINGS.CFL_number * bound)
    t, target, steps = np.float32(0.0), np.float32(-horizon), 0
    while abs(target - t) > 0:
        t = np.float32(t - min(dt, np.float32(abs(target - t))))
        steps += 1
    return steps, float(dt)


# ---- the XLA loop structure of one hjgym step ----------------------------------------------------


@contextlib.contextmanager
def _capture_advance(sink: list):
    """Record the kernel and the arguments of hjgym's first advance call (solver internals)."""
    original = grid_solver.build_advance

    def build(spec):
        advance = original(spec)

        def recorded(*args):
            if not sink:
                sink.append((advance, args))
            return advance(*args)

        return recorded

    grid_solver.build_advance = build
    try:
        yield
    finally:
        grid_solver.build_advance = original


def fusion_counts(case: Case, l_grid: np.ndarray) -> dict | None:
    """Loops (XLA fusions) in the compiled hjgym kernel: in all, and per RK stage (cond branch)."""
    sink: list = []
    try:
        with _capture_advance(sink):
            solve(case.dynamics, case.grid, l_grid, 1e-3, "safety", settings=HJGYM_SETTINGS, progress=False)
        advance, args = sink[0]
        text = advance.lower(*args).compile().as_text()
    except Exception as exc:  # optional diagnostic: never fail the benchmark over it
        print(f"  (fusion count unavailable: {type(exc).__name__}: {exc})")
        return None
    computations = re.split(r"\n(?=\S)", text)
    fusion = re.compile(r"%(\S+) = (\S+) fusion\(")
    total = sum(len(fusion.findall(c)) for c in computations)
    # the RK stages are the branches of the conditionals in the fori_loop body; take the first
    stage = next((c for c in computations if "branch_1_fun" in c and fusion.search(c) and "while/body" in c), "")
    kinds = [(name.rsplit(".", 1)[0] if name.rsplit(".", 1)[-1].isdigit() else name, shape)
             for name, shape in fusion.findall(stage)]
    return {"total": total, "per_stage": len(kinds), "per_stage_kinds": kinds}


# ---- the benchmark -------------------------------------------------------------------------------


def iou(a: np.ndarray, b: np.ndarray) -> float:
    inter = np.logical_and(a, b).sum()
    union = np.logical_or(a, b).sum()
    return float(inter / union) if union else 1.0


def where_differs(case: Case, v_ours: np.ndarray, v_hj: np.ndarray, l_grid: np.ndarray) -> str:
    diff = np.abs(v_ours - v_hj)
    idx = np.unravel_index(int(np.argmax(diff)), diff.shape)
    coords = [float(case.grid.coordinate_vector(i)[j]) for i, j in enumerate(idx)]
    near = np.abs(v_hj) < 0.05
    interior = tuple(slice(3, n - 3) if not p else slice(None) for n, p in zip(case.grid.shape, case.grid.is_periodic,
                                                                                  strict=True))
    return (f"max at index {tuple(int(i) for i in idx)} = state {np.round(coords, 3).tolist()} "
            f"(V_hj {v_hj[idx]:.4f}, V_hjgym {v_ours[idx]:.4f}, l {l_grid[idx]:.4f}); "
            f"max |dV| where |V| < 0.05: {diff[near].max() if near.any() else 0.0:.2e}; "
            f"max |dV| 3+ nodes from the non-periodic edges: {diff[interior].max():.2e}; "
            f"mean |dV| {diff.mean():.2e}; BRT sizes {int((v_ours <= 0).sum())} / {int((v_hj <= 0).sum())}, "
            f"nodes in one BRT only: {int(((v_ours <= 0) != (v_hj <= 0)).sum())}")


def bench_case(case: Case, repeats: int, order_offset: int, warmup_horizon: float, count_fusions: bool,
               save: str | None = None) -> dict:
    points = case.grid.size
    print(f"\n== {case.name}: {case.description}")
    print(f"   grid {'x'.join(map(str, case.grid.shape))} = {points:,} points, periodic dims {case.grid.periodic_dims}")
    l_grid = evaluate_target(case.target, case.grid)  # the same array goes to both solvers
    hj_dyn = HJ_SYSTEMS[type(case.dynamics)](case.dynamics)
    hjg = hj_grid(case.grid)
    coord_err = max(float(np.max(np.abs(np.asarray(a, np.float64) - b)))
                    for a, b in zip(hjg.coordinate_vectors, case.grid.coordinate_vectors(), strict=True))
    print(f"   grids agree node for node: max coordinate difference {coord_err:.1e}")

    # warm-up: compile both (hj.step's horizon and hjgym's step count are traced, so a short
    # horizon compiles the same programs that the full solve runs)
    t0 = time.perf_counter()
    run_hj(case, hj_dyn, hjg, l_grid, warmup_horizon)
    t1 = time.perf_counter()
    run_hjgym(case, l_grid, warmup_horizon)
    t2 = time.perf_counter()
    print(f"   warm-up ({warmup_horizon} s horizon, compile included): hj {t1 - t0:.1f} s, hjgym {t2 - t1:.1f} s")

    hj_steps, hj_dt = hj_step_count(hj_dyn, hjg, case.horizon)
    hj_times, ours_times, hj_cpu, ours_cpu = [], [], [], []
    v_hj = v_ours = stats = None
    for r in range(repeats):
        hj_first = (r + order_offset) % 2 == 0
        for which in (("hj", "hjgym") if hj_first else ("hjgym", "hj")):
            if which == "hj":
                wall, cpu, v_hj = run_hj(case, hj_dyn, hjg, l_grid, case.horizon)
                hj_times.append(wall)
                hj_cpu.append(cpu)
            else:
                wall, cpu, v_ours, stats = run_hjgym(case, l_grid, case.horizon)
                ours_times.append(wall)
                ours_cpu.append(cpu)
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
            print(f"   run {r + 1}/{repeats} {which:>5}: {wall:8.2f} s wall, {cpu:8.2f} s CPU   "
                  f"(1-min load average {load:.2f})", flush=True)
    steps = int(stats["steps"])
    hj_wall, ours_wall = min(hj_times), min(ours_times)
    diff = float(np.max(np.abs(v_ours - v_hj)))
    result = {
        "case": case.name,
        "grid": "x".join(map(str, case.grid.shape)),
        "points": points,
        "horizon": case.horizon,
        "steps": steps,
        "hj_steps": hj_steps,
        "dt_hjgym": float(stats["dt_max"]),
        "dt_hj": hj_dt,
        "hj_s": hj_wall,
        "hjgym_s": ours_wall,
        "hj_all": hj_times,
        "hjgym_all": ours_times,
        "ratio": hj_wall / ours_wall,
        "hj_cpu_s": min(hj_cpu),
        "hjgym_cpu_s": min(ours_cpu),
        "cpu_ratio": min(hj_cpu) / min(ours_cpu),
        "hj_ns": hj_wall / (points * 3 * hj_steps) * 1e9,
        "hjgym_ns": ours_wall / (points * 3 * steps) * 1e9,
        "max_dv": diff,
        "iou": iou(v_ours <= 0, v_hj <= 0),
    }
    print(f"   steps: hjgym {steps} (dt {result['dt_hjgym']:.6f}), hj {hj_steps} (dt {hj_dt:.6f})")
    print(f"   |dV|: {where_differs(case, v_ours, v_hj, l_grid)}")
    if save:
        path = Path(save) / f"{case.name}.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, l=l_grid, v_hj=v_hj, v_hjgym=v_ours)
        print(f"   saved l, v_hj, v_hjgym to {path}")
    if count_fusions:
        counts = fusion_counts(case, l_grid)
        if counts is not None:
            result["fusions"] = counts
            print(f"   hjgym compiled kernel: {counts['total']} fusions in all, {counts['per_stage']} per RK stage: "
                  + ", ".join(f"{n} x {name} -> {shape}" for (name, shape), n in
                              Counter(counts["per_stage_kinds"]).items()))
    print(f"   => hj {hj_wall:.2f} s, hjgym {ours_wall:.2f} s, {result['ratio']:.1f}x; "
          f"CPU time {result['hj_cpu_s']:.1f} s / {result['hjgym_cpu_s']:.1f} s = {result['cpu_ratio']:.1f}x; "
          f"ns/point/stage hj {result['hj_ns']:.1f}, hjgym {result['hjgym_ns']:.2f}; "
          f"max|dV| {diff:.2e}, IoU {result['iou']:.5f}", flush=True)
    return result


def print_table(results: list[dict]) -> None:
    head = ("| case | grid | points | steps | hj_reachability (s) | hjgym (s) | speed-up | "
            "CPU-time ratio | hj ns/pt/stage | hjgym ns/pt/stage | max abs dV | BRT IoU |")
    print("\n" + head)
    print("|" + "---|" * 12)
    for r in results:
        steps = str(r["steps"]) if r["steps"] == r["hj_steps"] else f"{r['steps']} (hj {r['hj_steps']})"
        print(f"| {r['case']} | {r['grid']} | {r['points']:,} | {steps} | {r['hj_s']:.2f} | {r['hjgym_s']:.2f} | "
              f"{r['ratio']:.1f}x | {r['cpu_ratio']:.1f}x | {r['hj_ns']:.1f} | {r['hjgym_ns']:.2f} | "
              f"{r['max_dv']:.1e} | {r['iou']:.5f} |")
    print("\nTargets: speed-up >= 10x, BRT IoU >= 0.999, max |dV| < 1e-4.")
    for r in results:
        checks = [f"speed-up {'ok' if r['ratio'] >= 10 else 'MISSED'}",
                  f"IoU {'ok' if r['iou'] >= 0.999 else 'MISSED'}",
                  f"max|dV| {'ok' if r['max_dv'] < 1e-4 else 'MISSED'}"]
        print(f"  {r['case']}: " + ", ".join(checks))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=["dubins3d_101", "dubins_paper", "blimp_paper"],
                        help="cases to run: dubins3d_101, dubins_paper, blimp_paper")
    parser.add_argument("--repeats", type=int, default=1, help="timed runs of each solver per case (best reported)")
    parser.add_argument("--quick", action="store_true", help="small grids, for a smoke run")
    parser.add_argument("--warmup-horizon", type=float, default=1e-3,
                        help="horizon (s) of the compile run; one or two RK steps")
    parser.add_argument("--no-fusions", action="store_true", help="skip counting the fusions of the hjgym kernel")
    parser.add_argument("--save", metavar="DIR", help="save l and both value functions per case to DIR/<case>.npz")
    args = parser.parse_args(argv)
    cases = make_cases(args.quick)
    unknown = [c for c in args.cases if c not in cases]
    if unknown:
        parser.error(f"unknown case(s) {unknown}; expected some of {sorted(cases)}")
    print(f"jax {jax.__version__} ({jax.default_backend()}, {jax.device_count()} device(s)), "
          f"hj_reachability {getattr(hj, '__version__', '?')}, numpy {np.__version__}, python {sys.version.split()[0]}")
    results = [bench_case(cases[name], args.repeats, i, args.warmup_horizon, not args.no_fusions, args.save)
               for i, name in enumerate(args.cases)]
    print_table(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
