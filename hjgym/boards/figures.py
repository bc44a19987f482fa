"""Figures like the paper's: trajectories, control profiles, the metric comparison, the gamma sweep
and the time-step study. matplotlib (the ``plot`` extra) loads when a figure is drawn."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from hjgym.boards.tables import Summary
from hjgym.metrics.episode import Trace

__all__ = ["grid_slice", "plot_controls", "plot_gamma_sweep", "plot_metrics", "plot_timestep", "plot_trajectories",
           "plot_value_slice", "save_figure", "value_slice"]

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


def save_figure(fig, path) -> Path:
    """Write ``fig`` as a PNG, atomically (a reader never sees half a picture), and close it."""
    import io

    import matplotlib.pyplot as plt

    from hjgym._files import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=110, format=path.suffix.lstrip(".") or "png")
    atomic_write_bytes(path, buffer.getvalue())

    plt.close(fig)
    return path


CONTOUR_COLOR = "#7b3294"


def _core(env_id: str):
    from hjgym.envs import env_core_class
    from hjgym.envs.base import Core

    return env_core_class(env_id) or Core


def _legend(env_handles: list, *, contour: str = "") -> list:
    """Legend handles: what the environment's plan view drew (`Core.draw_plan`), then the paths'
    colours and the V = 0 contour."""
    from matplotlib.lines import Line2D

    handles = list(env_handles)
    handles += [Line2D([], [], color=NOMINAL_COLOR, lw=1.6, label="nominal action applied"),
                Line2D([], [], color=FILTERED_COLOR, lw=1.6, label="filter intervened"),
                Line2D([], [], ls="", marker="o", ms=3, color="black", label="start")]
    if contour:
        handles.append(Line2D([], [], color=CONTOUR_COLOR, lw=0.9, label=contour))
    return handles


def grid_slice(values, grid, fixed: Mapping[int, float], dims=(0, 1)):
    """(x, y, V) of an array on ``grid`` in the plane of ``dims``, through the nodes nearest to the
    ``fixed`` coordinates of the other dimensions (0 where not given); V has shape (len(y), len(x)),
    as contour plots take it."""
    index = []
    for i in range(grid.ndim):
        if i in dims:
            index.append(slice(None))
        else:
            c = grid.coordinate_vector(i)
            index.append(int(np.argmin(np.abs(c - fixed.get(i, 0.0)))))
    v = np.asarray(values)[tuple(index)]  # ordered (dims[0], dims[1]) when dims[0] < dims[1]
    v = v.T if dims[0] < dims[1] else v
    return grid.coordinate_vector(dims[0]), grid.coordinate_vector(dims[1]), v


def value_slice(value_function, fixed: Mapping[int, float], dims=(0, 1)):
    """`grid_slice` of a grid value function's values (at its first output time)."""
    return grid_slice(value_function.values[0], value_function.grid, fixed, dims)


def _value_contour(ax, value_function, fixed, dims=(0, 1)) -> None:
    x, y, v = value_slice(value_function, fixed, dims)
    if float(v.min()) < 0 < float(v.max()):
        ax.contour(x, y, v, levels=[0.0], colors=CONTOUR_COLOR, linewidths=0.9, zorder=2)


def _slice_text(dynamics, fixed: Mapping[int, float]) -> str:
    return ", ".join(f"{dynamics.state_names[i]} = {val:g}" + (f" {dynamics.state_units[i]}"
                                                                if i < len(dynamics.state_units) else "")
                     for i, val in fixed.items())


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


