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
rolled out for ``horizon`` seconds: the sampled-data pi* of `hjgym.filters` (the candidate
control whose held step ends at the highest V) against the worst held disturbance of each step
among d* and the disturbance set's extreme points (a greedy one-step adversary, stronger than
the environments' d*). c is verified when every such rollout keeps l > 0 at the end of every
step. ``returned_share`` is the share of those rollouts that come back to V >= c within the
horizon, handing back to the nominal inside {V >= c}: where one does not, the fallback runs on
past the checked horizon. So the statement is: on the grid nodes of the band, the fallback stays
safe for at least ``horizon`` seconds against held disturbances at the checked points; it is not
a proof between nodes or beyond the horizon, and the stress runs of bench/safety_stress.py test
it with thousands of episodes. (Asking every rollout to return to {V >= c}, which would close an
induction over the fallback's phases, fails at every level on the paper's grids: a V that is
converged near its zero level only is still falling at higher levels, and a converged one is
held constant by pi*, so a state just below c stays there.)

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

__all__ = ["LevelFileError", "LevelSettings", "SafeLevel", "cached_safe_level", "safe_level", "supports_level"]

LEVEL_FORMAT = 2


class LevelFileError(ValueError):
    """A cached level file is unreadable, corrupted or was computed for something else."""


@dataclass(frozen=True)
class LevelSettings:
    """How `safe_level` searches: rollouts of ``horizon`` seconds from the band's nodes and from
    ``samples_per_node`` random states in each node's cell (drawn with ``seed``); levels on a grid
    of ``resolution`` up to ``max_level`` (None: 1/200 and 1/2 of the largest V); ``batch``
    states per compiled call."""

    horizon: float = 3.0
    resolution: float | None = None
    max_level: float | None = None
    samples_per_node: int = 1
    seed: int = 0
    batch: int = 4096

    def __post_init__(self):
        for name in ("horizon", "resolution", "max_level"):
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
    failing_at_zero: int
    min_l: float | None
    returned_share: float | None
    domain_share: float | None
    certified_one_step: float | None
    one_step_cover: float
    one_step_shortfall: float
    lipschitz: tuple[float, ...]
    fingerprint: str = ""
    seconds: float = field(default=0.0, compare=False)

    def summary(self) -> str:
        """One line for `hjgym solve` and logs."""
        if self.level is None:
            head = f"no safe level up to {self.max_level:.4g} verified at step {self.step:g} s"
        else:
            share = "" if self.domain_share is None else f", gives up {100 * self.domain_share:.1f}% of the safe set"
            head = (f"safe level c = {self.level:.4g} at step {self.step:g} s (fallback rollouts of {self.horizon:g} s "
                    f"from {self.nodes_checked} band states (nodes and cell samples) keep l > 0, "
                    f"min l {self.min_l:+.4f}, "
                    f"{100 * self.returned_share:.1f}% back to V >= c{share})")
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
    """Whether `safe_level` applies: a time-invariant grid value function of a safety problem."""
    from hjgym.reach.grid.value_function import GridValueFunction

    return mode == "safety" and isinstance(value_function, GridValueFunction) and value_function.is_time_invariant


def level_fingerprint(dynamics, value_function, target, step: float, settings: LevelSettings) -> str:
    vf = value_function
    return io.fingerprint({
        "kind": "safe_level", "level_format": LEVEL_FORMAT,
        "value_function": io.array_digest(np.asarray(vf.values, np.float32)), "grid": vf.grid.describe(),
        "gradient_scheme": vf.gradient_scheme, "dynamics": io.describe_pytree(dynamics),
        "target": io.describe_pytree(target), "step": float(step), "settings": asdict(settings)})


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


