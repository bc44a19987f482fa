"""Shooting MPC: single shooting with projected gradient steps, warm-started (the Turtlebot's nominal).

The paper's hardware run (section VI) drives the Turtlebot with "a shooting-based MPC nominal
controller that does not consider obstacle avoidance". This one optimises the control sequence
of a horizon directly (single shooting): the rollout cost is differentiated through the
integrator with `jax.grad`, and each iteration takes a projected step of decreasing length
(a fraction of the control range, along the normalised gradient) onto the control set. The
initial guess is the best of the shifted previous plan and ``candidates`` constant sequences
spread over the control range (for several controls, all components move together), which keeps
it from settling into the wrong turn. The best sequence seen is returned; its first control is
applied (receding horizon). Everything but the plan is pure and compiled once: a control step of
the Dubins preset (horizon 30, 10 iterations) takes well under 2 ms on a CPU after compilation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym.baselines.rollout import (
    control_centre,
    control_half_range,
    make_integrator,
    planning_state,
    rollout_cost,
    shift_plan,
)

__all__ = ["ShootingConfig", "ShootingMPC", "shooting_update"]


@dataclass(frozen=True)
class ShootingConfig:
    """horizon: planning steps of ``dt`` seconds (None: the environment's step). iterations:
    projected gradient steps per control step; the k-th moves at most ``step_size * decay**k``
    half ranges. candidates: constant initial guesses besides the warm start. integrator,
    substeps: the rollout's scheme."""

    horizon: int = 30
    dt: float | None = 0.1
    iterations: int = 10
    step_size: float = 0.5
    decay: float = 0.75
    candidates: int = 7
    integrator: str = "rk4"
    substeps: int = 1

    def __post_init__(self):
        for name in ("horizon", "iterations", "substeps"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer; got {value}")
        if int(self.candidates) != self.candidates or self.candidates < 0:
            raise ValueError(f"candidates must be an integer >= 0; got {self.candidates}")
        if self.dt is not None and not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt must be a positive number of seconds or None; got {self.dt}")
        if not (self.step_size > 0 and 0 < self.decay <= 1):
            raise ValueError(f"need step_size > 0 and 0 < decay <= 1; got {self.step_size}, {self.decay}")
        make_integrator(self.integrator, 1.0, self.substeps)

    def replace(self, **changes) -> ShootingConfig:
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


@eqx.filter_jit
def shooting_update(dynamics, cost, config: ShootingConfig, dt: float, x0, plan):
    """Optimise ``plan`` (H, m) from ``x0``; returns ``(best plan, its cost)``. Pure."""
    step = make_integrator(config.integrator, dt, config.substeps)
    cset = dynamics.control_set
    half = control_half_range(cset)

    def total(u):
        return rollout_cost(dynamics, cost, step, x0, u)

    if config.candidates:
        levels = jnp.linspace(-1.0, 1.0, config.candidates)
        constants = cset.project(control_centre(cset) + levels[:, None, None] * half * jnp.ones_like(plan)[None])
        guesses = jnp.concatenate([plan[None], constants], axis=0)
        costs = jax.vmap(total)(guesses)
        plan = guesses[jnp.argmin(costs)]
    value_and_grad = jax.value_and_grad(total)

    def body(carry, k):
        u, best_u, best_c = carry
        c, g = value_and_grad(u)
        better = c < best_c
        best_u, best_c = jnp.where(better, u, best_u), jnp.where(better, c, best_c)
        g = g / half
        scale = jnp.max(jnp.abs(g))
        length = config.step_size * config.decay ** k
        u = cset.project(u - length * half * g / jnp.where(scale > 0, scale, 1.0))
        return (u, best_u, best_c), None

    ks = jnp.arange(config.iterations, dtype=jnp.float32)
    (u, best_u, best_c), _ = jax.lax.scan(body, (plan, plan, jnp.asarray(jnp.inf, jnp.float32)), ks)
    c_last = total(u)
    better = c_last < best_c
    return jnp.where(better, u, best_u), jnp.where(better, c_last, best_c)


class ShootingMPC:
    """The shooting-MPC controller: ``mpc(obs) -> action``, re-planned at every call.

    ``dynamics`` gives the model and the control set (the action bounds), ``cost`` a `Cost`
    (``make_cost("dubins_goal")`` for the Turtlebot), ``config`` a `ShootingConfig` (keyword
    arguments override its fields); ``control_dt`` is the environment's step (the plan is shifted
    by one planning step once ``config.dt`` seconds have passed). Deterministic: no sampling.
    """

    def __init__(self, dynamics, cost, config: ShootingConfig | None = None, *, control_dt: float | None = None,
                 **overrides):
        config = config or ShootingConfig()
        if overrides:
            config = config.replace(**overrides)
        if config.dt is None and control_dt is None:
            raise ValueError("give the planning step: config.dt or control_dt (the environment's dt)")
        self.dynamics, self.cost, self.config = dynamics, cost, config
        self.control_dt = float(control_dt if control_dt is not None else config.dt)
        self.dt = float(config.dt if config.dt is not None else self.control_dt)
        self._centre = np.asarray(control_centre(dynamics.control_set))
        self.plan: jnp.ndarray | None = None
        self.plan_cost = None
        self._elapsed = 0.0

    @classmethod
    def from_env(cls, env, cost, config: ShootingConfig | None = None, **overrides) -> ShootingMPC:
        base = env.unwrapped
        return cls(base.dynamics, cost, config, control_dt=float(base.dt), **overrides)

    def reset(self, seed: int | None = None) -> None:
        """Forget the plan (the seed is accepted for the protocol; nothing here is random)."""
        self.plan, self.plan_cost, self._elapsed = None, None, 0.0

    def __call__(self, obs) -> np.ndarray:
        x = planning_state(obs, self.dynamics.state_dim, batch=False)
        if self.plan is None:
            self.plan = jnp.broadcast_to(jnp.asarray(self._centre), (self.config.horizon, self._centre.shape[0]))
        else:
            self._elapsed += self.control_dt
            while self._elapsed >= self.dt - 1e-9:  # a planning step has passed: recede
                self.plan = shift_plan(self.plan)
                self._elapsed -= self.dt
        self.plan, self.plan_cost = shooting_update(self.dynamics, self.cost, self.config, self.dt, x, self.plan)
        return np.asarray(self.dynamics.control_set.project(self.plan[0]), np.float32)

    def __repr__(self) -> str:
        c = self.config
        return f"ShootingMPC(horizon={c.horizon}, dt={self.dt}, iterations={c.iterations})"
