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
import time
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from hjgym._machine import machine_info
from hjgym.baselines.sb3 import ObservationScaler, algorithm_class
from hjgym.baselines.train_setup import (
    ALGO_DEFAULTS,
    TrainConfig,
    TrainResult,
    _intervened,
    evaluate_final,
    evaluate_policy,
    make_training_env,
    resolve_env_id,
    train_command,
    training_value_function,
    write_summary,
)

__all__ = ["ALGO_DEFAULTS", "SafetyRecorder", "TrainConfig", "TrainResult", "evaluate_policy",
           "machine_info", "make_training_env", "resolve_env_id", "train", "train_command", "training_value_function"]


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


def train(config: TrainConfig, out_dir, *, progress: bool = True, command: str | None = None,
          value_function=None) -> TrainResult:
    """Train ``config.algo`` on ``config.env_id`` under ``config.filter``; save and return it. A config
    with ``backend="jax"`` is trained by `hjgym.baselines.jax_training.train_jax` instead."""
    if config.backend == "jax":
        from hjgym.baselines.jax_training import train_jax

        return train_jax(config, out_dir, progress=progress, command=command, value_function=value_function)
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    vf = value_function if value_function is not None else training_value_function(config, progress=progress)
    vec = make_vec_env(lambda: make_training_env(config, vf), n_envs=config.n_envs, seed=config.seed)
    kwargs = {**ALGO_DEFAULTS[config.algo], **config.algo_kwargs}
    model = algorithm_class(config.algo)("MlpPolicy", vec, seed=config.seed, device="cpu", verbose=0, **kwargs)
    # a logger with no outputs: SB3's default makes an empty /tmp/SB3-<date> folder on every learn
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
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
    rows = recorder.rows
    last = rows[-min(len(rows), 20):]
    training = {"timesteps": int(model.num_timesteps), "episodes": len(rows),
                "violations": recorder.violations, "interventions": recorder.interventions,
                "last_episodes_mean_return": float(np.mean([r["return"] for r in last])) if last else None,
                "last_episodes_violation_rate": float(np.mean([r["violations"] > 0 for r in last]))
                if last else None}
    summary = write_summary(out, config, command=command, wall=wall, scaling=scaling, training=training,
                            evaluation=evaluate_final(controller, config, vf))
    return TrainResult(model, out, summary)
