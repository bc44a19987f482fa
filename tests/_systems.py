"""Small systems defined the way a user would, shared by the solver tests."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from hjgym.dynamics import ControlAffineDynamics, param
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
