"""MPC costs: small pure functions of (x, u), as equinox modules, with named presets.

A cost has ``stage(x, u)`` -- charged at every planning step, at the state x reached by applying
u (the convention of the environments' rewards) -- and ``terminal(x)`` at the end of the horizon.
The presets are the paper's nominal objectives. None of them knows about obstacles or the
liveness deadline, on purpose: the nominal controller ignores them, so the filter has work to do.

* ``rocket_landing`` -- the paper's MPC cost for the rocket (eq. ``mpc_cost_liveness``):
  ||(u_y, u_z)|| + sqrt((|y| - 20)^2 + (|z| - 20)^2) per step. Its optimum over the MPC's
  horizon is zero thrust (see `RocketLandingCost`), so this nominal never lands by itself.
* ``blimp_goal`` -- the distance from (x, y, z) to the blimp's goal (7, 7, 3) (section V).
* ``dubins_goal`` -- the distance from (x, y) to the Turtlebot's goal (1, 5) (section VI), with a
  terminal weight and a small turn-rate penalty for a smooth plan.
* ``dubins_moving_goal`` -- the same to the goal (1, 3.4) of ``hjgym/DubinsMovingObstacles-v0``
  (the moving disks ignored, as every nominal here ignores the obstacles).
* ``goal_distance`` -- the same for any goal and state components (``goal=``, ``dims=``).

``make_cost(name, **params)`` builds one and rejects unknown names and parameters.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

__all__ = ["COSTS", "Cost", "GoalDistance", "RocketLandingCost", "make_cost"]


def _f32(v):
    return jnp.asarray(v, jnp.float32)


class Cost(eqx.Module):
    """Abstract MPC cost: ``stage(x, u)`` per step and ``terminal(x)`` at the horizon (scalars)."""

    def stage(self, x, u) -> jnp.ndarray:
        raise NotImplementedError

    def terminal(self, x) -> jnp.ndarray:
        return jnp.zeros((), jnp.float32)


class RocketLandingCost(Cost):
    """The paper's rocket MPC cost (eq. ``mpc_cost_liveness``), per step:
    ``control_weight * ||u|| + distance_weight * sqrt((|y| - pad_y)^2 + (|z| - pad_z)^2)``.

    With the paper's weights (1, 1) its minimum over any horizon shorter than about 1.4 s is the
    zero-thrust plan, from every state: thrust u_i moves the position at a later step j by at most
    dt^2 (j - i - 1) ||u_i|| (Euler; rotating the thrust keeps its norm) and the distance term is
    1-Lipschitz, so ``J(u) - J(0) >= (1 - dt^2 H (H - 1) / 2) sum ||u_i||`` -- positive for the
    paper's 1000 steps of 0.0005 s (0.125) and for the preset's 50 of 0.01 s (0.12). A plan that
    lands from (-56.2, 42.5) at rest within the 1-s episode costs 3.8x the free fall over that
    second (``tests/baselines/test_baselines.py``). So the MPC nominal commands (numerically) no thrust and
    never lands: the paper's own observation that "such a nominal controller is insufficient to
    assure the liveness of our system" -- the liveness filter has to do the landing. Lowering
    ``control_weight`` (0.05, 0.01) makes MPPI thrust (|u| about 60-90) but still does not land
    within 1 s from three sampled starts: the 0.5-s horizon and the pad-corner distance stay myopic.
    """

    pad: jnp.ndarray = eqx.field(default=(20.0, 20.0), converter=_f32)
    control_weight: jnp.ndarray = eqx.field(default=1.0, converter=_f32)
    distance_weight: jnp.ndarray = eqx.field(default=1.0, converter=_f32)

    def distance(self, x):
        return jnp.sqrt((jnp.abs(x[0]) - self.pad[0]) ** 2 + (jnp.abs(x[1]) - self.pad[1]) ** 2)

    def stage(self, x, u):
        return self.control_weight * jnp.sqrt(jnp.sum(u * u) + 1e-12) + self.distance_weight * self.distance(x)


class GoalDistance(Cost):
    """``weight * ||x[dims] - goal|| + control_weight * ||u||^2`` per step and
    ``terminal_weight * ||x[dims] - goal||`` at the horizon."""

    goal: jnp.ndarray = eqx.field(converter=_f32)
    dims: tuple[int, ...] = eqx.field(static=True)
    weight: jnp.ndarray = eqx.field(default=1.0, converter=_f32)
    terminal_weight: jnp.ndarray = eqx.field(default=0.0, converter=_f32)
    control_weight: jnp.ndarray = eqx.field(default=0.0, converter=_f32)

    def __check_init__(self):
        if self.goal.shape != (len(self.dims),):
            raise ValueError(f"goal {self.goal.tolist()} must have one entry per dim in {self.dims}")

    def distance(self, x):
        d = x[jnp.array(self.dims)] - self.goal
        return jnp.sqrt(jnp.sum(d * d) + 1e-12)

    def stage(self, x, u):
        return self.weight * self.distance(x) + self.control_weight * jnp.sum(u * u)

    def terminal(self, x):
        return self.terminal_weight * self.distance(x)


def _blimp_goal(**params) -> GoalDistance:
    from hjgym.problems import BLIMP_LAYOUT

    return GoalDistance(**{"goal": BLIMP_LAYOUT.goal, "dims": (0, 1, 2), **params})


def _dubins_goal(**params) -> GoalDistance:
    from hjgym.problems import DUBINS_LAYOUT

    defaults = {"goal": DUBINS_LAYOUT.goal, "dims": (0, 1), "terminal_weight": 5.0, "control_weight": 0.01}
    return GoalDistance(**{**defaults, **params})


def _dubins_moving_goal(**params) -> GoalDistance:
    from hjgym.problems import MOVING_DISKS_LAYOUT

    defaults = {"goal": MOVING_DISKS_LAYOUT.goal, "dims": (0, 1), "terminal_weight": 5.0, "control_weight": 0.01}
    return GoalDistance(**{**defaults, **params})


#: preset name -> builder(**params)
COSTS = {
    "rocket_landing": RocketLandingCost,
    "blimp_goal": _blimp_goal,
    "dubins_goal": _dubins_goal,
    "dubins_moving_goal": _dubins_moving_goal,
    "goal_distance": GoalDistance,
}


def make_cost(name: str, **params) -> Cost:
    """The cost preset ``name`` (see the module docstring) with ``params`` overriding its defaults."""
    if name not in COSTS:
        raise ValueError(f"unknown cost {name!r}; expected one of {sorted(COSTS)}")
    try:
        return COSTS[name](**params)
    except TypeError as exc:
        raise ValueError(f"cost {name!r}: {exc}") from None
