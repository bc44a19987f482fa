"""Pictures of the environments with matplotlib's Agg canvas (loaded only when rendering).

A `Scene` draws its static background (arena, obstacles, target) once and caches it; each frame
restores it and redraws only the dynamic artists (robot, path, BRT slice, text), which keeps a
frame at a few milliseconds. `Window` shows frames for ``render_mode="human"``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BRT_COLOR", "GOAL_COLOR", "GROUND_COLOR", "OBSTACLE_COLOR", "Scene", "Window", "blimp_plan",
           "draw_blimp_footprints", "draw_disk_paths", "draw_dubins_arena", "draw_rocket_ground", "dubins_plan",
           "rocket_plan", "rounded_box", "values_on"]

BRT_COLOR = (0.20, 0.45, 0.85, 0.35)  # the BRT slice {V <= 0}, translucent blue
OBSTACLE_COLOR = "0.35"
GOAL_COLOR = (0.95, 0.55, 0.70)
GROUND_COLOR = "0.8"
PATH_COLOR = (0.10, 0.10, 0.55)
_VALUE = None


def _require_matplotlib():
    from hjgym._extras import require

    require("plot", "rendering hjgym environments")


def rounded_box(lo, hi, radius: float, per_quarter: int = 32) -> np.ndarray:
    """The boundary of the box [lo, hi] (2D) inflated by ``radius``: a rounded rectangle, whose
    corners are quarter circles of ``radius`` about the box's corners -- the zero level of the
    box's Euclidean distance minus ``radius`` (`hjgym.sets.Offset` of a `Rectangle`).

    Returns the (4 * (per_quarter + 1), 2) vertices of a closed polygon, counter-clockwise; every
    vertex lies on the rounded boundary, and a chord strays from it by at most
    ``radius * (1 - cos(pi / (4 * per_quarter)))`` (5e-5 m for the Dubins robot's 0.17 m and 32).
    """
    (x0, y0), (x1, y1) = ((float(a), float(b)) for a, b in (np.asarray(v, np.float64).reshape(2) for v in (lo, hi)))
    if not (x1 >= x0 and y1 >= y0):
        raise ValueError(f"rounded_box needs lo <= hi; got lo={[x0, y0]}, hi={[x1, y1]}")
    if not radius > 0:
        raise ValueError(f"rounded_box needs a radius > 0; got {radius}")
    if int(per_quarter) != per_quarter or per_quarter < 1:
        raise ValueError(f"per_quarter must be a positive integer; got {per_quarter}")
    corners = ((x1, y0), (x1, y1), (x0, y1), (x0, y0))  # the arcs run from -90, 0, 90 and 180 degrees
    arcs = []
    for k, (cx, cy) in enumerate(corners):
        a = np.linspace(-0.5 * np.pi, 0.0, int(per_quarter) + 1) + k * 0.5 * np.pi
        arcs.append(np.column_stack([cx + radius * np.cos(a), cy + radius * np.sin(a)]))
    return np.concatenate(arcs)


def draw_dubins_arena(ax, layout, *, zorder: int = 2, wall_width: float = 2.0) -> list:
    """The Turtlebot arena (a `DubinsLayout`) on matplotlib axes: walls, disks, boxes and goal,
    and, dashed, the collision boundary exactly as l(x) has it (each disk grown by the robot's
    radius, each box a `rounded_box`, the walls moved in by the radius). Returns the dashed
    patches. The environments' pictures and the boards' figures both draw it with this."""
    from matplotlib.patches import Circle, Polygon, Rectangle

    lay, r = layout, layout.robot_radius
    ax.add_patch(Rectangle((0, 0), lay.width, lay.length, fill=False, lw=wall_width, ec="black"))
    for cx, cy, cr in lay.circles:
        ax.add_patch(Circle((cx, cy), cr, color=OBSTACLE_COLOR, zorder=zorder))
    for x0, y0, x1, y1 in lay.boxes:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=OBSTACLE_COLOR, zorder=zorder))
    ax.add_patch(Circle(lay.goal, lay.goal_radius, color=GOAL_COLOR, zorder=zorder))
    dashed = dict(fill=False, ec="0.3", ls="--", lw=0.8, zorder=zorder)
    inflation = [Circle((cx, cy), cr + r, **dashed) for cx, cy, cr in lay.circles]
    inflation += [Polygon(rounded_box((x0, y0), (x1, y1), r), closed=True, **dashed) for x0, y0, x1, y1 in lay.boxes]
    inflation.append(Rectangle((r, r), lay.width - 2 * r, lay.length - 2 * r, **dashed))  # the walls
    for patch in inflation:
        ax.add_patch(patch)
    return inflation


def draw_disk_paths(ax, layout, *, zorder: int = 1) -> None:
    """A `MovingDisksLayout`'s disks at t = 0 (light) and their centres' paths to the horizon
    (dotted, an arrow at the end): the static picture of obstacles that move."""
    from matplotlib.patches import Circle

    start, end = layout.disk_centers(0.0), layout.disk_centers(layout.horizon)
    for (x0, y0), (x1, y1), r in zip(start, end, layout.disk_radii(), strict=True):
        ax.add_patch(Circle((x0, y0), r, color=OBSTACLE_COLOR, alpha=0.35, zorder=zorder))
        ax.plot([x0, x1], [y0, y1], ls=":", color="0.35", lw=1.0, zorder=zorder)
        ax.annotate("", (x1, y1), (x1 - 0.05 * (x1 - x0), y1 - 0.05 * (y1 - y0)), zorder=zorder,
                    arrowprops=dict(arrowstyle="->", color="0.35", lw=1.0))


def draw_blimp_footprints(ax, layout, *, zorder: int = 1) -> None:
    """The blimp arena's spheres seen from above (their full radius, light) and the goal sphere's
    (a `BlimpLayout`; the environment's picture adds each sphere's section at the blimp's height)."""
    from matplotlib.patches import Circle

    for cx, cy, _, r in layout.spheres:
        ax.add_patch(Circle((cx, cy), r, fc="0.88", ec="0.6", lw=0.6, zorder=zorder))
    gx, gy, _ = layout.goal
    ax.add_patch(Circle((gx, gy), layout.goal_radius, color=GOAL_COLOR, zorder=zorder + 1))


def draw_rocket_ground(ax, layout, z_bottom: float) -> None:
    """The ground (z < 0, down to ``z_bottom``) and the landing pad (a `RocketLayout`) in the (y, z) plane."""
    from matplotlib.patches import Rectangle

    ax.axhspan(z_bottom, 0.0, color=GROUND_COLOR, zorder=0)
    ax.add_patch(Rectangle((-layout.pad_half_width, 0.0), 2 * layout.pad_half_width, layout.pad_height,
                           color=GOAL_COLOR, zorder=2))


# ---- plan views: an environment's arena in the boards' trajectory figures ---------------------
# Each returns the state indices on the plot's x and y axes and legend handles naming what it drew;
# the environments' cores call them from `Core.draw_plan`.

def dubins_plan(ax, layout, *, moving: bool = False) -> tuple[tuple[int, int], list]:
    """The Dubins room from above (x, y): `draw_dubins_arena`, and with ``moving`` the disks'
    paths (`draw_disk_paths`)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    draw_dubins_arena(ax, layout, zorder=1, wall_width=1.5)
    handles = [Patch(color=OBSTACLE_COLOR, label="obstacle"), Patch(color=GOAL_COLOR, label="goal")]
    if moving:
        draw_disk_paths(ax, layout, zorder=1)
        handles.append(Line2D([], [], ls=":", color="0.35", lw=1.0,
                              label="moving disk: at t = 0 (light) and its centre's path to the horizon"))
    else:
        handles.append(Line2D([], [], ls="--", color="0.3", lw=0.8,
                              label="obstacle grown by the robot's radius (collision boundary)"))
    ax.set_xlim(0, layout.width)
    ax.set_ylim(0, layout.length)
    ax.set_xticks([0, 1, 2])
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return (0, 1), handles


def blimp_plan(ax, layout, *, walls: bool = False) -> tuple[tuple[int, int], list]:
    """The blimp arena from above (x, y): the spheres' footprints and the goal; with ``walls``
    the arena's boundary, an obstacle in ``hjgym/BlimpWalls-v0``, drawn as a wall."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    draw_blimp_footprints(ax, layout)
    sx, sy, _ = layout.size
    handles = [Patch(fc="0.88", ec="0.6", label="obstacle sphere (seen from above)"),
               Patch(color=GOAL_COLOR, label="goal")]
    if walls:
        ax.add_patch(Rectangle((0, 0), sx, sy, fill=False, lw=2.5, ec=OBSTACLE_COLOR, zorder=1))
        handles.append(Line2D([], [], color=OBSTACLE_COLOR, lw=2.5, label="walls (an obstacle; floor and ceiling too)"))
        margin = 0.3
        ax.set_xlim(-margin, sx + margin)
        ax.set_ylim(-margin, sy + margin)
    else:
        ax.set_xlim(0, sx)
        ax.set_ylim(0, sy)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    return (0, 1), handles


def rocket_plan(ax, layout) -> tuple[tuple[int, int], list]:
    """The rocket's (y, z) plane: the ground and the landing pad."""
    from matplotlib.patches import Patch

    draw_rocket_ground(ax, layout, -10.0)
    ax.set_xlim(-150, 150)
    ax.set_ylim(-10, 150)
    ax.set_xlabel("y [m]")
    ax.set_ylabel("z [m]")
    return (0, 1), [Patch(color=GROUND_COLOR, label="ground"), Patch(color=GOAL_COLOR, label="landing pad (target)")]


def values_on(vf, points: np.ndarray, t: float) -> np.ndarray:
    """V at a batch of states (one compiled call per value function type and batch shape)."""
    global _VALUE
    import equinox as eqx

    if _VALUE is None:
        _VALUE = eqx.filter_jit(lambda f, x, s: f.value(x, s))
    return np.asarray(_VALUE(vf, np.asarray(points, np.float32), np.float32(t)))


class Scene:
    """A figure with a cached static background and blitted dynamic artists."""

    def __init__(self, figsize: tuple[float, float], dpi: int = 100):
        _require_matplotlib()
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.fig = Figure(figsize=figsize, dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self._dynamic: list = []
        self._background = None

    def axes(self, rect, xlim, ylim, xlabel: str, ylabel: str, title: str | None = None):
        ax = self.fig.add_axes(rect)
        ax.set_xlim(*xlim)
        ax.set_ylim(*ylim)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        if title:
            ax.set_title(title, fontsize=9)
        return ax

    def animated(self, artist):
        """Register a dynamic artist (drawn every frame, never into the cached background)."""
        artist.set_animated(True)
        self._dynamic.append(artist)
        return artist

    def path(self, ax, **kw):
        (line,) = ax.plot([], [], color=kw.pop("color", PATH_COLOR), lw=kw.pop("lw", 1.2), **kw)
        return self.animated(line)

    def text(self, ax, x=0.02, y=0.98):
        return self.animated(ax.text(x, y, "", transform=ax.transAxes, fontsize=8, va="top", ha="left",
                                     bbox=dict(facecolor="white", alpha=0.7, edgecolor="none", pad=1.5)))

    def brt_image(self, ax, extent):
        """An overlay for a BRT slice: call ``set_mask`` on the returned object with a (rows, cols)
        boolean array whose row 0 is the bottom edge of ``extent`` (x0, x1, y0, y1)."""
        image = ax.imshow(np.zeros((2, 2, 4)), extent=extent, origin="lower", interpolation="nearest", zorder=1)
        self.animated(image)
        image.set_visible(False)
        return _Overlay(image)

    def frame(self) -> np.ndarray:
        """The picture as an RGB uint8 array (height, width, 3)."""
        if self._background is None:
            self.canvas.draw()
            self._background = self.canvas.copy_from_bbox(self.fig.bbox)
        else:
            self.canvas.restore_region(self._background)
        for artist in self._dynamic:
            if artist.get_visible():
                artist.axes.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


class _Overlay:
    def __init__(self, image):
        self.image = image

    def set_mask(self, mask: np.ndarray | None):
        if mask is None:
            self.image.set_visible(False)
            return
        rgba = np.zeros((*mask.shape, 4), np.float32)
        rgba[mask] = BRT_COLOR
        self.image.set_data(rgba)
        self.image.set_visible(True)


class Window:
    """A pyplot window showing frames (``render_mode="human"``)."""

    def __init__(self, title: str):
        _require_matplotlib()
        self.title = title
        self.fig = None
        self.image = None

    def show(self, frame: np.ndarray, fps: float):
        import matplotlib.pyplot as plt

        if self.fig is None:
            h, w = frame.shape[:2]
            self.fig = plt.figure(self.title, figsize=(w / 100, h / 100), dpi=100)
            ax = self.fig.add_axes((0, 0, 1, 1))
            ax.axis("off")
            self.image = ax.imshow(frame)
            if plt.get_backend().lower() != "agg":
                plt.show(block=False)
        else:
            self.image.set_data(frame)
        self.fig.canvas.draw_idle()
        self.fig.canvas.flush_events()
        if plt.get_backend().lower() != "agg":
            plt.pause(1.0 / fps)

    def close(self):
        if self.fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self.fig)
            self.fig = None
