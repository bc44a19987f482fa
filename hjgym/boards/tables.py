"""Per-entry summaries of harness rows, as terminal and Markdown tables (pure numpy)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hjgym.harness.rows import Row

__all__ = ["COLUMNS", "TERMINAL_COLUMNS", "Summary", "markdown_table", "summarize", "text_table"]


@dataclass(frozen=True)
class Summary:
    """One entry over its episodes. Means are over episodes; ``min_distance_worst`` is the
    smallest min_k l(x_k) of any episode; the p95 timings are the mean of the episodes' p95."""

    label: str
    episodes: int
    successes: int
    min_distance_mean: float
    min_distance_worst: float
    total_cost: float
    control_energy: float
    jerk_energy: float
    nominal_ms_mean: float
    nominal_ms_p95: float
    filter_ms_mean: float
    filter_ms_p95: float
    intervention_fraction: float
    violations: float
    steps: float

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")


def summarize(label: str, rows: Sequence[Row]) -> Summary:
    if not rows:
        raise ValueError(f"no rows to summarise for {label!r}")
    m = [r.metrics for r in rows]

    def mean(values):
        return float(np.mean(values))

    return Summary(
        label=label,
        episodes=len(rows),
        successes=sum(x.success for x in m),
        min_distance_mean=mean([x.min_distance for x in m]),
        min_distance_worst=float(min(x.min_distance for x in m)),
        total_cost=mean([x.total_cost for x in m]),
        control_energy=mean([x.control_energy for x in m]),
        jerk_energy=mean([x.jerk_energy for x in m]),
        nominal_ms_mean=1e3 * mean([x.nominal_time.mean for x in m]),
        nominal_ms_p95=1e3 * mean([x.nominal_time.p95 for x in m]),
        filter_ms_mean=1e3 * mean([x.filter_time.mean for x in m]),
        filter_ms_p95=1e3 * mean([x.filter_time.p95 for x in m]),
        intervention_fraction=mean([x.intervention_fraction for x in m]),
        violations=mean([x.violations for x in m]),
        steps=mean([x.steps for x in m]),
    )


def _g(v: float, digits: int = 3) -> str:
    if not np.isfinite(v):
        return "n/a"
    if v != 0 and (abs(v) >= 1e4 or abs(v) < 1e-3):
        return f"{v:.2e}"
    return f"{v:.{digits}g}" if abs(v) >= 1 else f"{v:.{digits}f}".rstrip("0").rstrip(".") if v else "0"


#: (header, cell) of the comparison tables (the boards' Markdown tables: every column)
COLUMNS = (
    ("success", lambda s: f"{s.successes}/{s.episodes}"),
    ("min l: mean (worst)", lambda s: f"{s.min_distance_mean:+.3f} ({s.min_distance_worst:+.3f})"),
    ("total cost", lambda s: _g(s.total_cost, 4)),
    ("control energy", lambda s: _g(s.control_energy)),
    ("jerk energy", lambda s: _g(s.jerk_energy)),
    ("nominal ms/step (mean/p95)", lambda s: f"{s.nominal_ms_mean:.3f}/{s.nominal_ms_p95:.3f}"),
    ("filter ms/step (mean/p95)", lambda s: f"{s.filter_ms_mean:.3f}/{s.filter_ms_p95:.3f}"),
    ("intervened", lambda s: f"{100 * s.intervention_fraction:.0f}%"),
    ("violations/ep", lambda s: _g(s.violations)),
)

#: (header, cell, definition) of the terminal table: fewer, shorter columns (under 100 characters
#: with the demo's labels), each defined in a legend under the table
TERMINAL_COLUMNS = (
    ("success", lambda s: f"{s.successes}/{s.episodes}",
     "episodes that reached the goal (liveness: the target) with no step in collision"),
    ("min l", lambda s: f"{s.min_distance_worst:+.3f}",
     "smallest signed distance to the obstacles over every episode and step [m]; < 0: inside one"),
    ("viol/ep", lambda s: _g(s.violations), "steps in collision per episode (mean)"),
    ("interv", lambda s: f"{100 * s.intervention_fraction:.0f}%", "steps where the filter changed the nominal action"),
    ("cost", lambda s: _g(s.total_cost, 4), "total cost: minus the environment's return (mean)"),
    ("energy", lambda s: _g(s.control_energy), "control energy, sum of |u|^2 dt (mean)"),
    ("jerk", lambda s: _g(s.jerk_energy), "jerk energy, sum of |du/dt|^2 dt (mean)"),
    ("filter ms", lambda s: f"{s.filter_ms_mean:.3f}", "filter time per step [ms] (mean)"),
)


def _cells(summaries: Sequence[Summary], first: str, columns=COLUMNS) -> tuple[list[str], list[list[str]]]:
    header = [first] + [c[0] for c in columns]
    body = [[s.label] + [c[1](s) for c in columns] for s in summaries]
    return header, body


def text_table(summaries: Sequence[Summary], first: str = "filter", legend: bool = True) -> str:
    """A fixed-width table for the terminal (`TERMINAL_COLUMNS`), with a legend defining its columns."""
    header, body = _cells(summaries, first, TERMINAL_COLUMNS)
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    fmt = "  ".join(f"{{:<{w}}}" if i == 0 else f"{{:>{w}}}" for i, w in enumerate(widths))
    lines = [fmt.format(*header), "  ".join("-" * w for w in widths)]
    lines += [fmt.format(*r) for r in body]
    if legend:
        width = max(len(c[0]) for c in TERMINAL_COLUMNS)
        lines += [""] + [f"  {name:<{width}}  {text}" for name, _, text in TERMINAL_COLUMNS]
    return "\n".join(lines)


def markdown_table(summaries: Sequence[Summary], first: str = "entry", blocked: Sequence[tuple[str, str]] = ()) -> str:
    """A GitHub Markdown table; ``blocked`` rows (label, reason) are listed with their reason."""
    header, body = _cells(summaries, first)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    for label, reason in blocked:
        lines.append(f"| {label} | blocked: {reason.replace('|', '/')} |" + " |" * (len(header) - 2))
    return "\n".join(lines)
