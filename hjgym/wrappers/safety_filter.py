"""SafetyFilterWrapper: any policy's actions through a reachability filter, reported in ``info``."""

from __future__ import annotations

import time as _time
import warnings
from typing import Any

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from hjgym._jit import shared_jit
from hjgym.filters import BRANCHES, FILTER_PARAMS, Filter, filter_key, make_filter
from hjgym.filters.level import cached_safe_level, supports_level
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


def _tolerance(value) -> float:
    """``action_tolerance`` checked where the wrapper is built (a NaN one made every bound check pass)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not 0 <= value < np.inf:
        raise ValueError(f"action_tolerance must be a finite number >= 0; got {value!r}")
    return float(value)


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
    """The filter's control step: None (continuous time), a number of seconds, ``"env"`` (the
    environment's ``dt``) or ``"auto"`` (the default: ``dt`` when the environment has one, else
    continuous time)."""
    if step is None or isinstance(step, (int, float)) and not isinstance(step, bool):
        return step
    if step not in ("env", "auto"):
        raise ValueError(f"step must be None, a number of seconds, 'env' or 'auto'; got {step!r}")
    dt = getattr(env.unwrapped, "dt", None)
    if dt is None:
        if step == "auto":
            return None
        raise ValueError("step='env' needs an environment with a control step `dt` (seconds); pass step=<seconds>")
    return float(dt)


def _takes(spec, parameter: str) -> bool:
    """Whether the filter named ``spec`` has ``parameter`` (an unknown name: make_filter says so)."""
    return isinstance(spec, str) and parameter in FILTER_PARAMS.get(filter_key(spec), ())


def _progress_bar(description: str):
    """A ``callback(done, total)`` drawing a tqdm bar, opened on its first call."""
    bar = None

    def update(done, total):
        nonlocal bar
        if bar is None:
            from hjgym._progress import progress_bar

            bar = progress_bar(total=total, initial=done, desc=description, unit="state", leave=False, mininterval=1.0)
        else:
            bar.update(done - bar.n)

    return update


def _resolve_level(level, spec, source, step, env):
    """The filter's level c: a number, or ``"auto"`` (the default): the safe level of
    `hjgym.filters.level` for a sampled-data LR, SLR or SB on a time-invariant grid value function
    of a safety problem, or on any grid value function of a reach-avoid one (computed once, cached
    beside the value functions), else 0 (the paper's filters: continuous time, a liveness
    problem, a learned value function). Returns the level
    (None for filters without one) and the `SafeLevel` it came from, if any."""
    if not _takes(spec, "level"):
        if level not in (None, "auto"):
            raise ValueError(f"filter {spec!r} has no level; got level={level!r}")
        return None, None
    if level is None:
        return 0.0, None
    if level != "auto":
        if isinstance(level, bool) or not isinstance(level, (int, float, np.floating, np.integer)):
            raise ValueError(f"level must be a number or 'auto'; got {level!r}")
        return float(level), None
    if step is None or not supports_level(source.value_function, source.mode):
        return 0.0, None
    reach_avoid = source.mode == "reach_avoid"
    if source.target is None or (reach_avoid and source.obstacle is None):
        what = "obstacle function o(x, t)" if source.target is not None else "target function l(x)"
        warnings.warn(f"the environment gives no {what}, so the safe level cannot be checked; the filter runs at "
                      f"level 0 (pass {'obstacle' if source.target is not None else 'target'}=... or level=...)",
                      RuntimeWarning, stacklevel=4)
        return 0.0, None
    from hjgym._files import dynamics_fingerprint
    from hjgym.problems import cache_dir

    mismatch = getattr(env.unwrapped, "model_mismatch", None)
    solved_for = getattr(source.value_function, "metadata", {}).get("dynamics_fingerprint")
    if not mismatch and solved_for is not None and solved_for != dynamics_fingerprint(source.dynamics):
        mismatch = ("the value function was solved for other dynamics than the filter's (another disturbance "
                    "bound or other parameters)")
    if mismatch:  # before the level's computation, which may fail because of it
        warnings.warn(f"the safe level is checked for the filter's model, and here {mismatch}: it does not cover "
                      "that; add a margin with epsilon=... or a disturbance bound that covers it to the dynamics "
                      "the value function is solved for", RuntimeWarning, stacklevel=4)
    found = cached_safe_level(source.dynamics, source.value_function, source.target, step, cache_dir(),
                              progress=_progress_bar(f"safe level at step {step:g} s (once, then cached)"),
                              obstacle=source.obstacle if reach_avoid else None)
    if found.level is None:
        choose = ("level=<number below 0> (or level=0 with epsilon < 0)" if reach_avoid else
                  "level=<number> to choose one (the paper's filters: step=None, level=0)")
        raise ValueError(f"no safe level for this value function at the control step {step:g} s: "
                         f"{found.summary()}. Pass {choose}, or solve the value function on a finer grid"
                         + (f" (and note: {mismatch})" if mismatch else ""))
    return found.level, found


def _build_filter(spec, source, probe, *, step, level, **params):
    """The filter, its control step and level (see `_resolve_step`, `_resolve_level`), and the
    `SafeLevel` behind the level, for either wrapper."""
    if isinstance(spec, Filter):  # a filter object carries its own step and level
        if level not in (None, "auto"):
            raise ValueError("level applies to a filter given by name, not to a filter object")
        flt = _filter_from(spec, source, {**params, "step": None if step == "auto" else step})
        return flt, None
    step_s = _resolve_step(step, probe)
    if step == "auto" and not _takes(spec, "step"):  # none, cbf: no control step of their own
        step_s = None
    lvl, found = _resolve_level(level, spec, source, step_s, probe)
    return _filter_from(spec, source, {**params, "step": step_s, "level": lvl}), found


def _report(flt: Filter) -> dict[str, Any]:
    """The filter's control step and level, for ``info["safety_filter"]``."""
    level = getattr(flt, "level", None)
    return {"step": getattr(flt, "control_step", None), "level": None if level is None else float(level)}


