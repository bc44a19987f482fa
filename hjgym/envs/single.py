"""The single-environment Gymnasium shell over a `Core` of one (see `hjgym.envs.base`)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from hjgym.envs.base import Core
from hjgym.envs.shell import CoreShell

__all__ = ["HJEnv", "info_row"]


def info_row(data: dict[str, np.ndarray], i: int) -> dict[str, Any]:
    """The single-environment info dict (Python scalars) of row ``i``."""
    return {"signed_distance": float(data["signed_distance"][i]), "cost": float(data["cost"][i]),
            "is_success": bool(data["is_success"][i]), "collision": bool(data["collision"][i]),
            "out_of_arena": bool(data["out_of_arena"][i])}


class HJEnv(CoreShell, gym.Env):
    """Abstract single environment over a `Core` of one; subclasses set ``core_class``.

    Implements hjgym's FilterableEnv protocol: ``dynamics``, ``reach_mode``, ``target_function`` and
    ``value_function()`` come from `hjgym.envs.shell.CoreShell` (shared with the vector shell),
    ``state`` (the true state) and ``time`` (seconds since reset) are this shell's.
    """

    core_class: type[Core]
    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 20}

    def __init__(self, render_mode: str | None = None, **kwargs):
        self.observation_space, self.action_space = self._start_core(1, render_mode, kwargs)
        self._path: list[np.ndarray] = []
        self._window = None
        self._all = np.ones(1, bool)

    # ---- the filter protocol: dynamics, reach_mode, target_function, value_function() from CoreShell
    @property
    def state(self) -> np.ndarray:
        return self.core.states[0].copy()

    @property
    def model_state(self) -> np.ndarray:
        """The state in the coordinates of ``dynamics``, what the filter wrappers read (the true
        ``state`` except where a core says otherwise: `hjgym.envs.base.Core.model_states`)."""
        return np.array(self.core.model_states()[0], np.float32)

    @property
    def time(self) -> float:
        return float(self._steps[0] * self.core.dt)

    # ---- Gymnasium API -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        start = None if not options else options.get("state")
        data = self.core.reset_rows(self._all, [self.np_random], start)
        self._steps[:] = 0
        obs = self.core.observe([self.np_random])[0].copy()
        self._path = [self.core.states[0].copy()] if self.render_mode else []
        if self.render_mode == "human":
            self.render()
        return obs, info_row(data, 0)

    def step(self, action):
        u = self._check(action)
        self._steps += 1
        data = self.core.transition(u, [self.np_random], self._all, self._steps)
        obs = self.core.observe([self.np_random])[0].copy()
        if self.render_mode:
            self._path.append(self.core.states[0].copy())
        if self.render_mode == "human":
            self.render()
        return (obs, float(data["reward"][0]), bool(data["terminated"][0]), bool(data["truncated"][0]),
                info_row(data, 0))

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; make the environment with "
                            "render_mode='rgb_array' or 'human'")
            return None
        path = np.array(self._path if self._path else [self.core.states[0]])
        frame = self.core.render(self.core.states[0], path, self.time)
        if self.render_mode == "rgb_array":
            return frame
        from hjgym.envs.rendering import Window

        if self._window is None:
            self._window = Window(type(self).__name__)
        self._window.show(frame, self.metadata["render_fps"])
        return None

    def close(self):
        if self._window is not None:
            self._window.close()
            self._window = None
