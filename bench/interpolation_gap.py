"""How high can the interpolated V be inside an obstacle? The safety level's interpolation gap.

V <= l holds at the grid nodes (the solver enforces it), not between them: a filter that rides V = c
keeps l > 0 only if c exceeds max{V(x) : l(x) <= 0}. This samples states with |l| < 0.1 uniformly in
the domain and prints that maximum, max(V - l), and the safe level of the sampled-data filters at 0.05 s.

    python bench/interpolation_gap.py dubins 41x101x61
    python bench/interpolation_gap.py dubins            # the paper grid (about 70 s to solve, cached)
    python bench/interpolation_gap.py blimp 41x41x21x11
"""
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import hjgym
from hjgym.filters.level import cached_safe_level
from hjgym.problems import cache_dir, get_problem

CACHE = cache_dir()
name = sys.argv[1]
shape = tuple(int(s) for s in sys.argv[2].split("x")) if len(sys.argv) > 2 else None
p = get_problem(name)
if shape:
    p = p.with_grid(shape)
t0 = time.perf_counter()
vf = hjgym.value_function(p, progress=False, directory=CACHE, out_of_domain="clamp")
print(name, p.grid.shape, "vf", round(time.perf_counter() - t0), "s", flush=True)
lvl = cached_safe_level(p.dynamics, vf, p.target, 0.05, CACHE)
print("level", lvl.level, flush=True)
rng = np.random.default_rng(0)
lo, hi = np.asarray(p.grid.lo), np.asarray(p.grid.hi)
val = jax.jit(jax.vmap(lambda x: vf.value(x)))
lf = jax.jit(jax.vmap(p.target))
worst_v_inside, worst_gap, n = -np.inf, -np.inf, 0
for _ in range(40):
    x = rng.uniform(lo, hi, (200_000, len(lo))).astype(np.float32)
    l = np.asarray(lf(jnp.asarray(x)))
    keep = np.abs(l) < 0.1
    x, l = x[keep], l[keep]
    v = np.asarray(val(jnp.asarray(x)))
    n += len(x)
    if (l <= 0).any():
        worst_v_inside = max(worst_v_inside, float(v[l <= 0].max()))
    worst_gap = max(worst_gap, float((v - l).max()))
print(f"{n} samples with |l| < 0.1: max V where l <= 0: {worst_v_inside:+.5f}; max V - l: {worst_gap:+.5f}; "
      f"level {lvl.level}; spacings {p.grid.spacings}", flush=True)
