"""Safety and liveness filters: a projection set plus a projection operator over a value function.

The names (`FILTER_PARAMS`, `ALIASES`, `filter_key`) are plain tables: importing them loads no JAX, so
the harness's specs read them at no cost. The classes load on first use (PEP 562), and the QP
projection of `hjgym.filters.qp` (qpsolvers, scipy) only when it is asked for.
"""

from __future__ import annotations

import importlib

__all__ = [
    "ALIASES",
    "BRANCHES",
    "FILTERS",
    "FILTER_PARAMS",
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

_LAZY = {
    **{name: "hjgym.filters.filters" for name in (
        "BRANCHES", "ControlBarrierFunction", "Filter", "FilterInfo", "LeastRestrictive", "NoFilter",
        "ReachabilityController", "SmoothBlending", "SmoothLeastRestrictive")},
    **{name: "hjgym.filters.projection" for name in (
        "ProjectionResult", "project_ball", "project_box", "solve_projection")},
    **{name: "hjgym.filters.qp" for name in ("QPProjectionResult", "qp_project")},
}

#: filter names for `make_filter` (and SafetyFilterWrapper), with the parameters each takes
FILTER_PARAMS = {
    "none": (),
    "reach": ("step",),
    "least_restrictive": ("epsilon", "step", "level"),
    "smooth_least_restrictive": ("epsilon", "equality", "step", "level"),
    "smooth_blending": ("gamma", "epsilon", "step", "level"),
    "cbf": ("gain", "order"),
}
_CLASSES = {"none": "NoFilter", "reach": "ReachabilityController", "least_restrictive": "LeastRestrictive",
            "smooth_least_restrictive": "SmoothLeastRestrictive", "smooth_blending": "SmoothBlending",
            "cbf": "ControlBarrierFunction"}
#: other names of the filters (matched without case: "LR", "SB" and "pi*" as the paper writes them)
ALIASES = {"lr": "least_restrictive", "slr": "smooth_least_restrictive", "sb": "smooth_blending",
           "pi*": "reach", "pi_star": "reach", "default": "reach"}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name == "FILTERS":  # name -> (class, parameters): loads the filter classes
        module = importlib.import_module("hjgym.filters.filters")
        return {key: (getattr(module, _CLASSES[key]), params) for key, params in FILTER_PARAMS.items()}
    raise AttributeError(f"module 'hjgym.filters' has no attribute {name!r}")


def filter_key(name: str) -> str | None:
    """The `FILTER_PARAMS` key of a filter name or alias (any case), else None."""
    key = ALIASES.get(name.lower(), name.lower()) if isinstance(name, str) else None
    return key if key in FILTER_PARAMS else None


def make_filter(name: str, dynamics, value_function=None, *, mode: str = "safety", target=None, **params):
    """Build a filter by name: ``none``, ``reach`` (pi*), ``least_restrictive`` (``lr``),
    ``smooth_least_restrictive`` (``slr``), ``smooth_blending`` (``sb``) or ``cbf``.

    Parameters a filter does not take raise a ValueError (so a typo is not silently ignored);
    ``None`` values are dropped, so callers may pass every knob and let each filter pick its own.
    ``step`` (seconds) makes a value filter sampled-data: see `hjgym.filters.filters._ValueFilter`.
    ``mode`` is the value function's: ``"safety"``, ``"liveness"``, or ``"reach_avoid"`` (a value
    function of `hjgym.reach.solve(..., mode="reach_avoid", obstacle=o)`: the liveness filters, which
    then also keep out of the obstacle, given a margin ``epsilon < 0``).
    """
    key = filter_key(name)
    if key is None:
        raise ValueError(f"unknown filter {name!r}; expected one of {sorted(FILTER_PARAMS)} "
                         f"(aliases {sorted(ALIASES)})")
    from hjgym.filters import filters as classes

    cls, accepted = getattr(classes, _CLASSES[key]), FILTER_PARAMS[key]
    params = {k: v for k, v in params.items() if v is not None}
    unknown = sorted(set(params) - set(accepted))
    if unknown:
        raise ValueError(f"filter {key!r} takes parameters {list(accepted)}; got unexpected {unknown}")
    if key == "none":
        return classes.NoFilter(dynamics, value_function)
    if key == "cbf":
        if target is None:
            raise ValueError("the cbf filter needs the target function l(x) (target=...)")
        if mode != "safety":
            raise ValueError("the cbf baseline is a safety filter; mode must be 'safety'")
        return classes.ControlBarrierFunction(dynamics, target, **params)
    if value_function is None:
        raise ValueError(f"filter {key!r} needs a value function")
    return cls(dynamics, value_function, mode, **params)
