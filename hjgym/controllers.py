"""The controller protocol: anything with ``__call__(obs) -> action`` is a nominal controller.

This module is the one place the protocol and its adapters live: the episode runner
(`hjgym.metrics.episode`), the harness's nominal specs (`hjgym.harness.specs`) and the baselines
(`hjgym.baselines`, which re-exports it) all use it. It sits at the bottom of the layers (it needs
only numpy).

A controller maps one observation (for hjgym's environments, the state in physical units) to an
action inside the environment's action space. It may also have ``reset(seed=None)``, called at
the start of every episode: a controller with memory (a warm-started MPC plan, a random stream)
clears it there, and a given seed makes the episode reproducible. `as_controller` turns what a
user has -- a function, a stable-baselines3 model (anything with ``predict``) -- into one, and
`reset_controller` calls ``reset`` only where there is one.

Nothing here imports torch, stable-baselines3 or gymnasium: `SB3Controller` only calls
``model.predict``, and the action-space controllers read only ``low`` and ``high``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Controller", "FunctionController", "RandomController", "SB3Controller", "ZeroController",
           "as_controller", "reset_controller"]


@runtime_checkable
class Controller(Protocol):
    """A nominal controller: ``controller(obs) -> action`` (``reset(seed)`` is optional)."""

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...


def reset_controller(controller, seed: int | None = None) -> None:
    """Call ``controller.reset(seed=seed)`` if it has a ``reset`` (plain functions have none)."""
    reset = getattr(controller, "reset", None)
    if callable(reset):
        reset(seed=seed)


class FunctionController:
    """A plain function ``f(obs) -> action`` as a controller, the action as a float32 array."""

    def __init__(self, fn: Callable[[np.ndarray], Any], name: str | None = None):
        if not callable(fn):
            raise TypeError(f"FunctionController needs a callable; got {fn!r}")
        self.fn = fn
        self.name = name or getattr(fn, "__name__", "function")

    def __call__(self, obs):
        return np.asarray(self.fn(obs), dtype=np.float32)

    def reset(self, seed: int | None = None) -> None:
        reset_controller(self.fn, seed)

    def __repr__(self) -> str:
        return f"FunctionController({self.name})"


class SB3Controller:
    """A stable-baselines3 model (anything with ``predict(obs, deterministic=...)``) as a controller.

    Args:
        model: the model; only its ``predict`` is used, so this module loads neither torch nor SB3.
        deterministic: pass ``deterministic=True`` to ``predict`` (the policy's mean action).
        obs_transform: applied to the observation first -- the map the agent was trained on (for
            agents trained by `hjgym.baselines.train`, the affine map of the observation box onto
            [-1, 1]; `load_agent` sets it from the saved config).
        action_space: when given, one action is reshaped to its shape (SB3 already clips Box actions);
            a batch of observations (a vector environment) gives a batch of actions.

    A recurrent policy's hidden state is kept between calls and cleared by ``reset``.
    """

    def __init__(self, model, *, deterministic: bool = True, obs_transform: Callable | None = None,
                 action_space=None):
        if not callable(getattr(model, "predict", None)):
            raise TypeError(f"SB3Controller needs an object with predict(obs); got {type(model).__name__}")
        self.model = model
        self.deterministic = bool(deterministic)
        self.obs_transform = obs_transform
        self.action_space = action_space
        self._state = None
        self._episode_start = np.ones((1,), bool)

    def __call__(self, obs):
        x = np.asarray(obs, dtype=np.float32)
        if self.obs_transform is not None:
            x = np.asarray(self.obs_transform(x), dtype=np.float32)
        action, self._state = self.model.predict(x, state=self._state, episode_start=self._episode_start,
                                                 deterministic=self.deterministic)
        self._episode_start = np.zeros((1,), bool)
        action = np.asarray(action, dtype=np.float32)
        if self.action_space is not None and action.size == int(np.prod(self.action_space.shape)):
            action = action.reshape(self.action_space.shape)  # one observation in, one action out
        return action

    def reset(self, seed: int | None = None) -> None:
        self._state = None
        self._episode_start = np.ones((1,), bool)
        if seed is not None and hasattr(self.model, "set_random_seed"):
            self.model.set_random_seed(seed)

    def __repr__(self) -> str:
        return f"SB3Controller({type(self.model).__name__}, deterministic={self.deterministic})"


class ZeroController:
    """The zero action (the centre of a Box action space): free drift, a reference point."""

    def __init__(self, action_space):
        self.action = ((np.asarray(action_space.low, np.float32) + np.asarray(action_space.high, np.float32)) / 2)

    def __call__(self, obs):
        return self.action.copy()

    def reset(self, seed: int | None = None) -> None:
        pass


class RandomController:
    """Actions uniform in a Box action space, from a seeded NumPy generator (reproducible by seed)."""

    def __init__(self, action_space, seed: int | None = 0):
        self.low = np.asarray(action_space.low, np.float32)
        self.high = np.asarray(action_space.high, np.float32)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs):
        return self.rng.uniform(self.low, self.high).astype(np.float32)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)


def as_controller(obj, **kwargs) -> Controller:
    """``obj`` as a controller: a callable is one already and is returned as it is; a model with
    ``predict`` (and no ``__call__``) becomes an `SB3Controller` (``kwargs`` go to it); anything
    else raises a TypeError."""
    if callable(obj):
        if kwargs:
            raise TypeError(f"keyword arguments {sorted(kwargs)} apply to models with predict(), not to {obj!r}")
        return obj
    if callable(getattr(obj, "predict", None)):
        return SB3Controller(obj, **kwargs)
    raise TypeError(f"{type(obj).__name__} {obj!r} is not a controller: a controller is a callable obs -> action "
                    "(or a model with predict(obs))")
