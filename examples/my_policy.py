"""A nominal controller of your own, for `hjgym evaluate`, the boards and the wrappers.

The controller protocol (hjgym.harness.specs.NominalSpec): a controller is called with one
observation and returns one action inside the environment's action space (an action outside it is
an error, not clipped). ``reset(seed=...)``, if the controller has it, runs before every episode.
An import path ``module:attribute`` may name

* a class or function with a parameter ``env``: called as ``attribute(env=env, **kwargs)`` with the
  environment and the ``--nominal-arg`` values (``GoToGoal`` below);
* another class: called as ``attribute(**kwargs)``;
* a controller object or a plain function of the observation (``wiggle`` below).

Run it (from the repository's root; a small grid and short episodes for a quick try):

    PYTHONPATH=examples hjgym evaluate dubins --nominal my_policy:GoToGoal --nominal-arg gain=2 \\
        --filter lr --episodes 3 --value-grid 41,101,61
"""

from __future__ import annotations

import math

import numpy as np


class GoToGoal:
    """Turn towards the Dubins arena's goal, ignoring the obstacles: what a filter is for."""

    def __init__(self, env, gain: float = 2.0):
        from hjgym.problems import DUBINS_LAYOUT

        self.goal = np.asarray(DUBINS_LAYOUT.goal, np.float64)
        self.gain = float(gain)
        self.low, self.high = env.action_space.low, env.action_space.high

    def reset(self, seed=None):
        pass  # no state between episodes

    def __call__(self, obs):
        x, y, phi = (float(v) for v in obs)
        wanted = math.atan2(self.goal[0] - x, self.goal[1] - y)  # phi is measured from the y axis
        error = math.remainder(wanted - phi, 2 * math.pi)
        return np.clip(np.array([self.gain * error], np.float32), self.low, self.high)


def wiggle(obs):
    """A plain function of the observation: a slow weave (turn rate in rad/s)."""
    return np.array([0.5 * math.sin(3.0 * float(obs[1]))], np.float32)
