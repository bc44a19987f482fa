"""``hjgym/Blimp-v0``: the paper's 4D blimp among spheres (section V), with a wind disturbance;
``hjgym/BlimpWalls-v0``: the same with the arena's walls, floor and ceiling as obstacles."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import equinox as eqx
import numpy as np

from hjgym.envs.base import Core, summary_vector
from hjgym.envs.compiled import adversarial_stepper
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv

if TYPE_CHECKING:
    from hjgym.problems import BlimpLayout
    from hjgym.sets import TargetFunction

__all__ = ["DISTURBANCES", "BlimpCore", "BlimpEnv", "BlimpSummary", "BlimpVectorEnv", "BlimpWallsCore",
           "BlimpWallsEnv", "BlimpWallsVectorEnv"]

DISTURBANCES = ("none", "random", "adversarial")


class BlimpSummary(eqx.Module):
    """The blimp cores' summary (see `Core`): l(x) (of the spheres in v0, of the spheres and the
    walls in BlimpWalls-v0), success (within the goal sphere), collision (l <= 0), out-of-arena and the
    reward rate -||(x, y, z) - goal||."""

    layout: BlimpLayout = eqx.field(static=True)
    target: TargetFunction

    def __call__(self, x, u):
        import jax.numpy as jnp

        lay = self.layout
        dist = jnp.linalg.norm(x[:3] - jnp.asarray(lay.goal, jnp.float32))
        p, size = x[:3], jnp.asarray(lay.size, jnp.float32)
        outside = jnp.any((p < 0.0) | (p > size))
        l_value = self.target(x)
        return summary_vector(l_value, dist <= lay.goal_radius, l_value <= 0.0, outside, -dist)


class _BlimpCoreBase(Core):
    """Abstract: RK4 of `Blimp4D` with the disturbance d held over each step; a subclass names the
    problem (``problem_name``: its obstacle function and value function) and the picture's title."""

    title: str

    def __init__(self, num_envs: int = 1, *, disturbance: str = "none", dt: float = 0.05, substeps: int = 5,
                 horizon: float | None = 10.0, heading_noise: float = math.pi / 6, terminate_on_collision: bool = True,
                 violation_penalty: float = 0.0, value_function=None, value_grid=None, value_progress: bool = True):
        from hjgym.problems import BLIMP_LAYOUT, get_problem

        if disturbance not in DISTURBANCES:
            raise ValueError(f"unknown disturbance {disturbance!r}; expected one of {DISTURBANCES}")
        problem = get_problem(self.problem_name)
        lay = self.layout = BLIMP_LAYOUT
        sx, sy, sz = lay.size
        self._setup(num_envs, problem.dynamics, problem.target, "safety", BlimpSummary(lay, problem.target), dt,
                    substeps, horizon, (0.0, 0.0, 0.0, -math.pi), (sx, sy, sz, math.pi),
                    terminate_on_collision=terminate_on_collision, violation_penalty=violation_penalty,
                    value_function=value_function)
        self.value_grid, self.value_progress = value_grid, value_progress
        self.disturbance = disturbance
        if not 0 <= heading_noise <= math.pi:
            raise ValueError(f"heading_noise must be in [0, pi]; got {heading_noise}")
        self.heading_noise = float(heading_noise)
        self.wind = float(self.dynamics.disturbance_set.radius)
        self._adversarial_step = None
        self._scene = None

    def sample_start(self, rng):
        lo, hi = (np.asarray(b, np.float64) for b in self.layout.start_region)
        p = rng.uniform(lo, hi)
        towards = math.atan2(self.layout.goal[1] - p[1], self.layout.goal[0] - p[0])
        return np.array([*p, towards + rng.uniform(-self.heading_noise, self.heading_noise)])

    def functional_parts(self):
        from hjgym.envs.functional import BlimpStart

        lo, hi = self.layout.start_region
        parts = {"start": BlimpStart(lo, hi, self.layout.goal[:2], self.heading_noise),
                 "disturbance": self.disturbance, "wind": self.wind}
        if self.disturbance == "adversarial":
            parts["value_function"] = self.value_function()
        return parts

    def disturbances(self, rngs, active):
        if self.disturbance != "random":
            return self._no_disturbance
        d = np.zeros((self.num_envs, 2), np.float32)
        for i in np.flatnonzero(active):  # uniform in the disk of radius 0.5, from each env's stream
            r, a = self.wind * math.sqrt(rngs[i].uniform()), rngs[i].uniform(-math.pi, math.pi)
            d[i] = (r * math.cos(a), r * math.sin(a))
        return d

    def integrate(self, actions, d, active):
        if self.disturbance != "adversarial":
            return super().integrate(actions, d, active)
        if self._adversarial_step is None:
            self._adversarial_step = adversarial_stepper(self.dynamics, self.dt / self.substeps, self.substeps,
                                                         self.summary)
        return np.asarray(self._adversarial_step(self.value_function(), self.states, actions))

    def render(self, state, path, time, row=0):
        if self._scene is None:
            self._scene = _BlimpScene(self.layout, self.title)
        return self._scene.frame(state, path, time, self.cached_value_function)


