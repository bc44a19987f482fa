"""``hjgym/DubinsClutterPhysics-v0``: the Turtlebot as a pymunk rigid body -- deliberate model mismatch."""

from __future__ import annotations

import math

import numpy as np
import pymunk

from hjgym.envs.base import Core
from hjgym.envs.dubins import DubinsSummary, dubins_start, start_noise_of
from hjgym.envs.dubins_world import OBSTACLE_CATEGORY, ROBOT_CATEGORY, DubinsScene, DubinsWorld
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv

__all__ = ["DubinsClutterPhysicsEnv", "DubinsClutterPhysicsVectorEnv", "DubinsPhysicsCore"]


class DubinsPhysicsCore(Core):
    """Each environment is a pymunk space with the static arena and one dynamic robot disk."""

    problem_name = "dubins"
    model_mismatch = ("a pymunk rigid body with actuator lag (and sensor noise when set) moves the robot, not the "
                      "kinematic Dubins3D that the value function and the filter predict with")

    def __init__(self, num_envs: int = 1, *, dt: float = 0.05, substeps: int = 5, horizon: float | None = 30.0,
                 start_noise=(0.1, 0.1, 0.3), turn_lag: float = 0.1, drive_lag: float = 0.05, mass: float = 3.3,
                 friction: float = 0.5, ground_damping: float = 0.9, sensor_noise=0.0,
                 terminate_on_collision: bool = True, violation_penalty: float = 0.0, value_function=None,
                 value_grid=None, value_progress: bool = True):
        from hjgym.problems import DUBINS_LAYOUT, get_problem

        problem = get_problem("dubins")
        lay = self.layout = DUBINS_LAYOUT
        self._setup(num_envs, problem.dynamics, problem.target, "safety", DubinsSummary(lay), dt, substeps, horizon,
                    (0.0, 0.0, -math.pi), (lay.width, lay.length, math.pi),
                    terminate_on_collision=terminate_on_collision, violation_penalty=violation_penalty,
                    value_function=value_function, integrator=False)
        for name, v in (("turn_lag", turn_lag), ("drive_lag", drive_lag), ("mass", mass)):
            if not v > 0:
                raise ValueError(f"{name} must be > 0; got {v}")
        if not 0 < ground_damping <= 1:
            raise ValueError(f"ground_damping (the fraction of velocity kept per second) must be in (0, 1]; "
                             f"got {ground_damping}")
        self.sensor_noise = np.broadcast_to(np.asarray(sensor_noise, np.float64), (3,)).copy()
        if np.any(self.sensor_noise < 0) or not np.all(np.isfinite(self.sensor_noise)):
            raise ValueError(f"sensor_noise must be >= 0 (m, m, rad); got {sensor_noise}")
        self.value_grid, self.value_progress = value_grid, value_progress
        self.start_noise = start_noise_of(start_noise)
        self.speed = float(self.dynamics.speed)  # the Dynamics' V drives the wheels
        h = self.dt / self.substeps
        self._turn_keep = math.exp(-h / turn_lag)
        self._drive_gain = 1.0 - math.exp(-h / drive_lag)
        self.world = DubinsWorld(lay)
        self.spaces, self.bodies = [], []
        for _ in range(self.num_envs):
            space = self.world.build(owner=self)
            space.damping = float(ground_damping)
            space.collision_slop = 1e-3
            body = pymunk.Body(float(mass), pymunk.moment_for_circle(float(mass), 0.0, lay.robot_radius))
            shape = pymunk.Circle(body, lay.robot_radius)
            shape.friction, shape.elasticity = float(friction), 0.0
            shape.filter = pymunk.ShapeFilter(categories=ROBOT_CATEGORY, mask=OBSTACLE_CATEGORY)
            space.add(body, shape)
            self.spaces.append(space)
            self.bodies.append(body)
        self.turn_rates = np.zeros(self.num_envs)  # the lagged turn rate of each robot
        self._contact = np.zeros(self.num_envs, bool)
        self._obs = np.zeros((self.num_envs, 3), np.float32)
        self._scene = None

    def release(self):
        self.spaces, self.bodies = [], []

    def sample_start(self, rng):
        return dubins_start(self.layout, self.start_noise, rng)

    def set_state(self, i, x):
        super().set_state(i, x)
        px, py, phi = (float(v) for v in self.states[i])
        body = self.bodies[i]
        body.position = (px, py)
        body.angle = math.pi / 2 - phi  # pymunk's angle is counter-clockwise from +x
        body.velocity = (self.speed * math.sin(phi), self.speed * math.cos(phi))
        body.angular_velocity = 0.0
        self.spaces[i].reindex_shapes_for_body(body)
        self.turn_rates[i] = 0.0
        self._contact[i] = False

    def integrate(self, actions, d, active):
        h = self.dt / self.substeps
        for i in np.flatnonzero(active):
            body, space = self.bodies[i], self.spaces[i]
            u = float(actions[i, 0])
            w = self.turn_rates[i]
            touched = False
            for _ in range(self.substeps):
                w = u + (w - u) * self._turn_keep  # first-order actuator lag of the turn rate
                heading = body.angle
                body.angular_velocity = -w
                vx, vy = body.velocity
                tx, ty = self.speed * math.cos(heading), self.speed * math.sin(heading)
                body.velocity = (vx + (tx - vx) * self._drive_gain, vy + (ty - vy) * self._drive_gain)
                space.step(h)
                arbiters = []
                body.each_arbiter(arbiters.append)
                touched = touched or bool(arbiters)
            self.turn_rates[i] = w
            self._contact[i] = touched
            px, py = body.position
            phi = math.remainder(math.pi / 2 - body.angle, 2 * math.pi)
            self.states[i] = (px, py, -math.pi if phi >= math.pi else phi)
        return np.concatenate([self.states, np.asarray(self._summary_fn(self.states, actions))], axis=1)

    def ground_truth(self, l_values, collision):
        clearance = np.array([self.world.clearance(s, *b.position) for s, b in zip(self.spaces, self.bodies,
                                                                                    strict=True)])
        return clearance, (clearance <= 0.0) | self._contact

    def observe(self, rngs, rows=None):
        rows = np.ones(self.num_envs, bool) if rows is None else rows
        for i in np.flatnonzero(rows):
            x = self.states[i].astype(np.float64)
            if self.sensor_noise.any():
                x = x + rngs[i].normal(0.0, 1.0, 3) * self.sensor_noise
                x[2] = math.remainder(x[2], 2 * math.pi)
            self._obs[i] = np.clip(x, self.obs_low, self.obs_high)
        return self._obs.copy()

    def render(self, state, path, time):
        if self._scene is None:
            self._scene = DubinsScene(self.layout, "DubinsClutterPhysics-v0")
        return self._scene.frame(state, path, time, self.cached_value_function)


