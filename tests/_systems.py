"""Small systems defined the way a user would, shared by the solver and the learners' tests."""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from hjgym.dynamics import ControlAffineDynamics, Dubins3D, param
from hjgym.envs.base import summary_vector
from hjgym.envs.functional import FunctionalEnv, NoisyStart
from hjgym.sets import Ball, Box, InputSet


class SimpleMotion(ControlAffineDynamics):
    """x' = u (+ d) in the plane, ||u|| <= control radius (and ||d|| <= disturbance radius)."""

    control_set: InputSet = Ball.centered(2, 1.0)
    disturbance_set: InputSet | None = None
    state_names = ("x", "y")

    def drift(self, x):
        return jnp.zeros(2, dtype=jnp.float32) * x[0]

    def control_matrix(self, x):
        return jnp.eye(2, dtype=jnp.float32)

    def disturbance_matrix(self, x):
        return jnp.eye(2, dtype=jnp.float32)


class DoubleIntegrator(ControlAffineDynamics):
    """x1' = x2, x2' = u, |u| <= 1."""

    control_set: InputSet = Box.symmetric(1.0)
    disturbance_set: InputSet | None = None
    state_names = ("position", "velocity")

    def drift(self, x):
        return jnp.stack([x[1], jnp.zeros_like(x[1])])

    def control_matrix(self, x):
        return jnp.array([[0.0], [1.0]], dtype=jnp.float32)


class Air3D(ControlAffineDynamics):
    """Relative dynamics of an evader (control, turn rate a) and a pursuer (disturbance, turn rate b):
    x' = -v_a + v_b cos(psi) + a y,  y' = v_b sin(psi) - a x,  psi' = b - a (hj_reachability's Air3d)."""

    evader_speed: jnp.ndarray = param(5.0)
    pursuer_speed: jnp.ndarray = param(5.0)
    control_set: InputSet = Box.symmetric(1.0)
    disturbance_set: InputSet | None = Box.symmetric(1.0)
    state_names = ("x", "y", "psi")
    angle_dims = (2,)

    def drift(self, s):
        psi = s[2]
        return jnp.stack([-self.evader_speed + self.pursuer_speed * jnp.cos(psi),
                          self.pursuer_speed * jnp.sin(psi), jnp.zeros_like(psi)])

    def control_matrix(self, s):
        return jnp.stack([s[1:2], -s[0:1], -jnp.ones(1, dtype=s.dtype)])

    def disturbance_matrix(self, s):
        return jnp.array([[0.0], [0.0], [1.0]], dtype=jnp.float32)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


class _Goal(eqx.Module):
    """A goal disk of radius 0.4 m at (0, 2) in an open 8 x 8 m square; the reward rate is minus the distance."""

    def __call__(self, x, u):
        d = jnp.hypot(x[0], x[1] - 2.0)
        return summary_vector(1.0, d <= 0.4, False, (jnp.abs(x[0]) > 4) | (jnp.abs(x[1]) > 4), -d)


def goal_env():
    """A fast car (1 m/s, 1.5 rad/s) starting at the origin with any heading, 4 s to reach the goal:
    a random policy reaches it in about one episode in ten."""
    box = jnp.array([4.0, 4.0, math.pi], jnp.float32)
    return FunctionalEnv(dynamics=Dubins3D.with_turn_rate(1.5, speed=1.0), summary=_Goal(),
                         start=NoisyStart((0.0, 0.0, 0.0), (0.0, 0.0, math.pi)), obs_low=-box, obs_high=box,
                         violation_penalty=jnp.float32(0.0), wind=jnp.float32(0.0), dt=0.1, substeps=2,
                         horizon_steps=40)
