"""One fused Runge-Kutta stage of the level-set PDE on XLA.

Each stage reads shifted slices of one padded array (every stencil of every dimension), forms
the Lax-Friedrichs numerical Hamiltonian and the Runge-Kutta combination, and writes one array:
one loop over the grid per stage, which is what makes it fast on a CPU: a solver that
makes one pass per stencil, Hamiltonian term and Runge-Kutta combination streams the grid from
memory dozens of times per step (bench/RESULTS.md). The time
variable is the time to go tau = T - t, so V_tau = H_LF and the solve runs forward in tau:

    H_LF = H(x, (p^- + p^+) / 2) + sum_i alpha_i(x) (p_i^+ - p_i^-) / 2

(Osher & Fedkiw eq. 5.6 with the sign of a backward equation), and after each full step
V <- min(V, l) (the paper's HJI-VI) or, in hj_reachability's form, H_LF <- min(H_LF, 0). In a
reach-avoid problem (Fisac et al. 2015) the step ends with V <- max(min(V, l), -o): reach
{l <= 0} while staying out of the obstacle {o <= 0}; l and o may depend on time, and are then
evaluated at the step's end (`hjgym.reach.grid.fields`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import jax
import jax.numpy as jnp
from jax import lax

from hjgym.reach.grid import schemes

__all__ = ["KernelSpec", "build_advance", "work_shape"]

LANES = 8  # the last axis is padded to a multiple of this, so vector loops have no scalar tail


@dataclass(frozen=True)
class KernelSpec:
    """Everything static about a solve: it keys the compiled kernel."""

    shape: tuple[int, ...]
    inv_dx: tuple[float, ...]
    periodic: tuple[bool, ...]
    scheme: str
    integrator: str
    semantics: str  # "vi" | "hj_reachability"
    boundary: str  # "extrapolate_away_from_zero" | "extrapolate"
    sign: int  # +1 safety, -1 liveness
    pattern: tuple  # GridCoefficients.pattern() with work-layout shapes
    has_disturbance: bool


def work_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    last = shape[-1]
    return (*shape[:-1], int(math.ceil(last / LANES) * LANES))


def to_work_layout(a: jnp.ndarray, shape: tuple[int, ...], edge: bool = True) -> jnp.ndarray:
    """Pad the last axis of a grid (or broadcast) array to the work layout (edge values)."""
    if a.shape[-1] == 1:
        return a
    extra = work_shape(shape)[-1] - shape[-1]
    if extra == 0:
        return a
    return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, extra)], mode="edge")


def _ghosts(v, axis, width_lo, width_hi, periodic, boundary):
    """The ghost slabs below and above ``v`` along ``axis``."""
    n = v.shape[axis]
    take = lambda start, stop: lax.slice_in_dim(v, start, stop, axis=axis)  # noqa: E731
    if periodic:
        if width_hi > n:  # the lane padding of a short last axis: wrap around more than once
            tiled = jnp.concatenate([v] * (-(-width_hi // n)), axis=axis)
            return take(n - width_lo, n), lax.slice_in_dim(tiled, 0, width_hi, axis=axis)
        return take(n - width_lo, n), take(0, width_hi)
    first, second = take(0, 1), take(1, 2)
    last, before = take(n - 1, n), take(n - 2, n - 1)
    shape_lo = [1] * v.ndim
    shape_lo[axis] = width_lo
    shape_hi = [1] * v.ndim
    shape_hi[axis] = width_hi
    k_lo = jnp.arange(width_lo, 0, -1, dtype=v.dtype).reshape(shape_lo)
    k_hi = jnp.arange(1, width_hi + 1, dtype=v.dtype).reshape(shape_hi)
    if boundary == "extrapolate":
        return first - k_lo * (second - first), last + k_hi * (last - before)
    # extrapolate away from zero (hj_reachability's default): the ghost values move away from 0
    return (first + k_lo * jnp.sign(first) * jnp.abs(second - first),
            last + k_hi * jnp.sign(last) * jnp.abs(last - before))


def _pad(v, spec: KernelSpec, g: int):
    """Ghost cells for every dimension in one padded array (lax.pad, then slab updates)."""
    ndim = v.ndim
    extra = work_shape(spec.shape)[-1] - spec.shape[-1]
    widths = [(g, g + (extra if i == ndim - 1 else 0)) for i in range(ndim)]
    padded = lax.pad(v, jnp.zeros((), v.dtype), [(lo, hi, 0) for lo, hi in widths])
    for i in range(ndim):
        lo_slab, hi_slab = _ghosts(v, i, widths[i][0], widths[i][1], spec.periodic[i], spec.boundary)
        start = [g] * ndim
        start[i] = 0
        padded = lax.dynamic_update_slice(padded, lo_slab, start)
        start[i] = g + v.shape[i]
        padded = lax.dynamic_update_slice(padded, hi_slab, start)
    return padded


def _rhs(padded, coeffs, sets, spec: KernelSpec, g: int):
    """The numerical Hamiltonian H_LF at every node of the work layout."""
    ndim = len(spec.shape)
    wshape = work_shape(spec.shape)
    scheme = schemes.get_scheme(spec.scheme)
    it = iter(coeffs)
    drift_p, control_p, dist_p, diss_p = spec.pattern
    drift = [None if s is None else next(it) for s in drift_p]
    control = [[None if s is None else next(it) for s in row] for row in control_p]
    dist = [[None if s is None else next(it) for s in row] for row in dist_p]
    diss = [None if s is None else next(it) for s in diss_p]

    p_avg, dissipation = [], 0.0
    for i in range(ndim):
        def shift(k, i=i):
            start = [g] * ndim
            start[i] += k
            return lax.slice(padded, start, [s + w for s, w in zip(start, wshape, strict=True)])

        left, right = scheme(shift, spec.inv_dx[i])
        p_avg.append(0.5 * (left + right))
        if diss[i] is not None:
            dissipation = dissipation + diss[i] * (0.5 * (right - left))

    s = spec.sign
    ham = 0.0
    for i in range(ndim):
        if drift[i] is not None:
            ham = ham + drift[i] * p_avg[i]

    def projected(matrix):
        cols = len(matrix[0]) if matrix else 0
        out = []
        for j in range(cols):
            acc = 0.0
            for i in range(ndim):
                if matrix[i][j] is not None:
                    acc = acc + matrix[i][j] * p_avg[i]
            out.append(acc)
        return out

    control_set, disturbance_set = sets
    beta = projected(control)
    if beta:
        ham = ham + s * control_set.support_terms([s * b for b in beta])
    if spec.has_disturbance:
        gamma = projected(dist)
        ham = ham - s * disturbance_set.support_terms([-s * c for c in gamma])
    total = ham + dissipation
    if spec.semantics == "hj_reachability":
        total = jnp.minimum(total, 0.0)
    return total


_RK = {
    # (a, b) per stage: stage_k = a * V_n + b * (W + dt F(W)), Shu-Osher TVD form
    "rk1": ((0.0, 1.0),),
    "rk2": ((0.0, 1.0), (0.5, 0.5)),
    "rk3": ((0.0, 1.0), (0.75, 0.25), (1.0 / 3.0, 2.0 / 3.0)),
}


def integrator_stages(name: str):
    if name not in _RK:
        raise ValueError(f"unknown time integrator {name!r}; expected one of {sorted(_RK)}")
    return _RK[name]


@lru_cache(maxsize=32)
def build_advance(spec: KernelSpec):
    """A jitted ``advance(W, fields, coeffs, sets, n_full, dt, last_dt, tau0) -> W``.

    It takes ``n_full`` steps of size ``dt`` and then, if ``last_dt > 0``, one of ``last_dt``.
    """
    g = schemes.ghost_width(spec.scheme)
    stages = integrator_stages(spec.integrator)
    n_last = spec.shape[-1]

    def stage(w_in, w_base, fields, tau_end, coeffs, sets, dt, a, b, final):
        v = lax.slice_in_dim(w_in, 0, n_last, axis=w_in.ndim - 1)
        f = _rhs(_pad(v, spec, g), coeffs, sets, spec, g)
        out = b * (w_in + dt * f)
        if a:
            out = out + a * w_base
        if final and spec.semantics == "vi":
            target, obstacle = fields
            out = jnp.minimum(out, target.at(tau_end))  # reach l, or (safety) avoid {l <= 0}
            if obstacle is not None:  # reach-avoid: stay out of {o <= 0} on the way
                out = jnp.maximum(out, -obstacle.at(tau_end))
        return out

    def rk_step(w, fields, tau_end, coeffs, sets, dt):
        w_stage = w
        for k, (a, b) in enumerate(stages):
            final = k == len(stages) - 1

            def run(ops, a=a, b=b, final=final):
                w_in, w_base, dt_ = ops
                return stage(w_in, w_base, fields, tau_end, coeffs, sets, dt_, a, b, final)

            # A conditional around each stage is a fusion barrier: it keeps XLA from merging the
            # Runge-Kutta combination into the ghost-cell padding (3-5x slower when merged).
            w_stage = lax.cond(dt > 0, run, lambda ops: ops[0], (w_stage, w, dt))
        return w_stage

    @jax.jit
    def advance(w, fields, coeffs, sets, n_full, dt, last_dt, tau0):
        """``fields``: the target and obstacle (`hjgym.reach.grid.fields`; the obstacle None
        outside reach-avoid), evaluated at each step's end; ``tau0``: the time to go at ``w``."""
        # One Runge-Kutta step in the program, not two: the loop's last pass takes the step of
        # last_dt (a step of 0 when last_dt is 0, which each stage's conditional skips): the
        # step is compiled once, which halves the solver's compile time (bench/RESULTS.md).
        def body(i, w):
            step = jnp.where(i < n_full, dt, last_dt)
            tau_end = tau0 + jnp.minimum(i, n_full).astype(dt.dtype) * dt + step
            return rk_step(w, fields, tau_end, coeffs, sets, step)

        return lax.fori_loop(0, n_full + 1, body, w)

    return advance


@jax.jit
def max_abs_difference(a, b, band):
    """max |a - b| over the nodes where |a| or |b| is below ``band`` (everywhere if band is inf)."""
    near = (jnp.abs(a) < band) | (jnp.abs(b) < band)
    return jnp.max(jnp.where(near, jnp.abs(a - b), 0.0))