def _build(dynamics, vf, target, step: float, steps: int):
    """The compiled per-state checks: the one-step margins and the fallback rollout."""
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

    def rollout(x0):
        """min l at the step ends and max V after the first step, along the fallback."""
        def body(carry, _):
            x, min_l, max_v = carry
            _, u, _, _, _ = flt.linearise(x, jnp.zeros((), jnp.float32))
            ds = disturbances(x, vf.gradient(x))
            ends = jax.vmap(lambda d: held(x, u, d if has_d else None))(ds)
            worst = ends[jnp.argmin(vf.value(ends))]
            return (worst, jnp.minimum(min_l, target(worst)), jnp.maximum(max_v, vf.value(worst))), None

        init = (x0, jnp.asarray(jnp.inf, jnp.float32), jnp.asarray(-jnp.inf, jnp.float32))
        (_, min_l, max_v), _ = jax.lax.scan(body, init, None, length=steps)
        return min_l, max_v

    return jax.jit(jax.vmap(one_step)), jax.jit(jax.vmap(rollout))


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
    steps = max(1, int(math.ceil(settings.horizon / step - 1e-9)))
    one_step, rollout = _build(dynamics, vf, target, step, steps)
    sample = np.flatnonzero((flat > -half_cell) & (flat < max_level + half_cell))
    xs_sample = _node_states(grid, sample)
    speed = np.asarray(jax.vmap(dynamics.dissipation_bound)(jnp.asarray(xs_sample)))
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
        half = np.asarray(grid.spacings, np.float32) / 2
        lo, hi = np.asarray(grid.lo, np.float32), np.asarray(grid.hi, np.float32)
        periodic = np.asarray(grid.is_periodic)
        jitter = np.concatenate([xs + rng.uniform(-half, half, xs.shape).astype(np.float32)
                                 for _ in range(settings.samples_per_node)])
        jitter = np.where(periodic, jitter, np.clip(jitter, lo, hi)).astype(np.float32)
        v_jitter = np.concatenate(_in_batches(jax.jit(lambda z: (vf.value(z),)), jitter, settings.batch))
        starts = np.concatenate([xs, jitter])
        v_starts = np.concatenate([v_nodes, v_jitter.astype(np.float64)])
        order = np.argsort(v_starts, kind="stable")
        starts, v_starts = starts[order], v_starts[order]
    min_l = np.full(len(starts), np.nan)
    max_v = np.full(len(starts), np.nan)
    done = None  # the sorted nodes [first, done) have their rollouts; the bands move up with c
    level, failing_at_zero, level_min_l, checked, returned = None, 0, None, 0, None
    for c in levels:
        a, b = np.searchsorted(v_starts, c - below, "left"), np.searchsorted(v_starts, c + band, "right")
        done = a if done is None else max(done, a)
        while done < b:  # whole batches ahead of the band: one compiled shape, few calls
            end = min(done + settings.batch, len(starts))
            min_l[done:end], max_v[done:end] = _in_batches(rollout, starts[done:end], settings.batch)
            done = end
            if progress is not None:
                progress(done, len(starts))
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
    return SafeLevel(level=level, step=step, horizon=steps * step, band=band, band_below=below,
                     resolution=float(resolution),
                     max_level=float(max_level), nodes_checked=checked, failing_at_zero=failing_at_zero,
                     min_l=level_min_l, returned_share=returned, domain_share=share,
                     certified_one_step=certified, one_step_cover=float(cover),
                     one_step_shortfall=float(shortfall), lipschitz=tuple(float(v) for v in lips),
                     fingerprint=fingerprint or level_fingerprint(dynamics, value_function, target, step, settings),
                     seconds=time.perf_counter() - started)


def cached_safe_level(dynamics, value_function, target, step: float, directory, *,
                      settings: LevelSettings | None = None, progress=None) -> SafeLevel:
    """`safe_level`, loaded from ``directory`` when a file with its fingerprint is there, else
    computed and written atomically. A damaged or mismatched file is reported and recomputed."""
    settings = settings or LevelSettings()
    fp = level_fingerprint(dynamics, value_function, target, step, settings)
    path = Path(directory) / f"safe-level-{fp[:16]}.json"
    with io.fill_lock(path):  # processes asking at once: one computes, the others load its file
        if path.exists():
            try:
                return load_level(path, fp)
            except LevelFileError as exc:
                warnings.warn(f"{exc}; recomputing", RuntimeWarning, stacklevel=2)
        result = safe_level(dynamics, value_function, target, step, settings, progress, fingerprint=fp)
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
