"""Safety and liveness filters (paper, sections IV-V): a projection set plus the l2 projection.

Every filter maps (x, u_nom, t) to (u, FilterInfo), is a pure function of its inputs given a
Dynamics and a ValueFunction, and is jit- and vmap-able. The constraints are linear in u for
control-affine dynamics (paper section IV-A):

    dV/dt along f(x, u, d*) = D_t V + grad V . (f1 + f3 d*) + grad V . f2 u = alpha + beta . u,

with d* the optimal (worst-case) disturbance for grad V. Safety keeps V > 0 (the BRT {V <= 0} is
unsafe), liveness keeps V <= 0 (the BRT is where the target can still be reached).

* `ReachabilityController` -- pi*, the default controller (argmax / argmin of the Hamiltonian).
* `LeastRestrictive` -- u_nom, or pi* once V crosses the switching margin epsilon (VII-A).
* `SmoothLeastRestrictive` -- u_nom, or, past epsilon, the action closest to u_nom with
  alpha + beta . u >= 0 (safety; <= 0 liveness). ``equality=True`` is the paper's literal
  constraint alpha + beta . u = 0.
* `SmoothBlending` -- at every step the action closest to u_nom with alpha + beta . u >= -gamma V
  (safety; <= -gamma V liveness); optionally -gamma (V - epsilon).
* `ControlBarrierFunction` -- the CBF-QP baseline: the same projection built from l(x) instead of
  V, with a class-K gain, of order 1 or 2 (a high-order CBF). It may be infeasible or unsafe:
  it reports that, it does not hide it.

``step=delta`` makes LR, SLR, SB and pi* sampled-data filters for a zero-order hold of delta
seconds (see `_ValueFilter`); the default is the paper's continuous-time filters. ``level=c``
(LR, SLR, SB; default 0, the paper's) moves their switch or settling level from V = 0 to V = c,
the safe level of `hjgym.filters.level` for that step; ``epsilon`` is a user margin on top of it.

A nominal action outside the control set is first projected onto it (``intervened`` says so).
When a projection set is empty (possible off the boundary with a discretised V, and for the
CBF), the filter falls back to pi* and sets ``fallback``. The action is always in the control set.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym.dynamics.base import ControlAffineDynamics, mode_sign, rk4_step
from hjgym.filters.projection import solve_projection
from hjgym.reach.value_function import ValueFunction

__all__ = [
    "BRANCHES",
    "ControlBarrierFunction",
    "Filter",
    "FilterInfo",
    "LeastRestrictive",
    "NoFilter",
    "ReachabilityController",
    "SmoothBlending",
    "SmoothLeastRestrictive",
]

#: codes of FilterInfo.branch
BRANCHES = {0: "nominal", 1: "projection", 2: "reachability_controller", 3: "fallback"}
NOMINAL, PROJECTION, OPTIMAL, FALLBACK = 0, 1, 2, 3


class FilterInfo(eqx.Module):
    """Diagnostics of one filter decision (arrays; batched under vmap)."""

    value: jnp.ndarray  # V(x, t) (l(x) for the CBF)
    intervened: jnp.ndarray  # the applied action differs from the nominal one
    branch: jnp.ndarray  # int code, see BRANCHES
    fallback: jnp.ndarray  # the projection set was empty and pi* was applied
    constraint: jnp.ndarray  # alpha + beta . u of the applied action (the total derivative of V)


def _is_concrete(v) -> bool:
    return not isinstance(v, jax.core.Tracer)


def _check_parameter(owner: str, name: str, value, *, positive: bool = False, nonnegative: bool = False,
                     nonpositive: bool = False) -> None:
    """A ValueError naming the parameter, its value and what is expected, for a concrete value
    that is NaN, infinite, or on the wrong side of zero (traced values, e.g. a filter vmapped
    over its parameters, are left to the caller)."""
    if not _is_concrete(value):
        return
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{owner}: {name} must be a finite number; got {v}")
    if positive and not v > 0:
        raise ValueError(f"{owner}: {name} must be > 0; got {v}")
    if nonnegative and not v >= 0:
        raise ValueError(f"{owner}: {name} must be >= 0; got {v}")
    if nonpositive and not v <= 0:
        raise ValueError(f"{owner}: {name} must be <= 0; got {v}")


def _changed(u, u_nom):
    scale = 1.0 + jnp.max(jnp.abs(u_nom))
    return jnp.any(jnp.abs(u - u_nom) > 1e-6 * scale)


@eqx.filter_jit
def _decide_batch(flt, x, u_nom, t):
    """`Filter.__call__` past its checks: one compiled decision per (filter structure, batch shape),
    where the eager path is op by op and slow; inside a caller's jit this is inlined."""
    if x.ndim == 1:
        return flt._decide_admissible(x, u_nom, t)
    n, m, lead = x.shape[-1], u_nom.shape[-1], x.shape[:-1]
    t = jnp.broadcast_to(t, lead).reshape(-1)
    u, info = jax.vmap(flt._decide_admissible)(x.reshape(-1, n), u_nom.reshape(-1, m), t)
    return u.reshape(*lead, m), jax.tree_util.tree_map(lambda a: a.reshape(*lead, *a.shape[1:]), info)