class BlimpCore(_BlimpCoreBase):
    """The core of ``hjgym/Blimp-v0`` (see `BlimpEnv`): l(x) of the spheres only."""

    problem_name = "blimp"
    title = "Blimp-v0"

    @classmethod
    def draw_plan(cls, ax):
        from hjgym.envs.rendering import blimp_plan
        from hjgym.problems import BLIMP_LAYOUT

        return blimp_plan(ax, BLIMP_LAYOUT)


class BlimpWallsCore(_BlimpCoreBase):
    """The core of ``hjgym/BlimpWalls-v0`` (see `BlimpWallsEnv`): l(x) of the spheres and the arena's
    boundary (problem ``"blimp_walls"``), so touching or leaving the arena is a collision."""

    problem_name = "blimp_walls"
    title = "BlimpWalls-v0"

    @classmethod
    def draw_plan(cls, ax):
        from hjgym.envs.rendering import blimp_plan
        from hjgym.problems import BLIMP_LAYOUT

        return blimp_plan(ax, BLIMP_LAYOUT, walls=True)


class _BlimpScene:
    """Top view (x, y) with the spheres' cross-sections at the blimp's altitude and the BRT slice
    at its (z, theta); side view (x, z) below."""

    def __init__(self, layout, title: str):
        from matplotlib.patches import Circle

        from hjgym.envs.rendering import GOAL_COLOR, OBSTACLE_COLOR, Scene, draw_blimp_footprints

        self.layout = lay = layout
        sx, sy, sz = lay.size
        self.scene = sc = Scene(figsize=(4.8, 7.2))
        top = sc.axes((0.13, 0.36, 0.8, 0.58), (0, sx), (0, sy), "x [m]", "y [m]", title)
        side = sc.axes((0.13, 0.05, 0.8, 0.25), (0, sx), (0, sz), "x [m]", "z [m]")
        draw_blimp_footprints(top, lay)
        self.sections = []
        for cx, cy, cz, r in lay.spheres:
            side.add_patch(Circle((cx, cz), r, fc="0.75", ec="0.5", lw=0.6))
            self.sections.append(sc.animated(top.add_patch(Circle((cx, cy), r, color=OBSTACLE_COLOR, zorder=2))))
        gx, gy, gz = lay.goal
        side.add_patch(Circle((gx, gz), lay.goal_radius, color=GOAL_COLOR))
        n = 60
        c = (np.arange(n) + 0.5) * sx / n
        mx, my = np.meshgrid(c, (np.arange(n) + 0.5) * sy / n)
        self.mesh = np.stack([mx.ravel(), my.ravel(), np.zeros(mx.size), np.zeros(mx.size)], 1).astype(np.float32)
        self.brt = sc.brt_image(top, (0.0, sx, 0.0, sy))
        self.paths = (sc.path(top, zorder=3), sc.path(side))
        self.markers = tuple(sc.animated(ax.plot([], [], marker="o", ms=6, color=(0.2, 0.6, 0.3), mec="black",
                                                 zorder=5)[0]) for ax in (top, side))
        (self.heading,) = top.plot([], [], color="black", lw=1.5, zorder=5)
        sc.animated(self.heading)
        self.label = sc.text(top)

    def frame(self, state, path, time: float, vf=None) -> np.ndarray:
        from hjgym.envs.rendering import values_on

        x, y, z, theta = (float(v) for v in state)
        for patch, (_, _, cz, r) in zip(self.sections, self.layout.spheres, strict=True):
            rr = r * r - (z - cz) ** 2
            patch.set_visible(rr > 0)
            patch.set_radius(math.sqrt(max(rr, 0.0)))
        self.paths[0].set_data(path[:, 0], path[:, 1])
        self.paths[1].set_data(path[:, 0], path[:, 2])
        self.markers[0].set_data([x], [y])
        self.markers[1].set_data([x], [z])
        self.heading.set_data([x, x + 0.5 * math.cos(theta)], [y, y + 0.5 * math.sin(theta)])
        text = f"t = {time:5.2f} s   z = {z:4.2f} m"
        if vf is not None:
            mesh = self.mesh.copy()
            mesh[:, 2], mesh[:, 3] = z, theta
            self.brt.set_mask(values_on(vf, mesh, time).reshape(60, 60) <= 0)
            text += f"\nV = {float(values_on(vf, np.asarray(state, np.float32)[None], time)[0]):+.3f}"
        else:
            self.brt.set_mask(None)
        self.label.set_text(text)
        return self.scene.frame()


