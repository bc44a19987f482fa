"""``hjgym/DubinsMovingObstacles-v0``: the Dubins car must reach its goal while disks cross its room (reach-avoid)."""

from __future__ import annotations

import math
import numbers

import numpy as np

from hjgym.envs.base import Core
from hjgym.envs.dubins import DubinsSummary, dubins_start, start_noise_of
from hjgym.envs.dubins_world import DubinsScene
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv

__all__ = ["DISKS", "DubinsMovingCore", "DubinsMovingObstaclesEnv", "DubinsMovingObstaclesVectorEnv"]

#: the env's ``disks`` argument -> the named problem its value function is solved from
DISKS = {"known": "dubins_moving", "wobbling": "dubins_moving_wobble"}


class DubinsMovingCore(Core):
    """The kinematic car among moving disks (see `DubinsMovingObstaclesEnv`)."""

    problem_name = "dubins_moving"
    plan_tall = True

    @classmethod
    def draw_plan(cls, ax):
        from hjgym.envs.rendering import dubins_plan
        from hjgym.problems import MOVING_DISKS_LAYOUT

        return dubins_plan(ax, MOVING_DISKS_LAYOUT, moving=True)

    def __init__(self, num_envs: int = 1, *, dt: float = 0.05, substeps: int = 5, horizon: float | None = None,
                 start_noise=(0.3, 0.2, 0.5), disks: str = "known", terminate_on_collision: bool = True,
                 violation_penalty: float = 0.0, value_function=None, value_grid=None, value_progress: bool = True):
        from hjgym.problems import MOVING_DISKS_LAYOUT, WOBBLING_DISKS_LAYOUT, get_problem

        if disks not in DISKS:
            raise ValueError(f"disks must be one of {sorted(DISKS)}; got {disks!r}")
        self.problem_name = DISKS[disks]
        problem = get_problem(self.problem_name)
        lay = self.layout = WOBBLING_DISKS_LAYOUT if disks == "wobbling" else MOVING_DISKS_LAYOUT
        horizon = lay.horizon if horizon is None else horizon
        if isinstance(horizon, bool) or not (isinstance(horizon, numbers.Real) and 0 < horizon <= lay.horizon):
            raise ValueError(f"horizon must be a number of seconds in (0, {lay.horizon:g}], the time the value "
                             f"function is solved over (the disks' paths are known that far); got {horizon!r}")
        # the observation: the state, the time and the disks' centres (the room, and the paths' ends beyond it)
        ends = lay.disk_centers(np.array([0.0, lay.horizon]))  # (2, k, 2)
        room = np.broadcast_to([[[0.0, 0.0]], [[lay.width, lay.length]]], (2, len(lay.disks), 2))
        ends = np.concatenate([ends - lay.wobble, ends + lay.wobble, room])
        self._setup(num_envs, problem.dynamics, problem.target, "reach_avoid", DubinsSummary(lay), dt, substeps,
                    horizon, (0.0, 0.0, -math.pi, 0.0, *ends.min(axis=0).ravel()),
                    (lay.width, lay.length, math.pi, lay.horizon, *ends.max(axis=0).ravel()),
                    terminate_on_collision=terminate_on_collision, violation_penalty=violation_penalty,
                    value_function=value_function)
        self.obstacle_function = problem.obstacle
        self.value_grid, self.value_progress = value_grid, value_progress
        self.start_noise = start_noise_of(start_noise)
        self.times = np.zeros(self.num_envs, np.float64)
        self.phases = np.zeros((self.num_envs, len(lay.disks)), np.float64)  # of the wobble, per row and disk
        self._scene = None

    def disk_centers(self) -> np.ndarray:
        """Where each row's disks are now: (N, k, 2)."""
        return self.layout.disk_centers(self.times, self.phases)

    def functional_parts(self):
        raise NotImplementedError(f"{type(self).__name__} has no pure JAX form: "
                                  "not yet: the disks' clock and wobble phases live in this Python core; it runs "
                                  "on the Python path")

    def sample_start(self, rng):
        return dubins_start(self.layout, self.start_noise, rng)

    def ground_truth(self, l_values, collision):
        clearance = self.layout.clearance(self.states[:, :2], self.times, self.phases)
        return clearance, clearance <= 0.0

    def transition(self, actions, rngs, active, steps):
        self.times = np.where(active, steps * self.dt, self.times)  # the time at the end of this step
        return super().transition(actions, rngs, active, steps)

    def reset_rows(self, rows, rngs, states=None):
        self.times[rows] = 0.0
        if self.layout.wobble:  # each episode's own pattern, from its row's generator (before the start)
            for i in np.flatnonzero(rows):
                self.phases[i] = rngs[i].uniform(0.0, 2 * math.pi, len(self.layout.disks))
        return super().reset_rows(rows, rngs, states)

    def observe(self, rngs, rows=None):
        centres = self.disk_centers().reshape(self.num_envs, -1)
        obs = np.concatenate([self.states, self.times[:, None], centres], axis=1)
        return np.minimum(np.maximum(obs, self.obs_low), self.obs_high).astype(np.float32)

    def render(self, state, path, time, row=0):
        if self._scene is None:
            self._scene = DubinsScene(self.layout, "DubinsMovingObstacles-v0")
        return self._scene.frame(state, path, time, self.cached_value_function, disk_phases=self.phases[row])


