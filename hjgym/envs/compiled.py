"""Jitted functions shared by the environment cores: one compilation per kind of computation.

A core's compiled functions (its RK4 step, its batched summary) depend on two things: the static
part of the pytrees they compute with -- the Dynamics' class and non-array fields, the summary's
layout, the target function's structure, the step ``h`` and ``substeps`` -- and their arrays (the
Dynamics' parameters such as a speed, the target's centres and radii). `split_arrays` separates
the two once, at construction; the static part keys a bounded module-level cache (`shared_jit`)
and the arrays are passed at every call, never closed over. So every ``gym.make`` of the same
kind of environment reuses one compilation, and two cores that differ only in parameter values
share it too while each computes with its own values. Nothing is hashed per call: a core looks
the cache up once and keeps the jitted function bound to its arrays (`rk4_stepper`,
`batched_summary` return ``functools.partial(jitted, arrays)``).

Beside the step, its meaning for the episode (`episode_rules`: success, termination, truncation,
cost, reward), written once for the Gymnasium cores (NumPy) and the pure JAX environments.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Hashable

import numpy as np

from hjgym._jit import shared_jit

__all__ = ["adversarial_stepper", "batched_summary", "episode_rules", "held_step", "join_arrays", "rk4_jit",
           "rk4_stepper", "split_arrays", "wrap_angle_dims"]


def split_arrays(tree) -> tuple[tuple, Hashable]:
    """``(arrays, spec)``: the array leaves of ``tree`` packed into a few flat JAX arrays (one per
    dtype and weak type: each array passed to a jitted function costs ~0.3 us per call) and the
    static rest with the packing, from which `join_arrays` rebuilds ``tree``."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    params, static = eqx.partition(tree, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(params)
    leaves = [jnp.asarray(v) for v in leaves]
    groups: dict[tuple, list] = {}
    where = []
    for v in leaves:
        members = groups.setdefault((v.dtype, v.weak_type), [])
        where.append((list(groups).index((v.dtype, v.weak_type)), sum(m.size for m in members), v.shape))
        members.append(v)
    packed = tuple(jnp.concatenate([m.ravel() for m in members]) for members in groups.values())
    return packed, (treedef, static, tuple(where))


def join_arrays(arrays, spec):
    """The pytree that `split_arrays` gave ``(arrays, spec)`` for, with ``arrays`` (traced or not)."""
    import equinox as eqx
    import jax

    treedef, static, where = spec
    leaves = [arrays[g][start:start + math.prod(shape)].reshape(shape) for g, start, shape in where]
    return eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static)


def rk4_jit(spec, h: float, substeps: int) -> Callable:
    """The shared jitted, batched RK4 of `rk4_stepper` for ``spec`` (of ``(dynamics, summary)``):
    ``(arrays, x, u, d) -> [x', summary(x', u)]``."""
    h, substeps = float(h), int(substeps)
    return shared_jit(("rk4", spec, h, substeps), lambda: _build_rk4(spec, h, substeps))


def held_step(dynamics, summary, x, u, d, h: float, substeps: int):
    """One environment step of one state: ``substeps`` RK4 steps of ``h`` seconds with ``u`` and
    ``d`` held, the angles of ``dynamics.angle_dims`` wrapped into [-pi, pi), then
    ``[x', summary(x', u)]`` (n + 5,). The one step of every core, jitted here batched
    (`rk4_jit`) and inside the pure JAX environments (`hjgym.envs.functional`)."""
    import jax.numpy as jnp
    from jax import lax

    from hjgym.dynamics.base import rk4_step

    def body(_, y):
        return rk4_step(lambda z: dynamics(z, u, d), y, h)

    y = wrap_angle_dims(dynamics, lax.fori_loop(0, substeps, body, x))
    return jnp.concatenate([y, summary(y, u)])


