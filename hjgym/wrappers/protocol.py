"""What a filter wrapper needs from an environment, and how it finds it.

An environment is *filterable* when its unwrapped object gives:

* ``dynamics`` -- the `ControlAffineDynamics` its integrator uses;
* ``state`` -- the true state, an array of shape (n,) (not the observation, which may be noisy);
* ``model_state`` (optional) -- the state in the coordinates of ``dynamics``, where the true state
  is not (``hjgym/DubinsClutterPhysics-v0``: its heading ahead by the turn still in the actuator);
  the wrapper reads it in place of ``state`` when the environment has it;
* ``time`` -- the time t since the episode started (seconds; liveness value functions use it);
* ``value_function()`` -- its value function (a `ValueFunction`);
* ``reach_mode`` -- ``"safety"``, ``"liveness"`` or ``"reach_avoid"`` (`hjgym._modes.MODES`);
* ``target_function`` -- l(x), for the CBF baseline and the safe level (optional);
* ``obstacle_function`` -- a reach-avoid problem's obstacle o(x) or o(x, t), for its level (optional).

hjgym's environments implement this. Because the wrapper reads it from ``env.unwrapped``, it
works through any stack of other wrappers. A user's own environment can be filtered without
implementing it by passing ``dynamics``, ``value_function`` and a ``state_fn`` (and ``time_fn``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["FilterableEnv", "FilterSource", "resolve_source"]


@runtime_checkable
class FilterableEnv(Protocol):
    dynamics: Any
    reach_mode: str

    @property
    def state(self) -> np.ndarray: ...

    @property
    def time(self) -> float: ...

    def value_function(self) -> Any: ...


@dataclass
class FilterSource:
    """Where the wrapper gets the dynamics, value function, state and time of an environment."""

    dynamics: Any
    value_function: Any
    mode: str
    state_fn: Callable[[Any], np.ndarray]
    time_fn: Callable[[Any], float]
    target: Any = None
    obstacle: Any = None


def _unwrapped_attr(env, name):
    return getattr(env.unwrapped, name)


def resolve_source(env, *, dynamics=None, value_function=None, mode=None, state_fn=None, time_fn=None,
                   target=None, obstacle=None, need_value_function: bool = True) -> FilterSource:
    """Fill what the caller did not give from the environment's protocol, or explain what is missing."""
    base = env.unwrapped
    missing = []
    if dynamics is None:
        dynamics = getattr(base, "dynamics", None)
        if dynamics is None:
            missing.append("dynamics")
    if state_fn is None:
        name = "model_state" if hasattr(base, "model_state") else "state"
        if hasattr(type(base), name) or hasattr(base, name):
            def state_fn(e):
                return np.asarray(_unwrapped_attr(e, name), dtype=np.float32)
        else:
            missing.append("state_fn")
    if time_fn is None:
        if hasattr(base, "time"):
            def time_fn(e):
                return float(_unwrapped_attr(e, "time"))
        else:
            def time_fn(e):
                return 0.0
    if mode is None:
        mode = getattr(base, "reach_mode", None) or "safety"
    if target is None:
        target = getattr(base, "target_function", None)
    if obstacle is None:
        obstacle = getattr(base, "obstacle_function", None)
    if value_function is None and need_value_function:
        provider = getattr(base, "value_function", None)
        if callable(provider):
            value_function = provider()
        elif provider is not None:
            value_function = provider
        else:
            missing.append("value_function")
    if missing:
        raise ValueError(
            f"{type(base).__name__} does not provide {missing} for the safety filter; implement the "
            f"hjgym.wrappers.FilterableEnv protocol or pass them (dynamics=..., value_function=..., "
            f"state_fn=lambda env: ...)")
    return FilterSource(dynamics, value_function, mode, state_fn, time_fn, target, obstacle)
