"""Figures like the paper's: trajectories, control profiles, the metric comparison, the gamma sweep
and the time-step study. matplotlib (the ``plot`` extra) loads when a figure is drawn."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hjgym.metrics.episode import Trace
from hjgym.metrics.tables import Summary

__all__ = ["plot_controls", "plot_gamma_sweep", "plot_metrics", "plot_timestep", "plot_trajectories"]

NOMINAL_COLOR, FILTERED_COLOR = "#1f77b4", "#d62728"


def _plt():
    from hjgym._extras import require

    require("plot", "figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width)) if text else text


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _scene(ax, env_id: str) -> tuple[int, int]:
    """Draw the environment's obstacles and goal; return the state indices of the plot's axes."""
    from matplotlib.patches import Circle, Rectangle

    if "Dubins" in env_id:
        from hjgym.problems import DUBINS_LAYOUT as lay

        ax.add_patch(Rectangle((0, 0), lay.width, lay.length, fill=False, lw=1.5, ec="black"))
        for cx, cy, r in lay.circles:
            ax.add_patch(Circle((cx, cy), r, color="0.45", zorder=1))
            ax.add_patch(Circle((cx, cy), r + lay.robot_radius, fill=False, ls="--", ec="0.5", lw=0.7, zorder=1))
        for x0, y0, x1, y1 in lay.boxes:
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.45", zorder=1))
            ax.add_patch(Rectangle((x0 - lay.robot_radius, y0 - lay.robot_radius), x1 - x0 + 2 * lay.robot_radius,
                                   y1 - y0 + 2 * lay.robot_radius, fill=False, ls="--", ec="0.5", lw=0.7, zorder=1))
        ax.add_patch(Circle(lay.goal, lay.goal_radius, color="#f4a6c6", zorder=1))
        ax.set_xlim(0, lay.width)
        ax.set_ylim(0, lay.length)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        return 0, 1
    if "Blimp" in env_id:
        from hjgym.problems import BLIMP_LAYOUT as lay

        for cx, cy, _, r in lay.spheres:
            ax.add_patch(Circle((cx, cy), r, color="0.6", alpha=0.7, zorder=1))
        gx, gy, _ = lay.goal
        ax.add_patch(Circle((gx, gy), lay.goal_radius, color="#f4a6c6", zorder=1))
        ax.set_xlim(0, lay.size[0])
        ax.set_ylim(0, lay.size[1])
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        return 0, 1
    if "Rocket" in env_id:
        from hjgym.envs.rocket import PAD

        ax.axhspan(-10, 0, color="0.85", zorder=0)
        ax.add_patch(Rectangle((-PAD[0], 0), 2 * PAD[0], PAD[1], color="#f4a6c6", zorder=1))
        ax.set_xlim(-150, 150)
        ax.set_ylim(-10, 150)
        ax.set_xlabel("y [m]")
        ax.set_ylabel("z [m]")
        return 0, 1
    ax.set_xlabel("x0")
    ax.set_ylabel("x1")
    return 0, 1


def _segments(ax, xy: np.ndarray, flags: np.ndarray, lw: float = 1.6):
    """The path, blue where the nominal action was applied and red where the filter intervened
    (flag k colours the segment from x_k to x_{k+1})."""
    from matplotlib.collections import LineCollection

    if len(xy) < 2:
        return
    ax.plot(xy[:, 0], xy[:, 1], color=NOMINAL_COLOR, lw=lw, solid_capstyle="round", zorder=3)
    segs = np.stack([xy[:-1], xy[1:]], axis=1)[np.asarray(flags, bool)]
    if len(segs):
        ax.add_collection(LineCollection(segs, colors=FILTERED_COLOR, linewidths=lw, capstyle="round", zorder=4))


def plot_trajectories(traces: Mapping[str, Trace], env_id: str, path, title: str = "") -> Path:
    """One panel per entry: the arena and the path of its first episode (blue: nominal, red:
    the filter intervened), like the paper's Turtlebot figure."""
    plt = _plt()
    n = max(len(traces), 1)
    tall = "Dubins" in env_id
    fig, axes = plt.subplots(1, n, figsize=(1.9 * n + 0.6, 5.2) if tall else (3.2 * n, 3.4), squeeze=False,
                             sharey=True)
    for ax, (label, tr) in zip(axes[0], traces.items(), strict=False):
        i, j = _scene(ax, env_id)
        _segments(ax, tr.state[:, [i, j]], tr.intervened)
        ax.plot(*tr.state[0, [i, j]], "o", color="black", ms=3, zorder=4)
        ax.set_aspect("equal")
        ax.set_title(_wrap(label, 16 if tall else 30), fontsize=8)
        if ax is not axes[0][0]:
            ax.set_ylabel("")
    fig.suptitle(_wrap(title or "trajectories (blue: nominal applied, red: filter intervened)",
                       max(50, (20 if tall else 35) * n)), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_controls(traces: Mapping[str, Trace], path, control_names: Sequence[str] | None = None,
                  title: str = "") -> Path:
    """Control profiles: one row per entry, one column per control; the applied action, the
    nominal one (grey) and black dots where the filter intervened."""
    plt = _plt()
    n = max(len(traces), 1)
    m = next(iter(traces.values())).action.shape[1] if traces else 1
    fig, axes = plt.subplots(n, m, figsize=(5.5 * m, 1.25 * n + 0.8), squeeze=False, sharex=True)
    for row, (label, tr) in enumerate(traces.items()):
        t = tr.time[:-1]
        for c in range(m):
            ax = axes[row][c]
            ax.plot(t, tr.nominal_action[:, c], color="0.7", lw=0.8, label="nominal")
            ax.plot(t, tr.action[:, c], color=NOMINAL_COLOR, lw=1.1, label="applied")
            k = tr.intervened
            ax.plot(t[k], tr.action[k, c], ".", color="black", ms=2.5, label="intervened")
            name = control_names[c] if control_names else f"u{c + 1}"
            ax.set_ylabel(f"{_wrap(label, 18)}\n{name}", fontsize=7)
    for c in range(m):
        axes[-1][c].set_xlabel("t [s]")
    axes[0][0].legend(loc="upper right", fontsize=7, ncol=3)
    fig.suptitle(_wrap(title or "control profiles", 80 * m), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


_METRICS = (("min l (mean)", "min_distance_mean"), ("total cost", "total_cost"),
            ("filter ms/step", "filter_ms_mean"), ("control energy", "control_energy"),
            ("jerk energy", "jerk_energy"))


def plot_metrics(summaries: Sequence[Summary], path, title: str = "") -> Path:
    """The paper's comparison figure: one bar chart per metric, one bar per entry."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(_METRICS), figsize=(3.0 * len(_METRICS), 3.2))
    labels = [s.label for s in summaries]
    colors = plt.get_cmap("tab10")(np.arange(len(summaries)) % 10)
    for ax, (name, attr) in zip(axes, _METRICS, strict=True):
        ax.bar(range(len(summaries)), [getattr(s, attr) for s in summaries], color=colors)
        ax.set_xticks(range(len(summaries)), labels, rotation=60, ha="right", fontsize=7)
        ax.set_title(name, fontsize=9)
        if attr in ("jerk_energy",) and all(getattr(s, attr) > 0 for s in summaries):
            ax.set_yscale("log")
        ax.axhline(0, color="black", lw=0.6)
    fig.suptitle(_wrap(title or "comparison", 150), fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_gamma_sweep(points: Sequence[tuple[float, float]], path, references: Mapping[str, float] | None = None,
                     title: str = "") -> Path:
    """Total cost normalised by pi*'s against gamma (log scale), with other filters' normalised
    costs as horizontal references."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.0, 3.4))
    g, c = zip(*sorted(points), strict=True) if points else ((), ())
    ax.plot(g, c, "o-", color="#17becf", label="smooth blending")
    for i, (name, value) in enumerate((references or {}).items()):
        ax.axhline(value, ls="--", lw=0.9, color=plt.get_cmap("tab10")(i + 1), label=name)
    ax.set_xscale("log")
    ax.set_xlabel("gamma")
    ax.set_ylabel("total cost / total cost of pi*")
    ax.legend(fontsize=8)
    ax.set_title(_wrap(title or "effect of gamma", 60), fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def plot_timestep(traces: Mapping[str, Trace], env_id: str, path, title: str = "") -> Path:
    """The trajectories of one filter under different control steps delta (and margins), on one
    plot, like the paper's time-step figure."""
    plt = _plt()
    tall = "Dubins" in env_id
    fig, ax = plt.subplots(figsize=(3.4, 6.0) if tall else (5.0, 4.0))
    i, j = _scene(ax, env_id)
    cmap = plt.get_cmap("tab10")
    for k, (label, tr) in enumerate(traces.items()):
        ax.plot(tr.state[:, i], tr.state[:, j], color=cmap(k), lw=1.4, label=label, zorder=3)
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(_wrap(title or "effect of the time step", 40 if tall else 60), fontsize=9)
    fig.tight_layout()
    return _save(fig, path)