def _compiled(flt: Filter):
    """The filter's decision as one jitted function of (arrays, x, u, t).

    The filter is split once into its arrays and its static rest; passing the arrays keeps the
    call cheap (no re-flattening or hashing of the module on every step, ~25 us instead of ~70
    us). The jitted function is shared (`hjgym._jit.shared_jit`) by the wrappers whose filters
    have equal static rests, so a new wrapper over the same kind of environment reuses the
    compilation.
    """
    params, static = eqx.partition(flt, eqx.is_array)

    def run(p, x, u, t):
        f = eqx.combine(p, static)
        applied, info = f(x, u, t)
        vf = getattr(f, "value_function", None)  # where V was evaluated outside its domain, say so
        inside = vf.in_domain(x) if vf is not None else jnp.ones(x.shape[:-1], bool)
        return applied, info, inside

    decide = shared_jit(("filter", static), lambda: jax.jit(run))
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
        step: ``"auto"`` (default: the environment's control step ``dt`` when it has one, else
            continuous time), ``"env"`` (``dt``, an error without one), seconds, or None (the
            paper's continuous-time filters). With a step the filter is sampled-data: it accounts
            for the zero-order hold over one step (see `hjgym.filters`).
        level: ``"auto"`` (default) or a number: the level c at which LR and SLR switch and SB
            settles (``epsilon`` is a margin on top). ``"auto"`` is the safe level of
            `hjgym.filters.level` for a sampled-data filter on a time-invariant grid value
            function of a safety problem, or the reach-avoid level (< 0) on a grid value function
            of a reach-avoid one (computed once per value function and step, then cached beside
            the value functions), and 0 otherwise. The paper's filters: ``step=None, level=0``.
        value_function, dynamics, mode, target, obstacle, state_fn, time_fn: override what the
            environment provides (see `hjgym.wrappers.protocol`).
        clip_actions: clip out-of-bounds nominal actions (reported as ``nominal_clipped``) instead
            of raising.
        report_time: write the filter's wall-clock time into ``info`` (``solve_time_s``); with
            False it is None, so that two identical steps give identical infos (Gymnasium's
            ``check_env`` compares them).

    Each step writes ``info["safety_filter"]``: ``nominal_action``, ``action`` (applied), ``value``,
    ``intervened``, ``branch``, ``fallback``, ``nominal_clipped``, ``in_domain`` (False where the
    state lies outside the value function's domain box: a grid V then errors or clamps as it was
    built to, a neural V is evaluated where it was never trained unless its ``with_options(
    out_of_domain="clamp" | "error")`` says otherwise), ``step`` and ``level`` (the
    filter's), ``solve_time_s``. ``safe_level`` holds the `SafeLevel` behind an automatic level.
    """

    def __init__(self, env: gym.Env, filter: str | Filter = "smooth_blending", *, gamma=None, epsilon=None,
                 gain=None, order=None, equality=None, step="auto", level="auto", value_function=None, dynamics=None,
                 mode=None, target=None, obstacle=None, state_fn=None, time_fn=None, clip_actions: bool = False,
                 action_tolerance: float = 1e-6, report_time: bool = True):
        gym.utils.RecordConstructorArgs.__init__(
            self, filter=filter, gamma=gamma, epsilon=epsilon, gain=gain, order=order, equality=equality, step=step,
            level=level, value_function=value_function, dynamics=dynamics, mode=mode, target=target,
            obstacle=obstacle, state_fn=state_fn, time_fn=time_fn, clip_actions=clip_actions,
            action_tolerance=action_tolerance, report_time=report_time)
        gym.Wrapper.__init__(self, env)
        self.report_time = report_time
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"SafetyFilterWrapper needs a Box action space; got {env.action_space}")
        needs_vf = not (isinstance(filter, Filter) or filter_key(filter) in ("cbf", "none"))
        self.source = resolve_source(env, dynamics=dynamics, value_function=value_function, mode=mode,
                                     state_fn=state_fn, time_fn=time_fn, target=target, obstacle=obstacle,
                                     need_value_function=needs_vf)
        self.filter, self.safe_level = _build_filter(filter, self.source, env, step=step, level=level, gamma=gamma,
                                                     epsilon=epsilon, gain=gain, order=order, equality=equality)
        self._report = _report(self.filter)
        if self.filter.dynamics.control_dim != int(np.prod(env.action_space.shape)):
            raise ValueError(f"the filter's dynamics have {self.filter.dynamics.control_dim} controls; the action "
                             f"space has shape {env.action_space.shape}")
        self.clip_actions = clip_actions
        self.action_tolerance = _tolerance(action_tolerance)
        self._decide = _compiled(self.filter)

    def step(self, action):
        nominal, clipped = validate_action(action, self.env.action_space, tolerance=self.action_tolerance,
                                           clip=self.clip_actions)
        x = self.source.state_fn(self.env)
        t = self.source.time_fn(self.env)
        started = _time.perf_counter()
        u, info, inside = self._decide(x, nominal.reshape(-1), np.float32(t))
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
            "in_domain": bool(inside),
            **self._report,
            "solve_time_s": elapsed if self.report_time else None,
        }
        return obs, reward, terminated, truncated, env_info


class VectorSafetyFilterWrapper(gym.vector.VectorWrapper, gym.utils.RecordConstructorArgs):
    """The filter for all sub-environments of a vector environment, in one batched call.

    States come from ``states_fn(vector_env) -> (num_envs, n)`` if given, else from the vector
    environment's ``model_states`` or ``states`` attribute (native vector environments), else from
    each sub-environment's ``model_state`` or ``state`` (``get_attr``; see the protocol).
    ``info["safety_filter"]`` holds arrays with one row per sub-environment. ``step`` and ``level``
    are the single wrapper's: by default the environment's ``dt`` (native vector environments have
    it) and the safe level.
    """

    def __init__(self, env: gym.vector.VectorEnv, filter: str | Filter = "smooth_blending", *, gamma=None,
                 epsilon=None, gain=None, order=None, equality=None, step="auto", level="auto", value_function=None,
                 dynamics=None, mode=None, target=None, obstacle=None, states_fn=None, times_fn=None,
                 clip_actions: bool = False, action_tolerance: float = 1e-6, report_time: bool = True):
        gym.utils.RecordConstructorArgs.__init__(
            self, filter=filter, gamma=gamma, epsilon=epsilon, gain=gain, order=order, equality=equality, step=step,
            level=level, value_function=value_function, dynamics=dynamics, mode=mode, target=target,
            obstacle=obstacle, states_fn=states_fn, times_fn=times_fn, clip_actions=clip_actions,
            action_tolerance=action_tolerance, report_time=report_time)
        gym.vector.VectorWrapper.__init__(self, env)
        self.report_time = report_time
        space = env.single_action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"VectorSafetyFilterWrapper needs a Box action space; got {space}")
        probe = _VectorProbe(env)
        needs_vf = not (isinstance(filter, Filter) or filter_key(filter) in ("cbf", "none"))
        self.source = resolve_source(probe, dynamics=dynamics, value_function=value_function, mode=mode,
                                     state_fn=lambda e: None, time_fn=lambda e: 0.0, target=target,
                                     obstacle=obstacle, need_value_function=needs_vf)
        self.filter, self.safe_level = _build_filter(filter, self.source, probe, step=step, level=level, gamma=gamma,
                                                     epsilon=epsilon, gain=gain, order=order, equality=equality)
        self._report = _report(self.filter)
        self.states_fn = states_fn or _default_states(env)
        self.times_fn = times_fn or _default_times
        self.clip_actions = clip_actions
        self.action_tolerance = _tolerance(action_tolerance)
        self._decide = _compiled(self.filter)

    def step(self, actions):
        space = self.env.single_action_space
        nominal, _ = validate_action(actions, space, tolerance=self.action_tolerance, clip=self.clip_actions,
                                     batch_shape=(self.num_envs,))
        xs = np.asarray(self.states_fn(self.env), np.float32).reshape(self.num_envs, -1)
        ts = np.asarray(self.times_fn(self.env), np.float32).reshape(self.num_envs)
        started = _time.perf_counter()
        u, info, inside = self._decide(xs, nominal.reshape(self.num_envs, -1), ts)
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
            "in_domain": np.asarray(inside),
            **self._report,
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
        for name in ("dynamics", "reach_mode", "target_function", "obstacle_function", "dt", "model_mismatch"):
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
    """``vec_env -> states (N, n)``, the attribute chosen once: the native vector environment's
    ``model_states`` or ``states``, else each sub-environment's ``model_state`` or ``state``."""
    base = vec_env.unwrapped
    for name in ("model_states", "states"):  # the filter model's coordinates where they differ
        if hasattr(base, name):
            return lambda e: np.asarray(getattr(e.unwrapped, name))
    try:
        vec_env.get_attr("model_state")
        name = "model_state"
    except AttributeError:
        name = "state"
    return lambda e: np.stack([np.asarray(s) for s in e.get_attr(name)])


def _default_times(vec_env):
    base = vec_env.unwrapped
    if hasattr(base, "times"):
        return np.asarray(base.times)
    try:
        return np.asarray(vec_env.get_attr("time"), np.float32)
    except Exception:  # noqa: BLE001 - sub-environments without a clock: time-invariant filters
        return np.zeros(vec_env.num_envs, np.float32)
