"""Native vector environments: N copies of a system stepped in one array call.

`HJVectorEnv` drives a `Core` of ``num_envs`` rows -- the same code as the single environment --
and follows Gymnasium 1.x's autoreset semantics (``metadata["autoreset_mode"]``, next-step by
default). Sub-environment ``i`` of ``reset(seed=s)`` uses the random stream of a single
environment reset with ``seed=s + i`` (as `gymnasium.vector.SyncVectorEnv` does), so both give the
same trajectories for the same actions. For hjgym's filter wrapper it exposes ``states``
(num_envs, n) and ``times`` (num_envs,), and, from `hjgym.envs.shell.CoreShell` (shared with the
single shell), ``dynamics``, ``reach_mode``, ``target_function`` and ``value_function()``.
"""

from __future__ import annotations

import gymnasium as _gym
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from hjgym.envs.base import INFO_KEYS, Core
from hjgym.envs.shell import CoreShell

__all__ = ["HJVectorEnv"]


def _batch_info(data: dict[str, np.ndarray], rows: np.ndarray | None = None) -> dict:
    """Vector infos like SyncVectorEnv's: arrays with one entry per env and ``_key`` masks."""
    mask = np.ones(len(data["cost"]), bool) if rows is None else rows.copy()
    out = {}
    for key in INFO_KEYS:
        value = np.asarray(data[key])
        dtype = np.bool_ if value.dtype == bool else np.float64
        arr = np.where(mask, value, 0).astype(dtype)
        out[key], out[f"_{key}"] = arr, mask.copy()
    return out


class HJVectorEnv(CoreShell, VectorEnv):
    """Abstract native vector environment over a `Core`; subclasses set ``core_class``.

    Args: ``num_envs``, ``render_mode``, ``autoreset_mode`` (an `AutoresetMode` or its value:
    ``"NextStep"`` (default), ``"SameStep"``, ``"Disabled"``), ``max_episode_steps`` (an extra step
    limit, as `gymnasium.make` would apply; the environment's own horizon applies regardless) and
    the single environment's keyword arguments.
    """

    core_class: type[Core]
    metadata = {"render_modes": ["rgb_array"], "render_fps": 20, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 max_episode_steps: int | None = None, **kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1; got {num_envs}")
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self.single_observation_space, self.single_action_space = self._start_core(self.num_envs, render_mode, kwargs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, bool)
        self._rngs: list[np.random.Generator] | None = None
        self._paths: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]

    # ---- the filter protocol: dynamics, reach_mode, target_function, value_function() from CoreShell
    @property
    def states(self) -> np.ndarray:
        return self.core.states.copy()

    @property
    def model_states(self) -> np.ndarray:
        """The states in the coordinates of ``dynamics`` (see `HJEnv.model_state`)."""
        return np.array(self.core.model_states(), np.float32)

    @property
    def times(self) -> np.ndarray:
        return self._steps * self.core.dt

    # ---- Gymnasium API -------------------------------------------------------------------------
    def _seed(self, seed):
        if seed is None:
            if self._rngs is None:
                self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
            return
        seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"got {len(seeds)} seeds for {self.num_envs} environments")
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self._np_random, self._np_random_seed = seeding.np_random(seeds[0])

    def reset(self, *, seed=None, options: dict | None = None):
        self._seed(seed)
        options = dict(options or {})
        rows = np.asarray(options.get("reset_mask", np.ones(self.num_envs, bool)), bool)
        if rows.shape != (self.num_envs,):
            raise ValueError(f"reset_mask must have shape ({self.num_envs},); got {rows.shape}")
        data = self.core.reset_rows(rows, self._rngs, options.get("state"))
        self._steps[rows] = 0
        self._autoreset[rows] = False
        self._record(rows)
        return self.core.observe(self._rngs, rows).copy(), _batch_info(data, rows)

    def step(self, actions):
        if self._rngs is None:
            raise RuntimeError("call reset() before step()")
        u = self._check(actions)
        mode = self.autoreset_mode
        restart = self._autoreset.copy() if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        active = ~restart
        self._steps[active] += 1
        data = self.core.transition(u, self._rngs, active, self._steps)
        if self.max_episode_steps is not None:
            data["truncated"] = data["truncated"] | (self._steps >= self.max_episode_steps)
        done = (data["terminated"] | data["truncated"]) & active
        infos: dict = {}
        if mode == AutoresetMode.SAME_STEP:
            observed = self.core.observe(self._rngs).copy()
            if done.any():
                final_obs = np.full(self.num_envs, None, dtype=object)
                for i in np.flatnonzero(done):
                    final_obs[i] = observed[i].copy()
                infos.update(final_obs=final_obs, _final_obs=done.copy(), final_info=_batch_info(data, done),
                             _final_info=done.copy())
                restart = done
        if restart.any():
            start = self.core.reset_rows(restart, self._rngs)
            self._steps[restart] = 0
            for key in INFO_KEYS:
                data[key] = np.where(restart, start[key], data[key])
            if mode == AutoresetMode.NEXT_STEP:  # the reset step of an env that ended the step before
                data["reward"] = np.where(restart, 0.0, data["reward"])
                data["terminated"] = data["terminated"] & active
                data["truncated"] = data["truncated"] & active
        self._record(restart, step_rows=active & ~restart)
        self._autoreset = done if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, bool)
        if mode == AutoresetMode.SAME_STEP:
            obs = self.core.observe(self._rngs, restart).copy() if restart.any() else observed
        else:
            obs = self.core.observe(self._rngs).copy()
        infos.update(_batch_info(data))
        return obs, data["reward"].copy(), data["terminated"].copy(), data["truncated"].copy(), infos

    def _record(self, restarted: np.ndarray, step_rows: np.ndarray | None = None):
        if self.render_mode is None:
            return
        for i in range(self.num_envs):
            if restarted[i]:
                self._paths[i] = [self.core.states[i].copy()]
            elif step_rows is not None and step_rows[i]:
                self._paths[i].append(self.core.states[i].copy())

    def render(self):
        if self.render_mode is None:
            _gym.logger.warn("render() called without a render_mode; use render_mode='rgb_array'")
            return None
        times = self.times
        return tuple(self.core.render(self.core.states[i], np.array(self._paths[i] or [self.core.states[i]]),
                                      float(times[i]), row=i) for i in range(self.num_envs))
