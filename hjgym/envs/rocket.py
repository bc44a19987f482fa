"""``hjgym/RocketLanding-v0``: the paper's 6D rocket landing (liveness; sections III-IV)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import equinox as eqx
import numpy as np

from hjgym.envs.base import Core, summary_vector
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv

if TYPE_CHECKING:
    from hjgym.sets import TargetFunction

__all__ = ["RocketCore", "RocketLandingEnv", "RocketLandingVectorEnv", "RocketSummary"]

ARENA = ((-150.0, 0.0), (150.0, 150.0))  # (y, z) of the value-function domain, down to the ground
VELOCITY_BOUND, SPIN_BOUND = 600.0, 100.0
START = ((40.0, 40.0), (100.0, 100.0))  # |y| and z of the starting region
VALUE_LEVELS = ("verified", "learned")  # which level of the shipped network value_function() gives


class RocketSummary(eqx.Module):
    """The rocket core's summary (see `Core`): l(x) of the pad, landed (l <= 0), crashed (on the
    ground beside the pad), out-of-arena and minus the paper's MPC stage cost as the reward rate."""

    target: TargetFunction

    def __call__(self, x, u):
        import jax.numpy as jnp

        l_value = self.target(x)
        landed = l_value <= 0.0
        crashed = (x[1] <= 0.0) & ~landed  # hit the ground beside the pad
        (ylo, _), (yhi, zhi) = ARENA
        outside = (x[0] < ylo) | (x[0] > yhi) | (x[1] > zhi)
        from hjgym.problems import ROCKET_LAYOUT as pad

        mpc_distance = jnp.sqrt((jnp.abs(x[0]) - pad.pad_half_width) ** 2 + (jnp.abs(x[1]) - pad.pad_height) ** 2)
        return summary_vector(l_value, landed, crashed, outside, -(jnp.linalg.norm(u) + mpc_distance))


class RocketCore(Core):
    """RK4 of `Rocket6D` at the paper's 0.0005 s step (see `RocketLandingEnv`)."""

    problem_name = "rocket"
    unfinished_is_cost = True  # the liveness constraint: 1.0 on the step an episode ends without landing

    @classmethod
    def draw_plan(cls, ax):
        from hjgym.envs.rendering import rocket_plan
        from hjgym.problems import ROCKET_LAYOUT

        return rocket_plan(ax, ROCKET_LAYOUT)

    def __init__(self, num_envs: int = 1, *, sim_dt: float = 0.0005, action_repeat: int = 1,
                 horizon: float | None = 1.0, violation_penalty: float = 0.0, value_function=None,
                 value_level: str = "verified"):
        from hjgym.problems import get_problem

        if int(action_repeat) != action_repeat or action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive integer; got {action_repeat}")
        if value_level not in VALUE_LEVELS:
            raise ValueError(f"value_level must be one of {VALUE_LEVELS}; got {value_level!r}")
        self.value_level = value_level
        (ylo, zlo), (yhi, zhi) = ARENA
        v, w = VELOCITY_BOUND, SPIN_BOUND
        problem = get_problem("rocket")  # its dynamics and its pad, the layout's
        pad = problem.target
        self._setup(num_envs, problem.dynamics, pad, "liveness", RocketSummary(pad), sim_dt * action_repeat,
                    int(action_repeat), horizon, (ylo, zlo, -math.pi, -v, -v, -w), (yhi, zhi, math.pi, v, v, w),
                    violation_penalty=violation_penalty, value_function=value_function)
        self._scene = None

    def value_function(self):
        """The value function passed in, else the shipped DeepReach one, loaded on first use: at its
        verified level (``hjgym.problems.shipped.shipped_value_function("rocket")``), or with
        ``value_level="learned"`` the learned V itself (``verified=False``; the paper filters with it)."""
        if self._vf is None:
            from hjgym.problems.shipped import shipped_value_function

            self._vf = shipped_value_function("rocket", verified=self.value_level == "verified")
        return self._vf

    def sample_start(self, rng):
        (alo, zlo), (ahi, zhi) = START
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        return np.array([side * rng.uniform(alo, ahi), rng.uniform(zlo, zhi), 0.0, 0.0, 0.0, 0.0])

    def functional_parts(self):
        from hjgym.envs.functional import RocketStart

        (alo, zlo), (ahi, zhi) = START
        return {"start": RocketStart((alo, zlo), (ahi, zhi))}

    def render(self, state, path, time, row=0):
        if self._scene is None:
            self._scene = _RocketScene()
        return self._scene.frame(state, path, time, self.cached_value_function)


