"""Training stable-baselines3 agents under a safety filter, with the violations and interventions recorded.

The agent interacts with ``SafetyFilterWrapper(env, filter)`` inside stable-baselines3's vector
environment (a ``DummyVecEnv`` of single filtered environments, each behind SB3's ``Monitor``),
with observations scaled onto [-1, 1].

Which action the agent learns from: **the action it proposed** (the nominal action). The filter
is part of the environment the agent sees: it stores (obs, proposed action, reward, next obs) and
the applied, filtered action only shapes what happens next. Every stored transition is then a
transition of one fixed Markov decision process (the filtered environment), the PPO likelihood
ratios are those of actions the policy actually sampled, and the trained agent is deployed the
same way -- behind the same filter. Learning from the applied action instead would mix the
filter's actions into the policy's data (off-policy for PPO; for SAC it would teach the critic
about actions the actor never proposed). What the filter did is recorded, not hidden: every step's
``info["safety_filter"]`` (with ``intervened``) and ``info["cost"]`` (1.0 on a constraint
violation, the Safety-Gymnasium convention) are counted by `SafetyRecorder`.

Outputs of `train` (in ``out_dir``): ``model.zip``, ``config.json`` (the `TrainConfig`, the
observation scaling, the command, wall time, machine and versions, the training totals and an
evaluation of the final policy with and without the filter) and ``episodes.csv`` (one row per
training episode: timesteps so far, return, length, violations, interventions, success, and the
cumulative violations and interventions).
"""

from __future__ import annotations

import csv
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from hjgym._machine import machine_info
from hjgym.baselines.sb3 import ALGORITHMS, ObservationScaler, algorithm_class
from hjgym.envs import ENV_ALIASES
from hjgym.envs import resolve_env_id as _resolve

