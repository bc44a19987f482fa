"""Helpers shared by the environment tests."""

from __future__ import annotations

import warnings

import jax.numpy as jnp
import numpy as np


def checked(fn, *args, **kwargs):
    """Run a checker; fail on any warning except the advice to normalise Box actions to [-1, 1]
    (the actions are physical units, as the paper states them), to check unwrapped envs, and the
    filter wrapper's notice that its safe level does not cover a model mismatch (the tests give
    the physics twin the kinematic car's small value function; the checker rebuilds the wrapped
    environment from its spec, which repeats that notice)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    benign = ("normalized", "different from the unwrapped", "does not cover that")
    bad = [str(w.message) for w in caught if not any(b in str(w.message) for b in benign)]
    assert not bad, bad


def rk4_reference(dynamics, x, u, d, h, steps):
    """RK4 of dynamics(x, u, d) in float64, computed independently of the environment."""
    def f(y):
        return np.asarray(dynamics(jnp.asarray(y, jnp.float32), jnp.asarray(u, jnp.float32),
                                   None if d is None else jnp.asarray(d)), np.float64)

    y = np.asarray(x, np.float64)
    for _ in range(steps):
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y