class Filter(eqx.Module):
    """Abstract filter: ``filter(x, u_nom, t=None) -> (u, FilterInfo)``."""

    dynamics: eqx.AbstractVar[ControlAffineDynamics]

    def decide(self, x, u_nom, t) -> tuple[jnp.ndarray, FilterInfo]:
        raise NotImplementedError

    def __call__(self, x, u_nom, t=None):
        x = jnp.asarray(x, jnp.float32)
        u_nom = jnp.asarray(u_nom, jnp.float32)
        t = jnp.zeros((), jnp.float32) if t is None else jnp.asarray(t, jnp.float32)
        n, m = self.dynamics.state_dim, self.dynamics.control_dim
        if x.shape[-1:] != (n,) or u_nom.shape[-1:] != (m,) or x.shape[:-1] != u_nom.shape[:-1]:
            raise ValueError(f"filter expects states (..., {n}) and actions (..., {m}) with the same batch shape; "
                             f"got {x.shape} and {u_nom.shape}")
        return _decide_batch(self, x, u_nom, t)


    def _decide_admissible(self, x, u_nom, t):
        """A nominal action outside the control set is first projected onto it (and reported)."""
        admissible = self.dynamics.control_set.project(u_nom)
        u, info = self.decide(x, admissible, t)
        return u, eqx.tree_at(lambda i: i.intervened, info, info.intervened | _changed(u, u_nom))


class NoFilter(Filter):
    """The identity (on admissible actions): the nominal action, with the value reported when a
    value function is given."""

    dynamics: ControlAffineDynamics
    value_function: ValueFunction | None = None

    def decide(self, x, u_nom, t):
        value = jnp.zeros(()) if self.value_function is None else self.value_function.value(x, t)
        info = FilterInfo(value, jnp.array(False), jnp.array(NOMINAL), jnp.array(False), jnp.zeros(()))
        return u_nom, info


def _float_field(default: float = 0.0):
    return eqx.field(default=default, converter=lambda v: jnp.asarray(v, jnp.float32))


def _step_converter(v):
    """None, or the step as a float32 array: a data leaf, so filters that differ only in their
    step share one compilation (None, the continuous-time filter, is another structure)."""
    if v is None:
        return None
    v = float(v)
    if not (v > 0 and v < float("inf")):
        raise ValueError(f"the control step must be a positive number of seconds (or None); got {v}")
    return jnp.asarray(v, jnp.float32)


