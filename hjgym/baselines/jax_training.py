"""``hjgym train --backend jax``: PPO or SAC in JAX with the safety filter inside the compiled loop.

The same `TrainConfig` as the stable-baselines3 path (`hjgym.baselines.training`), the same
filter (built by the wrappers' code: sampled-data at the env's ``dt``, the certified safe level),
the same evaluation of the final policy through `SafetyFilterWrapper` with and without the filter;
what differs is who steps and learns: `hjgym.wrappers.functional.FilteredEnv` vmapped over
``n_envs`` environments and `hjgym.baselines.jax_ppo` (on-policy) or `hjgym.baselines.jax_sac`
(off-policy). No torch or stable-baselines3.

Each algorithm's module has the same face, which is all this module uses: ``Config`` (its settings,
with ``planned_steps`` and ``round_steps``/``round_text``: the steps it trains and how they come
about), ``train(env, config, progress=...)``, ``save_policy``, ``load_policy``, ``controller(model,
meta, name)``, ``config_dict`` and ``UPDATE_FIELDS`` (its columns of updates.csv).

Outputs (in ``out_dir``): ``policy.npz`` (the policy network: arrays and a checked header, no
pickles), ``config.json`` (as the SB3 path writes it, with ``"backend": "jax"`` and the
algorithm's settings) and ``updates.csv`` (one row per PPO update or SAC chunk: steps so far,
violations, episodes, successes, the share of filtered steps, mean return, losses, wall time).
`hjgym.baselines.load_agent` loads the folder as a controller, as it loads an SB3 agent.
"""

from __future__ import annotations

import csv
import importlib
import io
import time
from pathlib import Path

import gymnasium as gym

from hjgym._files import atomic_write_bytes
from hjgym.baselines.sb3 import JAX_LEARNERS as LEARNERS
from hjgym.baselines.train_setup import (
    TrainConfig,
    TrainResult,
    config_record,
    evaluate_final,
    training_value_function,
    write_summary,
)

__all__ = ["LEARNERS", "learner", "learner_config", "train_jax"]

def learner(algo: str):
    """The module of the jax backend's ``algo`` (see the module's text), or a ValueError naming the choices."""
    if algo not in LEARNERS:
        raise ValueError(f"the jax backend has no {algo!r}; expected one of {sorted(LEARNERS)}")
    return importlib.import_module(LEARNERS[algo])


def learner_config(config: TrainConfig):
    """The algorithm's ``Config`` of a `TrainConfig`: its steps, envs and seed, and ``algo_kwargs``
    for the algorithm's own settings (a ValueError names an unknown one)."""
    from dataclasses import fields

    cls = learner(config.algo).Config
    names = {f.name for f in fields(cls)} - {"total_steps", "num_envs", "seed"}
    unknown = sorted(set(config.algo_kwargs) - names)
    if unknown:
        raise ValueError(f"unknown {config.algo.upper()} settings {unknown} for the jax backend; expected some of "
                         f"{sorted(names)}")
    return cls(total_steps=config.steps, num_envs=config.n_envs, seed=config.seed, **config.algo_kwargs)


def train_jax(config: TrainConfig, out_dir, *, progress: bool = True, command: str | None = None,
              value_function=None) -> TrainResult:
    """Train ``config.algo`` in JAX on ``config.env_id`` under ``config.filter``; save and return it
    (see the module)."""
    from hjgym.wrappers.functional import make_filtered

    if config.backend != "jax":
        raise ValueError(f"train_jax runs the jax backend; the config asks for {config.backend!r}")
    module = learner(config.algo)
    settings = learner_config(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    vf = value_function if value_function is not None else training_value_function(config, progress=progress)
    kwargs = dict(config.env_kwargs)
    if vf is not None:
        kwargs["value_function"] = vf
    env = gym.make(config.env_id, **kwargs)
    params = {"gamma": config.gamma, "epsilon": config.epsilon}
    filtered = make_filtered(env, config.filter, **{k: v for k, v in params.items() if v is not None})
    env.close()
    bar = None
    if progress:
        from hjgym._progress import progress_bar

        bar = progress_bar(total=settings.planned_steps, unit="step", desc=f"training ({config.algo}, jax)",
                           dynamic_ncols=True)

    def report(i, row):
        if bar is not None:
            bar.update(row["steps"] - bar.n)
            bar.set_postfix(violations=int(row["violations"]), episodes=int(row["episodes"]), refresh=False)

    started = time.perf_counter()
    model, history = module.train(filtered, settings, progress=report)
    wall = time.perf_counter() - started
    if bar is not None:
        bar.close()
    base = filtered.env
    meta = {"train": config_record(config), config.algo: module.config_dict(settings), "backend": "jax",
            "action_low": base.action_low.tolist(), "action_high": base.action_high.tolist()}
    module.save_policy(model, out / "policy.npz", meta)
    table = io.StringIO()
    writer = csv.DictWriter(table, fieldnames=module.UPDATE_FIELDS)
    writer.writeheader()
    for i, row in enumerate(history):
        writer.writerow({"update": i, **{k: row[k] for k in module.UPDATE_FIELDS if k != "update"}})
    atomic_write_bytes(out / "updates.csv", table.getvalue().encode())

    controller = module.controller(model, meta)
    last = history[-min(len(history), 5):]
    ended = sum(r["episodes"] for r in last)
    training = {"timesteps": int(history[-1]["steps"]), "updates": len(history),
                "episodes": int(sum(r["episodes"] for r in history)),
                "violations": float(sum(r["violations"] for r in history)),
                "interventions": int(round(sum(r["interventions"] * settings.round_steps for r in history))),
                "steps_per_s": history[-1]["steps"] / wall,
                "last_updates_success_rate": sum(r["successes"] for r in last) / ended if ended else None}
    summary = write_summary(out, config, command=command, wall=wall,
                            scaling={"low": base.obs_low.tolist(), "high": base.obs_high.tolist()},
                            training=training, evaluation=evaluate_final(controller, config, vf),
                            backend="jax", **{config.algo: module.config_dict(settings)})
    return TrainResult(model, out, summary)
