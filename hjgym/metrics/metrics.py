"""The per-episode metrics of the paper's comparisons (sections IV-E and V-E), on plain arrays.

An episode of K control steps of length delta (the environment's ``dt``, the zero-order-hold
step of section VII-A) visits the states x_0 (after reset), x_1, ..., x_K and applies the actions
u_0, ..., u_{K-1}; u_k is held over [k delta, (k + 1) delta). The metrics:

* ``min_distance`` -- min_{k=0..K} l(x_k), the environment's ``info["signed_distance"]``. Safety:
  the minimum signed distance to the obstacles (negative: the robot penetrated one). Liveness:
  the minimum signed distance to the target set (<= 0 once it is reached; the paper's "minimum
  distance to the target set" is max(min_distance, 0)).
* ``total_cost`` -- sum_{k} c_k with c_k = -r_k, minus the environment's reward: the objective
  that the environment's nominal controller minimises, already integrated over the step
  (Dubins, blimp: ||p_k - goal|| delta; rocket: the paper's MPC cost
  (||u_k|| + sqrt((|y|-20)^2 + (|z|-20)^2)) delta).
* ``control_energy`` -- sum_{k=0}^{K-1} ||u_k||^2 delta.
* ``jerk_energy`` -- sum_{k=1}^{K-1} ||(u_k - u_{k-1}) / delta||^2 delta (the first action has no
  predecessor and contributes nothing).
* computation time per step, for the nominal controller and for the filter separately: mean,
  95th percentile (linear interpolation, numpy's default) and max over the K steps, in seconds.
* ``success`` -- liveness: the target was reached; safety: the goal was reached and no step
  violated the constraint.
* ``violations`` -- the number of steps whose constraint cost c'_k (the environment's
  ``info["cost"]``, Safety-Gymnasium's convention) is positive: steps that end in collision for
  safety; for the rocket, the step that ends an episode without landing.
* ``intervention_fraction`` -- the fraction of the K steps on which the applied action differed
  from the nominal one (``info["safety_filter"]["intervened"]``); ``fallback_fraction`` the
  fraction on which the filter's projection set was empty and it fell back to pi*.

This module is pure numpy: no gymnasium, JAX or torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from hjgym._modes import check_mode

__all__ = ["EpisodeMetrics", "TimingStats", "control_energy", "episode_metrics", "jerk_energy", "min_distance",
           "timing_stats"]



@dataclass(frozen=True)
class TimingStats:
    """Wall-clock seconds per step: mean, 95th percentile and max (0 for an empty episode)."""

    mean: float
    p95: float
    max: float


@dataclass(frozen=True)
class EpisodeMetrics:
    """The metrics of one episode (see the module docstring for their definitions)."""

    steps: int
    duration_s: float
    success: bool
    min_distance: float
    total_cost: float
    control_energy: float
    jerk_energy: float
    violations: int
    intervention_fraction: float
    fallback_fraction: float
    nominal_time: TimingStats
    filter_time: TimingStats

    def to_dict(self) -> dict:
        """Flat: ``nominal_time`` becomes ``nominal_time_mean_s``, ``nominal_time_p95_s``, ..."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, TimingStats):
                out.update({f"{f.name}_{k}_s": v for k, v in asdict(value).items()})
            else:
                out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> EpisodeMetrics:
        kwargs = {}
        for f in fields(cls):
            if f.name in ("nominal_time", "filter_time"):
                kwargs[f.name] = TimingStats(*(float(data[f"{f.name}_{k}_s"]) for k in ("mean", "p95", "max")))
            else:
                kwargs[f.name] = data[f.name]
        kwargs["steps"], kwargs["violations"] = int(kwargs["steps"]), int(kwargs["violations"])
        kwargs["success"] = bool(kwargs["success"])
        return cls(**kwargs)


def _actions(actions) -> np.ndarray:
    u = np.asarray(actions, np.float64)
    if u.ndim == 1:
        u = u[:, None]
    if u.ndim != 2:
        raise ValueError(f"actions must have shape (K,) or (K, m); got {u.shape}")
    return u


def _dt(dt: float) -> float:
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"the control step delta must be > 0 seconds; got {dt}")
    return float(dt)