class _ValueFilter(Filter):
    """Shared machinery: V, grad V, D_t V, d*, pi* and the linear constraint alpha + beta . u.

    ``step`` (seconds, default None: the paper's continuous-time filters) is the control step
    delta of a zero-order hold. With it each filter accounts for the held step, using one RK4 step
    of the dynamics with u and d* held:

    * pi* is the sampled-data reachability controller: among the gradient's optimal control and
      the control set's extreme points (`InputSet.extreme_points`), the action whose held step
      ends at the best value (V(x(t + delta), t + delta) largest for safety, smallest for
      liveness). It is the gradient's pi* where V is smooth; at V's kinks, where the gradient's
      pi* can turn the wrong way (paper, section VII-B: a grid V has kinks where two turns are
      equally good), it is the one that does not lose value.
    * LR and SLR also switch when the nominal action's held step would end past epsilon (the
      continuous-time switch at V = epsilon comes up to one step late, section VII-A).
    * SLR and SB project once more, with the constraint shifted by the held step's shortfall
      against the linear prediction at the first answer, so that the step's end state, not only
      its linearisation, satisfies the condition (V(x_1) - V(x_0) >= delta * bound for safety).
    """

    dynamics: ControlAffineDynamics
    value_function: ValueFunction
    mode: str = eqx.field(static=True, default="safety")
    step: jnp.ndarray | None = eqx.field(default=None, converter=_step_converter)

    @property
    def control_step(self) -> float | None:
        """The step in seconds as a plain float (the float32 value's shortest decimal, 0.05 for a
        step of 0.05), or None for the continuous-time filter: for reports and records."""
        return None if self.step is None else float(str(np.float32(self.step)))

    def __check_init__(self):
        mode_sign(self.mode)
        if self.value_function.state_dim != self.dynamics.state_dim:
            raise ValueError(f"value function has {self.value_function.state_dim} states, dynamics "
                             f"{self.dynamics.state_dim}")

    def check_margin(self, epsilon, level) -> None:
        """The margin epsilon and the level must be finite. For safety both must be >= 0 (a
        negative one lets the filter wait until V < 0, i.e. inside the unsafe set); liveness may
        use a negative epsilon (the paper's rocket uses -0.1) and a level <= 0; reach-avoid must
        (level + epsilon < 0: the margin is its clearance from the obstacle)."""
        name, safety = type(self).__name__, self.mode == "safety"
        _check_parameter(name, "epsilon", epsilon, nonnegative=safety)
        _check_parameter(name, "level", level, nonnegative=safety, nonpositive=not safety)
        if self.mode == "reach_avoid" and _is_concrete(epsilon) and _is_concrete(level) \
                and not float(level) + float(epsilon) < 0:
            # {V <= 0} touches the obstacle: V >= -o, so a threshold c + eps < 0 keeps o >= -(c + eps)
            raise ValueError(f"{name}: a reach-avoid filter needs level + epsilon < 0, a margin inside "
                             f"{{V <= 0}} (V >= -o there, so it keeps o >= -(level + epsilon)); got level "
                             f"{float(level):g} + epsilon {float(epsilon):g}. At 0 the held steps ride the "
                             "obstacle's edge and enter it (tests/filters/test_reach_avoid_filters.py). The "
                             "filter wrappers' level='auto' finds a verified level for a grid value function "
                             "(hjgym.filters.level.reach_avoid_level); or pass epsilon < 0")

    def threshold(self, epsilon, level):
        """Where LR and SLR switch and SB settles: the level c (`hjgym.filters.level`, 0 for the
        paper's filters) plus the user's margin epsilon."""
        return level + epsilon

    def linearise(self, x, t):
        """V, pi*(x, t), and (alpha, beta) with dV/dt = alpha + beta . u under d*."""
        vf, dyn = self.value_function, self.dynamics
        value = vf.value(x, t)
        grad = vf.gradient(x, t)
        d_star = dyn.optimal_disturbance(x, grad, self.mode)
        alpha = vf.time_derivative(x, t) + grad @ dyn.drift(x)
        if dyn.disturbance_set is not None:
            alpha = alpha + grad @ (dyn.disturbance_matrix(x) @ d_star)
        beta = grad @ dyn.control_matrix(x)
        u_star = dyn.optimal_control(x, grad, self.mode)
        if self.step is not None:
            u_star = self.sampled_data_control(x, t, u_star, d_star)
        return value, u_star, alpha, beta, d_star

    def held_value(self, x, t, u, d_star):
        """V at the end of one held step from (x, t) under u and d* (RK4), and whether that end
        lies in V's domain (where it does not, V(x, t + delta) stands in: no out-of-domain query)."""
        vf, dyn, h = self.value_function, self.dynamics, self.step
        d = d_star if dyn.disturbance_set is not None else None
        end = rk4_step(lambda y: dyn(y, u, d), x, h)
        inside = vf.in_domain(end)
        return vf.value(jnp.where(inside, end, x), t + h), inside

    def sampled_data_control(self, x, t, u_grad, d_star):
        """The candidate (u_grad first, then the extreme points) with the best value after one
        held step; candidates whose step leaves the value function's domain are not chosen."""
        candidates = jnp.concatenate([u_grad[None], jnp.asarray(self.dynamics.control_set.extreme_points(),
                                                                u_grad.dtype)])
        values, inside = jax.vmap(lambda u: self.held_value(x, t, u, d_star))(candidates)
        score = jnp.where(inside, mode_sign(self.mode) * values, -jnp.inf)
        # ties go to the first, the gradient's control; if every step leaves the domain, keep it
        best = jnp.where(jnp.any(inside), jnp.argmax(score), 0)
        return candidates[best]

    def held_step_residual(self, x, t, value, u, alpha, beta, d_star):
        """How much worse one held step does than the linear prediction: the part of
        (V(x(t + delta)) - V(x)) / delta - (alpha + beta . u) that works against the filter
        (<= 0 for safety, >= 0 for liveness; zero without a step)."""
        if self.step is None:
            return jnp.zeros((), jnp.float32)
        s = mode_sign(self.mode)
        end_value, inside = self.held_value(x, t, u, d_star)
        residual = jnp.where(inside, (end_value - value) / self.step - (alpha + beta @ u), 0.0)
        return s * jnp.minimum(s * residual, 0.0)

    def project_held(self, x, t, value, u_nom, u_star, alpha, beta, d_star, bound, equality=False):
        """`project`, then, with a step, once more with the constraint shifted by the held
        step's residual at the first answer (one sequential correction: the condition then holds
        for the step's end state, V(x_{k+1}) - V(x_k) >= delta * bound for safety, to the
        residual's change between the two answers)."""
        proj = self.project(u_nom, alpha, beta, bound, equality)
        if self.step is None:
            return proj
        first = jnp.where(proj.feasible, proj.action, u_star)
        residual = self.held_step_residual(x, t, value, first, alpha, beta, d_star)
        return self.project(u_nom, alpha + residual, beta, bound, equality)

    def triggered(self, value, epsilon):
        """Safety: V <= epsilon; liveness: V >= epsilon (the paper's eq. for the epsilon margin)."""
        return value <= epsilon if self.mode == "safety" else value >= epsilon

    def switches(self, x, t, value, u_nom, d_star, epsilon):
        """Whether LR / SLR leave the nominal action: V(x) past epsilon or, with a step, the
        nominal action's held step ending past it (the switch one step early that a zero-order
        hold needs: at V = epsilon the continuous-time switch comes too late by up to a step)."""
        trig = self.triggered(value, epsilon)
        if self.step is None:
            return trig
        end_value, inside = self.held_value(x, t, u_nom, d_star)
        return trig | (inside & self.triggered(end_value, epsilon))

    def project(self, u_nom, alpha, beta, bound, equality=False):
        """Closest action to u_nom with alpha + beta . u >= bound (safety) or <= bound (liveness)."""
        s = mode_sign(self.mode)
        # safety: -beta . u <= alpha - bound; liveness: beta . u <= bound - alpha
        return solve_projection(u_nom, -s * beta, s * (alpha - bound), self.dynamics.control_set, equality)


