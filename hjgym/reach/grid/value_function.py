"""`GridValueFunction`: V on a grid at one or more times, interpolated multilinearly, and the
finite-difference gradients at its nodes."""

from __future__ import annotations

import itertools
import json
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from hjgym._files import json_default
from hjgym.reach.grid.grid import Grid
from hjgym.reach.value_function import GRADIENT_SCHEMES, OUT_OF_DOMAIN, ValueFunction, in_box

__all__ = ["GridValueFunction", "node_gradients"]


def node_gradients(values, grid: Grid, scheme: str = "central") -> jnp.ndarray:
    """Finite-difference gradients at the nodes, shape (n, *grid.shape).

    ``central`` by default; ``left`` / ``right`` are the one-sided differences of the paper's
    section VII-B (at a kink they pick one side's slope). Periodic dimensions wrap around; at
    the edges of a non-periodic dimension the one-sided difference that stays inside is used.
    """
    if scheme not in GRADIENT_SCHEMES:
        raise ValueError(f"unknown gradient scheme {scheme!r}; expected one of {GRADIENT_SCHEMES}")
    return _node_gradients(jnp.asarray(values, jnp.float32), grid, scheme)


@partial(jax.jit, static_argnums=(1, 2))
def _node_gradients(v, grid: Grid, scheme: str):
    out = []
    for i, h in enumerate(grid.spacings):
        if grid.is_periodic[i]:
            fwd = (jnp.roll(v, -1, axis=i) - v) / h
            bwd = (v - jnp.roll(v, 1, axis=i)) / h
        else:
            d = jnp.diff(v, axis=i) / h
            first = lax.slice_in_dim(d, 0, 1, axis=i)
            last = lax.slice_in_dim(d, d.shape[i] - 1, d.shape[i], axis=i)
            bwd = jnp.concatenate([first, d], axis=i)  # (v_i - v_{i-1}) / h; the first node uses the forward one
            fwd = jnp.concatenate([d, last], axis=i)
        out.append({"central": 0.5 * (fwd + bwd), "left": bwd, "right": fwd}[scheme])
    return jnp.stack(out)


