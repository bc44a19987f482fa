"""Sampling MPC in JAX: MPPI and its best-sample variant, warm-started and receding-horizon.

One planning update (`mppi_update`, pure and jitted) draws ``samples`` control sequences
``U_k = project(plan + eps_k)``, eps ~ N(0, (noise * half range)^2) i.i.d. per step and
component, rolls all of them out at once (vmapped over samples, scanned over the horizon) and
scores them with a `hjgym.baselines.costs.Cost`. MPPI (Williams et al., 2016) returns the
softmin average ``sum_k w_k U_k`` with ``w = softmax(-(S - min S) / temperature)``; the
best-sample mode returns ``U_argmin S``. Sample 0 is the warm start itself (eps = 0), so the
best-sample mode never does worse than the previous plan. Averages of admissible sequences stay
admissible because the control sets are convex.

`MPPI` is the stateful controller: it keeps the plan between calls, shifts it by one planning
step after each (`shift_plan`), re-plans every ``dt / control_dt`` calls when the planning step
is longer than the environment's (holding the first control meanwhile) and draws its noise from
a JAX key seeded by ``seed`` (``reset(seed)`` re-seeds it), so runs repeat exactly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym.baselines.polytrig import PolynomialTrigDynamics
from hjgym.baselines.rollout import (
    control_centre,
    control_half_range,
    make_integrator,
    planning_state,
    rollout_cost,
    rollout_costs,
    shift_plan,
)

__all__ = ["MPPI", "MPPI_MODES", "TRIG_MODES", "MPPIConfig", "MPPIInfo", "mppi_step", "mppi_update", "sample_noise"]

MPPI_MODES = ("mppi", "best")
TRIG_MODES = ("polynomial", "xla")


@dataclass(frozen=True)
class MPPIConfig:
    """Settings of the sampling MPC.

    samples: control sequences per update. horizon: planning steps. dt: the planning step in
    seconds (None: the environment's step). noise: the sampling standard deviation as a fraction
    of the control set's half range (a number, or one per control component). temperature: the
    MPPI lambda, in units of the cost. mode: ``"mppi"`` or ``"best"``. iterations: updates per
    control step. integrator: ``"euler"`` or ``"rk4"``, with ``substeps`` per planning step.
    trig: how the rollouts evaluate the model's float32 sin/cos: ``"polynomial"``
    (`hjgym.baselines.polytrig`, vectorised, within 2e-7; about 3x faster blimp updates on a CPU,
    see bench/RESULTS.md) or ``"xla"`` (``jnp.sin``/``jnp.cos`` as the model wrote them).
    seed: of the noise stream.
    """

    samples: int = 256
    horizon: int = 20
    dt: float | None = None
    noise: float | tuple[float, ...] = 0.3
    temperature: float = 1.0
    mode: str = "mppi"
    iterations: int = 1
    integrator: str = "rk4"
    substeps: int = 1
    trig: str = "polynomial"
    seed: int = 0

    def __post_init__(self):
        if self.mode not in MPPI_MODES:
            raise ValueError(f"unknown MPPI mode {self.mode!r}; expected one of {MPPI_MODES}")
        for name in ("samples", "horizon", "iterations", "substeps"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name} must be a positive integer; got {value}")
        if self.dt is not None and not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt must be a positive number of seconds or None; got {self.dt}")
        noise = np.atleast_1d(np.asarray(self.noise, np.float64))
        if not (np.all(np.isfinite(noise)) and np.all(noise >= 0)):
            raise ValueError(f"noise must be >= 0; got {self.noise}")
        if isinstance(self.noise, list):
            object.__setattr__(self, "noise", tuple(self.noise))
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0; got {self.temperature}")
        make_integrator(self.integrator, 1.0, self.substeps)  # validates the name
        if self.trig not in TRIG_MODES:
            raise ValueError(f"unknown trig {self.trig!r}; expected one of {TRIG_MODES}")

    def replace(self, **changes) -> MPPIConfig:
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


class MPPIInfo(eqx.Module):
    """What one update saw: the lowest and mean sample cost and the cost of the returned plan."""

    cost_min: jnp.ndarray
    cost_mean: jnp.ndarray
    plan_cost: jnp.ndarray


def mppi_step(dynamics, cost, config: MPPIConfig, dt: float, x0, plan, eps):
    """One update of ``plan`` (H, m) from ``x0`` with the given perturbations ``eps`` (K, H, m).

    Sample k is ``project(plan + eps[k])``; returns the softmin average (``"mppi"``) or the best
    sample (``"best"``), and an `MPPIInfo`. `mppi_update` draws ``eps`` and calls this.
    """
    step = make_integrator(config.integrator, dt, config.substeps)
    cset = dynamics.control_set
    model = PolynomialTrigDynamics(dynamics) if config.trig == "polynomial" else dynamics
    controls = cset.project(plan[None] + eps)
    costs = rollout_costs(model, cost, step, x0, controls)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    if config.mode == "best":
        new = controls[jnp.argmin(costs)]
    else:
        weights = jax.nn.softmax(-(costs - jnp.min(costs)) / config.temperature)
        new = jnp.tensordot(weights, controls, axes=1)
    info = MPPIInfo(jnp.min(costs), jnp.mean(jnp.where(jnp.isfinite(costs), costs, 0.0)),
                    rollout_cost(model, cost, step, x0, new))
    return new, info


def sample_noise(control_set, config: MPPIConfig, shape, key):
    """The perturbations (K, H, m): N(0, (noise * half range)^2), with sample 0 zero (the warm start)."""
    sigma = jnp.asarray(config.noise, jnp.float32) * control_half_range(control_set)
    eps = sigma * jax.random.normal(key, (config.samples, *shape), jnp.float32)
    return eps.at[0].set(0.0)


@eqx.filter_jit
def mppi_update(dynamics, cost, config: MPPIConfig, dt: float, x0, plan, key):
    """``config.iterations`` MPPI (or best-sample) updates of ``plan`` (H, m) from the state ``x0``.

    Returns ``(plan, MPPIInfo)``. Pure: the same inputs and key give the same plan. ``dynamics``
    and ``cost`` are pytrees (new parameter values do not recompile); ``config`` and ``dt`` are static.
    """
    keys = jax.random.split(key, config.iterations)

    def body(p, k):
        return mppi_step(dynamics, cost, config, dt, x0, p, sample_noise(dynamics.control_set, config, p.shape, k))

    plan, infos = jax.lax.scan(body, plan, keys)
    return plan, jax.tree_util.tree_map(lambda a: a[-1], infos)


@eqx.filter_jit
def _batched_update(dynamics, cost, config, dt, xs, plans, keys):
    return jax.vmap(lambda x, p, k: mppi_update(dynamics, cost, config, dt, x, p, k))(xs, plans, keys)


class MPPI:
    """The sampling-MPC controller: ``mppi(obs) -> action`` (see the module docstring).

    Args:
        dynamics: the model to plan with (the environment's ``dynamics``); the action bounds are
            its control set.
        cost: a `Cost` (e.g. ``make_cost("blimp_goal")``).
        config: an `MPPIConfig` (keyword arguments override its fields).
        control_dt: the environment's step in seconds; the planning step ``config.dt`` must be a
            whole multiple of it (default: equal).

    Observations may be one state (n,) or a batch (N, n) -- one plan per row (a vector
    environment); ``reset`` clears every plan.
    """

    def __init__(self, dynamics, cost, config: MPPIConfig | None = None, *, control_dt: float | None = None,
                 **overrides):
        config = (config or MPPIConfig()).replace(**overrides) if overrides else (config or MPPIConfig())
        if config.dt is None and control_dt is None:
            raise ValueError("give the planning step: config.dt or control_dt (the environment's dt)")
        self.dynamics, self.cost, self.config = dynamics, cost, config
        self._static = config.replace(seed=0)  # the seed only seeds the key: it must not recompile
        self.control_dt = float(control_dt if control_dt is not None else config.dt)
        self.dt = float(config.dt if config.dt is not None else self.control_dt)
        ratio = self.dt / self.control_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"the planning step {self.dt} s must be a whole multiple of the control step "
                             f"{self.control_dt} s")
        self.hold = int(round(ratio))
        self._centre = np.asarray(control_centre(dynamics.control_set))
        self._key = jax.random.key(config.seed)
        self.plan: jnp.ndarray | None = None
        self.info: MPPIInfo | None = None
        self._calls = 0

    @classmethod
    def from_env(cls, env, cost, config: MPPIConfig | None = None, **overrides) -> MPPI:
        """Plan with ``env.unwrapped.dynamics``, controlling at ``env.unwrapped.dt``."""
        base = env.unwrapped
        return cls(base.dynamics, cost, config, control_dt=float(base.dt), **overrides)

    def reset(self, seed: int | None = None) -> None:
        """Forget the plan; with a seed, restart the noise stream from it."""
        if seed is not None:
            self._key = jax.random.key(int(seed))
        self.plan, self.info, self._calls = None, None, 0

    def _initial_plan(self, batch: tuple[int, ...]):
        shape = (*batch, self.config.horizon, self._centre.shape[0])
        return jnp.broadcast_to(jnp.asarray(self._centre), shape)

    def __call__(self, obs) -> np.ndarray:
        x = planning_state(obs, self.dynamics.state_dim, batch=True)
        batch = x.shape[:-1]
        if self.plan is None or self.plan.shape[:-2] != batch:
            self.plan, self._calls = self._initial_plan(batch), 0
        if self._calls % self.hold == 0:
            if self._calls:
                self.plan = jax.vmap(shift_plan)(self.plan) if batch else shift_plan(self.plan)
            self._key, sub = jax.random.split(self._key)
            if batch:
                keys = jax.random.split(sub, batch[0])
                self.plan, self.info = _batched_update(self.dynamics, self.cost, self._static, self.dt, x, self.plan,
                                                       keys)
            else:
                self.plan, self.info = mppi_update(self.dynamics, self.cost, self._static, self.dt, x, self.plan, sub)
        self._calls += 1
        first = self.plan[..., 0, :]
        return np.asarray(self.dynamics.control_set.project(first), np.float32)

    def __repr__(self) -> str:
        c = self.config
        return (f"MPPI(mode={c.mode!r}, samples={c.samples}, horizon={c.horizon}, dt={self.dt}, noise={c.noise}, "
                f"temperature={c.temperature})")
