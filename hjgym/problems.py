"""The named reachability problems of the paper, and `value_function(name)` with its cache.

Each problem holds one Dynamics object, the obstacle (or target) geometry, the grid and the
solver settings; environments read the same geometry, so the world and the value function
never disagree. `value_function("dubins")` solves once into the cache folder and loads after.
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from hjgym import _files as io
from hjgym.dynamics import Blimp4D, ControlAffineDynamics, Dubins3D
from hjgym.reach.grid import io as grid_io
from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.solver import Convergence, SolverSettings, evaluate_target, solve
from hjgym.sets import Ball, Complement, Offset, Rectangle, Sphere, TargetFunction, Union

__all__ = ["BLIMP_LAYOUT", "BLIMP_WALL_MARGIN", "DUBINS_LAYOUT", "DUBINS_PHYSICS_MISMATCH", "PROBLEMS",
           "BlimpLayout", "DubinsLayout", "ReachProblem", "cache_dir", "cache_path", "get_problem", "load_or_solve",
           "value_function"]

log = logging.getLogger(__name__)


# ---- geometry -------------------------------------------------------------------------------
@dataclass(frozen=True)
class DubinsLayout:
    """The Turtlebot arena of the paper's hardware run (section VI), in metres.

    Obstacles are circles (cx, cy, r) and boxes (x_lo, y_lo, x_hi, y_hi) between the start and
    the goal; the robot is a disk of ``robot_radius``, so l(x) is the signed distance from the
    robot's centre to the obstacles and walls inflated by that radius.
    """

    width: float = 2.0
    length: float = 5.6
    robot_radius: float = 0.17
    circles: tuple[tuple[float, float, float], ...] = ((0.65, 1.9, 0.25), (1.35, 3.0, 0.25))
    boxes: tuple[tuple[float, float, float, float], ...] = ((0.55, 3.95, 1.45, 4.25),)
    start: tuple[float, float, float] = (1.0, 0.6, 0.0)
    goal: tuple[float, float] = (1.0, 5.0)
    goal_radius: float = 0.2

    def obstacle_function(self) -> TargetFunction:
        r = self.robot_radius
        parts = [Sphere((cx, cy), cr + r, dims=(0, 1)) for cx, cy, cr in self.circles]
        for x0, y0, x1, y1 in self.boxes:  # the box's Euclidean distance minus r: rounded corners
            parts.append(Offset(Rectangle((x0, y0), (x1, y1), dims=(0, 1)), r))
        inner = Rectangle((r, r), (self.width - r, self.length - r), dims=(0, 1))
        parts.append(Complement(inner))  # the walls: negative once the robot touches one
        return Union(*parts)


@dataclass(frozen=True)
class BlimpLayout:
    """The blimp's 10 x 10 x 5 m arena (paper section V): spheres (cx, cy, cz, r) block the
    straight route from the starting region around (2, 2, 2) to the goal sphere at (7, 7, 3)."""

    size: tuple[float, float, float] = (10.0, 10.0, 5.0)
    spheres: tuple[tuple[float, float, float, float], ...] = (
        (4.5, 4.5, 2.5, 1.3),
        (3.0, 6.5, 2.0, 0.9),
        (6.5, 3.0, 3.0, 0.9),
        (6.0, 6.0, 1.0, 0.7),
        (5.5, 7.8, 3.8, 0.6),
    )
    goal: tuple[float, float, float] = (7.0, 7.0, 3.0)
    goal_radius: float = 0.5
    start_region: tuple[tuple[float, float, float], tuple[float, float, float]] = ((1.0, 1.0, 1.5),
                                                                                   (2.5, 2.5, 2.5))

    def obstacle_function(self) -> TargetFunction:
        return Union(*[Sphere((x, y, z), r, dims=(0, 1, 2)) for x, y, z, r in self.spheres])

    def walled_obstacle_function(self) -> TargetFunction:
        """The spheres and the arena's walls, floor and ceiling (``hjgym/BlimpWalls-v0``):
        l(x) = min(min_i ||p - c_i|| - R_i, distance from p to the arena's boundary), negative
        outside the arena (the blimp is a point here, as the spheres' l has it)."""
        arena = Rectangle((0.0, 0.0, 0.0), self.size, dims=(0, 1, 2))
        return Union(self.obstacle_function(), Complement(arena))


DUBINS_LAYOUT = DubinsLayout()
BLIMP_LAYOUT = BlimpLayout()


# ---- problems ---------------------------------------------------------------------------------
#: the SHA-256 of a target's values on a grid, by (target description, grid): see ReachProblem.fingerprint
_TARGET_DIGESTS: dict[str, str] = {}


@dataclass(frozen=True)
class ReachProblem:
    """Everything that determines a value function; its fingerprint keys the cache."""

    name: str
    dynamics: ControlAffineDynamics
    grid: Grid
    target: TargetFunction
    horizon: float
    mode: str
    convergence: Convergence | None = None
    times: int | None = None
    settings: SolverSettings = field(default_factory=SolverSettings)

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
        return io.fingerprint({**spec, "target_sha256": digest})

    def solve(self, progress: bool = True):
        return solve(self.dynamics, self.grid, self.target, self.horizon, self.mode, times=self.times,
                     convergence=self.convergence, settings=self.settings, progress=progress,
                     description=f"solving {self.name}")


def _dubins() -> ReachProblem:
    lay = DUBINS_LAYOUT
    grid = Grid((0.0, 0.0, -math.pi), (lay.width, lay.length, math.pi), (101, 281, 181), periodic_dims=(2,))
    # The BRT of this cluttered arena settles slowly (loops get squeezed; measured on a 41 x 101 x 61
    # grid: the BRT volume is 0.5625 at 5 s and 0.5631 from 10 s on, while V near its zero level
    # keeps moving by ~3e-3 per 0.1 s): stop once that change is below 5e-3 per 0.1 s, or at 10 s.
    return ReachProblem("dubins", Dubins3D(), grid, lay.obstacle_function(), horizon=10.0, mode="safety",
                        convergence=Convergence(tol=5e-3, window=0.1, band=0.05))


#: m/s: the bound on the planar velocity error of ``hjgym/DubinsClutterPhysics-v0``'s pymunk body against
#: `Dubins3D` read at the body's effective heading (`hjgym.envs.dubins_physics`), at that env's default
#: lags, damping and step. Its first-order budget: the heading offset of the turn still in the actuator,
#: V c max|u| = 0.0214 (c = 0.0951 s); the traction lag, about V (drive_lag - h/2) max|u| = 0.0101; ground
#: damping's speed loss, 0.0017; pymunk's sub-stepping, 0.0023; about 0.036 in all. Measured over
#: adversarial control sequences (`measure_mismatch`, bench/RESULTS.md): at most 0.0325.
DUBINS_PHYSICS_MISMATCH = 0.04


def _dubins_physics() -> ReachProblem:
    """The Dubins arena for the pymunk body: the car's velocity error against the model, a disturbance
    ||(d1, d2)|| <= `DUBINS_PHYSICS_MISMATCH` that the filter's fallback must beat, on the grid and
    convergence settings of ``"dubins"``."""
    base = _dubins()
    dynamics = Dubins3D(disturbance_set=Ball.centered(2, DUBINS_PHYSICS_MISMATCH))
    return replace(base, name="dubins_physics", dynamics=dynamics)


def _blimp() -> ReachProblem:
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


def _blimp_walls() -> ReachProblem:
    """The blimp with the arena's boundary as an obstacle (``hjgym/BlimpWalls-v0``): the shape and the
    convergence settings of ``"blimp"`` on a domain grown by `BLIMP_WALL_MARGIN` (spacing
    0.1375 m in x, y and z instead of 0.125 m)."""
    lay = BLIMP_LAYOUT
    (sx, sy, sz), (mx, my, mz) = lay.size, BLIMP_WALL_MARGIN
    grid = Grid((-mx, -my, -mz, -math.pi), (sx + mx, sy + my, sz + mz, math.pi), (81, 81, 41, 21),
                periodic_dims=(3,))
    return ReachProblem("blimp_walls", Blimp4D(), grid, lay.walled_obstacle_function(), horizon=4.0, mode="safety",
                        convergence=Convergence(tol=2e-3, window=0.1, band=0.05))


PROBLEMS = {"dubins": _dubins, "dubins_physics": _dubins_physics, "blimp": _blimp, "blimp_walls": _blimp_walls}


def get_problem(name: str) -> ReachProblem:
    if name not in PROBLEMS:
        raise ValueError(f"unknown problem {name!r}; expected one of {sorted(PROBLEMS)}")
    return PROBLEMS[name]()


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


def value_function(name_or_problem: str | ReachProblem, *, grid_shape=None, accuracy: str | None = None,
                   recompute: bool = False, progress: bool = True, directory: str | os.PathLike | None = None,
                   **options):
    """The value function of a named problem: loaded from the cache, or solved and cached
    (``"rocket"``: the shipped, scenario-verified DeepReach network).

    A cached file whose checksum or fingerprint does not match is reported (a warning) and
    recomputed, never used. ``options`` (``gradient_scheme``, ``out_of_domain``) go to the
    `GridValueFunction`.
    """
    if name_or_problem == "rocket":  # learned, not gridded: the shipped DeepReach network
        from hjgym.reach.neural.shipped import shipped_value_function

        return shipped_value_function("rocket")
    problem = get_problem(name_or_problem) if isinstance(name_or_problem, str) else name_or_problem
    if grid_shape is not None:
        problem = problem.with_grid(grid_shape)
    if accuracy is not None:
        problem = problem.with_accuracy(accuracy)
    return load_or_solve(problem, recompute=recompute, progress=progress, directory=directory, **options)[0]


def load_or_solve(problem: ReachProblem, *, recompute: bool = False, progress: bool = True,
                  directory: str | os.PathLike | None = None, **options):
    """(value function, whether it was loaded from the cache): `value_function` for a problem, also
    saying which it did (``hjgym solve`` and ``hjgym demo`` print it)."""
    fp = problem.fingerprint()
    path = cache_path(problem, directory, fp)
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
