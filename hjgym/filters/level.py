"""The safe level of a sampled-data safety filter: how far above V = 0 its fallback must take over.

A filter that holds each action for a control step delta, on a grid value function V, can cross
the zero level that the paper's continuous-time argument protects: the held step, V's numerical
error and an unconverged V all let V fall while pi* is applied (measured on the paper's Dubins
grid: up to 0.005 per 0.05 s step at nodes of every level). The filters therefore switch (LR, SLR)
or settle (SB) at a level c >= 0 instead of 0. `safe_level` finds the smallest such c for a value
function, a control step and the dynamics' control and disturbance sets:

**Verified level** (``SafeLevel.level``, what the filters use). For every grid node x_k in the
band c - e <= V(x_k) <= c + w, and for one random state in each band node's cell (between the
nodes: on a coarse grid that is where the fallback fails), where w is the largest one-step
change of V seen at the nodes and e how much lower than its d* prediction a held step can end
there, plus one level step (a filter whose look-ahead keeps V >= c enters its fallback only from
that band), the fallback is
rolled out: the sampled-data pi* of `hjgym.filters` (the candidate
control whose held step ends at the highest V) against the worst held disturbance of each step
among d* and the disturbance set's extreme points (a greedy one-step adversary, stronger than
the environments' d*). c is verified when every such rollout keeps l > 0 at the end of every
step of the ``horizon`` (`SAFETY_HORIZON`, 10 s, by default). ``returned_share`` is the share of
those rollouts that come back to V >= c within the horizon, handing back to the nominal inside
{V >= c}. So the statement is: from the checked states (the band's nodes and cell samples), the
fallback stays safe for at least the horizon against held disturbances, at the step ends; it is
not a proof between the checked states or beyond the horizon, and the stress runs of
bench/safety_stress.py and bench/jitted_stress.py test it with thousands of episodes. The horizon
is long because a closed loop that mixes nominal and fallback steps can ride the level for long:
with rollouts of 3 s (this module's horizon before), LR and SLR collided in 27 and 50 of 32,768
random-nominal episodes on a coarse 21 x 51 x 31 Dubins grid, after fallback phases of 7 s; at the
10 s level, in none (bench/RESULTS.md, "The safe level's horizon"); the paper grids' levels did
not change. (Asking every rollout to return to {V >= c}, which would close an induction over the
fallback's phases, fails at every level of a game's converged V: pi* against the worst
disturbance holds V constant, so a state just below c stays there -- the Air3D example has no
level then.) A first pass of ``screen`` seconds rejects levels whose band fails early before the
rest of the horizon is rolled out; it changes the time taken, not the result.

**One-step certificate** (``SafeLevel.certified_one_step``): the sound check of the level's
invariance. For every node of the band widened by the
between-node term, max_u min_d V(Phi(x_k, u, d)) >= c + L_Phi * sum_i L_i h_i / 2, with L_i the
largest edge slope of the multilinear interpolant in dimension i (so |V(a) - V(b)| <= sum_i L_i
|a_i - b_i| everywhere) and L_Phi = exp(delta L_f) in that weighted norm. It needs V to rise
strictly under pi* by more than about L h per step; a converged V holds V constant along pi*,
so on the paper's grids no level passes (``None``; ``one_step_shortfall`` says by how much). The
disturbance is checked at d* and the extreme points of its set (held over the step).

Only time-invariant grid value functions of safety problems are supported; the result is cached
(`cached_safe_level`) under a fingerprint of the value function's arrays, the dynamics, l, delta
and the settings.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjgym import _files as io
from hjgym.dynamics.base import rk4_step

__all__ = ["LevelFileError", "LevelSettings", "SafeLevel", "cached_safe_level", "reach_avoid_level", "safe_level",
           "supports_level"]

LEVEL_FORMAT = 4

#: seconds of a safety level's fallback rollouts: long enough for the fallback phases that ride the
#: level (7 s measured on a coarse grid; every band rollout of the Dubins and Blimp paper grids is
#: back to V >= c within it)
SAFETY_HORIZON = 10.0
#: seconds of a reach-avoid level's rollouts (they end at the target sooner)
REACH_AVOID_HORIZON = 3.0


class LevelFileError(ValueError):
    """A cached level file is unreadable, corrupted or was computed for something else."""


@dataclass(frozen=True)
class LevelSettings:
    """How `safe_level` searches: fallback rollouts from the band's nodes and from
    ``samples_per_node`` random states in each node's cell (drawn with ``seed``), of ``horizon``
    seconds (None: `SAFETY_HORIZON` for `safe_level`; `REACH_AVOID_HORIZON` for
    `reach_avoid_level`, whose rollouts also end at the target), after a first pass of ``screen``
    seconds (speed only); levels on a grid
    of ``resolution`` up to ``max_level`` (None: 1/200 and 1/2 of the largest V); ``batch``
    states per compiled call; ``time_stride`` (`reach_avoid_level` only) the spacing of the
    checked output times of a time-varying V."""

    horizon: float | None = None
    screen: float = 3.0
    resolution: float | None = None
    max_level: float | None = None
    samples_per_node: int = 1
    seed: int = 0
    batch: int = 4096
    #: seconds between the output times whose nodes a reach-avoid level checks (the cell samples
    #: fill the time between them); the output times themselves when shorter
    time_stride: float = 1.0

    def __post_init__(self):
        for name in ("horizon", "screen", "resolution", "max_level", "time_stride"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"LevelSettings.{name} must be a positive number of seconds/units; got {v}")
        if int(self.batch) != self.batch or self.batch < 1:
            raise ValueError(f"LevelSettings.batch must be a positive integer; got {self.batch}")
        if int(self.samples_per_node) != self.samples_per_node or self.samples_per_node < 0:
            raise ValueError(f"LevelSettings.samples_per_node must be an integer >= 0; got {self.samples_per_node}")


@dataclass(frozen=True)
class SafeLevel:
    """What `safe_level` found (see the module docstring for what each number means)."""

    level: float | None
    step: float
    horizon: float
    band: float
    band_below: float
    resolution: float
    max_level: float
    nodes_checked: int
    #: band states whose rollouts fail at c = 0 (None for reach-avoid: 0 is under its interpolation floor)
    failing_at_zero: int | None
    min_l: float | None
    returned_share: float | None
    domain_share: float | None
    certified_one_step: float | None
    one_step_cover: float
    one_step_shortfall: float
    lipschitz: tuple[float, ...]
    fingerprint: str = ""
    seconds: float = field(default=0.0, compare=False)
    #: "safety", or "reach_avoid" (`reach_avoid_level`: then ``level`` is <= 0, ``min_l`` is the
    #: smallest obstacle value o, and ``returned_share`` counts rollouts that reach the target too)
    mode: str = "safety"
    #: reach-avoid: how far below -V the obstacle o can lie between the nodes (the level is below -it)
    interpolation_floor: float = 0.0

    def summary(self) -> str:
        """One line for `hjgym solve` and logs."""
        if self.mode == "reach_avoid":
            if self.level is None:
                return (f"no reach-avoid level down to {-self.max_level:.4g} verified at step {self.step:g} s "
                        f"(interpolation floor {self.interpolation_floor:.4g})")
            return (f"reach-avoid level c = {self.level:.4g} at step {self.step:g} s (fallback rollouts of "
                    f"{self.horizon:g} s, or to the target or the horizon, from {self.nodes_checked} band states "
                    f"(nodes and cell samples, in space and time) keep o > 0, min o {self.min_l:+.4f}, "
                    f"{100 * self.returned_share:.1f}% reach the target or come back to V <= c, interpolation "
                    f"floor {self.interpolation_floor:.4g}, gives up {100 * self.domain_share:.1f}% of the "
                    "reach-avoid set)")
        if self.level is None:
            head = f"no safe level up to {self.max_level:.4g} verified at step {self.step:g} s"
        else:
            share = "" if self.domain_share is None else f", gives up {100 * self.domain_share:.1f}% of the safe set"
            head = (f"safe level c = {self.level:.4g} at step {self.step:g} s (fallback rollouts of {self.horizon:g} s "
                    f"from {self.nodes_checked} band states (nodes and cell samples) keep l > 0, "
                    f"min l {self.min_l:+.4f}, {100 * self.returned_share:.1f}% back to V >= c{share})")
        one = ("one-step certificate: none (V must rise by "
               f"{self.one_step_cover:.3g} per step between nodes; short by {self.one_step_shortfall:.3g})"
               if self.certified_one_step is None else f"one-step certificate c = {self.certified_one_step:.4g}")
        return f"{head}; {one}"

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> SafeLevel:
        data = json.loads(text)
        data["lipschitz"] = tuple(data["lipschitz"])
        return cls(**data)


def supports_level(value_function, mode: str) -> bool:
    """Whether a level is computed for it: a time-invariant grid value function of a safety
    problem (`safe_level`), or any grid value function of a reach-avoid one (`reach_avoid_level`)."""
    from hjgym.reach.grid.value_function import GridValueFunction

    if not isinstance(value_function, GridValueFunction):
        return False
    return mode == "reach_avoid" or (mode == "safety" and value_function.is_time_invariant)


def level_fingerprint(dynamics, value_function, target, step: float, settings: LevelSettings, *,
                      obstacle=None) -> str:
    """Everything a level depends on. l (and o) enter by their values on the value function's grid
    nodes (o at its output times) as well as by their description: two plain functions describe
    alike."""
    from hjgym.reach.grid.fields import node_states, on_nodes, on_nodes_at, takes_time

    vf = value_function
    states = node_states(vf.grid)
    spec = {"kind": "safe_level", "level_format": LEVEL_FORMAT,
            "value_function": io.array_digest(np.asarray(vf.values, np.float32)), "grid": vf.grid.describe(),
            "gradient_scheme": vf.gradient_scheme, "dynamics": io.describe_pytree(dynamics),
            "target": io.describe_pytree(target), "step": float(step), "settings": asdict(settings),
            "target_sha256": io.array_digest(np.asarray(on_nodes(target, states), np.float32))}
    if obstacle is None:
        del spec["settings"]["time_stride"]  # a safety level does not depend on it
    else:
        times = np.asarray(vf.times, np.float32)
        o = obstacle if takes_time(obstacle) else (lambda x, t: obstacle(x))
        spec.update(mode="reach_avoid", obstacle=io.describe_pytree(obstacle), times=times.tolist(),
                    obstacle_sha256=io.array_digest(np.asarray(on_nodes_at(o, states, jnp.asarray(times)),
                                                               np.float32)))
    return io.fingerprint(spec)


def _lipschitz(values: np.ndarray, grid, lo: float, hi: float) -> np.ndarray:
    """Per dimension, the largest |V_{i+1} - V_i| / h_i over the grid's edges with an end in
    [lo, hi] (periodic edges included): within a cell the multilinear interpolant's partial
    derivative in i is a convex combination of the cell's edge slopes, so |V(a) - V(b)| <=
    sum_i L_i |a_i - b_i| for a and b in the cells around the band (the steep inside of an
    obstacle, far below the band, does not count)."""
    out = []
    for i, h in enumerate(grid.spacings):
        nxt = np.roll(values, -1, axis=i)
        d = np.abs(nxt - values)
        if not grid.is_periodic[i]:  # drop the wrap-around edge
            d = np.delete(d, -1, axis=i)
            near = np.delete((values >= lo) & (values <= hi) | (nxt >= lo) & (nxt <= hi), -1, axis=i)
        else:
            near = (values >= lo) & (values <= hi) | (nxt >= lo) & (nxt <= hi)
        out.append(float(np.max(d[near], initial=0.0)) / h)
    return np.asarray(out)


def _expm_nonnegative(a: np.ndarray, terms: int = 30) -> np.ndarray:
    """exp(a) of a small nonnegative matrix by its series (every term is nonnegative)."""
    out, term = np.eye(len(a)), np.eye(len(a))
    for k in range(1, terms):
        term = term @ a / k
        out = out + term
    return out


def _candidates(input_set, dim: int) -> np.ndarray:
    return np.asarray(input_set.extreme_points(), np.float32).reshape(-1, dim)


def _build(dynamics, vf, target, step: float, steps: int, more_steps: int):
    """The compiled per-state checks: the one-step margins, and the fallback's rollout over ``steps``
    steps and its continuation over ``more_steps`` more (both of packed rows, `_rows`)."""
    from hjgym.filters.filters import ReachabilityController

    flt = ReachabilityController(dynamics, vf, "safety", step=step)
    u_ext = jnp.asarray(_candidates(dynamics.control_set, dynamics.control_dim))
    has_d = dynamics.disturbance_set is not None
    d_ext = jnp.asarray(_candidates(dynamics.disturbance_set, dynamics.disturbance_dim)) if has_d else None

    def held(x, u, d):
        return rk4_step(lambda y: dynamics(y, u, d), x, step)

    def disturbances(x, grad):
        if not has_d:
            return jnp.zeros((1, 0), jnp.float32)
        d_star = dynamics.optimal_disturbance(x, grad, "safety")
        return jnp.concatenate([d_star[None], d_ext])

    def one_step(x):
        """Over the candidates: max_u min_d V(Phi(x, u, d)); max_{u, d} |V(Phi) - V(x)|; and
        max_u (V(Phi(x, u, d*)) - min_d V(Phi(x, u, d))), how much lower than the filter's d*
        prediction a held step can end."""
        value, grad = vf.value(x), vf.gradient(x)
        us = jnp.concatenate([dynamics.optimal_control(x, grad, "safety")[None], u_ext])
        ds = disturbances(x, grad)
        ends = jax.vmap(lambda u: jax.vmap(lambda d: vf.value(held(x, u, d if has_d else None)))(ds))(us)
        worst = jnp.min(ends, axis=1)
        return jnp.max(worst), jnp.max(jnp.abs(ends - value)), jnp.max(ends[:, 0] - worst)

    def body(carry, _):
        x, min_l, max_v = carry
        _, u, _, _, _ = flt.linearise(x, jnp.zeros((), jnp.float32))
        ds = disturbances(x, vf.gradient(x))
        ends = jax.vmap(lambda d: held(x, u, d if has_d else None))(ds)
        worst = ends[jnp.argmin(vf.value(ends))]
        return (worst, jnp.minimum(min_l, target(worst)), jnp.maximum(max_v, vf.value(worst))), None

    def run(z, length):
        """The fallback from a packed row (state, min l and max V so far) for ``length`` steps: min l
        at the step ends, max V after the first step, and the last state. The step count is an
        argument, so one compiled program serves the first pass and the continuation."""
        n = dynamics.state_dim
        x, min_l, max_v = jax.lax.fori_loop(0, length, lambda _, carry: body(carry, None)[0], (z[:n], z[n], z[n + 1]))
        return min_l, max_v, x

    run = jax.jit(jax.vmap(run, in_axes=(0, None)))
    return (jax.jit(jax.vmap(one_step)), lambda z: run(z, steps), lambda z: run(z, max(1, more_steps)))


def _rows(xs: np.ndarray, min_l=np.inf, max_v=-np.inf) -> np.ndarray:
    """Packed rows for `_build`'s rollouts: each state, min l and max V so far (by default a start:
    inf and -inf; arrays, or scalars for every row)."""
    n = len(xs)
    return np.column_stack([xs, np.broadcast_to(min_l, (n,)), np.broadcast_to(max_v, (n,))]).astype(np.float32)


def _in_batches(fn, xs: np.ndarray, batch: int, progress=None):
    """``fn`` over ``xs`` in calls of exactly ``batch`` states (the last one padded): one compiled
    shape."""
    outs = []
    for start in range(0, len(xs), batch):
        chunk = xs[start:start + batch]
        pad = batch - len(chunk)
        if pad:
            chunk = np.concatenate([chunk, np.repeat(chunk[-1:], pad, axis=0)])
        res = fn(jnp.asarray(chunk))
        outs.append([np.asarray(r)[:batch - pad] for r in res])
        if progress is not None:
            progress(min(start + batch, len(xs)), len(xs))
    return [np.concatenate(parts) for parts in zip(*outs, strict=True)]


def _in_cells(xs: np.ndarray, grid, rng: np.random.Generator) -> np.ndarray:
    """One random state in each node's cell (|x - x_k| <= h / 2 per dimension), clipped into the
    domain in the dimensions that are not periodic: float32 (N, n)."""
    half = np.asarray(grid.spacings, np.float32) / 2
    lo, hi = np.asarray(grid.lo, np.float32), np.asarray(grid.hi, np.float32)
    jitter = xs + rng.uniform(-half, half, xs.shape).astype(np.float32)
    return np.where(np.asarray(grid.is_periodic), jitter, np.clip(jitter, lo, hi)).astype(np.float32)


def _node_states(grid, flat_index: np.ndarray) -> np.ndarray:
    idx = np.unravel_index(flat_index, grid.shape)
    return np.stack([grid.lo[i] + grid.spacings[i] * idx[i] for i in range(grid.ndim)], axis=-1).astype(np.float32)


def safe_level(dynamics, value_function, target, step: float, settings: LevelSettings | None = None,
               progress=None, *, fingerprint: str | None = None) -> SafeLevel:
    """The smallest level c >= 0 at which the sampled-data fallback keeps the system safe from the
    level's band (the module docstring says what is checked, and under which assumptions).

    Args:
        dynamics: the model the filter predicts with (its control and disturbance sets).
        value_function: a time-invariant `GridValueFunction` of the safety problem.
        target: l(x), the obstacle function (l <= 0 is a collision).
        step: the control step delta (seconds) that the filter holds each action.
        settings: `LevelSettings`.
        progress: optional ``callback(done, total)`` over the candidate nodes (the search usually
            stops well before ``total``).
        fingerprint: `level_fingerprint` of these arguments when the caller has it already.
    """
    import time

    from hjgym.reach.grid.value_function import GridValueFunction

    settings = settings or LevelSettings()
    if not isinstance(value_function, GridValueFunction) or not value_function.is_time_invariant:
        raise ValueError("safe_level needs a time-invariant GridValueFunction (a converged grid solve); got "
                         f"{type(value_function).__name__}")
    step = float(step)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"the control step must be a positive number of seconds; got {step}")
    started = time.perf_counter()
    vf = value_function.with_options(out_of_domain="clamp")
    grid = vf.grid
    values = np.asarray(vf.values[0], np.float64)
    flat = values.reshape(-1)
    top = float(flat.max())
    if not top > 0:
        raise ValueError(f"the value function has no safe states (max V = {top:.4g} <= 0)")
    max_level = settings.max_level if settings.max_level is not None else 0.5 * top
    resolution = settings.resolution if settings.resolution is not None else top / 200
    lips = _lipschitz(values, grid, -0.25 * top, max_level + 0.25 * top)
    half_cell = float(np.sum(lips * np.asarray(grid.spacings)) / 2)  # sum_i L_i h_i / 2

    # the a-priori band for the one-step pass: |V(Phi) - V| <= delta sum_i L_i max|f_i|
    horizon = SAFETY_HORIZON if settings.horizon is None else settings.horizon
    total = max(1, int(math.ceil(horizon / step - 1e-9)))
    steps = min(total, max(1, int(math.ceil(settings.screen / step - 1e-9))))
    one_step, rollout, extend = _build(dynamics, vf, target, step, steps, total - steps)
    sample = np.flatnonzero((flat > -half_cell) & (flat < max_level + half_cell))
    xs_sample = _node_states(grid, sample)
    speed = np.asarray(jax.jit(jax.vmap(dynamics.dissipation_bound))(jnp.asarray(xs_sample)))
    w0 = step * float(np.max(speed @ lips)) * 1.05 + half_cell
    lo_v, hi_v = -w0 - half_cell, max_level + w0 + half_cell
    nodes = np.flatnonzero((flat >= lo_v) & (flat <= hi_v))
    nodes = nodes[np.argsort(flat[nodes], kind="stable")]
    v_nodes = flat[nodes]
    xs = _node_states(grid, nodes)
    m_best, dv, gap = _in_batches(one_step, xs, settings.batch)
    band = float(dv.max()) if len(dv) else 0.0
    # a filter that keeps V >= c with the look-ahead enters its fallback from V >= c - (how much
    # lower than predicted with d* a step can end), plus one level step as a cushion
    below = float(gap.max()) + resolution if len(gap) else resolution

    # how far apart two held steps from the same cell end, per component: for |a - b| <= h / 2
    # componentwise, |Phi(a) - Phi(b)| <= M h / 2 with M = exp(delta |J|) (the comparison system
    # of the flow's variational equation, |J| the elementwise largest |df_i / dx_j| seen over the
    # band's states and the candidate controls), so |V(Phi(a)) - V(Phi(b))| <= L . M h / 2
    u_ext = _candidates(dynamics.control_set, dynamics.control_dim)
    probe = jnp.asarray(xs[:: max(1, len(xs) // 20000)])
    d0 = None if dynamics.disturbance_set is None else jnp.zeros(dynamics.disturbance_dim, jnp.float32)
    jac = jax.jit(jax.vmap(lambda x: jnp.max(jnp.stack([jnp.abs(jax.jacfwd(lambda y, u=u: dynamics(y, u, d0))(x))
                                                          for u in jnp.asarray(u_ext)]), axis=0)))
    abs_jac = np.max(np.asarray(jac(probe)), axis=0) if len(probe) else np.zeros((grid.ndim, grid.ndim))
    growth = _expm_nonnegative(step * abs_jac)
    cover = float(lips @ growth @ (np.asarray(grid.spacings) / 2))

    levels = np.arange(0.0, max_level + 0.5 * resolution, resolution)
    certified, shortfall = None, math.inf
    for c in levels:
        sel = (v_nodes >= c - half_cell) & (v_nodes <= c + band + half_cell)
        gap = float(np.max(c + cover - m_best[sel])) if sel.any() else -math.inf
        shortfall = min(shortfall, gap)
        if gap <= 0:
            certified = float(c)
            break

    # the verified level: rollouts from the band of each candidate level, computed once per node
    # the rollouts start from the nodes and from ``samples_per_node`` random states in each node's
    # cell (|x - x_k| <= h / 2 per dimension, clipped into the domain), sorted by V
    starts, v_starts = xs, v_nodes
    if settings.samples_per_node:
        rng = np.random.default_rng(settings.seed)
        jitter = np.concatenate([_in_cells(xs, grid, rng) for _ in range(settings.samples_per_node)])
        v_jitter = np.concatenate(_in_batches(jax.jit(lambda z: (vf.value(z),)), jitter, settings.batch))
        starts = np.concatenate([xs, jitter])
        v_starts = np.concatenate([v_nodes, v_jitter.astype(np.float64)])
        order = np.argsort(v_starts, kind="stable")
        starts, v_starts = starts[order], v_starts[order]
    min_l = np.full(len(starts), np.nan)
    max_v = np.full(len(starts), np.nan)
    ends = np.zeros_like(starts)
    done = None  # the sorted nodes [first, done) have their rollouts; the bands move up with c
    ext = None  # ... and [a, ext) theirs for the whole horizon
    level, failing_at_zero, level_min_l, checked, returned = None, 0, None, 0, None
    for c in levels:
        a, b = np.searchsorted(v_starts, c - below, "left"), np.searchsorted(v_starts, c + band, "right")
        done = a if done is None else max(done, a)
        while done < b:  # whole batches ahead of the band: one compiled shape, few calls
            end = min(done + settings.batch, len(starts))
            min_l[done:end], max_v[done:end], ends[done:end] = _in_batches(rollout, _rows(starts[done:end]),
                                                                           settings.batch)
            done = end
            if progress is not None:
                progress(done, len(starts))
        # a band that passes the first pass: its rollouts (and those ahead of it, in whole batches)
        # go on for the rest of the horizon
        if total > steps and b > a and np.all(min_l[a:b] > 0):
            ext = a if ext is None else max(ext, a)
            while ext < b:
                end = min(ext + settings.batch, done)
                packed = _rows(ends[ext:end], min_l[ext:end], max_v[ext:end])
                min_l[ext:end], max_v[ext:end], ends[ext:end] = _in_batches(extend, packed, settings.batch)
                ext = end
        ok = min_l[a:b] > 0  # safe at every step end of the fallback's horizon
        if c == 0.0:
            failing_at_zero = int(np.sum(~ok))
        if b > a and np.all(ok):
            level, level_min_l, checked = float(c), float(np.min(min_l[a:b])), int(b - a)
            returned = float(np.mean(max_v[a:b] >= c))
            break
    share = None
    if level is not None:
        safe = flat > 0
        share = float(np.sum(safe & (flat < level)) / max(1, np.sum(safe)))
    return SafeLevel(level=level, step=step, horizon=total * step, band=band, band_below=below,
                     resolution=float(resolution),
                     max_level=float(max_level), nodes_checked=checked, failing_at_zero=failing_at_zero,
                     min_l=level_min_l, returned_share=returned, domain_share=share,
                     certified_one_step=certified, one_step_cover=float(cover),
                     one_step_shortfall=float(shortfall), lipschitz=tuple(float(v) for v in lips),
                     fingerprint=fingerprint or level_fingerprint(dynamics, value_function, target, step, settings),
                     seconds=time.perf_counter() - started)


def _build_reach_avoid(dynamics, vf, target, obstacle, step: float, steps: int, horizon: float):
    """The compiled per-(x, t) checks of a reach-avoid level, on W = -V (so that the level search
    is the safety one's): one-step margins, and the fallback's rollout."""
    from hjgym.filters.filters import ReachabilityController

    flt = ReachabilityController(dynamics, vf, "reach_avoid", step=step)
    u_ext = jnp.asarray(_candidates(dynamics.control_set, dynamics.control_dim))
    has_d = dynamics.disturbance_set is not None
    d_ext = jnp.asarray(_candidates(dynamics.disturbance_set, dynamics.disturbance_dim)) if has_d else None

    def w(x, t):
        return -vf.value(x, t)

    def held(x, u, d):
        return rk4_step(lambda y: dynamics(y, u, d), x, step)

    def disturbances(x, t):
        if not has_d:
            return jnp.zeros((1, 0), jnp.float32)
        d_star = dynamics.optimal_disturbance(x, vf.gradient(x, t), "reach_avoid")
        return jnp.concatenate([d_star[None], d_ext])

    def one_step(x, t):
        value, grad = w(x, t), vf.gradient(x, t)
        us = jnp.concatenate([dynamics.optimal_control(x, grad, "reach_avoid")[None], u_ext])
        ds = disturbances(x, t)
        ends = jax.vmap(lambda u: jax.vmap(lambda d: w(held(x, u, d if has_d else None), t + step))(ds))(us)
        worst = jnp.min(ends, axis=1)
        return jnp.max(worst), jnp.max(jnp.abs(ends - value)), jnp.max(ends[:, 0] - worst)

    def rollout(x0, t0):
        """min o at the start and the step ends until the target is reached or the horizon
        passes, whether the target was reached, and max W after the first step, along the fallback."""
        def body(carry, _):
            x, t, live, min_o, reached, max_w = carry
            _, u, _, _, _ = flt.linearise(x, t)
            ds = disturbances(x, t)
            ends = jax.vmap(lambda d: held(x, u, d if has_d else None))(ds)
            t1 = t + step
            worst = ends[jnp.argmin(jax.vmap(lambda e: w(e, t1))(ends))]
            o1, w1 = obstacle(worst, t1), w(worst, t1)
            min_o = jnp.where(live, jnp.minimum(min_o, o1), min_o)
            max_w = jnp.where(live, jnp.maximum(max_w, w1), max_w)
            hit = live & (target(worst) <= 0)
            live = live & ~hit & (t1 < horizon - 1e-6)
            return (worst, t1, live, min_o, reached | hit, max_w), None

        # the start counts too: a filter that keeps V <= c rides states of V near c, whose o the
        # interpolated V does not bound (V >= -o holds at the nodes only)
        inf = jnp.asarray(jnp.inf, jnp.float32)
        init = (x0, t0, t0 < horizon - 1e-6, obstacle(x0, t0), jnp.array(False), -inf)
        (_, _, _, min_o, reached, max_w), _ = jax.lax.scan(body, init, None, length=steps)
        return min_o, reached, max_w

    return jax.jit(jax.vmap(one_step)), jax.jit(jax.vmap(rollout))


def _interpolation_floor(obstacle, vf) -> float:
    """How far below -V the obstacle o can be between the nodes and output times: V >= -o holds at
    the nodes (the solver enforces it), and V's interpolant is a convex combination of its
    corners, so o(x, t) >= -V(x, t) - (sum_i L_i h_i / 2 + L_t max dt / 2), with L_i and L_t the
    largest slopes of o between neighbouring nodes and output times."""
    from hjgym.reach.grid.fields import node_states, on_nodes_at

    times = np.asarray(vf.times, np.float32)
    o = np.asarray(on_nodes_at(obstacle, node_states(vf.grid), jnp.asarray(times)), np.float64)
    space = sum(float(s) / 2 * max(float(_lipschitz(ok, vf.grid, -np.inf, np.inf)[i]) for ok in o)
                for i, s in enumerate(vf.grid.spacings))
    if len(times) < 2:
        return space
    dts = np.diff(times.astype(np.float64))
    rate = float(np.max(np.abs(np.diff(o, axis=0)) / dts.reshape(-1, *[1] * vf.grid.ndim)))
    return space + rate * float(np.max(dts)) / 2


def reach_avoid_level(dynamics, value_function, target, obstacle, step: float, settings: LevelSettings | None = None,
                      progress=None, *, fingerprint: str | None = None) -> SafeLevel:
    """The level c <= 0 closest to 0 at which a sampled-data reach-avoid filter's fallback keeps
    out of the obstacle: the filters keep V <= c (LR and SLR switch there, SB settles there).

    The check is `safe_level`'s verified level, in space and time, on W = -V: for every grid node
    and output time (x_k, t_j) in the level's band -c - below <= W <= -c + band (``band`` the
    largest one-step change of W seen there, ``below`` how much worse than its d* prediction a
    held step can end, plus one level step), and ``samples_per_node`` random states in each
    node's cell and time interval, the fallback pi* of `hjgym.filters` is rolled out in held steps
    against the worst held disturbance among d* and the set's extreme points, for
    ``settings.horizon`` seconds (`REACH_AVOID_HORIZON` by default), or until it reaches the
    target {l <= 0} (the episode's end), or
    until the value function's horizon; c is verified when every rollout keeps o > 0 at its start
    and at the end of every step, and -c exceeds the interpolation floor plus one level step
    (``interpolation_floor``): LR and SLR ride states of V near c, and V >= -o holds at the nodes
    only, so between the nodes and output times o can lie below -V by up to
    sum_i L_i h_i / 2 + L_t dt / 2 (`_interpolation_floor`, from o's slopes between neighbouring
    nodes). Otherwise the statement is `safe_level`'s: on the checked points, for the checked
    horizon, for held disturbances, at the step ends; not a proof between them, and the stress
    runs test it.

    Args:
        dynamics: the model the filter predicts with.
        value_function: a `GridValueFunction` of the reach-avoid problem (time-varying or not).
        target: l(x), the target (l <= 0: reached).
        obstacle: o(x) or o(x, t), the obstacle (o <= 0: a collision).
        step: the control step delta (seconds).
        settings: `LevelSettings` (``max_level`` bounds |c|).
        progress: optional ``callback(done, total)``.
        fingerprint: `level_fingerprint` of these arguments when the caller has it already.
    """
    import time

    from hjgym.reach.grid.fields import takes_time
    from hjgym.reach.grid.value_function import GridValueFunction

    settings = settings or LevelSettings()
    if not isinstance(value_function, GridValueFunction):
        raise ValueError(f"reach_avoid_level needs a GridValueFunction; got {type(value_function).__name__}")
    step = float(step)
    if not (math.isfinite(step) and step > 0):
        raise ValueError(f"the control step must be a positive number of seconds; got {step}")
    started = time.perf_counter()
    o_fn = obstacle if takes_time(obstacle) else (lambda x, t: obstacle(x))
    vf = value_function.with_options(out_of_domain="clamp")
    grid = vf.grid
    times = np.asarray(vf.times, np.float64)
    horizon = float(times[-1]) if not vf.is_time_invariant else math.inf
    w_all = -np.asarray(vf.values, np.float64)[: 1 if vf.is_time_invariant else len(times)]  # (K, *grid)
    if vf.is_time_invariant:
        times = times[:1]
    else:  # every output time at least time_stride after the last one kept, and the last
        keep = [0]
        for k in range(1, len(times)):
            if times[k] - times[keep[-1]] >= settings.time_stride - 1e-9 or k == len(times) - 1:
                keep.append(k)
        times, w_all = times[keep], w_all[keep]
    top = float(w_all.max())
    if not top > 0:
        raise ValueError(f"the value function has no state that reaches the target (min V = {-top:.4g} >= 0)")
    max_level = settings.max_level if settings.max_level is not None else 0.5 * top
    resolution = settings.resolution if settings.resolution is not None else top / 200
    lips = np.max([_lipschitz(wk, grid, -0.25 * top, max_level + 0.25 * top) for wk in w_all], axis=0)
    half_cell = float(np.sum(lips * np.asarray(grid.spacings)) / 2)
    rate = float(np.max(np.abs(np.diff(w_all, axis=0)) / np.diff(times).reshape(-1, *[1] * grid.ndim))) \
        if len(times) > 1 else 0.0

    floor = _interpolation_floor(o_fn, vf)

    seconds = REACH_AVOID_HORIZON if settings.horizon is None else settings.horizon
    steps = max(1, int(math.ceil(seconds / step - 1e-9)))
    one_step, rollout = _build_reach_avoid(dynamics, vf, target, o_fn, step, steps, horizon)
    flat = w_all.reshape(len(times), -1)
    probe = np.flatnonzero((flat[0] > -half_cell) & (flat[0] < max_level + half_cell))
    speed = np.asarray(jax.jit(jax.vmap(dynamics.dissipation_bound))(jnp.asarray(_node_states(grid, probe))))
    w0 = step * (float(np.max(speed @ lips, initial=0.0)) + rate) * 1.05 + half_cell
    lo_w, hi_w = -w0 - half_cell, max_level + w0 + half_cell
    k_idx, n_idx = np.nonzero((flat >= lo_w) & (flat <= hi_w))
    order = np.argsort(flat[k_idx, n_idx], kind="stable")
    k_idx, n_idx = k_idx[order], n_idx[order]
    w_nodes = flat[k_idx, n_idx]
    xs, ts = _node_states(grid, n_idx), times[k_idx].astype(np.float32)
    xts = np.concatenate([xs, ts[:, None]], axis=1)
    _, dv, gap = _in_batches(lambda z: one_step(z[:, :-1], z[:, -1]), xts, settings.batch)
    band = float(dv.max()) if len(dv) else 0.0
    below = float(gap.max()) + resolution if len(gap) else resolution

    starts, w_starts = xts, w_nodes
    if settings.samples_per_node:
        rng = np.random.default_rng(settings.seed)
        dt_half = (float(np.min(np.diff(times))) / 2) if len(times) > 1 else 0.0
        jitter = []
        for _ in range(settings.samples_per_node):
            jt = np.clip(ts + rng.uniform(-dt_half, dt_half, ts.shape), 0.0, float(times[-1]))
            jitter.append(np.concatenate([_in_cells(xs, grid, rng), jt[:, None]], axis=1).astype(np.float32))
        jitter = np.concatenate(jitter)
        w_jitter = np.concatenate(_in_batches(jax.jit(lambda z: (-jax.vmap(vf.value)(z[:, :-1], z[:, -1]),)),
                                              jitter, settings.batch))
        starts = np.concatenate([xts, jitter])
        w_starts = np.concatenate([w_nodes, w_jitter.astype(np.float64)])
        order = np.argsort(w_starts, kind="stable")
        starts, w_starts = starts[order], w_starts[order]
    min_o = np.full(len(starts), np.nan)
    reached = np.zeros(len(starts), bool)
    max_w = np.full(len(starts), np.nan)

    def fn(z):
        return rollout(z[:, :-1], z[:, -1])

    # c = -level: W >= c is V <= -c. Below the interpolation floor (plus the band's lower reach)
    # V <= -c does not keep o > 0 between the nodes whatever the rollouts say: those levels,
    # c = 0 among them, are not rolled out (so ``failing_at_zero`` is None)
    levels = np.arange(0.0, max_level + 0.5 * resolution, resolution)
    levels = levels[levels > floor + below]
    done, level, level_min_o, checked, returned = None, None, None, 0, None
    for c in levels:
        a, b = np.searchsorted(w_starts, c - below, "left"), np.searchsorted(w_starts, c + band, "right")
        done = a if done is None else max(done, a)
        while done < b:  # whole batches ahead of the band: one compiled shape, few calls
            end = min(done + settings.batch, len(starts))
            min_o[done:end], reached[done:end], max_w[done:end] = _in_batches(fn, starts[done:end], settings.batch)
            done = end
            if progress is not None:
                progress(done, len(starts))
        ok = min_o[a:b] > 0
        if b > a and np.all(ok):
            level, level_min_o, checked = -float(c), float(np.min(min_o[a:b])), int(b - a)
            returned = float(np.mean(reached[a:b] | (max_w[a:b] >= c)))
            break
    share = None
    if level is not None:
        inside = flat >= 0
        share = float(np.sum(inside & (flat < -level)) / max(1, np.sum(inside)))
    return SafeLevel(level=level, step=step, horizon=steps * step, band=band, band_below=below,
                     resolution=float(resolution), max_level=float(max_level), nodes_checked=checked,
                     failing_at_zero=None, min_l=level_min_o, returned_share=returned, domain_share=share,
                     certified_one_step=None, one_step_cover=0.0, one_step_shortfall=math.inf,
                     interpolation_floor=float(floor),
                     lipschitz=tuple(float(v) for v in lips),
                     fingerprint=fingerprint or level_fingerprint(dynamics, value_function, target, step, settings,
                                                                  obstacle=obstacle),
                     seconds=time.perf_counter() - started, mode="reach_avoid")


def cached_safe_level(dynamics, value_function, target, step: float, directory, *,
                      settings: LevelSettings | None = None, progress=None, obstacle=None) -> SafeLevel:
    """`safe_level` (with an ``obstacle``: `reach_avoid_level`, ``target`` the target), loaded from
    ``directory`` when a file with its fingerprint is there, else computed and written atomically.
    A damaged or mismatched file is reported and recomputed."""
    settings = settings or LevelSettings()
    fp = level_fingerprint(dynamics, value_function, target, step, settings, obstacle=obstacle)
    path = Path(directory) / f"safe-level-{fp[:16]}.json"
    with io.fill_lock(path):  # processes asking at once: one computes, the others load its file
        if path.exists():
            try:
                return load_level(path, fp)
            except LevelFileError as exc:
                warnings.warn(f"{exc}; recomputing", RuntimeWarning, stacklevel=2)
        if obstacle is None:
            result = safe_level(dynamics, value_function, target, step, settings, progress, fingerprint=fp)
        else:
            result = reach_avoid_level(dynamics, value_function, target, obstacle, step, settings, progress,
                                       fingerprint=fp)
        try:
            save_level(result, path)
        except OSError as exc:  # a read-only or full cache folder: keep the result
            warnings.warn(f"the safe level could not be cached at {path} ({exc}); it is used uncached",
                          RuntimeWarning, stacklevel=2)
    return result


def save_level(result: SafeLevel, path) -> Path:
    body = result.to_json()
    payload = json.dumps({"format": LEVEL_FORMAT, "sha256": hashlib.sha256(body.encode()).hexdigest(),
                          "level": json.loads(body)}, sort_keys=True)
    io.atomic_write_bytes(path, payload.encode())
    return Path(path)


def load_level(path, expected_fingerprint: str | None = None) -> SafeLevel:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        body = json.dumps(data["level"], sort_keys=True)
        ok = data.get("format") == LEVEL_FORMAT and hashlib.sha256(body.encode()).hexdigest() == data["sha256"]
        result = SafeLevel.from_json(body)
    except Exception as exc:  # noqa: BLE001 - any damage reads as a bad file
        raise LevelFileError(f"level file {path} is unreadable or corrupted: {exc!r}") from exc
    if not ok:
        raise LevelFileError(f"level file {path} is corrupted (format or checksum mismatch)")
    if expected_fingerprint is not None and result.fingerprint != expected_fingerprint:
        raise LevelFileError(f"level file {path} was computed for another value function or step")
    return result
