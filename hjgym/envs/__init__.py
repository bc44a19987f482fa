"""hjgym's Gymnasium environments, registered as ``hjgym/<Name>-v<k>`` by ``import hjgym``.

Registration uses string entry points, so importing this package loads neither JAX nor pymunk;
the environment classes load on first use (``hjgym.envs.DubinsClutterEnv`` or ``gym.make``).
Every id has a native vector entry point: ``gym.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")`` steps N environments in one array call, and all but
the pymunk twin and the moving disks have a pure JAX form, `hjgym.envs.functional` (jit-, vmap- and
scan-able: the filter inside a compiled loop is `hjgym.wrappers.functional`).
"""

from __future__ import annotations

import importlib

__all__ = ["ENVIRONMENTS", "ENV_ALIASES", "BlimpEnv", "BlimpVectorEnv", "BlimpWallsEnv", "BlimpWallsVectorEnv",
           "DubinsClutterEnv", "DubinsClutterPhysicsEnv", "DubinsClutterPhysicsVectorEnv", "DubinsClutterVectorEnv",
           "DubinsMovingObstaclesEnv", "DubinsMovingObstaclesVectorEnv",
           "RocketLandingEnv", "RocketLandingVectorEnv", "env_core_class", "register_envs", "resolve_env_id"]

#: id -> (module, single-environment class, vector-environment class)
ENVIRONMENTS = {
    "hjgym/DubinsClutter-v0": ("hjgym.envs.dubins", "DubinsClutterEnv", "DubinsClutterVectorEnv"),
    "hjgym/DubinsClutterPhysics-v0": ("hjgym.envs.dubins_physics", "DubinsClutterPhysicsEnv",
                                      "DubinsClutterPhysicsVectorEnv"),
    "hjgym/DubinsMovingObstacles-v0": ("hjgym.envs.dubins_moving", "DubinsMovingObstaclesEnv",
                                       "DubinsMovingObstaclesVectorEnv"),
    "hjgym/Blimp-v0": ("hjgym.envs.blimp", "BlimpEnv", "BlimpVectorEnv"),
    "hjgym/BlimpWalls-v0": ("hjgym.envs.blimp", "BlimpWallsEnv", "BlimpWallsVectorEnv"),
    "hjgym/RocketLanding-v0": ("hjgym.envs.rocket", "RocketLandingEnv", "RocketLandingVectorEnv"),
}

#: the short names the CLI, the boards and training accept for the ids (one per problem of hjgym.problems)
ENV_ALIASES = {
    "dubins": "hjgym/DubinsClutter-v0",
    "dubins_physics": "hjgym/DubinsClutterPhysics-v0",
    "dubins_moving": "hjgym/DubinsMovingObstacles-v0",
    "blimp": "hjgym/Blimp-v0",
    "blimp_walls": "hjgym/BlimpWalls-v0",
    "rocket": "hjgym/RocketLanding-v0",
}

_CLASSES = {name: module for module, *names in ENVIRONMENTS.values() for name in names}


def resolve_env_id(name: str, *, hjgym_only: bool = False) -> str:
    """The id of a short name in `ENV_ALIASES`, else ``name`` itself (any registered Gymnasium id);
    with ``hjgym_only``, a ValueError unless the result is one of hjgym's `ENVIRONMENTS`."""
    env_id = ENV_ALIASES.get(name, name)
    if hjgym_only and env_id not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {name!r}; expected one of {sorted(ENVIRONMENTS)} "
                         f"or {sorted(ENV_ALIASES)}")
    return env_id


def env_core_class(env_id: str):
    """The `Core` class behind a registered environment id or short name (what draws its arena in
    the boards' figures, `Core.draw_plan`), or None for an environment not built on one."""
    import gymnasium as gym

    try:
        entry = gym.spec(resolve_env_id(env_id)).entry_point
    except gym.error.Error:
        return None
    if isinstance(entry, str):
        module, _, name = entry.partition(":")
        entry = getattr(importlib.import_module(module), name)
    return getattr(entry, "core_class", None)


def register_envs() -> None:
    """Register every id with Gymnasium (idempotent). Episode lengths come from each
    environment's ``horizon`` in seconds (the step length depends on its arguments)."""
    from gymnasium.envs.registration import register, registry

    for env_id, (module, single, vector) in ENVIRONMENTS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=f"{module}:{single}", vector_entry_point=f"{module}:{vector}")


def __getattr__(name: str):
    if name in _CLASSES:
        return getattr(importlib.import_module(_CLASSES[name]), name)
    raise AttributeError(f"module 'hjgym.envs' has no attribute {name!r}")