__all__ = ["ALGO_DEFAULTS", "SafetyRecorder", "TrainConfig", "TrainResult", "evaluate_policy",
           "machine_info", "make_training_env", "resolve_env_id", "train", "train_command", "training_value_function"]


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
    `ALGO_DEFAULTS`; ``eval_episodes`` deterministic episodes of the final policy; ``threads`` for torch."""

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

    def __post_init__(self):
        from hjgym.filters import ALIASES, FILTER_PARAMS, filter_key

        self.env_id = resolve_env_id(self.env_id)
        if self.algo not in ALGORITHMS:
            raise ValueError(f"unknown algorithm {self.algo!r}; expected one of {ALGORITHMS}")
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


class SafetyRecorder(BaseCallback):
    """Counts, per training step, the constraint violations (``info["cost"]``) and the filter's
    interventions (``info["safety_filter"]["intervened"]``), and keeps one row per episode.
    With ``progress``, shows a tqdm bar with the running totals."""

    def __init__(self, total_steps: int, progress: bool = True):
        super().__init__()
        self.total_steps, self.progress = int(total_steps), progress
        self.rows: list[dict] = []
        self.violations = 0.0
        self.interventions = 0
        self._bar = None

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._ret, self._len = np.zeros(n), np.zeros(n, np.int64)
        self._cost, self._int = np.zeros(n), np.zeros(n, np.int64)
        if self.progress:
            from hjgym._progress import progress_bar

            self._bar = progress_bar(total=self.total_steps, unit="step", desc="training", dynamic_ncols=True)

    def _on_step(self) -> bool:
        infos, rewards, dones = self.locals["infos"], self.locals["rewards"], self.locals["dones"]
        for i, info in enumerate(infos):
            cost, hit = float(info.get("cost", 0.0)), _intervened(info)
            self._ret[i] += float(rewards[i])
            self._len[i] += 1
            self._cost[i] += cost
            self._int[i] += hit
            self.violations += cost
            self.interventions += hit
            if dones[i]:
                self.rows.append({
                    "timesteps": int(self.num_timesteps), "env": i, "episode": len(self.rows),
                    "return": float(self._ret[i]), "length": int(self._len[i]), "violations": float(self._cost[i]),
                    "interventions": int(self._int[i]), "success": bool(info.get("is_success", False)),
                    "collision": bool(info.get("collision", False)), "cum_violations": float(self.violations),
                    "cum_interventions": int(self.interventions)})
                self._ret[i], self._len[i], self._cost[i], self._int[i] = 0.0, 0, 0.0, 0
        if self._bar is not None:
            self._bar.update(len(infos))
            self._bar.set_postfix(episodes=len(self.rows), violations=int(self.violations),
                                  interventions=self.interventions, refresh=False)
        return True

    def _on_training_end(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def write_csv(self, path) -> None:
        fields = ["timesteps", "env", "episode", "return", "length", "violations", "interventions", "success",
                  "collision", "cum_violations", "cum_interventions"]
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields)
            writer.writeheader()
            writer.writerows(self.rows)


def evaluate_policy(controller, env: gym.Env, episodes: int, seed: int = 10_000) -> dict:
    """Deterministic episodes of ``controller`` (raw observations of ``env``): mean return,
    violation rate (episodes with a violation), success rate, mean interventions per episode."""
    from hjgym.controllers import reset_controller

    returns, violated, success, interventions = [], [], [], []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        reset_controller(controller, seed + k)
        total, cost, hits, done, info = 0.0, 0.0, 0, False, {}
        while not done:
            obs, reward, terminated, truncated, info = env.step(controller(obs))
            total += float(reward)
            cost += float(info.get("cost", 0.0))
            hits += _intervened(info)
            done = terminated or truncated
        returns.append(total)
        violated.append(cost > 0)
        success.append(bool(info.get("is_success", False)))
        interventions.append(hits)
    if not episodes:
        return {}
    return {"episodes": episodes, "mean_return": float(np.mean(returns)), "std_return": float(np.std(returns)),
            "violation_rate": float(np.mean(violated)), "success_rate": float(np.mean(success)),
            "mean_interventions": float(np.mean(interventions))}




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
    for flag, value, default in (("--algo", config.algo, "ppo"), ("--filter", config.filter, "none"),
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


def train(config: TrainConfig, out_dir, *, progress: bool = True, command: str | None = None,
          value_function=None) -> TrainResult:
    """Train ``config.algo`` on ``config.env_id`` under ``config.filter``; save and return it."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    vf = value_function if value_function is not None else training_value_function(config, progress=progress)
    vec = make_vec_env(lambda: make_training_env(config, vf), n_envs=config.n_envs, seed=config.seed)
    kwargs = {**ALGO_DEFAULTS[config.algo], **config.algo_kwargs}
    model = algorithm_class(config.algo)("MlpPolicy", vec, seed=config.seed, device="cpu", verbose=0, **kwargs)
    recorder = SafetyRecorder(config.steps, progress=progress)
    started = time.perf_counter()
    model.learn(total_timesteps=config.steps, callback=recorder)
    wall = time.perf_counter() - started
    vec.close()
    model.save(out / "model.zip")
    recorder.write_csv(out / "episodes.csv")

    probe = make_training_env(config, vf)
    base_space = probe.env.observation_space
    probe.close()
    scaling = {"low": base_space.low.tolist(), "high": base_space.high.tolist()}
    from hjgym.controllers import SB3Controller

    controller = SB3Controller(model, obs_transform=ObservationScaler(scaling["low"], scaling["high"]))
    evaluation = {}
    if config.eval_episodes:
        filters = [config.filter] + ([] if config.filter == "none" else ["none"])
        for name in filters:
            env = make_training_env(config, vf, filter=name).env  # raw observations: the controller scales
            evaluation["filtered" if name != "none" else "unfiltered"] = evaluate_policy(
                controller, env, config.eval_episodes)
            env.close()
    rows = recorder.rows
    last = rows[-min(len(rows), 20):]
    summary = {
        "train": {**asdict(config), "value_grid": None if config.value_grid is None else list(config.value_grid)},
        "learn_from": "proposed",
        "observation_scaling": scaling,
        "command": command or " ".join(sys.argv),
        "wall_time_s": wall,
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(),
        "versions": _versions(),
        "training": {"timesteps": int(model.num_timesteps), "episodes": len(rows),
                     "violations": recorder.violations, "interventions": recorder.interventions,
                     "last_episodes_mean_return": float(np.mean([r["return"] for r in last])) if last else None,
                     "last_episodes_violation_rate": float(np.mean([r["violations"] > 0 for r in last]))
                     if last else None},
        "evaluation": evaluation,
    }
    (out / "config.json").write_text(json.dumps(summary, indent=2) + "\n")
    return TrainResult(model, out, summary)