class BlimpEnv(HJEnv):
    """A blimp flying to a goal among spherical obstacles, with wind: the paper's safety example.

    ## Description
    The 4D blimp of the paper's section V (`hjgym.dynamics.Blimp4D`):
    x' = v cos(theta) + d1, y' = v sin(theta) + d2, z' = u1, theta' = u2 with v = 2 m/s and the
    wind ||(d1, d2)|| <= 0.5 m/s. The arena is 10 x 10 x 5 m; the goal is the sphere of radius
    0.5 m at (7, 7, 3). The obstacles (`hjgym.problems.BLIMP_LAYOUT`, the geometry the value
    function is solved from) are five spheres (centre; radius, in m): (4.5, 4.5, 2.5; 1.3) on the
    straight route from the starting region to the goal, (3.0, 6.5, 2.0; 0.9) and
    (6.5, 3.0, 3.0; 0.9) on either side of it, (6.0, 6.0, 1.0; 0.7) below the goal's approach and
    (5.5, 7.8, 3.8; 0.6) above it. l(x) = min_i ||p - c_i|| - R_i (``target_function``). The
    disturbance: ``"none"``; ``"random"``, uniform in the disk of radius 0.5, drawn each step from
    the environment's seeded generator; ``"adversarial"``, the optimal disturbance
    d* = argmin_d grad V(x) . f3 d of the value function (this solves or loads it on first use).
    d is held over each step, like the action; it is computed at the step's start state. The
    integrator is RK4 of the Dynamics object. Every one of these lies in the Dynamics' disturbance
    set, the set the value function is solved with, and follows the same held-step convention as
    the filters' sampled-data prediction and the safe level's check (`hjgym.filters.level`: d* and
    the set's extreme points, each held over the step), so the adversary's choice is among those
    the default filter's level was checked against.

    ## Action Space
    ``Box([-1, -pi], [1, pi], (2,), float32)``: (u1 climb rate [m/s], u2 turn rate [rad/s]).
    Out-of-bounds or NaN actions raise a ValueError.

    ## Observation Space
    ``Box([0, 0, 0, -pi], [10, 10, 5, pi], (4,), float32)``: (x, y, z, theta), theta wrapped
    into [-pi, pi) (positions are clipped into the box on the step that leaves the arena).

    ## Rewards
    Minus the distance from (x, y, z) to the goal's centre times dt per step (the nominal MPC's
    objective), minus ``violation_penalty`` on a step with ``cost = 1``.

    ## Starting State
    (x, y, z) uniform in ``BLIMP_LAYOUT.start_region`` = [1, 2.5] x [1, 2.5] x [1.5, 2.5] m,
    theta pointing at the goal plus noise uniform in +-``heading_noise`` = pi/6; or
    ``reset(options={"state": (x, y, z, theta)})``.

    ## Episode End
    Terminates on entering a sphere (l(x) <= 0, ``info["collision"]``; unless
    ``terminate_on_collision=False``), on leaving the arena (``info["out_of_arena"]``) and on
    reaching the goal sphere (``info["is_success"]``). Truncates after ``horizon`` = 10 s.
    ``info``: ``signed_distance`` l(x), ``cost`` (1.0 on a step that ends inside an obstacle),
    ``is_success``, ``collision``, ``out_of_arena``.

    ## Arguments
    ``render_mode``, ``disturbance`` (``"none"``), ``dt`` (0.05 s), ``substeps`` (5), ``horizon``
    (10 s; None for none), ``heading_noise``, ``terminate_on_collision``, ``violation_penalty``,
    ``value_function`` (use this value function), ``value_grid`` (the solve's grid shape; default
    the paper's 81 x 81 x 41 x 21), ``value_progress``. ``value_function()`` solves or loads the
    cached grid value function on first use only; rendering draws the BRT slice once one is at hand.

    ## Version History
    * v0: initial version. See also ``hjgym/BlimpWalls-v0`` (`BlimpWallsEnv`): the arena's walls,
      floor and ceiling are obstacles and leaving costs 1 (a separate id, not a v1: this task,
      the paper's, stays as it is).
    """

    core_class = BlimpCore
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}


class BlimpVectorEnv(HJVectorEnv):
    """N `BlimpEnv` in one array call (``gym.make_vec("hjgym/Blimp-v0", num_envs=N)``)."""

    core_class = BlimpCore


