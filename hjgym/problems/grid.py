"""The grid problems: `ReachProblem` (dynamics, target, grid, solver settings), the paper's named
ones, and the cache that solves each once and loads it after (`load_or_solve`).

Each problem holds one Dynamics object and the geometry of `hjgym.problems.layouts`; the
environments read the same objects, so the world and the value function never disagree.
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hjgym import _files as io
from hjgym.dynamics import Blimp4D, ControlAffineDynamics, Dubins3D
from hjgym.problems.layouts import BLIMP_LAYOUT, DUBINS_LAYOUT, MOVING_DISKS_LAYOUT, WOBBLING_DISKS_LAYOUT
from hjgym.reach.grid import io as grid_io
from hjgym.reach.grid.fields import node_states, on_nodes_at, takes_time
from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.solver import Convergence, SolverSettings, evaluate_target, solve
from hjgym.sets import Ball, TargetFunction, TimeVaryingTarget

__all__ = ["BLIMP_WALL_MARGIN", "DUBINS_PHYSICS_MISMATCH", "ReachProblem", "blimp", "blimp_walls", "cache_dir",
           "cache_path", "dubins", "dubins_moving", "dubins_moving_wobble", "dubins_physics", "load_or_solve"]

log = logging.getLogger(__name__)


# ---- problems ---------------------------------------------------------------------------------
#: the SHA-256 of a target's values on a grid, by (target description, grid): see ReachProblem.fingerprint
_TARGET_DIGESTS: dict[str, str] = {}


@dataclass(frozen=True)
class ReachProblem:
    """Everything that determines a value function; its fingerprint keys the cache.

    ``obstacle`` is the reach-avoid problem's o (a `TargetFunction` of x, or a `TimeVaryingTarget`
    of (x, t)), None for the others; ``times`` the number of output times of a time-varying solve.
    """

    name: str
    dynamics: ControlAffineDynamics
    grid: Grid
    target: TargetFunction
    horizon: float
    mode: str
    convergence: Convergence | None = None
    times: int | None = None
    settings: SolverSettings = field(default_factory=SolverSettings)
    obstacle: TargetFunction | TimeVaryingTarget | None = None

    def with_grid(self, shape) -> ReachProblem:
        if isinstance(shape, (str, bytes)) or not all(isinstance(s, (int, np.integer)) and s >= 3 for s in shape):
            raise ValueError(f"{self.name}: a grid shape is {self.grid.ndim} integers >= 3, like "
                             f"{tuple(self.grid.shape)}; got {shape!r}")
        shape = tuple(int(s) for s in shape)
        if len(shape) != self.grid.ndim:
            raise ValueError(f"{self.name}: grid shape {shape} must have {self.grid.ndim} entries")
        return replace(self, grid=Grid(self.grid.lo, self.grid.hi, shape, self.grid.periodic_dims))

    def with_accuracy(self, accuracy: str) -> ReachProblem:
        base = asdict(self.settings)
        preset = SolverSettings.with_accuracy(accuracy)
        base.update(scheme=preset.scheme, integrator=preset.integrator)
        return replace(self, settings=SolverSettings(**base))

    def fingerprint(self) -> str:
        spec = {
            "dynamics": io.describe_pytree(self.dynamics),
            "grid": self.grid.describe(),
            "horizon": self.horizon,
            "mode": self.mode,
            "convergence": None if self.convergence is None else asdict(self.convergence),
            "times": self.times,
            "settings": self.settings.describe(),
        }
        # l(x) enters by its values on the grid (so two target objects of the same values share a
        # file), which takes 1-3 s at the paper's grids: within a process the target's type and
        # parameters determine them, so they are computed once per (target, grid)
        key = json.dumps({"target": io.describe_pytree(self.target), "grid": spec["grid"]}, sort_keys=True)
        digest = _TARGET_DIGESTS.get(key)
        if digest is None:
            digest = _TARGET_DIGESTS[key] = io.array_digest(evaluate_target(self.target, self.grid))
        if self.obstacle is not None:
            spec["obstacle"] = io.describe_pytree(self.obstacle)
            spec["obstacle_sha256"] = io.array_digest(self._obstacle_samples())
        return io.fingerprint({**spec, "target_sha256": digest})

    def _obstacle_samples(self) -> np.ndarray:
        """o on the grid (a static obstacle) or at each output time (one of (x, t))."""
        if not takes_time(self.obstacle):
            return evaluate_target(self.obstacle, self.grid)
        ts = jnp.asarray(np.linspace(0.0, self.horizon, self.times or 2), jnp.float32)
        return np.asarray(on_nodes_at(self.obstacle, node_states(self.grid), ts), np.float32)

    def solve(self, progress: bool = True):
        return solve(self.dynamics, self.grid, self.target, self.horizon, self.mode, obstacle=self.obstacle,
                     times=self.times, convergence=self.convergence, settings=self.settings, progress=progress,
                     description=f"solving {self.name}")


def dubins() -> ReachProblem:
    lay = DUBINS_LAYOUT
    grid = Grid((0.0, 0.0, -math.pi), (lay.width, lay.length, math.pi), (101, 281, 181), periodic_dims=(2,))
    # The BRT of this cluttered arena settles slowly (loops get squeezed: its volume has settled
    # by 10 s while V near its zero level still moves by a few 1e-3 per 0.1 s): stop once that
    # change is below 5e-3 per 0.1 s, or at 10 s.
    return ReachProblem("dubins", Dubins3D(), grid, lay.obstacle_function(), horizon=10.0, mode="safety",
                        convergence=Convergence(tol=5e-3, window=0.1, band=0.05))


#: m/s: the bound on the planar velocity error of ``hjgym/DubinsClutterPhysics-v0``'s pymunk body against
#: `Dubins3D` read at the body's effective heading (`hjgym.envs.dubins_physics`), at that env's default
#: lags, damping and step. Its first-order budget: the heading offset of the turn still in the actuator,
#: V c max|u| = 0.0214 (c = 0.0951 s); the traction lag, about V (drive_lag - h/2) max|u| = 0.0101; ground
#: damping's speed loss, 0.0017; pymunk's sub-stepping, 0.0023; about 0.036 in all. Measured over
#: adversarial control sequences (`measure_mismatch`, bench/RESULTS.md): at most 0.0325.
DUBINS_PHYSICS_MISMATCH = 0.04


def dubins_physics() -> ReachProblem:
    """The Dubins arena for the pymunk body: the car's velocity error against the model, a disturbance
    ||(d1, d2)|| <= `DUBINS_PHYSICS_MISMATCH` that the filter's fallback must beat, on the grid and
    convergence settings of ``"dubins"``."""
    base = dubins()
    dynamics = Dubins3D(disturbance_set=Ball.centered(2, DUBINS_PHYSICS_MISMATCH))
    return replace(base, name="dubins_physics", dynamics=dynamics)


def blimp() -> ReachProblem:
    lay = BLIMP_LAYOUT
    sx, sy, sz = lay.size
    grid = Grid((0.0, 0.0, 0.0, -math.pi), (sx, sy, sz, math.pi), (81, 81, 41, 21), periodic_dims=(3,))
    # the paper: "converges after 0.5 s"; by our criterion (V within 0.05 of its zero level moving by
    # less than 2e-3 per 0.1 s) it takes longer, so allow up to 4 s
    return ReachProblem("blimp", Blimp4D(), grid, lay.obstacle_function(), horizon=4.0, mode="safety",
                        convergence=Convergence(tol=2e-3, window=0.1, band=0.05))


#: the margin (m) by which the walled blimp problem's grid extends past the arena's walls, floor
#: and ceiling: the walls' zero level then lies inside the grid, with the WENO stencils' three
#: nodes on either side, instead of on its edge, where only extrapolated ghost values lie outside
BLIMP_WALL_MARGIN = (0.5, 0.5, 0.25)


def blimp_walls() -> ReachProblem:
    """The blimp with the arena's boundary as an obstacle (``hjgym/BlimpWalls-v0``): the shape and the
    convergence settings of ``"blimp"`` on a domain grown by `BLIMP_WALL_MARGIN` (spacing
    0.1375 m in x, y and z instead of 0.125 m)."""
    lay = BLIMP_LAYOUT
    (sx, sy, sz), (mx, my, mz) = lay.size, BLIMP_WALL_MARGIN
    grid = Grid((-mx, -my, -mz, -math.pi), (sx + mx, sy + my, sz + mz, math.pi), (81, 81, 41, 21),
                periodic_dims=(3,))
    return ReachProblem("blimp_walls", Blimp4D(), grid, lay.walled_obstacle_function(), horizon=4.0, mode="safety",
                        convergence=Convergence(tol=2e-3, window=0.1, band=0.05))




def _moving(name: str, lay) -> ReachProblem:
    grid = Grid((0.0, 0.0, -math.pi), (lay.width, lay.length, math.pi), (51, 101, 41), periodic_dims=(2,))
    return ReachProblem(name, Dubins3D(), grid, lay.goal_function(), horizon=lay.horizon,
                        mode="reach_avoid", times=int(round(lay.horizon / 0.25)) + 1,
                        obstacle=lay.obstacle_function())


def dubins_moving() -> ReachProblem:
    """Reach-avoid for ``hjgym/DubinsMovingObstacles-v0``: the Dubins car reaches the goal disk of
    `MOVING_DISKS_LAYOUT` within its horizon while keeping out of the moving disks and the walls
    (o(x, t) of the layout, a function of time), V(x, t) at 0.25 s intervals (65 output times)."""
    return _moving("dubins_moving", MOVING_DISKS_LAYOUT)


def dubins_moving_wobble() -> ReachProblem:
    """``dubins_moving`` for disks that stray up to 5 cm from their paths in a pattern the solver
    does not know (`WOBBLING_DISKS_LAYOUT`): their bound grows each disk (the env's ``disks="wobbling"``)."""
    return _moving("dubins_moving_wobble", WOBBLING_DISKS_LAYOUT)


def cache_dir() -> Path:
    """``$HJGYM_CACHE_DIR`` if set, else the platform's user cache folder for hjgym."""
    env = os.environ.get("HJGYM_CACHE_DIR")
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("hjgym"))


