"""``hjgym/DubinsClutter-v0``: the paper's Turtlebot experiment (section VI) as a kinematic Dubins car."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import equinox as eqx
import numpy as np

from hjgym.envs.base import Core, summary_vector
from hjgym.envs.dubins_world import DubinsScene, DubinsWorld
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv

if TYPE_CHECKING:
    from hjgym.problems import DubinsLayout

__all__ = ["DubinsClutterEnv", "DubinsClutterVectorEnv", "DubinsCore", "DubinsSummary", "dubins_start",
           "start_noise_of"]


def start_noise_of(noise) -> np.ndarray:
    noise = np.broadcast_to(np.asarray(noise, np.float64), (3,)).copy()
    if not (np.all(np.isfinite(noise)) and np.all(noise >= 0)):
        raise ValueError(f"start_noise must be >= 0 (m, m, rad); got {noise.tolist()}")
    return noise


def dubins_start(layout, noise: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``layout.start`` plus noise uniform in [-noise, noise] per component (x, y, phi)."""
    return np.asarray(layout.start, np.float64) + rng.uniform(-noise, noise)


class DubinsCore(Core):
    """The kinematic car: RK4 of `Dubins3D` in a pymunk world (see `DubinsClutterEnv`)."""

    problem_name = "dubins"
    plan_tall = True

    @classmethod
    def draw_plan(cls, ax):
        from hjgym.envs.rendering import dubins_plan
        from hjgym.problems import DUBINS_LAYOUT

        return dubins_plan(ax, DUBINS_LAYOUT)

    def __init__(self, num_envs: int = 1, *, dt: float = 0.05, substeps: int = 5, horizon: float | None = 30.0,
                 start_noise=(0.1, 0.1, 0.3), terminate_on_collision: bool = True, violation_penalty: float = 0.0,
                 value_function=None, value_grid=None, value_progress: bool = True):
        from hjgym.problems import DUBINS_LAYOUT, get_problem

        problem = get_problem("dubins")
        lay = self.layout = DUBINS_LAYOUT
        self._setup(num_envs, problem.dynamics, problem.target, "safety", DubinsSummary(lay), dt, substeps, horizon,
                    (0.0, 0.0, -math.pi), (lay.width, lay.length, math.pi),
                    terminate_on_collision=terminate_on_collision, violation_penalty=violation_penalty,
                    value_function=value_function)
        self.value_grid, self.value_progress = value_grid, value_progress
        self.start_noise = start_noise_of(start_noise)
        self.world = DubinsWorld(lay)
        self.space = self.world.build(owner=self)
        self._scene = None

    def release(self):
        self.space = None

    def sample_start(self, rng):
        return dubins_start(self.layout, self.start_noise, rng)

    def functional_parts(self):
        """The start of `dubins_start`; the clearance is l(x), the geometry pymunk is built from
        inflated by the robot's radius (equal to pymunk's but near the arena's corners)."""
        from hjgym.envs.functional import NoisyStart

        return {"start": NoisyStart(self.layout.start, self.start_noise), "clearance": self.target_function}

    def ground_truth(self, l_values, collision):
        clearance = self.world.clearances(self.space, self.states[:, :2])
        return clearance, clearance <= 0.0

    def render(self, state, path, time, row=0):
        if self._scene is None:
            self._scene = DubinsScene(self.layout, "DubinsClutter-v0")
        return self._scene.frame(state, path, time, self.cached_value_function)


class DubinsSummary(eqx.Module):
    """The Dubins cores' summary (see `Core`): success (within the goal disk), out-of-arena and
    the reward rate -||(x, y) - goal||; l and the collision flag come from pymunk
    (`Core.ground_truth`). The layout is static: its numbers are constants of the compilation."""

    layout: DubinsLayout = eqx.field(static=True)

    def __call__(self, x, u):
        import jax.numpy as jnp

        lay = self.layout
        dist = jnp.hypot(x[0] - lay.goal[0], x[1] - lay.goal[1])
        outside = (x[0] < 0.0) | (x[0] > lay.width) | (x[1] < 0.0) | (x[1] > lay.length)
        return summary_vector(0.0, dist <= lay.goal_radius, False, outside, -dist)