def control_energy(actions, dt: float) -> float:
    """sum_k ||u_k||^2 delta over the actions (K, m) (or (K,) for one control)."""
    u = _actions(actions)
    return float(np.sum(u * u) * _dt(dt))


def jerk_energy(actions, dt: float) -> float:
    """sum_{k>=1} ||(u_k - u_{k-1}) / delta||^2 delta = sum ||u_k - u_{k-1}||^2 / delta."""
    u = _actions(actions)
    dt = _dt(dt)
    if len(u) < 2:
        return 0.0
    du = np.diff(u, axis=0) / dt
    return float(np.sum(du * du) * dt)


def min_distance(signed_distance) -> float:
    """min_k l(x_k) over the visited states (x_0 included)."""
    d = np.asarray(signed_distance, np.float64).reshape(-1)
    if d.size == 0:
        raise ValueError("min_distance needs at least one state's signed distance")
    return float(np.min(d))


def timing_stats(seconds) -> TimingStats:
    """Mean, 95th percentile and max of per-step times (zeros for none)."""
    t = np.asarray(seconds, np.float64).reshape(-1)
    if t.size == 0:
        return TimingStats(0.0, 0.0, 0.0)
    return TimingStats(float(np.mean(t)), float(np.percentile(t, 95)), float(np.max(t)))


def episode_metrics(*, dt: float, mode: str, signed_distance, step_cost, actions, reached, constraint_cost,
                    nominal_times=None, filter_times=None, intervened=None, fallback=None) -> EpisodeMetrics:
    """The metrics of one episode of K steps.

    Args:
        dt: the control step delta (seconds).
        mode: ``"safety"``, ``"liveness"`` or ``"reach_avoid"`` (decides what success means:
            reaching the target in liveness; reaching the goal without a violation otherwise).
        signed_distance: l(x_k) for k = 0..K (K + 1 values; x_0 is the state after reset).
        step_cost: c_k = -r_k for k = 0..K-1, the environment's per-step objective.
        actions: the applied actions u_k, (K, m).
        reached: per step, whether x_{k+1} is in the goal (safety) or target set (liveness, reach-avoid) (K,).
        constraint_cost: the environment's constraint cost of each step (K,), > 0 on a violation.
        nominal_times, filter_times: seconds spent in the nominal controller and in the filter
            on each step (K,); None for none.
        intervened, fallback: the filter's flags per step (K,); None means never.
    """
    check_mode(mode)
    u = _actions(actions) if len(np.asarray(actions)) else np.zeros((0, 1))
    steps = len(u)
    dt = _dt(dt)
    d = np.asarray(signed_distance, np.float64).reshape(-1)
    if d.size != steps + 1:
        raise ValueError(f"signed_distance needs K + 1 = {steps + 1} values (x_0..x_K); got {d.size}")

    def per_step(name, values, default):
        a = np.full(steps, default) if values is None else np.asarray(values).reshape(-1)
        if a.size != steps:
            raise ValueError(f"{name} needs K = {steps} values; got {a.size}")
        return a

    cost = per_step("step_cost", step_cost, 0.0).astype(np.float64)
    hit = per_step("reached", reached, False).astype(bool)
    bad = per_step("constraint_cost", constraint_cost, 0.0).astype(np.float64) > 0
    flags = per_step("intervened", intervened, False).astype(bool)
    falls = per_step("fallback", fallback, False).astype(bool)
    violations = int(np.sum(bad))
    success = bool(hit.any()) if mode == "liveness" else bool(hit.any() and violations == 0)

    def frac(a):
        return float(np.mean(a)) if steps else 0.0

    return EpisodeMetrics(
        steps=steps,
        duration_s=steps * dt,
        success=success,
        min_distance=min_distance(d),
        total_cost=float(np.sum(cost)),
        control_energy=control_energy(u, dt) if steps else 0.0,
        jerk_energy=jerk_energy(u, dt) if steps else 0.0,
        violations=violations,
        intervention_fraction=frac(flags),
        fallback_fraction=frac(falls),
        nominal_time=timing_stats(per_step("nominal_times", nominal_times, 0.0)),
        filter_time=timing_stats(per_step("filter_times", filter_times, 0.0)),
    )