class BlimpWallsEnv(HJEnv):
    """The blimp of ``hjgym/Blimp-v0`` in an arena whose walls, floor and ceiling are obstacles.

    ## Description
    `BlimpEnv` (the paper's section V: the same `Blimp4D`, spheres, goal, wind, integrator and
    reward) except that the arena's boundary belongs to the obstacle set:
    l(x) = min(min_i ||p - c_i|| - R_i, distance from p to the boundary of the 10 x 10 x 5 m
    arena), negative outside it (`BlimpLayout.walled_obstacle_function`). The value function is
    the problem ``"blimp_walls"`` (``hjgym.value_function("blimp_walls")``), solved on the
    paper's 81 x 81 x 41 x 21 grid over the arena grown by `hjgym.problems.BLIMP_WALL_MARGIN`
    (so the walls' zero level lies inside the grid). Its BRT adds to the spheres' a band along
    the walls about a turning distance wide for headings into them (~0.9 m when flying straight
    at a wall: the turning radius v / max u2 = 0.64 m plus the wind's push), so the value
    function and every filter keep the blimp inside the arena.

    Why: in ``hjgym/Blimp-v0`` leaving the arena ends the episode at no cost, and with the reward
    -dist x dt and no bonus for the goal, flying straight out through the nearest wall (a
    return of about -10.6) beats reaching the goal (about -14.6): agents learn to leave, and a
    filter built from the spheres alone lets them. Here leaving the arena is a collision, as
    leaving the region is a crash in Gymnasium's LunarLander and BipedalWalker: it costs 1, so
    ``violation_penalty`` applies to it (with the default penalty of 0 the reward alone still
    prefers leaving, as it prefers a crash into a sphere: pass a penalty -- the shipped agents
    were trained with 200 -- or treat ``cost`` as a constraint). v0 stays as it is: the paper's
    experiment as written and the shipped agents are on it (and a ``Blimp-v1`` id would make
    Gymnasium warn every ``Blimp-v0`` user to upgrade to a different task). The blimp leaderboard
    runs on this environment (the paper's arena is enclosed), with a table on v0 beside it.

    ## Action Space
    ``Box([-1, -pi], [1, pi], (2,), float32)``: (u1 climb rate [m/s], u2 turn rate [rad/s]).
    Out-of-bounds or NaN actions raise a ValueError.

    ## Observation Space
    ``Box([0, 0, 0, -pi], [10, 10, 5, pi], (4,), float32)``: (x, y, z, theta), theta wrapped
    into [-pi, pi) (positions are clipped into the box on the step that leaves the arena).

    ## Rewards
    Minus the distance from (x, y, z) to the goal's centre times dt per step, minus
    ``violation_penalty`` on a step with ``cost = 1`` -- which now includes the step that
    touches or leaves the arena's boundary.

    ## Starting State
    As v0: (x, y, z) uniform in ``BLIMP_LAYOUT.start_region``, theta pointing at the goal plus
    noise uniform in +-``heading_noise``; or ``reset(options={"state": (x, y, z, theta)})``.

    ## Episode End
    Terminates on a collision (l(x) <= 0: entering a sphere, or touching or crossing the arena's
    boundary; ``info["collision"]``, ``cost`` = 1; unless ``terminate_on_collision=False``), on
    leaving the arena (``info["out_of_arena"]``, always a collision too, so it terminates
    regardless) and on reaching the goal sphere (``info["is_success"]``). Truncates after
    ``horizon`` = 10 s. ``info``: ``signed_distance`` l(x) (spheres and walls), ``cost``,
    ``is_success``, ``collision``, ``out_of_arena``.

    ## Arguments
    As `BlimpEnv`: ``render_mode``, ``disturbance`` (``"none"``, ``"random"``, ``"adversarial"``:
    d* of the ``"blimp_walls"`` value function), ``dt``, ``substeps``, ``horizon``,
    ``heading_noise``, ``terminate_on_collision``, ``violation_penalty``, ``value_function``,
    ``value_grid`` (the ``"blimp_walls"`` solve's grid shape), ``value_progress``.

    ## Version History
    * v0: initial version (derived from ``hjgym/Blimp-v0``, where leaving the arena ends the
      episode at no cost and l(x) holds the spheres only).
    """

    core_class = BlimpWallsCore
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}


class BlimpWallsVectorEnv(HJVectorEnv):
    """N `BlimpWallsEnv` in one array call (``gym.make_vec("hjgym/BlimpWalls-v0", num_envs=N)``)."""

    core_class = BlimpWallsCore
