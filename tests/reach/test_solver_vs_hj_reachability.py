"""The grid solver against hj_reachability, the peer library (a dev dependency; skipped without it)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest
from _systems import Air3D, iou

from hjgym.dynamics import Dubins3D
from hjgym.reach import Grid, SolverSettings, solve
from hjgym.sets import Ball, Box, Sphere

hj = pytest.importorskip("hj_reachability")

# radius 0.55: no node of the 0.1-spaced grids lies on the circle (no float32 ties in V <= 0)
DISK = Sphere((0.0, 0.0), 0.55, dims=(0, 1))


def hj_reference(hj_dynamics, lo, hi, shape, periodic_dim, l_fn, horizon):
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(hj.sets.Box(np.asarray(lo), np.asarray(hi)),
                                                                   shape, periodic_dims=periodic_dim)
    settings = hj.SolverSettings.with_accuracy("very_high",
                                               hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    values = hj.step(settings, hj_dynamics, grid, 0.0, l_fn(grid.states), -horizon, progress_bar=False)
    return np.asarray(grid.states), np.asarray(values)


@pytest.mark.slow
def test_air3d_matches_hj_reachability():
    lo, hi, shape, horizon = (-6.0, -10.0, 0.0), (20.0, 10.0, 2 * math.pi), (31, 31, 31), 0.5
    grid = Grid(lo, hi, shape, periodic_dims=(2,))
    ours = solve(Air3D(), grid, Sphere((0.0, 0.0), 5.0, dims=(0, 1)), horizon, "safety",
                 settings=SolverSettings(semantics="hj_reachability"), progress=False)
    states, ref = hj_reference(hj.systems.Air3d(), lo, hi, shape, 2,
                               lambda s: jnp.linalg.norm(s[..., :2], axis=-1) - 5.0, horizon)
    np.testing.assert_allclose(grid.states(), states, atol=1e-5)  # the same nodes
    v = np.asarray(ours.values[0])
    assert np.abs(v - ref).max() < 1e-4
    assert iou(v <= 0, ref <= 0) > 0.999
    # the BRT has grown beyond the capture cylinder
    assert (v <= 0).sum() > 1.2 * (np.linalg.norm(states[..., :2], axis=-1) <= 5.0).sum()


class HJDubins(hj.dynamics.ControlAndDisturbanceAffineDynamics):
    """Our Dubins car (phi from the y axis) written for hj_reachability."""

    def __init__(self, speed, turn_rate):
        self.speed = speed
        super().__init__("max", "min", hj.sets.Box(jnp.array([-turn_rate]), jnp.array([turn_rate])),
                         hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

    def open_loop_dynamics(self, state, time):
        return jnp.array([self.speed * jnp.sin(state[2]), self.speed * jnp.cos(state[2]), 0.0])

    def control_jacobian(self, state, time):
        return jnp.array([[0.0], [0.0], [1.0]])

    def disturbance_jacobian(self, state, time):
        return jnp.zeros((3, 1))


@pytest.mark.slow
def test_dubins_avoid_matches_hj_reachability():
    lo, hi, shape, horizon = (-1.5, -1.5, -math.pi), (1.5, 1.5, math.pi), (31, 31, 27), 1.0
    grid = Grid(lo, hi, shape, periodic_dims=(2,))
    dyn = Dubins3D.with_turn_rate(1.0, speed=1.0)
    ours = solve(dyn, grid, DISK, horizon, "safety", settings=SolverSettings(semantics="hj_reachability"),
                 progress=False)
    states, ref = hj_reference(HJDubins(1.0, 1.0), lo, hi, shape, 2,
                               lambda s: jnp.linalg.norm(s[..., :2], axis=-1) - 0.55, horizon)
    np.testing.assert_allclose(grid.states(), states, atol=1e-5)
    v = np.asarray(ours.values[0])
    assert np.abs(v - ref).max() < 1e-4
    assert iou(v <= 0, ref <= 0) > 0.999
    assert (v <= 0).sum() > 1.2 * (np.linalg.norm(states[..., :2], axis=-1) <= 0.55).sum()


class HJDubinsDrift(hj.dynamics.ControlAndDisturbanceAffineDynamics):
    """Our Dubins car with a planar velocity disturbance ||(d1, d2)|| <= radius, for hj_reachability."""

    def __init__(self, speed, turn_rate, radius):
        self.speed = speed
        super().__init__("max", "min", hj.sets.Box(jnp.array([-turn_rate]), jnp.array([turn_rate])),
                         hj.sets.Ball(jnp.zeros(2), radius))

    def open_loop_dynamics(self, state, time):
        return jnp.array([self.speed * jnp.sin(state[2]), self.speed * jnp.cos(state[2]), 0.0])

    def control_jacobian(self, state, time):
        return jnp.array([[0.0], [0.0], [1.0]])

    def disturbance_jacobian(self, state, time):
        return jnp.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_dubins_with_a_velocity_disturbance_matches_hj_reachability():
    """The disturbance of the physics twin's problem: the BRT grows past the undisturbed one."""
    lo, hi, shape, horizon = (-1.5, -1.5, -math.pi), (1.5, 1.5, math.pi), (31, 31, 27), 1.0
    grid = Grid(lo, hi, shape, periodic_dims=(2,))
    dyn = Dubins3D(speed=1.0, control_set=Box.symmetric(1.0), disturbance_set=Ball.centered(2, 0.3))
    ours = solve(dyn, grid, DISK, horizon, "safety", settings=SolverSettings(semantics="hj_reachability"),
                 progress=False)
    states, ref = hj_reference(HJDubinsDrift(1.0, 1.0, 0.3), lo, hi, shape, 2,
                               lambda s: jnp.linalg.norm(s[..., :2], axis=-1) - 0.55, horizon)
    v = np.asarray(ours.values[0])
    assert np.abs(v - ref).max() < 1e-4
    assert iou(v <= 0, ref <= 0) > 0.999
    calm = np.asarray(solve(Dubins3D.with_turn_rate(1.0, speed=1.0), grid, DISK, horizon, "safety",
                            settings=SolverSettings(semantics="hj_reachability"), progress=False).values[0])
    assert np.all(v[calm <= 0] <= 1e-5), "the disturbed BRT must contain the undisturbed one"
    assert (v <= 0).sum() > 1.2 * (calm <= 0).sum()


@pytest.mark.slow
def test_dubins_liveness_with_box_control_matches_hj_reachability():
    """Liveness (the control minimises) with a non-symmetric control box."""
    lo, hi, shape, horizon = (-1.5, -1.5, -math.pi), (1.5, 1.5, math.pi), (31, 31, 24), 0.8
    grid = Grid(lo, hi, shape, periodic_dims=(2,))
    dyn = Dubins3D(speed=1.0, control_set=Box([-0.5], [1.5]))

    class HJDubinsReach(HJDubins):
        def __init__(self):
            hj.dynamics.ControlAndDisturbanceAffineDynamics.__init__(
                self, "min", "max", hj.sets.Box(jnp.array([-0.5]), jnp.array([1.5])),
                hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))
            self.speed = 1.0

    ours = solve(dyn, grid, DISK, horizon, "liveness", settings=SolverSettings(semantics="hj_reachability"),
                 progress=False)
    _, ref = hj_reference(HJDubinsReach(), lo, hi, shape, 2,
                          lambda s: jnp.linalg.norm(s[..., :2], axis=-1) - 0.55, horizon)
    v = np.asarray(ours.values[0])
    assert np.abs(v - ref).max() < 1e-4
    assert iou(v <= 0, ref <= 0) > 0.999
