"""hjgym: Hamilton-Jacobi reachability safety and liveness filters for Gymnasium environments.

The core (``dynamics``, ``sets``, ``reach``) is pure JAX; heavy or optional parts load lazily.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

__all__ = ["__version__", "baselines", "boards", "dynamics", "envs", "filters", "harness", "metrics", "problems",
           "reach", "sets",
           "value_function", "wrappers"]

#: loaded on first access (``hjgym.filters``), so ``import hjgym`` starts neither JAX nor pymunk
_SUBMODULES = {"baselines", "boards", "dynamics", "envs", "filters", "harness", "metrics", "problems", "reach", "sets",
               "wrappers"}


def value_function(name, **kwargs):
    """The value function of a named problem (``"dubins"``, ``"blimp"``, ``"blimp_walls"`` solved
    and cached; ``"rocket"`` the shipped DeepReach network); see `hjgym.problems.value_function`."""
    from hjgym.problems import value_function as _value_function

    return _value_function(name, **kwargs)


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"hjgym.{name}")
    raise AttributeError(f"module 'hjgym' has no attribute {name!r}")


def _register_envs() -> None:
    # string entry points only: this loads gymnasium's registry, not JAX or pymunk
    from hjgym.envs import register_envs

    register_envs()


_register_envs()