def plot_trajectories(traces: Mapping[str, Trace], env_id: str, path, title: str = "", value_function=None,
                      fixed: Mapping[int, float] | None = None, dynamics=None) -> Path:
    """One panel per entry: the arena and the path of its first episode (blue: nominal, red:
    the filter intervened), like the paper's Turtlebot figure, with a legend. With a grid
    ``value_function``, its V = 0 contour on the slice ``fixed`` (e.g. ``{2: 0.0}``: heading +y)
    is drawn in every panel (``dynamics`` names the slice in the legend)."""
    plt = _plt()
    n = max(len(traces), 1)
    core = _core(env_id)
    tall = core.plan_tall
    fig, axes = plt.subplots(1, n, figsize=(1.9 * n + 0.6, 6.0) if tall else (3.2 * n, 4.2), squeeze=False,
                             sharey=True)
    contour = ""
    if value_function is not None and fixed is not None:
        where = _slice_text(dynamics, fixed) if dynamics is not None else ", ".join(f"x{i} = {v:g}"
                                                                                   for i, v in fixed.items())
        contour = f"V = 0 on the slice {where} (the unsafe set's edge there)"
    env_handles = []
    for ax, (label, tr) in zip(axes[0], traces.items(), strict=False):
        (i, j), env_handles = core.draw_plan(ax)
        if contour:
            _value_contour(ax, value_function, fixed, (i, j))
        _segments(ax, tr.state[:, [i, j]], tr.intervened)
        ax.plot(*tr.state[0, [i, j]], "o", color="black", ms=3, zorder=4)
        ax.set_aspect("equal")
        ax.set_title(_wrap(label, 16 if tall else 30), fontsize=8)
        if ax is not axes[0][0]:
            ax.set_ylabel("")
    handles = _legend(env_handles, contour=contour)
    ncol = min(len(handles), 4 if n > 3 else 2 if n > 1 else 1)  # one panel: one column fits its width
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False)
    fig.suptitle(_wrap(title or "trajectories (blue: nominal applied, red: filter intervened)",
                       max(50, (20 if tall else 35) * n)), fontsize=10)
    rows = -(-len(handles) // ncol)
    height = fig.get_figheight()
    fig.tight_layout(rect=(0, (0.22 * rows + 0.3) / height, 1, 1 - 0.3 / height))  # the legend below the panels
    return save_figure(fig, path)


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
    handles, names = axes[0][0].get_legend_handles_labels()
    fig.suptitle(_wrap(title or "control profiles", 80 * m), fontsize=10)
    # the legend above the panels, where it covers no curve
    fig.legend(handles, ["nominal action", "applied action", "filter intervened"], loc="upper center", ncol=3,
               fontsize=7, frameon=False, bbox_to_anchor=(0.5, 1 - 0.45 / fig.get_figheight()))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.55 / fig.get_figheight()))
    return save_figure(fig, path)


#: (panel title, value of a Summary, number format) of the comparison figure: the headline results first
_METRICS = (
    ("success rate", lambda s: s.success_rate, "{:.0%}"),
    ("violating steps per episode", lambda s: s.violations, "{:.3g}"),
    ("smallest signed distance [m] (worst episode)", lambda s: s.min_distance_worst, "{:+.3f}"),
    ("filter intervened [% of steps]", lambda s: 100 * s.intervention_fraction, "{:.0f}"),
    ("total cost (mean)", lambda s: s.total_cost, "{:.3g}"),
    ("control energy (mean)", lambda s: s.control_energy, "{:.3g}"),
    ("jerk energy (mean, log scale)", lambda s: s.jerk_energy, "{:.3g}"),
    ("filter time per step [ms] (mean)", lambda s: s.filter_ms_mean, "{:.3f}"),
)