class ReachabilityController(_ValueFilter):
    """pi*: the optimal control of the Hamiltonian (paper, default liveness and safety controllers)."""

    def decide(self, x, u_nom, t):
        value, u_star, alpha, beta, _ = self.linearise(x, t)
        info = FilterInfo(value, _changed(u_star, u_nom), jnp.array(OPTIMAL), jnp.array(False),
                          alpha + beta @ u_star)
        return u_star, info


class LeastRestrictive(_ValueFilter):
    """u_nom while V > epsilon (safety; V < epsilon for liveness), pi* otherwise."""

    epsilon: jnp.ndarray = _float_field()
    level: jnp.ndarray = _float_field()

    def __check_init__(self):
        self.check_margin(self.epsilon, self.level)

    def decide(self, x, u_nom, t):
        value, u_star, alpha, beta, d_star = self.linearise(x, t)
        trig = self.switches(x, t, value, u_nom, d_star, self.threshold(self.epsilon, self.level))
        u = jnp.where(trig, u_star, u_nom)
        info = FilterInfo(value, _changed(u, u_nom), jnp.where(trig, OPTIMAL, NOMINAL), jnp.array(False),
                          alpha + beta @ u)
        return u, info


class SmoothLeastRestrictive(_ValueFilter):
    """u_nom while V > epsilon (safety), else the closest action keeping dV/dt >= 0 (<= 0 liveness)."""

    epsilon: jnp.ndarray = _float_field()
    equality: bool = eqx.field(static=True, default=False)
    level: jnp.ndarray = _float_field()

    def __check_init__(self):
        self.check_margin(self.epsilon, self.level)

    def decide(self, x, u_nom, t):
        value, u_star, alpha, beta, d_star = self.linearise(x, t)
        trig = self.switches(x, t, value, u_nom, d_star, self.threshold(self.epsilon, self.level))
        proj = self.project_held(x, t, value, u_nom, u_star, alpha, beta, d_star, 0.0, self.equality)
        filtered = jnp.where(proj.feasible, proj.action, u_star)
        u = jnp.where(trig, filtered, u_nom)
        fallback = trig & ~proj.feasible
        branch = jnp.where(trig, jnp.where(proj.feasible, PROJECTION, FALLBACK), NOMINAL)
        return u, FilterInfo(value, _changed(u, u_nom), branch, fallback, alpha + beta @ u)


