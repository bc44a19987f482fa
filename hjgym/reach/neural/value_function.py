"""`NeuralValueFunction`: V(x, t) from a sine network, with the exact boundary condition.

    exact:    V(x, t) = l(x) + (T - t) s NN(z(x, t))      so V(x, T) = l(x) by construction
    additive: V(x, t) = l(x) + s NN(z(x, t))              (DeepReach's original form; the
                                                           boundary condition is a loss term)

with s the value scale and z the normalised input: 2 t / T - 1, then per state component
(x_i - centre_i) / half_width_i over the domain box, or (sin x_i, cos x_i) for an angle.
Value, gradient and time derivative are exact derivatives of that expression (the network's
input gradient comes from its hand-written reverse pass, the rest from JAX autodiff).

Levels. ``vf.with_level(delta)`` is the value function V - delta: its zero level set is the
delta level set of V. Scenario verification (`hjgym.reach.neural.verify`) returns the delta for
which {V <= delta} (liveness: every state there reaches the target) or {V > delta} (safety:
every state there stays safe) is verified; a filter built on ``vf.with_level(delta)`` then
enforces the verified set, with the same sign conventions as any other value function.
"""

from __future__ import annotations

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjgym._files import json_default
from hjgym.reach.neural.network import SineNetwork
from hjgym.reach.value_function import ValueFunction, in_box
from hjgym.sets import TargetFunction

__all__ = ["FORMS", "NEURAL_OUT_OF_DOMAIN", "NeuralValueFunction"]

FORMS = ("exact", "additive")
#: what a state outside the domain box gets (`NeuralValueFunction.with_options`)
NEURAL_OUT_OF_DOMAIN = ("extrapolate", "clamp", "error")


