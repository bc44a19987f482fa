"""The HJI-VI residual loss of DeepReach (paper section III; DeepReach's ``hji_loss``).

    r(x, t) = min{ D_t V + H(x, grad V), l(x) - V }      (the VI of DESIGN.md, both modes)

The loss is mean |r| over the sampled (x, t); with the additive form, plus
``dirichlet_weight * mean |V(x, T) - l(x)|`` over the samples at t = T (the exact form meets
the boundary condition by construction). On a CPU the batch is processed in chunks inside one
``lax.scan`` so that each chunk's activations stay in cache: the parameter gradient is the sum
of the chunks' gradients, the same number up to float rounding.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hjgym.dynamics.base import ControlAffineDynamics
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["hji_residual", "loss_and_grad"]


def hji_residual(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, x, t, fused_backward: bool = False,
                 backward_precision: str = "float32"):
    """(r, V - l) at a batch: the VI residual and the boundary mismatch (exact form: 0 at t = T)."""
    v, dv_dt, dv_dx = vf.derivatives(x, t, fused_backward, backward_precision)
    v = v + vf.level
    l_val = jax.vmap(vf.target)(x)
    ham = jax.vmap(lambda xi, pi: dynamics.hamiltonian(xi, pi, vf.mode))(x, dv_dx)
    return jnp.minimum(dv_dt + ham, l_val - v), v - l_val


def _chunk_loss(network, vf, dynamics, x, t, boundary, n_total, n_boundary, dirichlet_weight, precision):
    vf = vf.with_network(network)
    r, mismatch = hji_residual(vf, dynamics, x, t, fused_backward=True, backward_precision=precision)
    loss = jnp.sum(jnp.abs(r)) / n_total
    if vf.form == "additive" and dirichlet_weight:
        loss = loss + dirichlet_weight * jnp.sum(jnp.where(boundary, jnp.abs(mismatch), 0.0)) / max(n_boundary, 1)
    return loss


def loss_and_grad(vf: NeuralValueFunction, dynamics: ControlAffineDynamics, x, t, boundary, *, chunk: int,
                  n_boundary: int, dirichlet_weight: float = 1.0, backward_precision: str = "float32"):
    """(loss, d loss / d network) over a batch x (B, n), t (B,), boundary mask (B,).

    ``chunk`` must divide B; ``chunk == B`` is one pass (what a GPU wants).
    """
    b = x.shape[0]
    if b % chunk:
        raise ValueError(f"chunk {chunk} does not divide the batch {b}")
    grad_fn = jax.value_and_grad(_chunk_loss)
    args = (dynamics,)
    if chunk == b:
        return grad_fn(vf.network, vf, *args, x, t, boundary, b, n_boundary, dirichlet_weight, backward_precision)
    n = b // chunk

    def body(acc, inputs):
        xc, tc, bc = inputs
        loss, grads = grad_fn(vf.network, vf, *args, xc, tc, bc, b, n_boundary, dirichlet_weight,
                              backward_precision)
        return jax.tree.map(jnp.add, acc, (loss, grads)), None

    zero = (jnp.zeros((), jnp.float32), jax.tree.map(jnp.zeros_like, vf.network))
    (loss, grads), _ = jax.lax.scan(
        body, zero, (x.reshape(n, chunk, -1), t.reshape(n, chunk), boundary.reshape(n, chunk)))
    return loss, grads
