"""Controllers by name, and each environment's default nominal controller.

``make_controller(name, env, **kw)`` builds a controller for a (single) environment; the MPCs
plan with the environment's own Dynamics object (``env.unwrapped.dynamics``) at its step
``env.unwrapped.dt`` and take the action bounds from its control set. The per-environment
presets (`NOMINALS`, `MPPI_PRESETS`, `SHOOTING_PRESETS`; keyword arguments override them) are
data: the paper's nominal controller of each system, ignoring the obstacles (or the landing
deadline) on purpose.

=================================  ================================================================
``"mpc"``                          the environment's default nominal controller (`NOMINALS`)
``"mppi"``, ``"best_sample"``      the sampling MPC (`MPPI`; ``cost=``, `MPPIConfig` fields)
``"shooting"``                     the shooting MPC (`ShootingMPC`; ``cost=``, `ShootingConfig` fields)
``"random"``, ``"zero"``           uniform random actions (``seed=``), the zero action
``"agent"``                        a stable-baselines3 agent saved by ``hjgym train`` (``path=``)
=================================  ================================================================
"""

from __future__ import annotations

from hjgym.baselines.costs import Cost, make_cost
from hjgym.baselines.mppi import MPPI, MPPIConfig
from hjgym.baselines.shooting import ShootingConfig, ShootingMPC
from hjgym.controllers import RandomController, ZeroController

__all__ = ["CONTROLLERS", "MPPI_PRESETS", "NOMINALS", "SHOOTING_PRESETS", "default_nominal", "env_id_of",
           "make_controller"]

#: env id -> the sampling MPC's settings there (``make_controller("mppi", env)``)
MPPI_PRESETS: dict[str, dict] = {
    "hjgym/DubinsClutter-v0": {"cost": "dubins_goal", "samples": 256, "horizon": 30, "dt": 0.1, "noise": 0.5,
                               "temperature": 0.5},
    "hjgym/Blimp-v0": {"cost": "blimp_goal", "samples": 256, "horizon": 20, "noise": 0.3, "temperature": 0.5},
    # the paper's rocket MPC: Euler, its cost (eq. mpc_cost_liveness), 0.5 s ahead (paper: 1000 steps
    # of 0.0005 s), re-planned every 0.01 s. It plans zero thrust, which is that cost's exact optimum
    # (see RocketLandingCost), not a sampler failure: the rocket never lands without a filter.
    "hjgym/RocketLanding-v0": {"cost": "rocket_landing", "samples": 256, "horizon": 50, "dt": 0.01,
                               "integrator": "euler", "noise": 0.3, "temperature": 100.0},
}
MPPI_PRESETS["hjgym/DubinsClutterPhysics-v0"] = MPPI_PRESETS["hjgym/DubinsClutter-v0"]
MPPI_PRESETS["hjgym/DubinsMovingObstacles-v0"] = {**MPPI_PRESETS["hjgym/DubinsClutter-v0"],
                                                  "cost": "dubins_moving_goal"}
MPPI_PRESETS["hjgym/BlimpWalls-v0"] = MPPI_PRESETS["hjgym/Blimp-v0"]  # the same blimp, arena walls as obstacles

#: env id -> the shooting MPC's settings there (``make_controller("shooting", env)``)
SHOOTING_PRESETS: dict[str, dict] = {
    "hjgym/DubinsClutter-v0": {"cost": "dubins_goal", "horizon": 30, "dt": 0.1, "iterations": 10},
    "hjgym/DubinsClutterPhysics-v0": {"cost": "dubins_goal", "horizon": 30, "dt": 0.1, "iterations": 10},
    "hjgym/DubinsMovingObstacles-v0": {"cost": "dubins_moving_goal", "horizon": 30, "dt": 0.1, "iterations": 10},
}

#: env id -> the paper's nominal controller there (``default_nominal(env)``): the shooting MPC for
#: the Turtlebot (section VI), the sampling MPC for the blimp (section V) and the rocket (section II)
NOMINALS: dict[str, str] = {
    "hjgym/DubinsClutter-v0": "shooting",
    "hjgym/DubinsClutterPhysics-v0": "shooting",
    "hjgym/DubinsMovingObstacles-v0": "shooting",
    "hjgym/Blimp-v0": "mppi",
    "hjgym/BlimpWalls-v0": "mppi",
    "hjgym/RocketLanding-v0": "mppi",
}

