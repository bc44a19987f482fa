"""The geometry of every arena, once: the Dubins car's Turtlebot course, the blimp's room and the
rocket's landing pad. The problems (`hjgym.problems.grid`, `hjgym.problems.neural`), the
environments and the figures all read these objects."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hjgym.sets import Complement, MovingSpheres, Offset, Rectangle, Sphere, TargetFunction, TimeUnion, Union

__all__ = ["BLIMP_LAYOUT", "DUBINS_LAYOUT", "MOVING_DISKS_LAYOUT", "ROCKET_LAYOUT", "WOBBLING_DISKS_LAYOUT",
           "BlimpLayout", "DubinsLayout", "MovingDisksLayout", "RocketLayout"]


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
class MovingDisksLayout:
    """The room of ``hjgym/DubinsMovingObstacles-v0``, in metres and seconds: the Dubins car must
    reach the goal disk while disks cross the room on straight paths at constant speed.

    ``disks`` are (cx, cy, vx, vy, r): the centre at t = 0, its velocity and the radius; disk i is
    at (cx, cy) + (vx, vy) t. The paths are fixed (the value function is solved for them, over
    ``horizon`` seconds), chosen so that the car driving straight from ``start`` to the goal meets
    both. The robot is a disk of ``robot_radius``: the obstacle function o(x, t)
    (`obstacle_function`) is the disks inflated by it and the walls moved in by it, and
    `clearance` computes the same distance in float64, the environment's ground truth.
    ``circles`` and ``boxes`` (the static obstacles of a `DubinsLayout`) are empty.

    ``wobble`` (m) > 0 makes the disks stray from their paths by that much, on a circle of period
    ``wobble_period`` about the path with a phase per disk (drawn per episode): a pattern the
    solver knows only by its bound, as the disks grown by ``wobble`` in `obstacle_function`.
    """

    width: float = 2.0
    length: float = 4.0
    robot_radius: float = 0.1
    disks: tuple[tuple[float, float, float, float, float], ...] = ((0.1, 1.6, 0.2, 0.0, 0.25),
                                                                   (2.0, 2.7, -0.15, 0.0, 0.25))
    start: tuple[float, float, float] = (1.0, 0.5, 0.0)
    goal: tuple[float, float] = (1.0, 3.4)
    goal_radius: float = 0.3
    horizon: float = 16.0
    wobble: float = 0.0
    wobble_period: float = 4.0
    circles: tuple = ()
    boxes: tuple = ()

    def disk_centers(self, t, phases=None) -> np.ndarray:
        """The disks' centres at the times ``t`` (any shape): an array (*t.shape, k, 2); with
        ``phases`` (*t.shape, k) and a ``wobble``, where the wobbling disks are."""
        d = np.asarray(self.disks, np.float64)
        t = np.asarray(t, np.float64)
        centres = d[:, :2] + d[:, 2:4] * t[..., None, None]
        if phases is not None and self.wobble:
            a = 2 * np.pi * t[..., None] / self.wobble_period + np.asarray(phases, np.float64)
            centres = centres + self.wobble * np.stack([np.cos(a), np.sin(a)], axis=-1)
        return centres

    def disk_radii(self) -> np.ndarray:
        return np.asarray(self.disks, np.float64)[:, 4]

    def obstacle_function(self) -> TimeUnion:
        """o(x, t): the signed distance from the robot's disk to the moving disks (grown by
        ``wobble``: anywhere they may be) and the walls (o <= 0: they may touch)."""
        d, r = np.asarray(self.disks, np.float32), self.robot_radius
        moving = MovingSpheres(d[:, :2], d[:, 2:4], d[:, 4] + r + self.wobble, dims=(0, 1))
        walls = Complement(Rectangle((r, r), (self.width - r, self.length - r), dims=(0, 1)))
        return TimeUnion(walls, moving)

    def goal_function(self) -> Sphere:
        """l(x): the signed distance from the car's centre to the goal disk (l <= 0: reached)."""
        return Sphere(self.goal, self.goal_radius, dims=(0, 1))

    def clearance(self, xy: np.ndarray, t: np.ndarray, phases=None) -> np.ndarray:
        """The robot's clearance at positions ``xy`` (N, 2) at times ``t`` (N,) (the disks where
        they are: wobbling with ``phases`` (N, k) if given), in float64: the distance from its
        centre to the nearest disk or wall minus its radius, negative when they overlap (outside
        the room, minus the distance to it)."""
        xy = np.asarray(xy, np.float64)
        c = self.disk_centers(t, phases)  # (N, k, 2)
        disks = np.min(np.linalg.norm(xy[:, None, :] - c, axis=-1) - self.disk_radii(), axis=-1)
        x, y = xy[:, 0], xy[:, 1]
        walls = np.minimum(np.minimum(x, self.width - x), np.minimum(y, self.length - y))
        return np.minimum(disks, walls) - self.robot_radius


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




@dataclass(frozen=True)
class RocketLayout:
    """The paper's rocket landing (section IV), in metres: the pad L = {|y| < ``pad_half_width``,
    0 < z < ``pad_height``} standing on the ground z = 0, with l(x) = max(|y| - 20, z - 20, -z)."""

    pad_half_width: float = 20.0
    pad_height: float = 20.0

    def pad_target(self) -> TargetFunction:
        return Rectangle((-self.pad_half_width, 0.0), (self.pad_half_width, self.pad_height), dims=(0, 1),
                         exact=False)


DUBINS_LAYOUT = DubinsLayout()
MOVING_DISKS_LAYOUT = MovingDisksLayout()
#: the same room with disks that stray up to 5 cm from their paths (``hjgym/DubinsMovingObstacles-v0``,
#: ``disks="wobbling"``)
WOBBLING_DISKS_LAYOUT = MovingDisksLayout(wobble=0.05)
BLIMP_LAYOUT = BlimpLayout()
ROCKET_LAYOUT = RocketLayout()