class DubinsMovingObstaclesEnv(HJEnv):
    """A Dubins car that must reach its goal while disks cross the room: a reach-avoid problem.

    ## Description
    The kinematic car of ``hjgym/DubinsClutter-v0`` (`hjgym.dynamics.Dubins3D`: x' = V sin(phi),
    y' = V cos(phi), phi' = u, V = 0.3 m/s, phi measured from the y axis) in a room of 2 m x 4 m
    (`hjgym.problems.MOVING_DISKS_LAYOUT`). Two disks of radius 0.25 m cross it on straight
    paths at constant speed: one from (0.1, 1.6) at 0.2 m/s to the right, one from (2.0, 2.7) at
    0.15 m/s to the left, timed so that the car driving straight from its start (1.0, 0.5) to the
    goal disk of radius 0.3 m at (1.0, 3.4) meets both. The paths are fixed and known: the value
    function V(x, t) is the reach-avoid solve of `hjgym.problems` problem ``"dubins_moving"``
    (reach the goal within the horizon, keeping out of the disks and the walls, the obstacle
    o(x, t) a function of time; `hjgym.reach.solve(..., mode="reach_avoid", obstacle=o)`).
    The robot is a disk of radius 0.1 m; o(x, t) is the disks inflated by it and the walls moved
    in by it (``obstacle_function``). Filter it with ``hjgym.wrappers.SafetyFilterWrapper``, which
    reads ``reach_mode = "reach_avoid"``, the time and o: at its defaults the sampled-data filters
    keep V <= c at the verified reach-avoid level c < 0 (`hjgym.filters.level.reach_avoid_level`;
    c = -0.068 on the default grid at dt = 0.05 s, computed once in about 4 min on 2 cores, then
    cached), and a level of 0 is refused (the held steps would ride the obstacle's edge).

    With ``disks="wobbling"`` the disks stray from their paths: each circles its point on the
    path at 5 cm, with a period of 4 s and a phase per disk drawn at every reset (reproducible
    from the seed) -- a pattern the value function does not know: it is solved (problem
    ``"dubins_moving_wobble"``) with each disk grown by the 5 cm bound.

    ## Action Space
    ``Box(-0.75, 0.75, (1,), float32)``: the turn rate u in rad/s. Actions outside the bounds or
    not finite raise a ValueError (nothing is clipped).

    ## Observation Space
    ``Box`` of shape (8,), float32: (x [m], y [m], phi [rad], t [s], then the two disks' centres
    (x1, y1, x2, y2) [m] at time t, where they are, wobble included). The state (x, y, phi) is
    the true state, phi wrapped into [-pi, pi); the bounds of the centres span the room and their
    paths' ends over the horizon, widened by the wobble.

    ## Rewards
    Minus the distance from (x, y) to the goal's centre times dt per step, minus
    ``violation_penalty`` on a step with ``cost = 1``.

    ## Starting State
    ``MOVING_DISKS_LAYOUT.start`` = (1.0, 0.5, 0.0) plus noise uniform in +-``start_noise`` =
    (0.3 m, 0.2 m, 0.5 rad): inside the filters' set {V(x, 0) <= c} (on the default grid
    V(x, 0) <= -0.136 at 2,000 sampled starts, against c = -0.068; tests/envs/test_dubins_moving.py
    checks its 31 x 61 x 25 grid's). ``reset(options={"state": (x, y, phi)})`` starts from a given state.

    ## Episode End
    Terminates on a collision (the clearance -- distance from the robot's centre to the nearest
    disk or wall at that time, minus its radius, in float64 from the layout, the ground truth of
    o(x, t) -- is <= 0 at the end of a step; ``info["collision"]``) unless
    ``terminate_on_collision=False``, on leaving the room, and on reaching the goal disk
    (``info["is_success"]``). Truncates after ``horizon`` = 16 s, the time V is solved over (a
    longer horizon is an error: the reach-avoid guarantee ends there).
    ``info``: ``signed_distance`` (the clearance), ``cost`` (1.0 on a step that ends in
    collision), ``is_success``, ``collision``, ``out_of_arena``.

    ## Arguments
    ``render_mode`` (``"rgb_array"`` or ``"human"``), ``dt`` (0.05 s), ``substeps`` (5 RK4 steps
    per env step), ``horizon`` (16 s, at most that), ``start_noise``, ``disks`` (``"known"``, the
    default, or ``"wobbling"``), ``terminate_on_collision``
    (True), ``violation_penalty`` (0.0), ``value_function`` (instead of the grid solve),
    ``value_grid`` (grid shape for the solve; default 51 x 101 x 41, 4 cm and 0.15 rad, about
    20 s on 2 cores, then cached), ``value_progress``. Rendering draws the disks where they are
    and, once a value function is at hand, the slice {V(x, y, phi, t) <= 0} at the car's heading
    and the current time: the states from which the goal is reached unharmed.

    ## Version History
    * v0: initial version.
    """

    core_class = DubinsMovingCore
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}


class DubinsMovingObstaclesVectorEnv(HJVectorEnv):
    """N `DubinsMovingObstaclesEnv` in one array call
    (``gym.make_vec("hjgym/DubinsMovingObstacles-v0", num_envs=N)``)."""

    core_class = DubinsMovingCore
