"""A function transform: the same computation with float32 ``sin``/``cos`` as polynomials.

XLA:CPU evaluates ``jnp.sin`` and ``jnp.cos`` with a scalar routine, about 4x slower than NumPy's
vectorised ones (``bench/mpc.py`` times both) and, in the blimp's RK4 rollouts, most of an MPPI
update. `polynomial_trig(fn)` traces ``fn`` to a jaxpr and evaluates it again with every float32
``sin``/``cos`` replaced by `hjgym._math.sincos` (Cody-Waite reduction and polynomials, within
2e-7 of the true values for |x| up to about 1e4); ``sin`` and ``cos`` of the same value share one
reduction. Everything else is bound as traced, nested ``jit`` calls are inlined, so the result
runs under ``jit``, ``vmap``, ``scan`` and ``grad`` like ``fn``.

The model stays the one `Dynamics` object (no second copy of the equations):
`PolynomialTrigDynamics` wraps one so that ``model(x, u)`` is the transformed call; its
``control_set`` is the wrapped object's.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.extend import core as jcore

from hjgym._math import sincos

__all__ = ["PolynomialTrigDynamics", "polynomial_trig"]

_TRIG = {"sin": 0, "cos": 1}
_INLINE = ("jit", "pjit", "closed_call", "core_call")


def _inner(params):
    j = params.get("jaxpr", params.get("call_jaxpr"))
    return (j.jaxpr, j.consts) if isinstance(j, jcore.ClosedJaxpr) else (j, ())


def _eval(jaxpr, consts, args):
    env = {}
    shared = {}  # input var -> (sin, cos)

    def read(v):
        return v.val if isinstance(v, jcore.Literal) else env[v]

    for v, a in zip(jaxpr.constvars, consts, strict=True):
        env[v] = a
    for v, a in zip(jaxpr.invars, args, strict=True):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in _TRIG and eqn.invars[0].aval.dtype == jnp.float32:
            src = eqn.invars[0]
            key = src if not isinstance(src, jcore.Literal) else id(src)
            if key not in shared:
                shared[key] = sincos(ins[0])
            outs = [shared[key][_TRIG[name]]]
        elif name in _INLINE:
            outs = _eval(*_inner(eqn.params), ins)
        else:
            outs = eqn.primitive.bind(*ins, **eqn.primitive.get_bind_params(eqn.params))
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, o in zip(eqn.outvars, outs, strict=True):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def polynomial_trig(fn):
    """``fn`` with its float32 sin/cos evaluated by `hjgym._math.sincos` (see the module docstring).

    The arguments may be any pytrees; their array leaves are traced, the rest is held fixed.
    """

    def wrapped(*args):
        arrays, static = eqx.partition(args, eqx.is_array)
        leaves, tree = jax.tree_util.tree_flatten(arrays)

        def flat_fn(*flat):
            return fn(*eqx.combine(jax.tree_util.tree_unflatten(tree, flat), static))

        closed, out_shape = jax.make_jaxpr(flat_fn, return_shape=True)(*leaves)
        outs = _eval(closed.jaxpr, closed.consts, leaves)
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), outs)

    return wrapped


class PolynomialTrigDynamics(eqx.Module):
    """``dynamics`` whose ``__call__`` evaluates float32 sin/cos as polynomials (`polynomial_trig`).

    A pytree like the wrapped dynamics (new parameter values do not recompile).
    """

    dynamics: eqx.Module

    def __call__(self, x, u, d=None):
        if d is None:
            return polynomial_trig(lambda m, x_, u_: m(x_, u_))(self.dynamics, x, u)
        return polynomial_trig(lambda m, x_, u_, d_: m(x_, u_, d_))(self.dynamics, x, u, d)

    @property
    def control_set(self):
        return self.dynamics.control_set
