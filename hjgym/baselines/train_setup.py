"""What training under a filter needs whichever learner runs it: the configuration, the value
function, the environment as the agent sees it, the evaluation of a trained policy and the command
that reproduces a run. Nothing here imports stable-baselines3 or torch: `hjgym.baselines.training`
(stable-baselines3) and `hjgym.baselines.jax_training` (PPO and SAC in JAX) both build on it."""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from hjgym.baselines.sb3 import ALGORITHMS, ObservationScaler
from hjgym.envs import ENV_ALIASES
from hjgym.envs import resolve_env_id as _resolve

__all__ = ["ALGO_DEFAULTS", "BACKENDS", "TrainConfig", "TrainResult", "config_record", "evaluate_final",
           "evaluate_policy", "make_training_env", "resolve_env_id", "train_command", "training_value_function",
           "write_summary"]

#: who runs the learning: stable-baselines3 (torch, the `rl` extra) or PPO / SAC in JAX over the pure JAX envs
BACKENDS = ("sb3", "jax")

#: per algorithm, the hyperparameters `train` uses unless ``algo_kwargs`` overrides them
ALGO_DEFAULTS = {
    "ppo": {"n_steps": 512, "batch_size": 128, "n_epochs": 10, "learning_rate": 3e-4, "gae_lambda": 0.95,
            "gamma": 0.99},
    "sac": {"learning_starts": 1000, "buffer_size": 100_000, "batch_size": 256, "learning_rate": 3e-4},
}

_NO_VALUE_FUNCTION = ("none", "cbf")


def resolve_env_id(name: str) -> str:
    """A registered hjgym id, or one of the short names in `hjgym.envs.ENV_ALIASES`."""
    return _resolve(name, hjgym_only=True)


@dataclass
class TrainConfig:
    """What `train` does. ``filter`` is a SafetyFilterWrapper name (``"none"`` trains without one),
    with ``gamma`` / ``epsilon``; ``value_grid`` the grid shape of the filter's value function
    (None: the problem's default grid); ``env_kwargs`` go to ``gym.make``; ``algo_kwargs`` override
    `ALGO_DEFAULTS` (for the jax backend: the fields of `hjgym.baselines.jax_ppo.PPOConfig` or
    `hjgym.baselines.jax_sac.SACConfig`); ``eval_episodes``
    deterministic episodes of the final policy; ``threads`` for torch; ``backend`` one of `BACKENDS`."""

    env_id: str
    algo: str = "ppo"
    filter: str = "none"
    gamma: float | None = None
    epsilon: float | None = None
    steps: int = 50_000
    seed: int = 0
    n_envs: int = 4
    env_kwargs: dict = field(default_factory=dict)
    value_grid: tuple[int, ...] | None = None
    algo_kwargs: dict = field(default_factory=dict)
    eval_episodes: int = 10
    threads: int = 1
    backend: str = "sb3"

    def __post_init__(self):
        from hjgym.filters import ALIASES, FILTER_PARAMS, filter_key

        self.env_id = resolve_env_id(self.env_id)
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}; expected one of {ALGORITHMS}")
        if self.backend not in BACKENDS:
            raise ValueError(f"unknown backend {self.backend!r}; expected one of {BACKENDS}")
        key = filter_key(self.filter)
        if key is None:
            raise ValueError(f"unknown filter {self.filter!r}; expected one of {sorted(FILTER_PARAMS)} "
                             f"(aliases {sorted(ALIASES)})")
        self.filter = key
        for name in ("steps", "n_envs", "threads"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}")
        if self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be >= 0; got {self.eval_episodes}")
        if self.value_grid is not None:
            self.value_grid = tuple(int(s) for s in self.value_grid)


@dataclass
class TrainResult:
    model: object
    out_dir: Path
    summary: dict


def training_value_function(config: TrainConfig, progress: bool = True):
    """The value function the filter needs (None for ``none`` and ``cbf``), solved or loaded once
    and shared by every training and evaluation environment."""
    if config.filter in _NO_VALUE_FUNCTION:
        return None
    probe = gym.make(config.env_id, **config.env_kwargs)
    try:
        problem = getattr(probe.unwrapped.core, "problem_name", "")
        from hjgym.problems import KIND

        if KIND.get(problem) == "grid":  # a grid value function, on the requested grid
            import hjgym

            return hjgym.value_function(problem, grid_shape=config.value_grid, out_of_domain="clamp",
                                        progress=progress)
        if config.value_grid is not None:
            raise ValueError(f"{config.env_id} has no grid value function; value_grid does not apply")
        try:  # whatever the environment provides (e.g. a value_function given in env_kwargs)
            return probe.unwrapped.value_function()
        except NotImplementedError as exc:
            raise ValueError(f"the {config.filter!r} filter needs a value function: {exc}") from None
    finally:
        probe.close()