class DubinsClutterPhysicsEnv(HJEnv):
    """The Turtlebot arena of `DubinsClutterEnv` with a rigid-body robot: model mismatch on purpose.

    ## Description
    The arena, obstacles, goal, value function and filter interface are those of
    ``hjgym/DubinsClutter-v0`` (read its card), but the robot is a pymunk dynamic body -- a disk
    of radius 0.17 m and ``mass`` 3.3 kg -- rather than the Dubins model the value function is
    solved for. Each of the ``substeps`` pymunk steps the commanded turn rate u reaches the wheels
    through a first-order actuator lag (time constant ``turn_lag`` = 0.1 s), traction pulls the
    body's velocity towards the Dynamics' speed V = 0.3 m/s along its heading (time constant
    ``drive_lag`` = 0.05 s), ground friction damps it (pymunk ``damping``: ``ground_damping`` =
    0.9 of the velocity kept per second), and pymunk resolves contacts with the static obstacles
    (contact ``friction`` 0.5). Optional Gaussian ``sensor_noise`` (std in m, m, rad) perturbs
    the observation only; ``state`` (what the filter wrapper reads) stays the true pose. Like the
    paper's hardware run, a filter that switches exactly at V = 0 can fail here; the epsilon margin
    (``SafetyFilterWrapper(..., epsilon=0.05)``) is the remedy. The lagged turn rate is hidden
    state: reset sets it to zero.

    ## Action Space
    ``Box(-0.75, 0.75, (1,), float32)``: the commanded turn rate in rad/s (out-of-bounds or NaN
    actions raise a ValueError).

    ## Observation Space
    ``Box([0, 0, -pi], [2, 5.6, pi], (3,), float32)``: the (noisy, if ``sensor_noise``) pose
    (x, y, phi), phi wrapped into [-pi, pi), clipped into the box.

    ## Rewards
    Minus the distance to the goal's centre times dt per step, minus ``violation_penalty`` on a
    step with ``cost = 1``.

    ## Starting State
    As ``DubinsClutter-v0``: (1.0, 0.6, 0.0) plus uniform noise +-(0.1 m, 0.1 m, 0.3 rad), moving
    at V along the heading; or ``reset(options={"state": (x, y, phi)})``.

    ## Episode End
    Terminates on a collision (a pymunk contact with an obstacle or wall during the step, or
    clearance <= 0) unless ``terminate_on_collision=False`` -- then pymunk keeps the robot out of
    the obstacles, it slides along them and every step in contact has ``cost = 1`` -- and on
    reaching the goal disk. Truncates after ``horizon`` = 30 s. ``info`` as ``DubinsClutter-v0``.

    ## Arguments
    ``render_mode``, ``dt`` (0.05 s), ``substeps`` (5 pymunk steps per env step), ``horizon``,
    ``start_noise``, ``turn_lag``, ``drive_lag``, ``mass``, ``friction``, ``ground_damping``,
    ``sensor_noise`` (0.0; a number or three), ``terminate_on_collision``, ``violation_penalty``,
    ``value_function``, ``value_grid``, ``value_progress`` (as ``DubinsClutter-v0``).

    ## Version History
    * v0: initial version.
    """

    core_class = DubinsPhysicsCore
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}


class DubinsClutterPhysicsVectorEnv(HJVectorEnv):
    """N `DubinsClutterPhysicsEnv` (one pymunk space each) behind one array call."""

    core_class = DubinsPhysicsCore