def episode_rules(xp, collision, reached, outside, reward_rate, steps, *, dt: float, horizon_steps: int | None,
                  terminate_on_collision: bool, unfinished_is_cost: bool, violation_penalty):
    """What a step means for its episode, the same for every hjgym environment and both of its
    forms: written once on arrays of ``xp`` (``numpy`` for the Gymnasium cores, ``jax.numpy`` for
    `hjgym.envs.functional`), with the batch shape of ``collision``.

    ``reached`` (the goal's test), ``collision``, ``outside`` (left the arena) and the summary's
    ``reward_rate`` after the step; ``steps`` taken in the episode after it. Returns ``is_success``
    (reached without colliding), ``terminated`` (success, leaving the arena, and a collision where
    ``terminate_on_collision``), ``truncated`` (``steps`` reached ``horizon_steps``; never when
    None), ``cost`` (1 on a step that collides; with ``unfinished_is_cost``, the rocket's liveness
    constraint, 1 on the step an episode ends without success) and ``reward`` (``dt`` times the
    rate, less ``violation_penalty`` times the cost).
    """
    success = reached & ~collision
    terminated = success | outside
    if terminate_on_collision:
        terminated = terminated | collision
    truncated = xp.zeros_like(terminated) if horizon_steps is None else steps >= horizon_steps
    violated = ((terminated | truncated) & ~success) if unfinished_is_cost else collision
    cost = violated.astype(reward_rate.dtype)
    reward = reward_rate * dt - violation_penalty * cost
    return {"is_success": success, "terminated": terminated, "truncated": truncated, "cost": cost, "reward": reward}


def wrap_angle_dims(dynamics, x):
    """``x`` (n,) with the components ``dynamics.angle_dims`` wrapped into [-pi, pi), in JAX."""
    import jax.numpy as jnp

    dims = list(dynamics.angle_dims)
    if not dims:
        return x
    pi = np.float32(math.pi)
    a = jnp.mod(x[jnp.array(dims)] + pi, 2 * pi) - pi
    return x.at[jnp.array(dims)].set(jnp.where(a >= pi, -pi, a))


def _build_rk4(spec, h: float, substeps: int):
    import jax

    def one(arrays, x, u, d):
        dynamics, summary = join_arrays(arrays, spec)
        return held_step(dynamics, summary, x, u, d, h, substeps)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0)))


def rk4_stepper(dynamics, h: float, substeps: int, summary):
    """A jitted, batched zero-order-hold RK4 of ``dynamics``: ``(x, u, d) -> [x', summary(x', u)]``.

    ``x`` (N, n), ``u`` (N, m) and ``d`` (N, k) are held over ``substeps`` RK4 steps of ``h``
    seconds; the angles of ``dynamics.angle_dims`` are wrapped into [-pi, pi) at the end, and
    ``summary`` (a pytree callable as ``summary(x, u)``, see `hjgym.envs.base.Core`) is evaluated
    there, in the same compiled call. The result is one (N, n + 5) float32 array. The compiled
    function is shared with every stepper of equal static parts (`rk4_jit`); this one is bound
    to the arrays of ``dynamics`` and ``summary``.
    """
    arrays, spec = split_arrays((dynamics, summary))
    return functools.partial(rk4_jit(spec, h, substeps), arrays)


def adversarial_stepper(dynamics, h: float, substeps: int, summary, mode: str = "safety"):
    """`rk4_stepper` fed the worst disturbance of a value function, held over the step: d* =
    argmin_d grad V . f3 d for ``mode`` "safety" (argmax for "liveness"), from V's gradient at the
    step's start state: ``(vf, x, u) -> [x', summary]``, shared like the stepper (the value
    function is an argument, so one compilation serves every value function of one structure)."""
    import jax

    arrays, spec = split_arrays((dynamics, summary))
    step = rk4_jit(spec, h, substeps)

    def build():
        def adversarial(a, vf, x, u):
            dyn = join_arrays(a, spec)[0]
            d_star = jax.vmap(lambda y: dyn.optimal_disturbance(y, vf.gradient(y), mode))(x)
            return step(a, x, u, d_star)

        return jax.jit(adversarial)

    return functools.partial(shared_jit(("adversarial", spec, float(h), int(substeps), mode), build), arrays)


def batched_summary(summary):
    """``summary`` over a batch, jitted and shared like `rk4_stepper`: ``(x, u) -> (N, 5)``."""
    import jax

    arrays, spec = split_arrays(summary)

    def build():
        return jax.jit(jax.vmap(lambda a, x, u: join_arrays(a, spec)(x, u), in_axes=(None, 0, 0)))

    return functools.partial(shared_jit(("summary", spec), build), arrays)
