"""Running one filtered episode and measuring it (the only part of the harness that steps an env).

The environment is a `SafetyFilterWrapper` around an hjgym environment (or any environment that
reports ``signed_distance``, ``cost`` and ``is_success`` in ``info``). The nominal controller's
time is measured here, around its call; the filter's is the wrapper's
``info["safety_filter"]["solve_time_s"]``. Nothing here imports gymnasium itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from hjgym.controllers import reset_controller
from hjgym.metrics.metrics import EpisodeMetrics, episode_metrics

__all__ = ["Trace", "run_episode", "warm_up"]


@dataclass(frozen=True)
class Trace:
    """What happened at every step of one episode, for figures: K steps, K + 1 states."""

    time: np.ndarray  # (K + 1,) seconds
    state: np.ndarray  # (K + 1, n) true states
    action: np.ndarray  # (K, m) applied
    nominal_action: np.ndarray  # (K, m)
    intervened: np.ndarray  # (K,) bool
    value: np.ndarray  # (K,) V(x_k) as the filter saw it
    signed_distance: np.ndarray  # (K + 1,)

    def save(self, path) -> None:
        """Atomically (a temporary file, then a rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **{f.name: getattr(self, f.name) for f in fields(self)})
        tmp.replace(path)

    @classmethod
    def load(cls, path) -> Trace:
        with np.load(path) as data:
            return cls(**{f.name: np.asarray(data[f.name]) for f in fields(cls)})


def _options(start_state):
    return None if start_state is None else {"state": np.asarray(start_state, np.float64)}


def warm_up(env, controller, seed: int = 0, start_state=None) -> None:
    """One step with everything compiled that an episode compiles (the filter's and the
    nominal's JIT), so that the first measured step is not a compilation. The episodes that
    follow start with ``reset(seed)``, so this changes none of their results."""
    obs, _ = env.reset(seed=seed, options=_options(start_state))
    reset_controller(controller, seed)
    action = np.asarray(controller(obs), np.float32).reshape(env.action_space.shape)
    env.step(action)


def outcome_of(info: dict, terminated: bool, truncated: bool, collided: bool) -> str:
    if info.get("is_success"):
        return "success" if not collided else "success_after_collision"
    if terminated:
        if info.get("collision"):
            return "collision"
        if info.get("out_of_arena"):
            return "out_of_arena"
        return "terminated"
    return "truncated" if truncated else "max_steps"


def run_episode(env, controller, *, seed: int, start_state=None, max_steps: int | None = None,
                record: bool = False) -> tuple[EpisodeMetrics, str, Trace | None]:
    """Run one episode of ``controller`` through the filtered ``env`` from ``reset(seed=seed)``
    (and ``options={"state": start_state}`` if given), until it terminates, truncates or reaches
    ``max_steps``. Returns the metrics, how it ended (``"success"``, ``"collision"``,
    ``"out_of_arena"``, ``"truncated"``, ...) and, if ``record``, its `Trace`."""
    base = env.unwrapped
    mode = getattr(base, "reach_mode", "safety")
    dt = float(base.dt)
    obs, info = env.reset(seed=seed, options=_options(start_state))
    reset_controller(controller, seed)
    shape = env.action_space.shape
    distances = [float(info["signed_distance"])]
    states = [np.asarray(base.state, np.float64)] if record else None
    actions, nominals, step_cost, reached, violated = [], [], [], [], []
    t_nominal, t_filter, intervened, fallback, values = [], [], [], [], []
    terminated = truncated = False
    collided = False
    steps = 0
    while not (terminated or truncated) and (max_steps is None or steps < max_steps):
        started = time.perf_counter()
        action = controller(obs)
        t_nominal.append(time.perf_counter() - started)
        action = np.asarray(action, np.float32).reshape(shape)
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
        sf = info["safety_filter"]
        actions.append(np.asarray(sf["action"], np.float64).reshape(-1))
        nominals.append(np.asarray(sf["nominal_action"], np.float64).reshape(-1))
        t_filter.append(float(sf["solve_time_s"] or 0.0))
        intervened.append(bool(sf["intervened"]))
        fallback.append(bool(sf["fallback"]))
        values.append(float(sf["value"]))
        step_cost.append(-float(reward))
        reached.append(bool(info.get("is_success", False)))
        violated.append(float(info.get("cost", 0.0)))
        collided = collided or bool(info.get("collision", False))
        distances.append(float(info["signed_distance"]))
        if record:
            states.append(np.asarray(base.state, np.float64))
    m = len(np.zeros(shape).reshape(-1))
    u = np.array(actions).reshape(-1, m)
    metrics = episode_metrics(dt=dt, mode=mode, signed_distance=distances, step_cost=step_cost, actions=u,
                              reached=reached, constraint_cost=violated, nominal_times=t_nominal,
                              filter_times=t_filter, intervened=intervened, fallback=fallback)
    trace = None
    if record:
        trace = Trace(time=np.arange(steps + 1) * dt, state=np.array(states), action=u,
                      nominal_action=np.array(nominals).reshape(-1, m), intervened=np.array(intervened, bool),
                      value=np.array(values), signed_distance=np.array(distances))
    return metrics, outcome_of(info, terminated, truncated, collided), trace