def plot_metrics(summaries: Sequence[Summary], path, title: str = "") -> Path:
    """The paper's comparison figure, headline results first: one bar chart per metric, one bar per
    entry, each bar labelled with its value (negative distances in red: inside an obstacle)."""
    plt = _plt()
    cols = 4
    rows = -(-len(_METRICS) // cols)
    n = len(summaries)
    fig, axes = plt.subplots(rows, cols, figsize=(max(3.2, 0.42 * n + 1.2) * cols, 3.3 * rows), squeeze=False)
    labels = [s.label for s in summaries]
    colors = plt.get_cmap("tab10")(np.arange(n) % 10)
    for ax, (name, value, fmt) in zip(axes.flat, _METRICS, strict=False):
        values = np.array([value(s) for s in summaries], float)
        log = name.startswith("jerk") and bool(np.all(values > 0))
        bars = ax.bar(range(n), values, color=colors)
        for bar, v in zip(bars, values, strict=True):
            if not np.isfinite(v):
                continue
            bad = name.startswith("smallest") and v < 0
            ax.annotate(fmt.format(v), (bar.get_x() + bar.get_width() / 2, v), xytext=(0, 2 if v >= 0 else -2),
                        textcoords="offset points", ha="center", va="bottom" if v >= 0 else "top", fontsize=6,
                        color=FILTERED_COLOR if bad else "black", fontweight="bold" if bad else "normal")
        ax.set_xticks(range(n), labels, rotation=60, ha="right", fontsize=7)
        ax.set_title(name, fontsize=8)
        if log:
            ax.set_yscale("log")
        else:
            ax.axhline(0, color="black", lw=0.6)
            lo, hi = min(0.0, float(np.nanmin(values))), max(0.0, float(np.nanmax(values)))
            pad = 0.15 * (hi - lo or 1.0)
            ax.set_ylim(lo - (pad if lo < 0 else 0), hi + pad)
        ax.tick_params(axis="y", labelsize=7)
    for ax in axes.flat[len(_METRICS):]:
        ax.set_visible(False)
    fig.suptitle(_wrap(title or "comparison", 150), fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_value_slice(value_function, target, dynamics, path, fixed: Mapping[int, float], dims=(0, 1),
                     title: str = "") -> Path:
    """A slice of a grid value function: the set {V <= 0} filled, its edge, and the target set
    {l <= 0} (the obstacles of a safety problem, the target of a liveness one), with units and a
    legend."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    from hjgym.reach.grid.solver import evaluate_target

    plt = _plt()
    grid = value_function.grid
    x, y, v = value_slice(value_function, fixed, dims)
    l_slice = grid_slice(evaluate_target(target, grid), grid, fixed, dims)[2]
    span = (y[-1] - y[0]) / (x[-1] - x[0])
    fig, ax = plt.subplots(figsize=(5.2, min(8.0, max(3.0, 3.2 * span)) + 1.4))
    ax.contourf(x, y, v, levels=[float(v.min()) - 1.0, 0.0], colors=["#7fb3d5"])
    ax.contour(x, y, v, levels=[0.0], colors="#1f4e79", linewidths=1.2)
    ax.contourf(x, y, l_slice, levels=[float(l_slice.min()) - 1.0, 0.0], colors=["#808080"])
    ax.set_xlabel(dynamics.axis_label(dims[0]))
    ax.set_ylabel(dynamics.axis_label(dims[1]))
    ax.set_aspect("equal")
    ax.legend(handles=[Patch(color="#7fb3d5", label="V <= 0 (safety: the unsafe BRT; liveness: can reach)"),
                       Line2D([], [], color="#1f4e79", lw=1.2, label="V = 0"),
                       Patch(color="#808080", label="l <= 0 (safety: obstacles; liveness: target)")],
              loc="upper center", bbox_to_anchor=(0.5, -0.09), fontsize=7, frameon=False)
    notes = "; ".join(f"{dynamics.state_names[i]}: {dynamics.state_notes[i]}" for i in fixed
                      if i in getattr(dynamics, "state_notes", {}))
    ax.set_title(_wrap(f"{title + ': ' if title else ''}slice at {_slice_text(dynamics, fixed)}"
                       + (f" ({notes})" if notes else ""), 60), fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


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
    return save_figure(fig, path)


def plot_timestep(traces: Mapping[str, Trace], env_id: str, path, title: str = "") -> Path:
    """The trajectories of one filter under different control steps delta (and margins), on one
    plot, like the paper's time-step figure."""
    plt = _plt()
    core = _core(env_id)
    tall = core.plan_tall
    fig, ax = plt.subplots(figsize=(3.4, 6.0) if tall else (5.0, 4.0))
    (i, j), _ = core.draw_plan(ax)
    cmap = plt.get_cmap("tab10")
    for k, (label, tr) in enumerate(traces.items()):
        ax.plot(tr.state[:, i], tr.state[:, j], color=cmap(k), lw=1.4, label=label, zorder=3)
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(_wrap(title or "effect of the time step", 40 if tall else 60), fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)