class SmoothBlending(_ValueFilter):
    """At every step the closest action with dV/dt >= -gamma V (safety; <= -gamma V liveness).

    ``epsilon`` (default 0, the paper's filter) shifts the level: dV/dt >= -gamma (V - epsilon),
    so that V settles at epsilon instead of 0 -- the switching margin of section VII-A applied to
    smooth blending, a buffer against the time step and the grid's discretisation error.
    """

    gamma: jnp.ndarray = _float_field(1.0)
    epsilon: jnp.ndarray = _float_field()
    level: jnp.ndarray = _float_field()

    def __check_init__(self):
        _check_parameter("smooth blending", "gamma", self.gamma, nonnegative=True)
        self.check_margin(self.epsilon, self.level)

    def decide(self, x, u_nom, t):
        value, u_star, alpha, beta, d_star = self.linearise(x, t)
        proj = self.project_held(x, t, value, u_nom, u_star, alpha, beta, d_star,
                                 -self.gamma * (value - self.threshold(self.epsilon, self.level)))
        u = jnp.where(proj.feasible, proj.action, u_star)
        branch = jnp.where(proj.feasible, PROJECTION, FALLBACK)
        return u, FilterInfo(value, _changed(u, u_nom), branch, ~proj.feasible, alpha + beta @ u)


class ControlBarrierFunction(Filter):
    """The CBF-QP baseline (paper section V's comparison): the projection built from l(x).

    Order 1: grad l . f(x, u, d*) >= -gain * l. Order 2 (a high-order CBF for an l whose control
    enters at the second derivative, like the blimp's heading): psi_1 = grad l . f1 + gain * l and
    grad psi_1 . f(x, u, d*) >= -gain * psi_1. d* is the worst disturbance for the constraint.
    Infeasible constraints fall back to the action that maximises the constraint's left side.
    """

    dynamics: ControlAffineDynamics
    target: Callable = eqx.field(static=False)
    gain: jnp.ndarray = eqx.field(default=1.0, converter=lambda v: jnp.asarray(v, jnp.float32))
    order: int = eqx.field(static=True, default=1)

    def __check_init__(self):
        if self.order not in (1, 2):
            raise ValueError(f"CBF order must be 1 or 2; got {self.order}")
        _check_parameter("CBF", "gain", self.gain, positive=True)

    def barrier(self, x):
        if self.order == 1:
            return self.target(x)
        grad = jax.grad(self.target)(x)
        return grad @ self.dynamics.drift(x) + self.gain * self.target(x)

    def decide(self, x, u_nom, t):
        dyn = self.dynamics
        h, grad = jax.value_and_grad(self.barrier)(x)
        # a NaN barrier or gradient (a target function that is not differentiable where it is
        # evaluated) would otherwise read as an infeasible constraint and apply the fallback
        h = eqx.error_if(h, ~(jnp.isfinite(h) & jnp.all(jnp.isfinite(grad))),
                         "CBF: the barrier built from the target function l(x), or its gradient, is not finite "
                         "at this state; l must be differentiable (almost everywhere) with finite gradients")
        d_star = dyn.optimal_disturbance(x, grad, "safety")
        alpha = grad @ dyn.drift(x)
        if dyn.disturbance_set is not None:
            alpha = alpha + grad @ (dyn.disturbance_matrix(x) @ d_star)
        beta = grad @ dyn.control_matrix(x)
        proj = solve_projection(u_nom, -beta, alpha + self.gain * h, dyn.control_set)
        u_best = dyn.optimal_control(x, grad, "safety")
        u = jnp.where(proj.feasible, proj.action, u_best)
        branch = jnp.where(proj.feasible, PROJECTION, FALLBACK)
        return u, FilterInfo(self.target(x), _changed(u, u_nom), branch, ~proj.feasible, alpha + beta @ u)
