"""A new environment in one file: the README's Air3D pursuit-evasion game as ``example/Air3D-v0``.

What a new environment takes, and nothing else: its dynamics (a `ControlAffineDynamics`), its
reachability problem (a `ReachProblem`: dynamics, grid, l(x), horizon, mode), a `Core` that says
how episodes start and what the step reports, the two Gymnasium classes that wrap the core, and
one registry entry (`gym.register` at the bottom). No hjgym file changes: the filters, the
wrappers, the harness and the value-function cache work on it as they are.

The state is the pursuer's position and heading relative to the evader, (x, y, psi), in the
evader's frame; the evader (the agent) controls its turn rate, the pursuer's turn rate is the
disturbance, random or, with ``disturbance="adversarial"``, the worst one for the evader under
the value function (d* = argmin_d grad V . f3 d). Capture is ||(x, y)|| <= 5 m. The value
function is the problem's, solved on first use and cached like hjgym's own.

    import gymnasium as gym
    import examples.air3d_env  # registers example/Air3D-v0
    from hjgym.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(gym.make("example/Air3D-v0", disturbance="adversarial"), "lr")
"""

from __future__ import annotations

import math

import equinox as eqx
import gymnasium as gym
import jax.numpy as jnp
import numpy as np

from hjgym.dynamics import ControlAffineDynamics, param
from hjgym.envs.base import Core, summary_vector
from hjgym.envs.compiled import adversarial_stepper
from hjgym.envs.single import HJEnv
from hjgym.envs.vector import HJVectorEnv
from hjgym.problems.grid import ReachProblem, load_or_solve
from hjgym.reach import Grid
from hjgym.sets import Box, InputSet, Sphere, TargetFunction

__all__ = ["Air3D", "Air3DCore", "Air3DEnv", "Air3DVectorEnv", "air3d_problem"]

CAPTURE_RADIUS = 5.0
# the README's grid, with psi in [-pi, pi) as hjgym's environments wrap their angles
LO, HI = (-6.0, -10.0, -math.pi), (20.0, 10.0, math.pi)


class Air3D(ControlAffineDynamics):
    """The relative dynamics of two Dubins aircraft (the README's example)."""

    evader_speed: jnp.ndarray = param(5.0)
    pursuer_speed: jnp.ndarray = param(5.0)
    control_set: InputSet = Box([-1.0], [1.0])  # evader turn rate
    disturbance_set: InputSet | None = Box([-1.0], [1.0])  # pursuer turn rate
    state_names = ("x", "y", "psi")
    angle_dims = (2,)

    def drift(self, x):
        return jnp.stack([-self.evader_speed + self.pursuer_speed * jnp.cos(x[2]),
                          self.pursuer_speed * jnp.sin(x[2]), jnp.zeros_like(x[0])])

    def control_matrix(self, x):
        return jnp.stack([x[1], -x[0], -jnp.ones_like(x[0])])[:, None]

    def disturbance_matrix(self, x):
        return jnp.array([[0.0], [0.0], [1.0]])


def air3d_problem(shape=(51, 51, 51)) -> ReachProblem:
    """Avoid capture for 2.8 s (the BRT has converged by then) on the README's grid."""
    return ReachProblem("air3d", Air3D(), Grid(LO, HI, tuple(shape), periodic_dims=(2,)),
                        Sphere((0.0, 0.0), CAPTURE_RADIUS, dims=(0, 1)), horizon=2.8, mode="safety")


class Air3DSummary(eqx.Module):
    """l(x) (distance past the capture radius), no goal, captured (l <= 0), out of the grid's
    (x, y) box, and a reward of 1 per second not captured."""

    target: TargetFunction

    def __call__(self, x, u):
        l_value = self.target(x)
        outside = (x[0] < LO[0]) | (x[0] > HI[0]) | (x[1] < LO[1]) | (x[1] > HI[1])
        return summary_vector(l_value, False, l_value <= 0.0, outside, 1.0)


class Air3DCore(Core):
    """RK4 of `Air3D`; the pursuer's turn rate random (uniform, held over a step) or adversarial."""

    def __init__(self, num_envs: int = 1, *, disturbance: str = "random", dt: float = 0.05, substeps: int = 5,
                 horizon: float | None = 10.0, terminate_on_collision: bool = True, violation_penalty: float = 0.0,
                 value_function=None, value_grid=(51, 51, 51), value_progress: bool = False):
        if disturbance not in ("none", "random", "adversarial"):
            raise ValueError(f"disturbance must be 'none', 'random' or 'adversarial'; got {disturbance!r}")
        self.disturbance = disturbance
        problem = self.problem = air3d_problem(value_grid)
        self.value_grid, self.value_progress = tuple(value_grid), value_progress
        self._setup(num_envs, problem.dynamics, problem.target, "safety", Air3DSummary(problem.target), dt, substeps,
                    horizon, LO, HI, terminate_on_collision=terminate_on_collision,
                    violation_penalty=violation_penalty, value_function=value_function)
        self._adversarial = None

    def value_function(self):
        if self._vf is None:
            self._vf = load_or_solve(self.problem, progress=self.value_progress, out_of_domain="clamp")[0]
        return self._vf

    def sample_start(self, rng):
        """The pursuer 8-18 m ahead, within 8 m to either side, any heading: outside capture."""
        return np.array([rng.uniform(8.0, 18.0), rng.uniform(-8.0, 8.0), rng.uniform(-math.pi, math.pi)])

    def disturbances(self, rngs, active):
        if self.disturbance != "random":
            return self._no_disturbance
        d = np.zeros((self.num_envs, 1), np.float32)
        for i in np.flatnonzero(active):
            d[i, 0] = rngs[i].uniform(-1.0, 1.0)
        return d

    def integrate(self, actions, d, active):
        if self.disturbance != "adversarial":
            return super().integrate(actions, d, active)
        if self._adversarial is None:
            self._adversarial = adversarial_stepper(self.dynamics, self.dt / self.substeps, self.substeps,
                                                    self.summary)
        return np.asarray(self._adversarial(self.value_function(), self.states, actions))


class Air3DEnv(HJEnv):
    """Evade a pursuer for ``horizon`` seconds (see the module docstring)."""

    core_class = Air3DCore
    metadata = {"render_modes": [], "render_fps": 20}


class Air3DVectorEnv(HJVectorEnv):
    core_class = Air3DCore
    metadata = {**HJVectorEnv.metadata, "render_modes": []}


# the one registry entry
if "example/Air3D-v0" not in gym.registry:
    gym.register("example/Air3D-v0", entry_point=f"{__name__}:Air3DEnv",
                 vector_entry_point=f"{__name__}:Air3DVectorEnv")
