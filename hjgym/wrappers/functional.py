"""A safety filter inside a pure JAX environment: the filtered step as one jittable function.

`FilteredEnv` composes a `hjgym.filters.Filter` with a `hjgym.envs.functional.FunctionalEnv`:
its step is ``filter(x, u_nom, t)`` followed by the environment's step, so a filtered episode, a
batch of thousands of them (``jax.vmap``) or a training loop runs as one compiled program. The
filter is built as `hjgym.wrappers.SafetyFilterWrapper` builds it (`make_filtered`: the same names,
parameters and defaults -- sampled-data at the environment's ``dt`` with the certified safe level),
so it takes the same decisions as the wrapper on the same states (to float32 rounding).

Example::

    import jax, jax.numpy as jnp
    from hjgym.envs.functional import step
    from hjgym.wrappers.functional import make_filtered

    env = make_filtered("hjgym/DubinsClutter-v0", "least_restrictive")
    obs, state = env.reset(jax.random.key(0))
    obs, state, reward, cost, done, info = jax.jit(step)(jax.random.key(1), state, jnp.array([0.5]), env)
    print(info["safety_filter"]["action"], info["safety_filter"]["intervened"])

`hjgym.envs.functional.step` and `rollout` take a `FilteredEnv` wherever they take a `FunctionalEnv`
(pass the env as an argument of the jitted function, as here: a bound method of an equinox Module
is not a valid ``jax.jit`` target).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import gymnasium as gym
import jax.numpy as jnp

from hjgym.filters import Filter, filter_key
from hjgym.wrappers.protocol import resolve_source
from hjgym.wrappers.safety_filter import _build_filter

__all__ = ["FilteredEnv", "make_filtered"]


class FilteredEnv(eqx.Module):
    """A `hjgym.envs.functional.FunctionalEnv` whose every action passes through ``filter`` (see
    the module's text).

    ``step(key, state, u_nom)`` returns what the environment's step returns, with
    ``info["safety_filter"]``: ``nominal_action``, ``action`` (applied), ``value``, ``intervened``,
    ``branch`` (the code of `hjgym.filters.BRANCHES`), ``fallback``, ``constraint``,
    ``nominal_clipped`` (the nominal action lay outside the control set: the filter projected it
    first, and ``intervened`` is set) and ``level`` (the filter's, None for filters without one).
    """

    env: Any  # a hjgym.envs.functional.FunctionalEnv (this layer does not import the environments)
    filter: Filter

    def reset(self, key):
        return self.env.reset(key)

    def observe(self, x):
        return self.env.observe(x)

    def decide(self, state, u_nom):
        """The filter's ``(action, FilterInfo)`` at ``state`` (its time: ``steps * dt``)."""
        t = jnp.asarray(state.steps, jnp.float32) * jnp.float32(self.env.dt)
        return self.filter(state.x, jnp.asarray(u_nom, jnp.float32).reshape(self.env.dynamics.control_dim), t)

    def step(self, key, state, u_nom):
        u_nom = jnp.asarray(u_nom, jnp.float32).reshape(self.env.dynamics.control_dim)
        u, decision = self.decide(state, u_nom)
        obs, new, reward, cost, done, info = self.env.step(key, state, u)
        level = getattr(self.filter, "level", None)
        info = {**info, "safety_filter": {
            "nominal_action": u_nom, "action": u, "value": decision.value, "intervened": decision.intervened,
            "branch": decision.branch, "fallback": decision.fallback, "constraint": decision.constraint,
            "nominal_clipped": jnp.any((u_nom < self.env.action_low) | (u_nom > self.env.action_high)),
            "level": level}}
        return obs, new, reward, cost, done, info


def make_filtered(env, filter: str | Filter = "smooth_blending", *, gamma=None, epsilon=None, gain=None, order=None,
                  equality=None, step="auto", level="auto", **env_kwargs) -> FilteredEnv:
    """The `FilteredEnv` of an hjgym environment -- a Gymnasium env, or an id made with
    ``gym.make(env, **env_kwargs)`` -- and a filter by name or object, with the parameters and
    defaults of `hjgym.wrappers.SafetyFilterWrapper` (built by the same code): ``step="auto"`` is the
    environment's ``dt``, ``level="auto"`` the certified safe level (computed once per value
    function and step, then cached)."""
    if isinstance(env, str):
        env = gym.make(env, **env_kwargs)
    elif env_kwargs:
        raise ValueError(f"environment arguments {sorted(env_kwargs)} apply to an id, not to an environment object")
    functional = getattr(env.unwrapped, "functional", None)
    if functional is None:
        raise ValueError(f"{type(env.unwrapped).__name__} has no pure JAX form (``functional()``); filter it with "
                         "hjgym.wrappers.SafetyFilterWrapper")
    functional = functional()  # first: an env without one says why before any solve
    needs_vf = not (isinstance(filter, Filter) or filter_key(filter) in ("cbf", "none"))
    source = resolve_source(env, need_value_function=needs_vf)
    flt, _ = _build_filter(filter, source, env, step=step, level=level, gamma=gamma, epsilon=epsilon, gain=gain,
                           order=order, equality=equality)
    return FilteredEnv(functional, flt)
