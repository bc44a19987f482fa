"""The Turtlebot arena (paper, section VI) as a pymunk world, shared by both Dubins environments.

The geometry is `hjgym.problems.DUBINS_LAYOUT`, the one the value function is solved from:
circles and boxes between the start and the goal, and the arena's walls (four thick boxes just
outside it). The robot is a disk of ``layout.robot_radius``; its clearance -- the distance from
its centre to the nearest obstacle or wall minus its radius, negative when they overlap -- comes
from a pymunk nearest-point query, and is the ground truth of the obstacle function l(x) that
the solver uses (``layout.obstacle_function()``, the same shapes inflated by the robot's radius).
"""

from __future__ import annotations

import atexit
import gc
import math
import weakref

import numpy as np
import pymunk

__all__ = ["OBSTACLE_CATEGORY", "ROBOT_CATEGORY", "DubinsScene", "DubinsWorld"]

OBSTACLE_CATEGORY = 0b01
ROBOT_CATEGORY = 0b10
_QUERY = pymunk.ShapeFilter(mask=OBSTACLE_CATEGORY)
_OWNERS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _release_spaces():
    """Free the pymunk spaces before the interpreter tears pymunk down (which would otherwise
    print "Exception ignored ... spacefree" at exit)."""
    for owner in list(_OWNERS):
        owner.release()
    gc.collect()


class DubinsWorld:
    """Builds pymunk spaces holding the layout's static obstacles and walls, and queries them."""

    def __init__(self, layout, wall_thickness: float = 1.0):
        self.layout = layout
        self.wall_thickness = float(wall_thickness)
        self._max_query = 2.0 * math.hypot(layout.width, layout.length) + wall_thickness

    def boxes(self) -> list[tuple[float, float, float, float]]:
        """The obstacle boxes and the four walls, as (x_lo, y_lo, x_hi, y_hi)."""
        w, length, t = self.layout.width, self.layout.length, self.wall_thickness
        walls = [(-t, -t, 0.0, length + t), (w, -t, w + t, length + t), (0.0, -t, w, 0.0), (0.0, length, w, length + t)]
        return [tuple(map(float, b)) for b in self.layout.boxes] + walls

    def build(self, owner=None) -> pymunk.Space:
        """A space with the static obstacles (category ``OBSTACLE_CATEGORY``), friction 1. An
        ``owner`` with a ``release()`` method is asked to drop its spaces at interpreter exit."""
        if owner is not None:
            _OWNERS.add(owner)
        space = pymunk.Space()
        body = space.static_body
        shapes = [pymunk.Circle(body, float(r), (float(cx), float(cy))) for cx, cy, r in self.layout.circles]
        for x0, y0, x1, y1 in self.boxes():
            shapes.append(pymunk.Poly(body, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]))
        for shape in shapes:
            shape.friction = 1.0
            shape.elasticity = 0.0
            shape.filter = pymunk.ShapeFilter(categories=OBSTACLE_CATEGORY)
        space.add(*shapes)
        return space

    def clearance(self, space: pymunk.Space, x: float, y: float) -> float:
        """Signed distance from the robot's disk at (x, y) to the obstacles and walls."""
        hit = space.point_query_nearest((float(x), float(y)), self._max_query, _QUERY)
        return (hit.distance if hit is not None else self._max_query) - self.layout.robot_radius

    def clearances(self, space: pymunk.Space, xy: np.ndarray) -> np.ndarray:
        return np.array([self.clearance(space, x, y) for x, y in xy], np.float64)


class DubinsScene:
    """The arena seen from above: obstacles, their inflation l(x) = 0 (dashed), the goal, the
    robot with its heading, the path so far and, when a value function is at hand, the slice
    {V(x, y, phi, t) <= 0} at the robot's current heading and the frame's time (the BRT of a
    safety problem; the states that reach the goal unharmed, of a reach-avoid one). The moving
    disks of a `MovingDisksLayout` are drawn where they are at the frame's time.

    The inflation is drawn exactly, as l(x) has it (``layout.obstacle_function()``): each disk's
    radius grows by the robot's, each box becomes a rounded rectangle (`rounded_box`: the box's
    Euclidean distance equals the robot's radius, so its corners are quarter circles), and the
    walls move in by the robot's radius. ``inflation`` holds these patches.
    """

    def __init__(self, layout, title: str):
        from matplotlib.patches import Circle

        from hjgym.envs.rendering import OBSTACLE_COLOR, Scene, draw_dubins_arena

        lay = self.layout = layout
        self.scene = Scene(figsize=(3.2, 3.2 * lay.length / lay.width * 0.78))
        ax = self.scene.axes((0.2, 0.07, 0.75, 0.86), (0, lay.width), (0, lay.length), "x [m]", "y [m]", title)
        self.inflation = draw_dubins_arena(ax, lay)
        # a `MovingDisksLayout`'s disks, drawn where they are at the frame's time, with their inflation
        self.moving = []
        for *_, radius in getattr(lay, "disks", ()):
            disk = self.scene.animated(ax.add_patch(Circle((0, 0), radius, color=OBSTACLE_COLOR, zorder=2)))
            ring = self.scene.animated(ax.add_patch(Circle((0, 0), radius + lay.robot_radius, fill=False, ec="0.3",
                                                           ls="--", lw=0.8, zorder=2)))
            self.moving.append((disk, ring))
        nx, ny = 50, 140
        self.extent = (0.0, lay.width, 0.0, lay.length)
        cx = (np.arange(nx) + 0.5) * lay.width / nx
        cy = (np.arange(ny) + 0.5) * lay.length / ny
        mx, my = np.meshgrid(cx, cy)
        self.mesh = np.stack([mx.ravel(), my.ravel(), np.zeros(mx.size)], axis=1).astype(np.float32)
        self.mesh_shape = mx.shape
        self.brt = self.scene.brt_image(ax, self.extent)
        self.path = self.scene.path(ax, zorder=3)
        self.robot = self.scene.animated(ax.add_patch(Circle((0, 0), lay.robot_radius, fc=(0.2, 0.6, 0.3),
                                                             ec="black", zorder=4)))
        (self.heading,) = ax.plot([], [], color="white", lw=1.5, zorder=5)
        self.scene.animated(self.heading)
        self.label = self.scene.text(ax)

    def frame(self, state, path, time: float, vf=None, disk_phases=None) -> np.ndarray:
        from hjgym.envs.rendering import values_on

        x, y, phi = (float(v) for v in state)
        self.robot.center = (x, y)
        r = self.layout.robot_radius
        self.heading.set_data([x, x + r * math.sin(phi)], [y, y + r * math.cos(phi)])
        self.path.set_data(path[:, 0], path[:, 1])
        if self.moving:
            for (disk, ring), centre in zip(self.moving, self.layout.disk_centers(time, disk_phases), strict=True):
                disk.center = ring.center = tuple(centre)
        text = f"t = {time:5.2f} s"
        if vf is not None:
            mesh = self.mesh.copy()
            mesh[:, 2] = phi
            self.brt.set_mask(values_on(vf, mesh, time).reshape(self.mesh_shape) <= 0)
            text += f"\nV = {float(values_on(vf, np.asarray(state, np.float32)[None], time)[0]):+.3f}"
        else:
            self.brt.set_mask(None)
        self.label.set_text(text)
        return self.scene.frame()
