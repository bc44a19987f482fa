"""Nominal controllers behind one protocol: sampling MPC (MPPI) and shooting MPC in JAX, and RL
agents trained under a safety filter with ``hjgym train``: stable-baselines3 (`train`) or PPO and
SAC in JAX with the filter inside the compiled loop (`train_jax`, `train_ppo`, `train_sac`; no torch).

Anything with ``__call__(obs) -> action`` (and optionally ``reset(seed)``) is a `Controller`;
`SB3Controller` adapts any model with ``predict``. ``make_controller(name, env)`` builds one by
name and ``default_nominal(env)`` gives each environment's paper nominal. The submodules load on
first use: ``import hjgym.baselines`` imports neither JAX, torch nor stable-baselines3.
"""

from __future__ import annotations

import importlib

__all__ = [
    "AGENTS_DIR",
    "COSTS",
    "CONTROLLERS",
    "MPPI",
    "MPPI_PRESETS",
    "NOMINALS",
    "Controller",
    "Cost",
    "FunctionController",
    "GoalDistance",
    "JaxPolicyController",
    "MPPIConfig",
    "PPOConfig",
    "RandomController",
    "RocketLandingCost",
    "SACConfig",
    "SACPolicyController",
    "SB3Controller",
    "SHOOTING_PRESETS",
    "SafetyRecorder",
    "ShootingConfig",
    "ShootingMPC",
    "TrainConfig",
    "ZeroController",
    "as_controller",
    "default_nominal",
    "evaluate_policy",
    "load_agent",
    "make_controller",
    "make_cost",
    "make_training_env",
    "mppi_update",
    "reset_controller",
    "shipped_agents",
    "shooting_update",
    "train",
    "train_jax",
    "train_ppo",
    "train_sac",
]

#: where each name lives: the baselines' own modules, and the controller protocol below them
_MODULES = {
    "hjgym.controllers": ("Controller", "FunctionController", "RandomController", "SB3Controller",
                          "ZeroController", "as_controller", "reset_controller"),
    "hjgym.baselines.costs": ("COSTS", "Cost", "GoalDistance", "RocketLandingCost", "make_cost"),
    "hjgym.baselines.mppi": ("MPPI", "MPPIConfig", "mppi_update"),
    "hjgym.baselines.shooting": ("ShootingConfig", "ShootingMPC", "shooting_update"),
    "hjgym.baselines.factory": ("CONTROLLERS", "MPPI_PRESETS", "NOMINALS", "SHOOTING_PRESETS", "default_nominal",
                                "make_controller"),
    "hjgym.baselines.sb3": ("AGENTS_DIR", "load_agent", "shipped_agents"),
    "hjgym.baselines.train_setup": ("TrainConfig", "evaluate_policy", "make_training_env"),
    "hjgym.baselines.training": ("SafetyRecorder", "train"),
    "hjgym.baselines.jax_ppo": ("JaxPolicyController", "PPOConfig", "train_ppo"),
    "hjgym.baselines.jax_sac": ("SACConfig", "SACPolicyController", "train_sac"),
    "hjgym.baselines.jax_training": ("train_jax",),
}
_WHERE = {name: module for module, names in _MODULES.items() for name in names}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'hjgym.baselines' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
