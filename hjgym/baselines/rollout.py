"""What every MPC here shares: integrators of a Dynamics object, rollout costs, plan shifting.

Planning uses the controller's nominal model -- the environment's own Dynamics object with the
disturbance at zero -- integrated with a named scheme (``euler``, the paper's rocket MPC, or
``rk4``, the environments' integrator) over ``substeps`` sub-steps per planning step, holding the
control (zero-order hold, as the environments do).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from hjgym.dynamics.base import rk4_step

__all__ = ["INTEGRATORS", "control_centre", "control_half_range", "make_integrator", "planning_state", "rollout_cost",
           "rollout_costs", "rollout_states", "shift_plan"]


def planning_state(obs, state_dim: int, *, batch: bool) -> jnp.ndarray:
    """The state an MPC plans from: the first ``state_dim`` components of the observation (one
    (n',), or with ``batch`` also (N, n')). hjgym's observations start with the state; what
    follows it (``hjgym/DubinsMovingObstacles-v0``'s time and disk centres) the model does not use."""
    x = jnp.asarray(obs, jnp.float32)
    ranks = (1, 2) if batch else (1,)
    if x.ndim not in ranks or x.shape[-1] < state_dim:
        expected = "(n,) or (N, n)" if batch else "one state (n,)"
        raise ValueError(f"observation of shape {x.shape}: expected {expected} starting with the model's "
                         f"{state_dim} state components")
    return x[..., :state_dim]


def euler(dynamics, x, u, h):
    """One explicit Euler step of ``h`` seconds."""
    return x + h * dynamics(x, u)


def rk4(dynamics, x, u, h):
    """One classical Runge-Kutta step of ``h`` seconds (u held; `hjgym.dynamics.rk4_step`)."""
    return rk4_step(lambda y: dynamics(y, u), x, h)


INTEGRATORS = {"euler": euler, "rk4": rk4}


def make_integrator(name: str, dt: float, substeps: int = 1):
    """``step(dynamics, x, u) -> x'`` over ``dt`` seconds in ``substeps`` steps of scheme ``name``."""
    if name not in INTEGRATORS:
        raise ValueError(f"unknown integrator {name!r}; expected one of {sorted(INTEGRATORS)}")
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer; got {substeps}")
    scheme, h, n = INTEGRATORS[name], float(dt) / int(substeps), int(substeps)

    def step(dynamics, x, u):
        if n == 1:
            return scheme(dynamics, x, u, h)
        return lax.fori_loop(0, n, lambda _, y: scheme(dynamics, y, u, h), x)

    return step


def rollout_states(dynamics, step, x0, plan):
    """The states (H, n) after each of the H controls of ``plan`` (H, m), from ``x0``."""

    def body(x, u):
        x1 = step(dynamics, x, u)
        return x1, x1

    return lax.scan(body, x0, plan)[1]


def rollout_cost(dynamics, cost, step, x0, plan):
    """Sum over the plan of ``cost.stage(x_{i+1}, u_i)`` plus ``cost.terminal(x_H)``."""

    def body(x, u):
        x1 = step(dynamics, x, u)
        return x1, cost.stage(x1, u)

    x_end, stages = lax.scan(body, x0, plan)
    return jnp.sum(stages) + cost.terminal(x_end)


def rollout_costs(dynamics, cost, step, x0, controls):
    """`rollout_cost` of each of K sequences ``controls`` (K, H, m) from one ``x0``, as (K,).

    The samples ride on the last axis (the states are (n, K), the controls of a step (m, K)), so
    that every elementwise operation of the dynamics and the cost runs over K contiguous numbers;
    vmapping `rollout_cost` over a leading sample axis gives the same numbers about twice as
    slowly on a CPU (strided component access).
    """
    k = controls.shape[0]
    per_step = jnp.transpose(controls, (1, 2, 0))  # (H, m, K)
    one_step = jax.vmap(lambda x, u: step(dynamics, x, u), in_axes=(1, 1), out_axes=1)
    stage = jax.vmap(cost.stage, in_axes=(1, 1))

    def body(x, u):
        x1 = one_step(x, u)
        return x1, stage(x1, u)

    x_start = jnp.broadcast_to(jnp.asarray(x0, jnp.float32)[:, None], (x0.shape[0], k))
    x_end, stages = lax.scan(body, x_start, per_step)
    return jnp.sum(stages, axis=0) + jax.vmap(cost.terminal, in_axes=1)(x_end)


def shift_plan(plan):
    """The receding-horizon warm start: drop the executed first control, repeat the last one."""
    return jnp.concatenate([plan[1:], plan[-1:]], axis=0)


def control_centre(control_set) -> jnp.ndarray:
    """The centre of the control set (its support's maximiser for a zero direction)."""
    return jnp.asarray(control_set.argmax(jnp.zeros(control_set.dim, jnp.float32)), jnp.float32)


def control_half_range(control_set) -> jnp.ndarray:
    """Per component, half the width of the control set (the unit of sampling noise and steps)."""
    if hasattr(control_set, "lo") and hasattr(control_set, "hi"):
        return (jnp.asarray(control_set.hi) - jnp.asarray(control_set.lo)) / 2
    if hasattr(control_set, "radius"):
        return jnp.full((control_set.dim,), control_set.radius, jnp.float32)
    return jnp.asarray(control_set.max_magnitudes(), jnp.float32)
