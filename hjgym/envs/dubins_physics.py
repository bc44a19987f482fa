"""``hjgym/DubinsClutterPhysics-v0``: the Turtlebot as a pymunk rigid body -- deliberate model mismatch."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk

from hjgym.envs.base import Core, wrap_angles
from hjgym.envs.dubins import DubinsSummary, dubins_start, start_noise_of
from hjgym.envs.dubins_world import OBSTACLE_CATEGORY, ROBOT_CATEGORY, DubinsScene, DubinsWorld
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv

__all__ = ["DubinsClutterPhysicsEnv", "DubinsClutterPhysicsVectorEnv", "DubinsPhysicsCore", "measure_mismatch"]

#: the body's parameters for which `hjgym.problems.DUBINS_PHYSICS_MISMATCH` was measured
MEASURED_FOR = {"dt": 0.05, "substeps": 5, "turn_lag": 0.1, "drive_lag": 0.05, "ground_damping": 0.9}


class DubinsPhysicsCore(Core):
    """Each environment is a pymunk space with the static arena and one dynamic robot disk.

    The filter's model is read at the *effective heading* psi = phi + c w (`model_states`), with w the
    lagged turn rate and c = h a / (1 - a), a = exp(-h / turn_lag) per pymunk step h: the body's
    discrete lag w' = u + (w - u) a and pymunk's heading update phi' = phi + h w' give psi' = psi + h u
    exactly, so in these coordinates the commanded turn rate acts without lag, as in `Dubins3D`. What
    is left -- the velocity's direction off by the turn still in the actuator, the traction lag,
    ground damping, sub-stepping -- is a planar velocity error that the ``"dubins_physics"`` problem
    bounds as its disturbance (`measure_mismatch` measures it).
    """

    problem_name = "dubins_physics"
    plan_tall = True

    @classmethod
    def draw_plan(cls, ax):
        from hjgym.envs.rendering import dubins_plan
        from hjgym.problems import DUBINS_LAYOUT

        return dubins_plan(ax, DUBINS_LAYOUT)

    def __init__(self, num_envs: int = 1, *, dt: float = 0.05, substeps: int = 5, horizon: float | None = 30.0,
                 start_noise=(0.1, 0.1, 0.3), turn_lag: float = 0.1, drive_lag: float = 0.05, mass: float = 3.3,
                 friction: float = 0.5, ground_damping: float = 0.9, sensor_noise=0.0,
                 terminate_on_collision: bool = True, violation_penalty: float = 0.0, value_function=None,
                 value_grid=None, value_progress: bool = True):
        from hjgym.problems import DUBINS_LAYOUT, get_problem

        problem = get_problem(self.problem_name)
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
        #: s: the effective heading's lead per unit of turn rate (see the class docstring)
        self.heading_lead = h * self._turn_keep / (1.0 - self._turn_keep)
        given = {"dt": self.dt, "substeps": self.substeps, "turn_lag": turn_lag, "drive_lag": drive_lag,
                 "ground_damping": ground_damping}
        changed = {k: v for k, v in given.items() if not math.isclose(float(v), MEASURED_FOR[k])}
        self.model_mismatch = None if not changed else (
            f"the pymunk body runs with {changed}, and the disturbance bound of the value function was measured "
            f"for {MEASURED_FOR} (hjgym.envs.dubins_physics.measure_mismatch measures it for these)")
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

    def functional_parts(self):
        raise NotImplementedError(f"{type(self).__name__} has no pure JAX form: "
                                  "its body is a pymunk simulation (actuator lag, contacts), which does not run "
                                  "inside a JAX program: it stays on the Python path")

    def sample_start(self, rng):
        return dubins_start(self.layout, self.start_noise, rng)

    def model_states(self):
        out = self.states.astype(np.float64)
        out[:, 2] += self.heading_lead * self.turn_rates
        return wrap_angles(out, self.angle_dims)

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

    def render(self, state, path, time, row=0):
        if self._scene is None:
            self._scene = DubinsScene(self.layout, "DubinsClutterPhysics-v0")
        return self._scene.frame(state, path, time, self.cached_value_function)


@dataclass(frozen=True)
class Mismatch:
    """What `measure_mismatch` found: per step without contact, the equivalent constant velocity error
    (m/s) and heading-rate error (rad/s) that turn the model's held-control step into the body's."""

    velocity_error: np.ndarray  # (K, 2)
    heading_rate_error: np.ndarray  # (K,)
    contact_steps: int

    @property
    def max_velocity_error(self) -> float:
        return float(np.max(np.hypot(self.velocity_error[:, 0], self.velocity_error[:, 1])))

    @property
    def max_heading_rate_error(self) -> float:
        return float(np.max(np.abs(self.heading_rate_error)))


def measure_mismatch(num_envs: int = 64, steps: int = 200, seed: int = 0, **env_kwargs) -> Mismatch:
    """Drive ``num_envs`` pymunk bodies from random poses in the free arena for ``steps`` steps under
    control sequences chosen to bring out the lags -- bang-bang switching at every step, bang-bang
    held for 2-10 steps, uniform random, and a full turn held then reversed -- and compare each step
    with `Dubins3D`'s exact held-control step from the model state (`DubinsPhysicsCore.model_states`).

    The velocity error of a step is (body position - model position) / dt: the constant disturbance
    (d1, d2) held over the step that makes the model land where the body did (the position is affine
    in a held (d1, d2)); the heading-rate error likewise. Steps with a pymunk contact are left out
    (contact is the violation itself) and counted. ``env_kwargs`` go to `DubinsPhysicsCore`.
    """
    import jax
    import jax.numpy as jnp

    core = DubinsPhysicsCore(num_envs, terminate_on_collision=False, **env_kwargs)
    rng = np.random.default_rng(seed)
    rngs = [np.random.default_rng([seed, i]) for i in range(num_envs)]
    lay, umax, speed, dt = core.layout, float(core.action_high[0]), core.speed, core.dt
    clearance = jax.jit(jax.vmap(core.target_function))
    starts = np.zeros((0, 3))
    while len(starts) < num_envs:  # poses at least 0.1 m from every obstacle and wall
        cand = np.stack([rng.uniform(0, lay.width, 4 * num_envs), rng.uniform(0, lay.length, 4 * num_envs),
                         rng.uniform(-math.pi, math.pi, 4 * num_envs)], axis=1)
        keep = np.asarray(clearance(jnp.asarray(cand, jnp.float32))) > 0.1
        starts = np.concatenate([starts, cand[keep]])
    core.reset_rows(np.ones(num_envs, bool), rngs, starts[:num_envs])
    pattern = np.arange(num_envs) % 4
    hold = rng.integers(2, 11, num_envs)
    sign = rng.choice([-1.0, 1.0], num_envs)
    errors, heading_errors, contacts = [], [], 0
    for k in range(steps):
        flip = np.where(pattern == 1, (k // hold) % 2, np.where(pattern == 3, (k >= steps // 2), k % 2))
        u = np.where(pattern == 2, rng.uniform(-umax, umax, num_envs), sign * umax * np.where(flip, -1.0, 1.0))
        before = core.model_states().astype(np.float64)
        core.integrate(u[:, None].astype(np.float32), None, np.ones(num_envs, bool))
        after = np.array([[b.position[0], b.position[1], math.pi / 2 - b.angle] for b in core.bodies])
        after[:, 2] += core.heading_lead * core.turn_rates
        u = u.astype(np.float32).astype(np.float64)
        phi0, phi1 = before[:, 2], before[:, 2] + u * dt
        turning = np.abs(u) > 1e-9
        us = np.where(turning, u, 1.0)  # the exact arc of a held turn rate, or the straight line
        dx = np.where(turning, speed * (np.cos(phi0) - np.cos(phi1)) / us, speed * np.sin(phi0) * dt)
        dy = np.where(turning, speed * (np.sin(phi1) - np.sin(phi0)) / us, speed * np.cos(phi0) * dt)
        free = ~core._contact
        contacts += int((~free).sum())
        errors.append(((after[:, :2] - before[:, :2] - np.stack([dx, dy], 1)) / dt)[free])
        heading_errors.append((np.remainder(after[:, 2] - phi1 + math.pi, 2 * math.pi) - math.pi)[free] / dt)
    return Mismatch(np.concatenate(errors), np.concatenate(heading_errors), contacts)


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
    the observation only; ``state`` stays the true pose. The lagged turn rate is hidden state:
    reset sets it to zero.

    ## Filtering
    The filter wrappers read ``model_state``: the pose with the heading ahead by the turn still in
    the actuator (``heading_lead`` times the lagged turn rate; `DubinsPhysicsCore`), in which the
    commanded turn rate acts without lag. What the kinematic model still misses is a planar velocity
    error, at most 0.0325 m/s measured (`measure_mismatch`); the value function (problem
    ``"dubins_physics"``) is solved with it as a disturbance ||d|| <= 0.04 m/s that the filter's
    fallback must beat, and the default filter's safe level is checked against it. This holds for
    the default ``dt``, ``substeps``, ``turn_lag``, ``drive_lag`` and ``ground_damping``; with others
    the wrapper warns (``model_mismatch``) until the bound is measured again.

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
