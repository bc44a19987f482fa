"""Pure JAX environments (gymnax-style): ``reset(key, params)`` and ``step(key, state, action, params)``.

A `FunctionalEnv` is one environment as data: the Dynamics object, the summary (goal, arena,
obstacle function), the start distribution, the disturbance and the step settings of a `Core`
(`Core.functional`), as an equinox Module. Its arrays are leaves, so it can be passed into
``jax.jit`` as an argument, vmapped over thousands of copies with ``jax.vmap``, and stepped
inside ``lax.scan``: a rollout, a training loop or a filtered episode is one compiled program.

The step is the Gymnasium environments' own (`hjgym.envs.compiled.held_step`: RK4 with the action
and the disturbance held, the angles wrapped, the same summary), so a functional env and the
Gymnasium env of the same id move a state the same way (to float32 rounding: they are different
compiled programs), and their events (success, collision, leaving the arena, truncation) agree.
What differs:

* randomness comes from JAX keys, not NumPy generators: the same seed does not give the same
  start or wind as the Gymnasium env (the distributions are the same);
* the Dubins car's clearance is its obstacle function l(x) (the inflated geometry the value
  function is solved from), where the Gymnasium env asks pymunk; the two are equal but within the
  robot's radius of the arena's corners, where both are negative, so collisions are the same;
* an action outside the control set is projected onto it and reported (``info["action_clipped"]``),
  and a NaN or infinite one is reported (``info["action_invalid"]``) and makes the state NaN: a
  compiled step cannot raise, where the Gymnasium env raises a ValueError.

Not available as a functional env: ``hjgym/DubinsClutterPhysics-v0`` (its body is a pymunk
simulation, which does not run inside a JAX program) and ``hjgym/DubinsMovingObstacles-v0``
(not yet: its disks' clock and wobble live in the Python core).

Example::

    import jax
    from hjgym.envs.functional import make, reset, step

    params = make("hjgym/DubinsClutter-v0")
    obs, state = reset(jax.random.key(0), params)
    obs, state, reward, cost, done, info = step(jax.random.key(1), state, jax.numpy.zeros(1), params)
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from hjgym.envs.compiled import episode_rules, held_step, wrap_angle_dims

__all__ = ["DISTURBANCE_KINDS", "BlimpStart", "EnvState", "FunctionalEnv", "NoisyStart", "RocketStart", "first_episode",
           "make", "reset", "rollout", "step"]

#: how a functional env draws the disturbance held over a step
DISTURBANCE_KINDS = ("none", "random", "adversarial")


class EnvState(eqx.Module):
    """The state of one functional environment: the true state ``x`` (n,) and the steps taken in
    this episode (the time is ``steps * dt``)."""

    x: jnp.ndarray
    steps: jnp.ndarray


class NoisyStart(eqx.Module):
    """A start state ``centre`` plus noise uniform in [-noise, noise] per component (the Dubins cars)."""

    centre: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))
    noise: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))

    def __call__(self, key):
        return self.centre + jax.random.uniform(key, self.centre.shape, jnp.float32, -self.noise, self.noise)


class BlimpStart(eqx.Module):
    """A position uniform in the box [lo, hi] and a heading towards the goal's (x, y) plus noise
    uniform in [-heading_noise, heading_noise] (the blimps)."""

    lo: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))
    hi: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))
    goal: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))
    heading_noise: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))

    def __call__(self, key):
        kp, kh = jax.random.split(key)
        p = jax.random.uniform(kp, self.lo.shape, jnp.float32, self.lo, self.hi)
        towards = jnp.arctan2(self.goal[1] - p[1], self.goal[0] - p[0])
        heading = towards + jax.random.uniform(kh, (), jnp.float32, -self.heading_noise, self.heading_noise)
        return jnp.concatenate([p, heading[None]])


class RocketStart(eqx.Module):
    """|y| uniform in [lo[0], hi[0]] on either side of the pad (each with probability 1/2), z
    uniform in [lo[1], hi[1]], at rest and upright (the rocket)."""

    lo: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))
    hi: jnp.ndarray = eqx.field(converter=lambda v: jnp.asarray(v, jnp.float32))
    state_dim: int = eqx.field(static=True, default=6)

    def __call__(self, key):
        ks, kp = jax.random.split(key)
        side = jnp.where(jax.random.uniform(ks) < 0.5, 1.0, -1.0)
        p = jax.random.uniform(kp, (2,), jnp.float32, self.lo, self.hi)
        return jnp.concatenate([jnp.stack([side * p[0], p[1]]), jnp.zeros(self.state_dim - 2, jnp.float32)])


class FunctionalEnv(eqx.Module):
    """One environment as a pure JAX function of (key, state, action); build it with `make` or
    ``Core.functional()``. The module is the ``params`` of `reset` and `step`: its arrays (the
    Dynamics' parameters, the obstacles, the start region, the wind bound) are data.

    Fields: ``dynamics`` (what is integrated, the filters' model), ``summary`` (the core's
    summary: l(x), success, collision, out-of-arena, reward rate), ``start`` (a callable of a key
    giving a start state), ``clearance`` (l(x) as the ground truth of the signed distance and the
    collisions where the summary has none: the Dubins car), ``disturbance`` (one of
    `DISTURBANCE_KINDS`), ``wind`` (the radius of the disturbance disk for ``"random"``),
    ``value_function`` (the adversary's, for ``"adversarial"``: d* of its gradient at the step's
    start), ``dt``, ``substeps``, ``horizon_steps`` (None: no limit), ``terminate_on_collision``,
    ``violation_penalty``, ``unfinished_is_cost`` (liveness: the cost is 1 on the step an episode ends
    without success, the rocket's; else 1 on a step that ends in collision), ``obs_low``/``obs_high``.
    """

    dynamics: eqx.Module
    summary: eqx.Module
    start: eqx.Module
    obs_low: jnp.ndarray
    obs_high: jnp.ndarray
    violation_penalty: jnp.ndarray
    wind: jnp.ndarray
    clearance: eqx.Module | None = None
    value_function: eqx.Module | None = None
    disturbance: str = eqx.field(static=True, default="none")
    dt: float = eqx.field(static=True, default=0.05)
    substeps: int = eqx.field(static=True, default=1)
    horizon_steps: int | None = eqx.field(static=True, default=None)
    terminate_on_collision: bool = eqx.field(static=True, default=True)
    unfinished_is_cost: bool = eqx.field(static=True, default=False)
    reach_mode: str = eqx.field(static=True, default="safety")

    def __check_init__(self):
        if self.disturbance not in DISTURBANCE_KINDS:
            raise ValueError(f"unknown disturbance {self.disturbance!r}; expected one of {DISTURBANCE_KINDS}")
        if self.disturbance == "adversarial" and self.value_function is None:
            raise ValueError("an adversarial disturbance needs the value function whose d* it plays")

    @property
    def state_dim(self) -> int:
        return self.dynamics.state_dim

    @property
    def action_low(self):
        return jnp.asarray(self.dynamics.control_set.lo, jnp.float32)

    @property
    def action_high(self):
        return jnp.asarray(self.dynamics.control_set.hi, jnp.float32)

    def observe(self, x):
        """The observation of the true state: clipped into the observation box (which only bites
        at the last step of an episode that leaves the arena), as the Gymnasium envs do."""
        return jnp.minimum(jnp.maximum(x, self.obs_low), self.obs_high)

    def reset(self, key) -> tuple[jnp.ndarray, EnvState]:
        """``(obs, state)`` of a new episode drawn with ``key``."""
        x = jnp.asarray(self.start(key), jnp.float32)
        x = wrap_angle_dims(self.dynamics, x)
        return self.observe(x), EnvState(x, jnp.zeros((), jnp.int32))

    def _disturbance(self, key, x):
        k = self.dynamics.disturbance_dim
        if self.disturbance == "none" or k == 0:
            return jnp.zeros(k, jnp.float32)
        if self.disturbance == "random":  # uniform in the disk of radius `wind`, as the Gymnasium envs draw it
            kr, ka = jax.random.split(key)
            r = self.wind * jnp.sqrt(jax.random.uniform(kr))
            a = jax.random.uniform(ka, (), jnp.float32, -math.pi, math.pi)
            return jnp.stack([r * jnp.cos(a), r * jnp.sin(a)])
        return self.dynamics.optimal_disturbance(x, self.value_function.gradient(x), self.reach_mode)

    def step_env(self, key, state: EnvState, action):
        """One step without a reset: ``(obs, state', reward, cost, terminated, truncated, info)``."""
        a = jnp.asarray(action, jnp.float32).reshape(self.dynamics.control_dim)
        lo, hi = self.action_low, self.action_high
        u = jnp.minimum(jnp.maximum(a, lo), hi)  # NaN stays NaN: it is reported, not replaced
        d = self._disturbance(key, state.x)
        n = self.state_dim
        out = held_step(self.dynamics, self.summary, state.x, u, d, self.dt / self.substeps, self.substeps)
        x, s = out[:n], out[n:]
        if self.clearance is None:
            l_value, collision = s[0], s[2] > 0.5
        else:
            l_value = self.clearance(x)
            collision = l_value <= 0.0
        outside = s[3] > 0.5
        steps = state.steps + 1
        rules = episode_rules(jnp, collision, s[1] > 0.5, outside, s[4], steps, dt=self.dt,
                              horizon_steps=self.horizon_steps, terminate_on_collision=self.terminate_on_collision,
                              unfinished_is_cost=self.unfinished_is_cost, violation_penalty=self.violation_penalty)
        success, terminated, truncated = rules["is_success"], rules["terminated"], rules["truncated"]
        cost, reward = rules["cost"], rules["reward"]
        info = {"signed_distance": l_value, "is_success": success, "collision": collision, "out_of_arena": outside,
                "terminated": terminated, "truncated": truncated,
                "action_clipped": jnp.any((a < lo) | (a > hi)), "action_invalid": ~jnp.all(jnp.isfinite(a)),
                "disturbance": d}
        return self.observe(x), EnvState(x, steps), reward, cost, terminated, truncated, info

    def step(self, key, state: EnvState, action):
        """One step, resetting an episode that ends in it (gymnax's convention): ``(obs, state',
        reward, cost, done, info)``. After an ending step ``obs`` and ``state'`` are the next
        episode's first; ``info["final_obs"]`` is the ending step's observation and
        ``info["terminated"]``/``info["truncated"]`` say why it ended (a truncated episode's value
        bootstraps from ``final_obs``)."""
        k_step, k_reset = jax.random.split(key)
        obs, new, reward, cost, terminated, truncated, info = self.step_env(k_step, state, action)
        done = terminated | truncated
        obs0, first = self.reset(k_reset)
        info = {**info, "final_obs": obs}
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), first, new)
        return jnp.where(done, obs0, obs), new, reward, cost, done, info


def reset(key, params: FunctionalEnv):
    """gymnax's ``reset(key, params) -> (obs, state)`` for a `FunctionalEnv`."""
    return params.reset(key)


def step(key, state: EnvState, action, params: FunctionalEnv):
    """gymnax's ``step(key, state, action, params) -> (obs, state, reward, cost, done, info)``
    (with the reset of an episode that ends; see `FunctionalEnv.step`)."""
    return params.step(key, state, action)


def make(env_id: str, **kwargs) -> FunctionalEnv:
    """The `FunctionalEnv` of a registered hjgym id or short name, built with the Gymnasium env's
    keyword arguments (``disturbance="adversarial"``, ``dt=...``, ``value_function=...``)."""
    from hjgym.envs import env_core_class, resolve_env_id

    env_id = resolve_env_id(env_id, hjgym_only=True)
    return env_core_class(env_id)(num_envs=1, **kwargs).functional()


def rollout(params: FunctionalEnv, policy, key, state: EnvState, steps: int):
    """``steps`` steps of ``policy(obs, key) -> action`` from ``state`` (with resets), in one
    ``lax.scan``: ``(state, (obs, action, reward, cost, done, info))`` stacked over time. Jit it,
    and vmap it over keys and states for many environments."""

    def body(carry, k):
        st, obs = carry
        kp, ks = jax.random.split(k)
        a = policy(obs, kp)
        obs2, st2, r, c, done, info = params.step(ks, st, a)
        return (st2, obs2), (obs, a, r, c, done, info)

    (final, _), trace = jax.lax.scan(body, (state, params.observe(state.x)), jax.random.split(key, steps))
    return final, trace


def first_episode(params, policy, key, steps: int) -> dict:
    """Reset from ``key``, roll ``policy`` out for ``steps`` steps (`rollout`), and summarise the
    first episode (the steps before its first ``done``; the rollout's later episodes are left out):
    ``start`` (the reset state), ``collided`` and ``reached`` (any step of it reports a collision,
    a success), ``clearance`` (its smallest ``info["signed_distance"]``). Jit and vmap it over keys
    for many episodes; ``params`` is a `FunctionalEnv` or a filtered one."""
    k0, k1 = jax.random.split(key)
    _, state = params.reset(k0)
    _, (_, _, _, _, done, info) = rollout(params, policy, k1, state, steps)
    first = jnp.cumsum(done) - done == 0
    return {"start": state.x,
            "collided": jnp.any(info["collision"] & first),
            "reached": jnp.any(info["is_success"] & first),
            "clearance": jnp.min(jnp.where(first, info["signed_distance"], jnp.inf))}
