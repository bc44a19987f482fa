"""SafetyFilterWrapper: any policy's actions through a reachability filter, reported in ``info``."""

from __future__ import annotations

import time as _time
from typing import Any

import equinox as eqx
import gymnasium as gym
import jax
import numpy as np

from hjgym._jit import shared_jit
from hjgym.filters import BRANCHES, Filter, make_filter
from hjgym.wrappers.protocol import resolve_source

__all__ = ["SafetyFilterWrapper", "VectorSafetyFilterWrapper", "validate_action"]


def validate_action(action, space: gym.spaces.Box, *, tolerance: float = 1e-6, clip: bool = False,
                    batch_shape: tuple[int, ...] = ()) -> tuple[np.ndarray, bool]:
    """Check an action against a Box space; return it as float32 and whether it was clipped.

    Raises a ValueError that names the bad value for a wrong shape, a non-numeric dtype, NaN or
    inf, or (unless ``clip``) a component outside the bounds by more than ``tolerance``.
    """
    try:
        a = np.asarray(action)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise ValueError(f"action {action!r} is not an array") from exc
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"action {action!r} has dtype {a.dtype}; expected a real number array")
    expected = (*batch_shape, *space.shape)
    if a.shape != expected:
        raise ValueError(f"action {action!r} has shape {a.shape}; expected {expected}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action {action!r} contains NaN or inf")
    a = a.astype(np.float32)
    low, high = space.low.astype(np.float32), space.high.astype(np.float32)
    span = np.maximum(high - low, 1.0)
    outside = (a < low - tolerance * span) | (a > high + tolerance * span)
    if np.any(outside) and not clip:
        raise ValueError(f"action {action!r} lies outside the action space [{low}, {high}] "
                         f"(pass clip_actions=True to clip and report it instead)")
    clipped = bool(np.any(outside))
    return np.clip(a, low, high), clipped


def _filter_from(spec, source, params) -> Filter:
    if isinstance(spec, Filter):
        if any(v is not None for v in params.values()):
            raise ValueError(f"filter parameters {sorted(k for k, v in params.items() if v is not None)} "
                             "apply to a filter given by name, not to a filter object")
        return spec
    if not isinstance(spec, str):
        raise ValueError(f"filter must be a name or a hjgym.filters.Filter; got {spec!r}")
    return make_filter(spec, source.dynamics, source.value_function, mode=source.mode, target=source.target,
                       **params)


def _resolve_step(step, env):
    """The filter's control step: None, a number of seconds, or "env" (the environment's ``dt``)."""
    if step is None or isinstance(step, (int, float)) and not isinstance(step, bool):
        return step
    if step != "env":
        raise ValueError(f"step must be None, a number of seconds or 'env'; got {step!r}")
    dt = getattr(env.unwrapped, "dt", None)
    if dt is None:
        raise ValueError("step='env' needs an environment with a control step `dt` (seconds); pass step=<seconds>")
    return float(dt)


def _compiled(flt: Filter):
    """The filter's decision as one jitted function of (arrays, x, u, t).

    The filter is split once into its arrays and its static rest; passing the arrays keeps the
    call cheap (no re-flattening or hashing of the module on every step, ~25 us instead of ~70
    us). The jitted function is shared (`hjgym._jit.shared_jit`) by the wrappers whose filters
    have equal static rests, so a new wrapper over the same kind of environment reuses the
    compilation.
    """
    params, static = eqx.partition(flt, eqx.is_array)
    decide = shared_jit(("filter", static), lambda: jax.jit(lambda p, x, u, t: eqx.combine(p, static)(x, u, t)))
    return lambda x, u, t: decide(params, x, u, t)


def _host_info(info) -> dict[str, Any]:
    return jax.tree_util.tree_map(np.asarray, dict(
        value=info.value, intervened=info.intervened, branch=info.branch, fallback=info.fallback,
        constraint=info.constraint))


class SafetyFilterWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Filter every action of a policy through a safety or liveness filter.

    Args:
        env: the environment (an hjgym environment, or any environment given ``dynamics``,
            ``value_function`` and ``state_fn``).
        filter: a name (``"smooth_blending"``, ``"least_restrictive"``, ``"smooth_least_restrictive"``,
            ``"cbf"``, ``"reach"``, ``"none"``) or a `hjgym.filters.Filter`.
        gamma, epsilon, gain, order, equality: the named filter's parameters (see `make_filter`).
        step: None (default: the paper's continuous-time filters), seconds, or ``"env"`` (the
            environment's control step ``dt``): a sampled-data filter that accounts for the
            zero-order hold over one step (see `hjgym.filters`; with it LR, SLR and SB with a
            margin, and SB without one, keep the Dubins car out of the obstacles in the tests).
        value_function, dynamics, mode, target, state_fn, time_fn: override what the environment
            provides (see `hjgym.wrappers.protocol`).
        clip_actions: clip out-of-bounds nominal actions (reported as ``nominal_clipped``) instead
            of raising.
        report_time: write the filter's wall-clock time into ``info`` (``solve_time_s``); with
            False it is None, so that two identical steps give identical infos (Gymnasium's
            ``check_env`` compares them).

    Each step writes ``info["safety_filter"]``: ``nominal_action``, ``action`` (applied), ``value``,
    ``intervened``, ``branch``, ``fallback``, ``nominal_clipped``, ``solve_time_s``.
    """

    def __init__(self, env: gym.Env, filter: str | Filter = "smooth_blending", *, gamma=None, epsilon=None,
                 gain=None, order=None, equality=None, step=None, value_function=None, dynamics=None, mode=None,
                 target=None, state_fn=None, time_fn=None, clip_actions: bool = False, action_tolerance: float = 1e-6,
                 report_time: bool = True):
        gym.utils.RecordConstructorArgs.__init__(
            self, filter=filter, gamma=gamma, epsilon=epsilon, gain=gain, order=order, equality=equality, step=step,
            value_function=value_function, dynamics=dynamics, mode=mode, target=target, state_fn=state_fn,
            time_fn=time_fn, clip_actions=clip_actions, action_tolerance=action_tolerance, report_time=report_time)
        gym.Wrapper.__init__(self, env)
        self.report_time = report_time
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"SafetyFilterWrapper needs a Box action space; got {env.action_space}")
        needs_vf = not (isinstance(filter, Filter) or filter in ("cbf", "none"))
        self.source = resolve_source(env, dynamics=dynamics, value_function=value_function, mode=mode,
                                     state_fn=state_fn, time_fn=time_fn, target=target,
                                     need_value_function=needs_vf)
        params = dict(gamma=gamma, epsilon=epsilon, gain=gain, order=order, equality=equality,
                      step=_resolve_step(step, env))
        self.filter = _filter_from(filter, self.source, params)
        if self.filter.dynamics.control_dim != int(np.prod(env.action_space.shape)):
            raise ValueError(f"the filter's dynamics have {self.filter.dynamics.control_dim} controls; the action "
                             f"space has shape {env.action_space.shape}")
        self.clip_actions = clip_actions
        self.action_tolerance = action_tolerance
        self._decide = _compiled(self.filter)

    def step(self, action):
        nominal, clipped = validate_action(action, self.env.action_space, tolerance=self.action_tolerance,
                                           clip=self.clip_actions)
        x = self.source.state_fn(self.env)
        t = self.source.time_fn(self.env)
        started = _time.perf_counter()
        u, info = self._decide(x, nominal.reshape(-1), np.float32(t))
        u = np.asarray(u)
        host = _host_info(info)
        elapsed = _time.perf_counter() - started
        applied = u.reshape(self.env.action_space.shape).astype(self.env.action_space.dtype)
        obs, reward, terminated, truncated, env_info = self.env.step(applied)
        env_info = dict(env_info)
        env_info["safety_filter"] = {
            "nominal_action": np.asarray(action, dtype=np.float32).reshape(self.env.action_space.shape),
            "action": applied,
            "value": float(host["value"]),
            "intervened": bool(host["intervened"]) or clipped,
            "branch": BRANCHES[int(host["branch"])],
            "fallback": bool(host["fallback"]),
            "nominal_clipped": clipped,
            "solve_time_s": elapsed if self.report_time else None,
        }
        return obs, reward, terminated, truncated, env_info


class VectorSafetyFilterWrapper(gym.vector.VectorWrapper, gym.utils.RecordConstructorArgs):
    """The filter for all sub-environments of a vector environment, in one batched call.

    States come from ``states_fn(vector_env) -> (num_envs, n)`` if given, else from the vector
    environment's ``states`` attribute (native vector environments), else from each
    sub-environment's ``state`` (``get_attr``). ``info["safety_filter"]`` holds arrays with one
    row per sub-environment.
    """

    def __init__(self, env: gym.vector.VectorEnv, filter: str | Filter = "smooth_blending", *, gamma=None,
                 epsilon=None, gain=None, order=None, equality=None, step=None, value_function=None, dynamics=None,
                 mode=None, target=None, states_fn=None, times_fn=None, clip_actions: bool = False,
                 action_tolerance: float = 1e-6, report_time: bool = True):
        gym.utils.RecordConstructorArgs.__init__(
            self, filter=filter, gamma=gamma, epsilon=epsilon, gain=gain, order=order, equality=equality, step=step,
            value_function=value_function, dynamics=dynamics, mode=mode, target=target, states_fn=states_fn,
            times_fn=times_fn, clip_actions=clip_actions, action_tolerance=action_tolerance, report_time=report_time)
        gym.vector.VectorWrapper.__init__(self, env)
        self.report_time = report_time
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"VectorSafetyFilterWrapper needs a Box action space; got {space}")
        probe = _VectorProbe(env)
        needs_vf = not (isinstance(filter, Filter) or filter in ("cbf", "none"))
        self.source = resolve_source(probe, dynamics=dynamics, value_function=value_function, mode=mode,
                                     state_fn=lambda e: None, time_fn=lambda e: 0.0, target=target,
                                     need_value_function=needs_vf)
        self.filter = _filter_from(filter, self.source, dict(gamma=gamma, epsilon=epsilon, gain=gain, order=order,
                                                              equality=equality, step=_resolve_step(step, probe)))
        self.states_fn = states_fn or _default_states
        self.times_fn = times_fn or _default_times
        self.clip_actions = clip_actions
        self.action_tolerance = action_tolerance
        self._decide = _compiled(self.filter)

    def step(self, actions):
        space = self.env.single_action_space
        nominal, _ = validate_action(actions, space, tolerance=self.action_tolerance, clip=self.clip_actions,
                                     batch_shape=(self.num_envs,))
        xs = np.asarray(self.states_fn(self.env), np.float32).reshape(self.num_envs, -1)
        ts = np.asarray(self.times_fn(self.env), np.float32).reshape(self.num_envs)
        started = _time.perf_counter()
        u, info = self._decide(xs, nominal.reshape(self.num_envs, -1), ts)
        u = np.asarray(u)
        host = _host_info(info)
        elapsed = _time.perf_counter() - started
        applied = u.reshape(self.num_envs, *space.shape).astype(space.dtype)
        requested = np.asarray(actions, np.float32).reshape(applied.shape)
        row_clipped = np.any(requested != nominal.reshape(applied.shape), axis=tuple(range(1, applied.ndim)))
        obs, rewards, terminations, truncations, infos = self.env.step(applied)
        infos = dict(infos)
        infos["safety_filter"] = {
            "nominal_action": requested,
            "action": applied,
            "value": host["value"],
            "intervened": host["intervened"] | row_clipped,
            "branch": np.array([BRANCHES[int(b)] for b in host["branch"]]),
            "fallback": host["fallback"],
            "nominal_clipped": row_clipped,
            "solve_time_s": elapsed if self.report_time else None,
        }
        return obs, rewards, terminations, truncations, infos


class _VectorProbe:
    """Lets `resolve_source` read the protocol from a vector environment's first sub-environment."""

    def __init__(self, vec_env):
        base = vec_env.unwrapped
        if hasattr(base, "dynamics"):
            self.unwrapped = base
        elif hasattr(base, "envs"):
            self.unwrapped = base.envs[0].unwrapped
        else:
            self.unwrapped = _Attrs(vec_env)


class _Attrs:
    """Reads protocol attributes of an async vector environment's first sub-environment."""

    def __init__(self, vec_env):
        for name in ("dynamics", "reach_mode", "target_function"):
            try:
                setattr(self, name, vec_env.get_attr(name)[0])
            except Exception:  # noqa: BLE001 - an attribute the sub-environment does not have
                pass
        try:
            self._vf = vec_env.call("value_function")[0]
        except Exception:  # noqa: BLE001
            self._vf = None

    def value_function(self):
        return self._vf


def _default_states(vec_env):
    base = vec_env.unwrapped
    if hasattr(base, "states"):
        return np.asarray(base.states)
    return np.stack([np.asarray(s) for s in vec_env.get_attr("state")])


def _default_times(vec_env):
    base = vec_env.unwrapped
    if hasattr(base, "times"):
        return np.asarray(base.times)
    try:
        return np.asarray(vec_env.get_attr("time"), np.float32)
    except Exception:  # noqa: BLE001 - sub-environments without a clock: time-invariant filters
        return np.zeros(vec_env.num_envs, np.float32)