_PRESETS = {"mppi": MPPI_PRESETS, "best_sample": MPPI_PRESETS, "shooting": SHOOTING_PRESETS}


def env_id_of(env) -> str:
    """The registered id of an environment (from its spec, else its class), or a ValueError."""
    if isinstance(env, str):
        return env
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return spec.id
    from hjgym.envs import ENVIRONMENTS

    name = type(env.unwrapped).__name__
    for env_id, (_, single, vector) in ENVIRONMENTS.items():
        if name in (single, vector):
            return env_id
    raise ValueError(f"cannot tell which hjgym environment {name} is; pass the env id")


def _id_or_none(env) -> str | None:
    try:
        return env_id_of(env)
    except ValueError:
        return None


def _cost(value, env) -> Cost:
    if isinstance(value, Cost):
        return value
    if value is None:
        raise ValueError(f"no default MPC cost for {env_id_of(env)!r}; pass cost=... (a preset name or a Cost)")
    if isinstance(value, str):
        return make_cost(value)
    raise ValueError(f"cost must be a preset name or a hjgym.baselines.Cost; got {value!r}")


def _split(kw: dict, config_cls) -> tuple[dict, dict]:
    fields = set(config_cls.__dataclass_fields__)
    config = {k: v for k, v in kw.items() if k in fields}
    return config, {k: v for k, v in kw.items() if k not in fields}


def _mppi(env, *, mode="mppi", cost=None, config: MPPIConfig | None = None, **kw):
    fields, rest = _split(kw, MPPIConfig)
    if rest:
        raise ValueError(f"unknown MPPI arguments {sorted(rest)}; MPPIConfig fields are "
                         f"{sorted(MPPIConfig.__dataclass_fields__)}")
    config = (config or MPPIConfig()).replace(mode=mode, **fields)
    return MPPI.from_env(env, _cost(cost, env), config)


def _shooting(env, *, cost=None, config: ShootingConfig | None = None, **kw):
    fields, rest = _split(kw, ShootingConfig)
    if rest:
        raise ValueError(f"unknown shooting-MPC arguments {sorted(rest)}; ShootingConfig fields are "
                         f"{sorted(ShootingConfig.__dataclass_fields__)}")
    config = (config or ShootingConfig()).replace(**fields)
    return ShootingMPC.from_env(env, _cost(cost, env), config)


def _agent(env, *, path, deterministic: bool = True):
    from hjgym.baselines.sb3 import load_agent

    return load_agent(path, deterministic=deterministic, action_space=env.action_space)


def _mpc(env, **kw):
    env_id = env_id_of(env)
    if env_id not in NOMINALS:
        raise ValueError(f"no default nominal controller for {env_id!r}; known: {sorted(NOMINALS)}")
    return make_controller(NOMINALS[env_id], env, **kw)


CONTROLLERS = {
    "mpc": _mpc,
    "mppi": _mppi,
    "best_sample": lambda env, **kw: _mppi(env, mode="best", **kw),
    "shooting": _shooting,
    "random": lambda env, seed=0: RandomController(env.action_space, seed),
    "zero": lambda env: ZeroController(env.action_space),
    "agent": _agent,
}


def make_controller(name: str, env, **kwargs):
    """The controller ``name`` (see the module docstring) for the single environment ``env``.

    ``env`` may be an environment or a registered id (then one is made to read its dynamics and
    step, and closed). Unknown names or arguments raise a ValueError listing the valid ones.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; expected one of {sorted(CONTROLLERS)}")
    if isinstance(env, str):
        import gymnasium as gym

        made = gym.make(env)
        try:
            return make_controller(name, made, **kwargs)
        finally:
            made.close()
    presets = _PRESETS.get(name, {})
    if presets:
        kwargs = {**presets.get(_id_or_none(env), {}), **kwargs}
    try:
        return CONTROLLERS[name](env, **kwargs)
    except TypeError as exc:
        raise ValueError(f"controller {name!r}: {exc}") from None


def default_nominal(env, **kwargs):
    """The paper's nominal controller for an environment (or env id): the shooting MPC for the
    Dubins car, the sampling MPC for the blimp and the rocket; ``kwargs`` override the preset."""
    return make_controller("mpc", env, **kwargs)