class GridValueFunction(ValueFunction):
    """V on a grid at one or more times, interpolated multilinearly.

    Attributes:
        grid: the `Grid`.
        values: V at the nodes, shape (n_times, *grid.shape), times ascending.
        times: the times t of the snapshots (t = 0 is the start, T the horizon).
        gradients: node gradients (n_times, n, *grid.shape) for ``gradient_scheme``.
        out_of_domain: what a state outside a non-periodic dimension's [lo, hi] gets:
            ``"error"`` raises at run time (also under jit, through ``equinox.error_if``);
            ``"clamp"`` evaluates at the nearest point of the domain.

    Times outside [times[0], times[-1]] are clamped into it. Between snapshots V is linear in t,
    and ``time_derivative`` is the slope between the two bracketing snapshots.
    """

    grid: Grid = eqx.field(static=True)
    values: jnp.ndarray
    times: jnp.ndarray
    gradients: jnp.ndarray
    time_invariant: bool = eqx.field(static=True)
    gradient_scheme: str = eqx.field(static=True)
    out_of_domain: str = eqx.field(static=True)
    metadata_json: str = eqx.field(static=True)

    def __init__(self, grid: Grid, values, times, time_invariant: bool | None = None, metadata: dict | None = None,
                 gradient_scheme: str = "central", out_of_domain: str = "error"):
        values = np.asarray(values, dtype=np.float32)
        if values.shape == grid.shape:
            values = values[None]
        times = np.atleast_1d(np.asarray(times, dtype=np.float32))
        if values.shape[1:] != grid.shape or values.shape[0] != times.shape[0]:
            raise ValueError(f"values of shape {values.shape} do not match {times.shape[0]} times on a "
                             f"grid of shape {grid.shape}")
        if np.any(np.diff(times) <= 0):
            raise ValueError(f"times must be strictly increasing; got {times}")
        if not np.all(np.isfinite(values)):
            raise ValueError("value function contains non-finite values")
        if out_of_domain not in OUT_OF_DOMAIN:
            raise ValueError(f"unknown out_of_domain policy {out_of_domain!r}; expected one of {OUT_OF_DOMAIN}")
        self.grid = grid
        self.values = jnp.asarray(values)
        self.times = jnp.asarray(times)
        self.gradients = jnp.stack([node_gradients(v, grid, gradient_scheme) for v in values])
        self.time_invariant = bool(len(times) == 1 if time_invariant is None else time_invariant)
        self.gradient_scheme = gradient_scheme
        self.out_of_domain = out_of_domain
        self.metadata_json = json.dumps(metadata or {}, sort_keys=True, default=json_default)

    # ---- helpers ---------------------------------------------------------------------------
    @property
    def metadata(self) -> dict:
        return json.loads(self.metadata_json)

    @property
    def state_dim(self) -> int:
        return self.grid.ndim

    @property
    def is_time_invariant(self) -> bool:
        return self.time_invariant

    def with_options(self, *, gradient_scheme: str | None = None, out_of_domain: str | None = None):
        """The same value function with another gradient scheme or out-of-domain policy."""
        return GridValueFunction(
            self.grid, np.asarray(self.values), np.asarray(self.times), self.time_invariant, self.metadata,
            gradient_scheme or self.gradient_scheme, out_of_domain or self.out_of_domain)

    def in_domain(self, x) -> jnp.ndarray:
        """True where every non-periodic coordinate lies in [lo, hi] (batched over leading dims)."""
        return in_box(x, np.asarray(self.grid.lo), np.asarray(self.grid.hi), self.grid.is_periodic)

    def check_domain(self, x) -> None:
        """Raise a ValueError naming the state if ``x`` (one state or a batch) leaves the domain."""
        x = np.asarray(x, dtype=np.float64)
        ok = np.asarray(self.in_domain(x))
        if not np.all(ok):
            bad = x.reshape(-1, self.state_dim)[~ok.reshape(-1)][0]
            raise ValueError(f"state {bad.tolist()} lies outside the value function's domain "
                             f"lo={list(self.grid.lo)}, hi={list(self.grid.hi)} (non-periodic dims "
                             f"{[i for i in range(self.state_dim) if not self.grid.is_periodic[i]]})")

    def _corners(self, x):
        """Corner indices and weights for multilinear interpolation of one state."""
        grid = self.grid
        lo = jnp.asarray(grid.lo, jnp.float32)
        inv_dx = jnp.asarray([1.0 / h for h in grid.spacings], jnp.float32)
        pos = (x - lo) * inv_dx
        if self.out_of_domain == "error":
            pos = eqx.error_if(pos, ~self.in_domain(x),
                               f"state outside the value function's domain lo={list(grid.lo)}, hi={list(grid.hi)}")
        idx0, idx1, w1 = [], [], []
        for i, n in enumerate(grid.shape):
            p = pos[i]
            if grid.is_periodic[i]:
                p = jnp.mod(p, n)
                i0 = jnp.floor(p).astype(jnp.int32)
                frac = p - i0
                i0 = jnp.mod(i0, n)
                i1 = jnp.mod(i0 + 1, n)
            else:
                p = jnp.clip(p, 0.0, n - 1.0)
                i0 = jnp.clip(jnp.floor(p).astype(jnp.int32), 0, n - 2)
                frac = p - i0
                i1 = i0 + 1
            idx0.append(i0)
            idx1.append(i1)
            w1.append(frac)
        return idx0, idx1, w1

    def _interp_space(self, arrays, x):
        """Multilinear interpolation of ``arrays`` (..., *grid.shape) at one state."""
        idx0, idx1, w1 = self._corners(x)
        total = 0.0
        for bits in itertools.product((0, 1), repeat=self.grid.ndim):
            weight = 1.0
            index = []
            for i, b in enumerate(bits):
                weight = weight * (w1[i] if b else 1.0 - w1[i])
                index.append(idx1[i] if b else idx0[i])
            total = total + weight * arrays[(Ellipsis, *index)]
        return total

    def _time_bracket(self, t):
        times = self.times
        if self.time_invariant or times.shape[0] == 1:
            return 0, 0, jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32)
        t = jnp.clip(t, times[0], times[-1])
        k = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
        span = times[k + 1] - times[k]
        return k, k + 1, (t - times[k]) / span, span

    def _value(self, x, t):
        k0, k1, w, _ = self._time_bracket(t)
        v = self._interp_space(self.values, x)  # (n_times,)
        return (1.0 - w) * v[k0] + w * v[k1]

    def _gradient(self, x, t):
        k0, k1, w, _ = self._time_bracket(t)
        g = self._interp_space(self.gradients, x)  # (n_times, n)
        return (1.0 - w) * g[k0] + w * g[k1]

    def _time_derivative(self, x, t):
        if self.time_invariant or self.times.shape[0] == 1:
            return jnp.zeros((), jnp.float32) * x[0]
        k0, k1, _, span = self._time_bracket(t)
        v = self._interp_space(self.values, x)
        return (v[k1] - v[k0]) / span

    # ---- summaries -------------------------------------------------------------------------
    def brt_fraction(self, time_index: int = 0) -> float:
        """The fraction of grid nodes in the BRT {V <= 0} at one snapshot."""
        return float(jnp.mean(self.values[time_index] <= 0))