def cache_path(problem: ReachProblem, directory: str | os.PathLike | None = None,
               fingerprint: str | None = None) -> Path:
    """Where `value_function` keeps ``problem``'s value function: ``<name>-<fingerprint[:16]>.npz``
    in ``directory`` (default `cache_dir`)."""
    fp = fingerprint or problem.fingerprint()
    folder = Path(directory) if directory is not None else cache_dir()
    return folder / f"{problem.name}-{fp[:16]}.npz"


def load_or_solve(problem: ReachProblem, *, recompute: bool = False, progress: bool = True,
                  directory: str | os.PathLike | None = None, **options):
    """(value function, whether it was loaded from the cache): `hjgym.problems.value_function` for a problem, also
    saying which it did (``hjgym solve`` and ``hjgym demo`` print it)."""
    fp = problem.fingerprint()
    path = cache_path(problem, directory, fp)
    with io.fill_lock(path):  # processes asking at once: one solves, the others load its file
        if path.exists() and not recompute:
            try:
                vf = grid_io.load(path, expected_fingerprint=fp, expected_grid=problem.grid, **options)
                log.info("loaded %s from %s", problem.name, path)
                return vf, True
            except io.ValueFunctionFileError as exc:
                warnings.warn(f"{exc}; recomputing", RuntimeWarning, stacklevel=3)
        vf = problem.solve(progress=progress)
        try:
            grid_io.save(vf, path, fingerprint=fp)
        except OSError as exc:  # a read-only or full cache folder: the solve is not thrown away
            warnings.warn(f"the value function of {problem.name} could not be cached at {path} ({exc}); it is "
                          "returned uncached and will be solved again next time", RuntimeWarning, stacklevel=3)
    return (vf.with_options(**options) if options else vf), False
