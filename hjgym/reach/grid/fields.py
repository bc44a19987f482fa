"""The target l(x, t) and the obstacle o(x, t) of a solve, as grid fields the solver's compiled
loop evaluates at the end of every time step.

A field is constant (an array on the grid: today's static targets), sampled (arrays at given
times, linear in t between them and clamped outside them), or a function of (x, t) evaluated on
the grid's nodes inside the loop. Every kind gives its values in the kernel's work layout
(`hjgym.reach.grid.kernel.to_work_layout`), as a function of the time to go tau = T - t.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.kernel import to_work_layout

__all__ = ["ConstantField", "Field", "FunctionField", "SampledField", "as_field", "node_states", "on_nodes",
           "on_nodes_at", "takes_time"]


def node_states(grid: Grid) -> jnp.ndarray:
    """The grid's nodes as states, shape (*grid.shape, ndim), float32 (`Grid.states` on device)."""
    return jnp.asarray(grid.states(np.float32))


def on_nodes(fn: Callable, states: jnp.ndarray) -> jnp.ndarray:
    """``fn`` of one state mapped over every node of ``states`` (as `node_states` gives them)."""
    for _ in range(states.ndim - 1):
        fn = jax.vmap(fn)
    return fn(states)


class Field(eqx.Module):
    """Values on the grid as a function of the time to go tau (work layout)."""

    def at(self, tau):
        raise NotImplementedError

    @property
    def time_varying(self) -> bool:
        return True


class ConstantField(Field):
    values: jnp.ndarray  # work layout

    def at(self, tau):
        return self.values

    @property
    def time_varying(self) -> bool:
        return False


class SampledField(Field):
    """Arrays at the times to go ``taus`` (ascending), linear in between, clamped outside."""

    values: jnp.ndarray  # (K, *work shape)
    taus: jnp.ndarray  # (K,)

    def at(self, tau):
        k = jnp.clip(jnp.searchsorted(self.taus, tau, side="right") - 1, 0, self.taus.shape[0] - 2)
        span = self.taus[k + 1] - self.taus[k]
        w = jnp.clip((tau - self.taus[k]) / jnp.where(span > 0, span, 1.0), 0.0, 1.0)
        return (1 - w) * self.values[k] + w * self.values[k + 1]


class FunctionField(Field):
    """``fn(x, t)`` evaluated on every node at t = horizon - tau."""

    fn_arrays: object  # the function's arrays (an equinox Module's: a moving obstacle's centres)
    fn_static: object = eqx.field(static=True)  # and its static rest (a plain function: all of it)
    states: jnp.ndarray  # the grid's nodes, built once (`node_states`)
    horizon: jnp.ndarray
    shape: tuple = eqx.field(static=True)

    def __init__(self, fn: Callable, states, horizon, shape):
        self.fn_arrays, self.fn_static = eqx.partition(fn, eqx.is_array)
        self.states, self.horizon, self.shape = states, horizon, tuple(shape)

    def at(self, tau):
        t = self.horizon - tau
        fn = eqx.combine(self.fn_arrays, self.fn_static)
        values = on_nodes(lambda x: fn(x, t), self.states)
        if values.shape != self.shape:
            raise ValueError(f"a function of (x, t) must return a scalar per state; got shape "
                             f"{values.shape[len(self.shape):]}")
        return to_work_layout(values.astype(jnp.float32), self.shape)


@eqx.filter_jit
def on_nodes_at(fn: Callable, states: jnp.ndarray, ts: jnp.ndarray) -> jnp.ndarray:
    """``fn(x, t)`` on every node of ``states`` at each of the times ``ts``: (len(ts), *nodes)."""
    return jax.vmap(lambda t: on_nodes(lambda x: fn(x, t), states))(ts)


@eqx.filter_jit
def _field_at(field: Field, tau):
    return field.at(tau)


def takes_time(fn) -> bool:
    """Whether a callable is a function of (x, t) rather than of x alone: it takes two positional
    arguments (a bound method's self not counted)."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # builtins without a signature: a function of x
        return False
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = [p for p in positional if p.default is p.empty]
    return len(required) >= 2 or (len(required) == 1 and any(p.kind == p.VAR_POSITIONAL for p in params))


def as_field(spec, grid: Grid, horizon: float, times: np.ndarray | None, name: str,
             static_values: Callable[[object, Grid], np.ndarray]) -> Field:
    """The field of a target or obstacle given as a callable of x (constant), a callable of
    (x, t), an array on the grid (constant), or arrays of shape (len(times), *grid.shape) sampled
    at the output times ``times`` (ascending t).

    ``static_values(spec, grid)`` evaluates a time-invariant spec on the grid (the solver's
    `evaluate_target`, with its checks).
    """
    if callable(spec):
        if not takes_time(spec):
            return ConstantField(to_work_layout(jnp.asarray(static_values(spec, grid)), grid.shape))
        field = FunctionField(spec, node_states(grid), jnp.float32(horizon), tuple(grid.shape))
        for tau in (0.0, horizon):  # the ends of the solve: finite, one scalar per state
            values = np.asarray(_field_at(field, jnp.float32(tau)))
            if not np.all(np.isfinite(values)):
                raise ValueError(f"{name} function of (x, t) is not finite everywhere on the grid at "
                                 f"t = {horizon - tau:g}")
        return field
    values = np.asarray(spec, dtype=np.float32)
    if values.shape == tuple(grid.shape):
        return ConstantField(to_work_layout(jnp.asarray(static_values(values, grid)), grid.shape))
    if times is None or values.shape != (len(times), *grid.shape):
        per_time = "" if times is None else f" or {(len(times), *grid.shape)} (one per output time)"
        expected = f"{tuple(grid.shape)}{per_time}"
        raise ValueError(f"{name} array has shape {values.shape}; expected the grid's {expected}")
    if len(times) < 2:
        raise ValueError(f"a sampled {name} needs at least two output times; got {len(times)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name} samples are not finite everywhere on the grid")
    taus = horizon - np.asarray(times, np.float64)[::-1]  # ascending in tau
    work = to_work_layout(jnp.asarray(values[::-1].copy()), grid.shape)
    return SampledField(work, jnp.asarray(taus, jnp.float32))
