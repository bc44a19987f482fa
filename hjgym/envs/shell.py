"""What hjgym's two Gymnasium shells share: the `Core` they drive and the filter protocol read from it.

`hjgym.envs.single.HJEnv` (a core of one) and `hjgym.envs.vector.HJVectorEnv` (a core of N) both
inherit `CoreShell`, so the properties of hjgym's FilterableEnv protocol
(`hjgym.wrappers.protocol`) that do not depend on the batch -- ``dynamics``, ``reach_mode``,
``target_function``, ``value_function()`` and the control step ``dt`` -- are written once, here.
The batch-dependent parts stay with each shell: ``state``/``time`` (single) and ``states``/``times`` (vector).
"""

from __future__ import annotations

import numpy as np

from hjgym.envs.base import ActionCheck, Core

__all__ = ["CoreShell"]


class CoreShell:
    """Mixin of the single and vector shells: builds the `Core` and reads the protocol from it.

    A class using it sets ``core_class`` and ``metadata["render_modes"]`` and calls `_start_core`
    in its constructor; it must not be instantiated on its own.
    """

    core_class: type[Core]
    core: Core

    def _start_core(self, num_envs: int, render_mode: str | None, kwargs: dict):
        """Check ``render_mode``, build ``self.core`` with ``num_envs`` rows from ``kwargs``, set the
        action check (``self._check``) and the step counters (``self._steps``), and return the
        observation and action spaces of one environment."""
        import gymnasium as gym

        modes = self.metadata["render_modes"]
        if render_mode is not None and render_mode not in modes:
            raise ValueError(f"unknown render_mode {render_mode!r}; expected one of {modes}")
        self.render_mode = render_mode
        self.core = core = self.core_class(num_envs=num_envs, **kwargs)
        self._check = ActionCheck(core.action_low, core.action_high, (num_envs,))
        self._steps = np.zeros(num_envs, np.int64)
        return (gym.spaces.Box(core.obs_low, core.obs_high, dtype=np.float32),
                gym.spaces.Box(core.action_low, core.action_high, dtype=np.float32))

    # ---- the filter protocol (hjgym.wrappers.protocol.FilterableEnv) --------------------------
    @property
    def dynamics(self):
        """The `ControlAffineDynamics` that the core integrates (and the solver and filters use)."""
        return self.core.dynamics

    @property
    def model_mismatch(self) -> str | None:
        """What the filter's model does not capture of this environment's motion (None: nothing)."""
        return self.core.model_mismatch

    @property
    def dt(self) -> float:
        """The control step (seconds): each action is held this long (what ``step="env"`` of the
        filter wrappers reads)."""
        return self.core.dt

    @property
    def reach_mode(self) -> str:
        """``"safety"``, ``"liveness"`` or ``"reach_avoid"``."""
        return self.core.reach_mode

    @property
    def target_function(self):
        """l(x): the obstacle function of a safety problem, the target's of a liveness or reach-avoid
        problem (a reach-avoid core's obstacle o(x, t) is its ``obstacle_function``)."""
        return self.core.target_function

    @property
    def obstacle_function(self):
        """A reach-avoid problem's obstacle o(x, t) (None for the others): the safe level checks it."""
        return getattr(self.core, "obstacle_function", None)

    def value_function(self):
        """The environment's value function: the one passed to the constructor, else solved or
        loaded on first use (see `hjgym.envs.base.Core.value_function`)."""
        return self.core.value_function()

    def functional(self):
        """This environment as a pure JAX `hjgym.envs.functional.FunctionalEnv` (the core's, see
        `hjgym.envs.base.Core.functional`); NotImplementedError, saying why, where there is none."""
        return self.core.functional()