class NeuralValueFunction(ValueFunction):
    """A learned value function (see the module docstring for its form).

    Attributes:
        network: the `SineNetwork`.
        target: l(x).
        lo, hi: the domain box (normalisation; `in_domain`).
        horizon: T.
        value_scale: s.
        level: delta; the value returned is V - delta (0 unless from `with_level`).
        mode, form, angle_dims: static; see `NeuralProblem`.
        metadata_json: training and verification records (JSON).
    """

    network: SineNetwork
    target: TargetFunction
    lo: jnp.ndarray
    hi: jnp.ndarray
    level: jnp.ndarray
    horizon: float = eqx.field(static=True)
    value_scale: float = eqx.field(static=True)
    mode: str = eqx.field(static=True)
    form: str = eqx.field(static=True)
    angle_dims: tuple[int, ...] = eqx.field(static=True)
    metadata_json: str = eqx.field(static=True, default="{}")
    out_of_domain: str = eqx.field(static=True, default="extrapolate")

    def __check_init__(self):
        if self.form not in FORMS:
            raise ValueError(f"unknown form {self.form!r}; expected one of {FORMS}")
        if self.out_of_domain not in NEURAL_OUT_OF_DOMAIN:
            raise ValueError(f"unknown out_of_domain policy {self.out_of_domain!r}; expected one of "
                             f"{NEURAL_OUT_OF_DOMAIN}")
        expected = 1 + self.lo.shape[0] + len(self.angle_dims)
        if self.network.in_dim != expected:
            raise ValueError(f"network takes {self.network.in_dim} inputs; this state needs {expected}")

    # ---- interface ---------------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return self.lo.shape[0]

    @property
    def is_time_invariant(self) -> bool:
        return False

    @property
    def metadata(self) -> dict:
        return json.loads(self.metadata_json)

    def in_domain(self, x) -> jnp.ndarray:
        """True where every non-angle component lies in [lo, hi] (batched over leading dims)."""
        angles = np.zeros(self.state_dim, bool)
        angles[list(self.angle_dims)] = True
        return in_box(x, self.lo, self.hi, angles)  # lo, hi: arrays of the pytree, traced under jit

    def _value(self, x, t):
        return self.value_batch(x[None], t[None])[0]

    def _gradient(self, x, t):
        return self.derivatives(x[None], t[None])[2][0]

    def _time_derivative(self, x, t):
        return self.derivatives(x[None], t[None])[1][0]

    # ---- levels and metadata -----------------------------------------------------------------
    def with_level(self, delta) -> NeuralValueFunction:
        """The value function V - delta (replacing any previous level): its zero level set is
        {V = delta}. Use the delta of a `VerificationReport` to filter with the verified set."""
        return eqx.tree_at(lambda v: v.level, self, jnp.asarray(delta, jnp.float32))

    def with_metadata(self, **entries) -> NeuralValueFunction:
        meta = self.metadata
        meta.update(entries)
        return dataclasses.replace(self, metadata_json=json.dumps(meta, sort_keys=True, default=json_default))

    def with_options(self, *, out_of_domain: str | None = None) -> NeuralValueFunction:
        """The same function with another policy for states outside the domain box (the grid value
        functions' choice): ``"extrapolate"`` (the default) evaluates the network there, where it
        was never trained; ``"clamp"`` evaluates at the nearest point of the box; ``"error"``
        raises at run time (also under jit, through ``equinox.error_if``). Angles are never out."""
        return dataclasses.replace(self, out_of_domain=out_of_domain or self.out_of_domain)

    def _domain_policy(self, x):
        """``x`` (B, n) after the out-of-domain policy."""
        if self.out_of_domain == "extrapolate":
            return x
        if self.out_of_domain == "clamp":
            angles = np.zeros(self.state_dim, bool)
            angles[list(self.angle_dims)] = True
            return jnp.where(angles, x, jnp.clip(x, self.lo, self.hi))
        return eqx.error_if(x, ~self.in_domain(x), "state outside the neural value function's domain box")

    def with_network(self, network: SineNetwork) -> NeuralValueFunction:
        return eqx.tree_at(lambda v: v.network, self, network)

    # ---- batched evaluation (also the training loss's building block) ------------------------
    def encode(self, x, t) -> jnp.ndarray:
        """The network input z(x, t) for one state."""
        centre = (self.lo + self.hi) / 2
        half = (self.hi - self.lo) / 2
        parts = [jnp.reshape(2.0 * t / self.horizon - 1.0, (1,))]
        for i in range(self.state_dim):
            if i in self.angle_dims:
                parts.append(jnp.stack([jnp.sin(x[i]), jnp.cos(x[i])]))
            else:
                parts.append(jnp.reshape((x[i] - centre[i]) / half[i], (1,)))
        return jnp.concatenate(parts)

    def value_batch(self, x, t) -> jnp.ndarray:
        """V(x, t) - level for x of shape (B, n) and t of shape (B,)."""
        x = self._domain_policy(x)
        z = jax.vmap(self.encode)(x, t)
        o = self.network.forward(z)
        l_val = jax.vmap(self.target)(x)
        return self._combine_value(l_val, o, t) - self.level

    def derivatives(self, x, t, fused_backward: bool = False, backward_precision: str = "float32"):
        """(V - level, D_t V, grad_x V) for x of shape (B, n) and t of shape (B,).

        ``fused_backward`` selects the network's hand-written backward pass for the parameter
        gradient (the training loss; see `SineNetwork.value_and_input_grad` for
        ``backward_precision``); the default is differentiable to any order.
        """
        x = self._domain_policy(x)
        z = jax.vmap(self.encode)(x, t)
        o, g = self.network.value_and_input_grad(z, fused_backward, backward_precision)

        def input_chain(x1, t1, g1):
            _, vjp = jax.vjp(self.encode, x1, t1)
            return vjp(g1)

        dnn_dx, dnn_dt = jax.vmap(input_chain)(x, t, g)
        l_val, l_grad = jax.vmap(jax.value_and_grad(self.target))(x)
        s = self.value_scale
        if self.form == "exact":
            tau = self.horizon - t
            dv_dt = -s * o + tau * s * dnn_dt
            dv_dx = l_grad + (tau * s)[:, None] * dnn_dx
        else:
            dv_dt = s * dnn_dt
            dv_dx = l_grad + s * dnn_dx
        return self._combine_value(l_val, o, t) - self.level, dv_dt, dv_dx

    def _combine_value(self, l_val, o, t):
        if self.form == "exact":
            return l_val + (self.horizon - t) * self.value_scale * o
        return l_val + self.value_scale * o

    def value_and_derivatives(self, x, t=None):
        """(V, D_t V, grad V) at one state or a batch (..., n), t broadcast; jit-compiled."""
        return _value_and_derivatives(self, jnp.asarray(x, jnp.float32),
                                      jnp.zeros((), jnp.float32) if t is None else jnp.asarray(t, jnp.float32))


@eqx.filter_jit
def _value_and_derivatives(vf: NeuralValueFunction, x, t):
    lead = x.shape[:-1]
    flat = x.reshape(-1, vf.state_dim)
    tt = jnp.broadcast_to(t, lead).reshape(-1)
    v, dt, dx = vf.derivatives(flat, tt)
    return v.reshape(lead), dt.reshape(lead), dx.reshape(*lead, vf.state_dim)