def make_training_env(config: TrainConfig, value_function=None, *, filter: str | None = None) -> gym.Env:
    """One environment as the agent sees it: ``gym.make`` -> `SafetyFilterWrapper` -> observations
    scaled onto [-1, 1]. ``filter`` overrides ``config.filter`` (evaluation without one)."""
    from hjgym.wrappers import SafetyFilterWrapper

    name = config.filter if filter is None else filter
    kwargs = dict(config.env_kwargs)
    if value_function is not None and name not in _NO_VALUE_FUNCTION:
        kwargs["value_function"] = value_function
    env = gym.make(config.env_id, **kwargs)
    # the configured gamma / epsilon belong to the configured filter (a filter given a parameter it
    # does not take raises); an overriding filter (evaluation without one) takes its defaults
    params = {"gamma": config.gamma, "epsilon": config.epsilon} if name == config.filter else {}
    env = SafetyFilterWrapper(env, filter=name, report_time=False, **params)
    space = env.observation_space
    scaled = gym.spaces.Box(-1.0, 1.0, space.shape, np.float32)
    return gym.wrappers.TransformObservation(env, ObservationScaler(space.low, space.high), scaled)


def _intervened(info) -> bool:
    sf = info.get("safety_filter")
    return bool(sf["intervened"]) if sf else False


def evaluate_policy(controller, env: gym.Env, episodes: int, seed: int = 10_000) -> dict:
    """Deterministic episodes of ``controller`` on ``env`` (a `SafetyFilterWrapper`, raw
    observations), run and measured by the harness's `hjgym.metrics.episode.run_episode`: mean
    return (minus its total cost), violation rate (episodes with a violation), success rate (the
    goal reached, without a violation in a safety problem) and mean interventions per episode."""
    from hjgym.metrics.episode import run_episode

    if not episodes:
        return {}
    runs = [run_episode(env, controller, seed=seed + k)[0] for k in range(episodes)]
    returns = [-m.total_cost for m in runs]
    return {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "violation_rate": float(np.mean([m.violations > 0 for m in runs])),
            "success_rate": float(np.mean([m.success for m in runs])),
            # the fraction of the episode's steps, back to a count (exact: round off the float product)
            "mean_interventions": float(np.mean([round(m.intervention_fraction * m.steps) for m in runs]))}


def config_record(config: TrainConfig) -> dict:
    """The configuration as JSON data (what config.json and a policy archive's header keep)."""
    from dataclasses import asdict

    return {**asdict(config), "value_grid": None if config.value_grid is None else list(config.value_grid)}


def evaluate_final(controller, config: TrainConfig, value_function) -> dict:
    """The trained policy's ``config.eval_episodes`` deterministic episodes, under its filter
    ("filtered") and, when it has one, without ("unfiltered"), on raw observations (the controller
    scales its own)."""
    evaluation = {}
    if config.eval_episodes:
        for name in [config.filter] + ([] if config.filter == "none" else ["none"]):
            env = make_training_env(config, value_function, filter=name).env
            evaluation["filtered" if name != "none" else "unfiltered"] = evaluate_policy(
                controller, env, config.eval_episodes)
            env.close()
    return evaluation


def write_summary(out: Path, config: TrainConfig, *, command: str | None, wall: float, scaling: dict,
                  training: dict, evaluation: dict, **extra) -> dict:
    """``out/config.json`` (written atomically): the run's configuration, what the agent learnt
    from, its observation scaling, the command, wall time, date, machine and versions, the training
    totals and the evaluation; ``extra`` adds a backend's own keys. Returns the summary."""
    import sys
    import time

    from hjgym._files import atomic_write_bytes
    from hjgym._machine import machine_info

    summary = {
        "train": config_record(config), **extra, "learn_from": "proposed", "observation_scaling": scaling,
        "command": command or " ".join(sys.argv), "wall_time_s": wall,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "machine": machine_info(), "versions": _versions(),
        "training": training, "evaluation": evaluation,
    }
    atomic_write_bytes(Path(out) / "config.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for name in ("hjgym", "jax", "stable-baselines3", "torch", "gymnasium", "numpy"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            pass
    return out


def train_command(config, out: str) -> str:
    """The ``hjgym train`` command line that reproduces a `TrainConfig` (non-default options only)."""
    short = {v: k for k, v in ENV_ALIASES.items()}.get(config.env_id, config.env_id)
    parts = ["hjgym", "train", short]
    for flag, value, default in (("--algo", config.algo, "ppo"), ("--backend", config.backend, "sb3"),
                                 ("--filter", config.filter, "none"),
                                 ("--gamma", config.gamma, None), ("--epsilon", config.epsilon, None),
                                 ("--steps", config.steps, None), ("--seed", config.seed, None),
                                 ("--n-envs", config.n_envs, 4), ("--eval-episodes", config.eval_episodes, 10),
                                 ("--threads", config.threads, 1), ("--out", out, None)):
        if value != default or flag in ("--steps", "--seed"):
            parts += [flag, str(value)]
    if config.value_grid is not None:
        parts += ["--value-grid", ",".join(map(str, config.value_grid))]
    for flag, value in (("--env-kwargs", config.env_kwargs), ("--algo-kwargs", config.algo_kwargs)):
        if value:
            parts += [flag, json.dumps(value, separators=(",", ":"))]
    return " ".join(shlex.quote(str(p)) for p in parts)


