"""Safety and liveness filters: a projection set plus a projection operator over a value function."""

from __future__ import annotations

from hjgym.filters.filters import (
    BRANCHES,
    ControlBarrierFunction,
    Filter,
    FilterInfo,
    LeastRestrictive,
    NoFilter,
    ReachabilityController,
    SmoothBlending,
    SmoothLeastRestrictive,
)
from hjgym.filters.projection import ProjectionResult, project_ball, project_box, solve_projection
from hjgym.filters.qp import QPProjectionResult, qp_project

__all__ = [
    "BRANCHES",
    "FILTERS",
    "ControlBarrierFunction",
    "Filter",
    "FilterInfo",
    "LeastRestrictive",
    "NoFilter",
    "ProjectionResult",
    "QPProjectionResult",
    "ReachabilityController",
    "SmoothBlending",
    "SmoothLeastRestrictive",
    "filter_key",
    "make_filter",
    "project_ball",
    "project_box",
    "qp_project",
    "solve_projection",
]

#: filter names for `make_filter` (and SafetyFilterWrapper), with the parameters each takes
FILTERS = {
    "none": (NoFilter, ()),
    "reach": (ReachabilityController, ("step",)),
    "least_restrictive": (LeastRestrictive, ("epsilon", "step", "level")),
    "smooth_least_restrictive": (SmoothLeastRestrictive, ("epsilon", "equality", "step", "level")),
    "smooth_blending": (SmoothBlending, ("gamma", "epsilon", "step", "level")),
    "cbf": (ControlBarrierFunction, ("gain", "order")),
}
#: other names of the filters (matched without case: "LR", "SB" and "pi*" as the paper writes them)
ALIASES = {"lr": "least_restrictive", "slr": "smooth_least_restrictive", "sb": "smooth_blending",
           "pi*": "reach", "pi_star": "reach", "default": "reach"}


def filter_key(name: str) -> str | None:
    """The `FILTERS` key of a filter name or alias (any case), else None."""
    key = ALIASES.get(name.lower(), name.lower()) if isinstance(name, str) else None
    return key if key in FILTERS else None


def make_filter(name: str, dynamics, value_function=None, *, mode: str = "safety", target=None, **params) -> Filter:
    """Build a filter by name: ``none``, ``reach`` (pi*), ``least_restrictive`` (``lr``),
    ``smooth_least_restrictive`` (``slr``), ``smooth_blending`` (``sb``) or ``cbf``.

    Parameters a filter does not take raise a ValueError (so a typo is not silently ignored);
    ``None`` values are dropped, so callers may pass every knob and let each filter pick its own.
    ``step`` (seconds) makes a value filter sampled-data: see `hjgym.filters.filters._ValueFilter`.
    """
    key = filter_key(name)
    if key is None:
        raise ValueError(f"unknown filter {name!r}; expected one of {sorted(FILTERS)} (aliases {sorted(ALIASES)})")
    cls, accepted = FILTERS[key]
    params = {k: v for k, v in params.items() if v is not None}
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(f"filter {key!r} takes parameters {list(accepted)}; got unexpected {unknown}")
    if key == "none":
        return NoFilter(dynamics, value_function)
    if key == "cbf":
        if target is None:
            raise ValueError("the cbf filter needs the target function l(x) (target=...)")
        if mode != "safety":
            raise ValueError("the cbf baseline is a safety filter; mode must be 'safety'")
        return ControlBarrierFunction(dynamics, target, **params)
    if value_function is None:
        raise ValueError(f"filter {key!r} needs a value function")
    return cls(dynamics, value_function, mode, **params)