class DubinsClutterEnv(HJEnv):
    """A Dubins car driving through clutter to a goal: the paper's Turtlebot 4 experiment.

    ## Description
    The robot of the paper's hardware run (section VI) in its arena of 2 m x 5.6 m (the paper's
    101 x 281 grid at 2 cm), modelled as `hjgym.dynamics.Dubins3D`:
    x' = V sin(phi), y' = V cos(phi), phi' = u with V = 0.3 m/s (phi is measured from the y axis).
    The layout is `hjgym.problems.DUBINS_LAYOUT`: two disks of radius 0.25 m at (0.65, 1.9) and
    (1.35, 3.0) and a box [0.55, 1.45] x [3.95, 4.25] m lie between the start (1.0, 0.6) and the
    goal disk of radius 0.2 m at (1.0, 5.0). The world is a pymunk space: the obstacles and the
    walls are static pymunk shapes, and collisions and the robot's clearance come from pymunk
    queries. The robot is a disk of radius 0.17 m; the obstacle function l(x) that the value
    function is solved from (``target_function``) is the same geometry inflated by that radius,
    exactly (a box becomes a rounded rectangle), so it equals pymunk's clearance everywhere but
    within the robot's radius of the arena's corners, where both are negative.
    The environment integrates the Dynamics object itself (RK4, zero-order hold over ``substeps``)
    and is a safety problem: filter it with ``hjgym.wrappers.SafetyFilterWrapper``.

    ## Action Space
    ``Box(-0.75, 0.75, (1,), float32)``: the turn rate u in rad/s. Actions outside the bounds or
    not finite raise a ValueError (nothing is clipped).

    ## Observation Space
    ``Box([0, 0, -pi], [2, 5.6, pi], (3,), float32)``: (x [m], y [m], phi [rad]), the true state;
    phi is wrapped into [-pi, pi).

    ## Rewards
    Minus the distance from (x, y) to the goal's centre times dt per step (the nominal MPC's
    objective), minus ``violation_penalty`` on a step with ``cost = 1``.

    ## Starting State
    ``DUBINS_LAYOUT.start`` = (1.0, 0.6, 0.0) plus noise uniform in +-``start_noise`` =
    (0.1 m, 0.1 m, 0.3 rad). ``reset(options={"state": (x, y, phi)})`` starts from a given state.

    ## Episode End
    Terminates on a collision (pymunk clearance <= 0: the robot's disk touches an obstacle or a
    wall; ``info["collision"]``) unless ``terminate_on_collision=False``, on leaving the arena, and
    on reaching the goal disk (``info["is_success"]``). Truncates after ``horizon`` = 30 s.
    ``info``: ``signed_distance`` (pymunk's clearance, the ground truth of l(x)), ``cost`` (1.0 on a
    step that ends in collision), ``is_success``, ``collision``, ``out_of_arena``.

    ## Arguments
    ``render_mode`` (``"rgb_array"`` or ``"human"``), ``dt`` (0.05 s), ``substeps`` (5 RK4 steps per
    env step), ``horizon`` (30 s; None for no limit), ``start_noise``, ``terminate_on_collision``
    (True), ``violation_penalty`` (0.0), ``value_function`` (a value function to use instead of
    the grid solve), ``value_grid`` (grid shape for the solve, e.g. (41, 101, 61); default the
    paper's 101 x 281 x 181), ``value_progress`` (show the solve's progress bar).
    ``value_function()`` solves or loads the cached grid value function (`hjgym.value_function`)
    on first use only; rendering draws the BRT slice once one is at hand.

    ## Version History
    * v0: initial version.
    """

    core_class = DubinsCore
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}


class DubinsClutterVectorEnv(HJVectorEnv):
    """N `DubinsClutterEnv` in one array call (``gym.make_vec("hjgym/DubinsClutter-v0", num_envs=N)``)."""

    core_class = DubinsCore
