"""The value-function interface, one for grid and neural V(x, t) (their implementations:
`hjgym.reach.grid.value_function`, `hjgym.reach.neural.value_function`).

Every value function gives ``value(x, t)``, ``gradient(x, t)`` and ``time_derivative(x, t)``,
jit- and vmap-able, for a single state ``x`` of shape (n,) or a batch of shape (..., n). A
time-invariant (converged) value function ignores ``t`` and has ``D_t V = 0``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["GRADIENT_SCHEMES", "OUT_OF_DOMAIN", "ValueFunction", "in_box"]

GRADIENT_SCHEMES = ("central", "left", "right")
OUT_OF_DOMAIN = ("error", "clamp")


def in_box(x, lo, hi, unbounded) -> jnp.ndarray:
    """True where every coordinate of ``x`` (..., n) not flagged in ``unbounded`` (periodic or
    angle dimensions) lies in [lo, hi], up to 1e-6 of the range; the value functions' domain test.
    ``lo`` and ``hi`` may be traced (a value function's arrays under jit)."""
    x, lo, hi = jnp.asarray(x), jnp.asarray(lo), jnp.asarray(hi)
    tol = 1e-6 * (hi - lo)
    return jnp.all(((x >= lo - tol) & (x <= hi + tol)) | np.asarray(unbounded, bool), axis=-1)


class ValueFunction(eqx.Module):
    """Abstract value function V(x, t) on a state domain."""

    @property
    def state_dim(self) -> int:
        raise NotImplementedError

    @property
    def is_time_invariant(self) -> bool:
        raise NotImplementedError

    def _value(self, x, t):
        raise NotImplementedError

    def _gradient(self, x, t):
        raise NotImplementedError

    def _time_derivative(self, x, t):
        raise NotImplementedError

    def in_domain(self, x) -> jnp.ndarray:
        raise NotImplementedError

    def _batched(self, fn, x, t, out_tail: tuple[int, ...]):
        x = jnp.asarray(x, dtype=jnp.float32)
        if x.shape[-1:] != (self.state_dim,):
            raise ValueError(f"state must have shape (..., {self.state_dim}); got {x.shape}")
        t = jnp.zeros((), jnp.float32) if t is None else jnp.asarray(t, dtype=jnp.float32)
        lead = x.shape[:-1]
        if not lead and t.ndim == 0:
            return fn(x, t)
        t = jnp.broadcast_to(t, lead)
        flat = jax.vmap(fn)(x.reshape(-1, self.state_dim), t.reshape(-1))
        return flat.reshape(*lead, *out_tail)

    def value(self, x, t=None) -> jnp.ndarray:
        """V(x, t)."""
        return _query(self, "_value", *_as_arrays(x, t))

    def gradient(self, x, t=None) -> jnp.ndarray:
        """The spatial gradient of V at (x, t), shape (..., n)."""
        return _query(self, "_gradient", *_as_arrays(x, t))

    def time_derivative(self, x, t=None) -> jnp.ndarray:
        """D_t V(x, t) (zero for a time-invariant value function)."""
        return _query(self, "_time_derivative", *_as_arrays(x, t))


def _as_arrays(x, t):
    # arrays, not Python floats: a float would be a static argument and recompile for each t
    return jnp.asarray(x, dtype=jnp.float32), None if t is None else jnp.asarray(t, dtype=jnp.float32)


@eqx.filter_jit
def _query(vf: ValueFunction, method: str, x, t):
    """One compiled evaluation per (value function structure, batch shape): the eager path is
    op-by-op and slow; inside a caller's jit this is inlined."""
    tail = (vf.state_dim,) if method == "_gradient" else ()
    return vf._batched(getattr(vf, method), x, t, tail)