class _RocketScene:
    """The (y, z) plane: ground, landing pad, value-function domain, the rocket, its path and the
    BRT slice {V <= 0} through the rocket's current (theta, velocities) at the current time."""

    def __init__(self):
        from matplotlib.patches import Rectangle

        from hjgym.envs.rendering import Scene, draw_rocket_ground
        from hjgym.problems import ROCKET_LAYOUT

        (ylo, zlo), (yhi, zhi) = ARENA
        self.scene = sc = Scene(figsize=(6.4, 3.8))
        ax = sc.axes((0.1, 0.14, 0.86, 0.76), (ylo, yhi), (zlo - 10, zhi), "y [m]", "z [m]", "RocketLanding-v0")
        draw_rocket_ground(ax, ROCKET_LAYOUT, zlo - 10)
        ax.add_patch(Rectangle((ylo, 10.0), yhi - ylo, zhi - 10.0, fill=False, ls=":", ec="0.5", zorder=1))
        ny, nz = 75, 35
        cy = ylo + (np.arange(ny) + 0.5) * (yhi - ylo) / ny
        cz = 10.0 + (np.arange(nz) + 0.5) * (zhi - 10.0) / nz
        my, mz = np.meshgrid(cy, cz)
        self.mesh = np.zeros((my.size, 6), np.float32)
        self.mesh[:, 0], self.mesh[:, 1] = my.ravel(), mz.ravel()
        self.mesh_shape = my.shape
        self.brt = sc.brt_image(ax, (ylo, yhi, 10.0, zhi))
        self.path = sc.path(ax, zorder=3)
        (self.body,) = ax.plot([], [], color="black", lw=3, solid_capstyle="round", zorder=5)
        sc.animated(self.body)
        self.label = sc.text(ax)

    def frame(self, state, path, time: float, vf=None) -> np.ndarray:
        from hjgym.envs.rendering import values_on

        y, z, theta = (float(v) for v in state[:3])
        ay, az = -6.0 * math.sin(theta), 6.0 * math.cos(theta)  # the body axis, along the main thrust
        self.body.set_data([y - ay, y + ay], [z - az, z + az])
        self.path.set_data(path[:, 0], path[:, 1])
        text = f"t = {time:6.4f} s"
        if vf is not None:
            mesh = self.mesh.copy()
            mesh[:, 2:] = np.asarray(state[2:], np.float32)
            self.brt.set_mask(values_on(vf, mesh, time).reshape(self.mesh_shape) <= 0)
        else:
            self.brt.set_mask(None)
        self.label.set_text(text)
        return self.scene.frame()


class RocketLandingEnv(HJEnv):
    """A rocket that must land on a pad within one second: the paper's liveness example.

    ## Description
    The 6D rocket of the paper (`hjgym.dynamics.Rocket6D`), state (y, z, theta, y', z', theta'):
    y'' = cos(theta) u_y - sin(theta) u_z, z'' = sin(theta) u_y + cos(theta) u_z - g,
    theta'' = alpha u_y with alpha = 0.3, g = 9.81. The task is liveness: reach the landing pad
    L = {|y| < 20, 0 < z < 20} within the horizon T = 1 s; ``target_function`` is
    l(x) = max(|y| - 20, z - 20, -z) and ``reach_mode`` is ``"liveness"``. The simulation step
    is the paper's 0.0005 s (RK4 of the Dynamics object); an environment step applies one action
    for ``action_repeat`` simulation steps. The ground is z = 0.
    The value function is learned (DeepReach): ``value_function()`` gives the one passed in
    (``value_function=...``), else the shipped 3 x 256 network at its scenario-verified level
    (``leaderboards/rocket_verification/README.md`` says how good it is: far smaller than the paper's).

    ## Action Space
    ``Box(-250, 250, (2,), float32)``: the thrusts (u_y, u_z), the paper's box. Out-of-bounds or
    NaN actions raise a ValueError.

    ## Observation Space
    ``Box([-150, 0, -pi, -600, -600, -100], [150, 150, pi, 600, 600, 100], (6,), float32)``:
    the state, theta wrapped into [-pi, pi) (clipped into the box on the step that leaves the
    arena; the speed bounds exceed what is reachable within the horizon from the starts).

    ## Rewards
    Minus the per-step cost of the paper's MPC objective (its eq. for the MPC cost),
    -(||(u_y, u_z)|| + sqrt((|y| - 20)^2 + (|z| - 20)^2)) * dt with dt = 0.0005 * action_repeat,
    at the state after the step; minus ``violation_penalty`` on a step with ``cost = 1``.

    ## Starting State
    Above and to the side of the pad, as in the paper's figures: |y| uniform in [40, 100] m on
    either side (equally likely), z uniform in [40, 100] m, theta and all velocities zero; or
    ``reset(options={"state": (y, z, theta, vy, vz, omega)})``.

    ## Episode End
    Terminates on landing (l(x) <= 0, ``info["is_success"]``), on hitting the ground beside the
    pad (z <= 0, ``info["collision"]``) and on leaving the arena |y| > 150 or z > 150
    (``info["out_of_arena"]``). Truncates at the horizon, 1 s. ``info``: ``signed_distance`` l(x),
    ``cost`` (1.0 on the step an episode ends without landing: the liveness constraint),
    ``is_success``, ``collision``, ``out_of_arena``.

    ## Arguments
    ``render_mode``, ``sim_dt`` (0.0005 s), ``action_repeat`` (1), ``horizon`` (1 s; None for
    none), ``violation_penalty`` (0.0), ``value_function`` (a value function V(x, t), t the time
    since reset; rendering then draws its BRT slice), ``value_level`` (``"verified"``, the
    default: the shipped network shifted to its scenario-verified level, V - delta, a small and
    very conservative set; ``"learned"``: the learned V and its reach set {V <= 0}, which is
    what the paper filters with).

    ## Version History
    * v0: initial version.
    """

    core_class = RocketCore
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 50}


class RocketLandingVectorEnv(HJVectorEnv):
    """N `RocketLandingEnv` in one array call (``gym.make_vec("hjgym/RocketLanding-v0", num_envs=N)``)."""

    core_class = RocketCore
    metadata = {**HJVectorEnv.metadata, "render_fps": 50}
