"""Upwind first-derivative schemes, written on shifted views of one padded array.

A scheme is a function ``scheme(shift, inv_dx) -> (left, right)``: ``shift(k)`` returns the
values phi_{i+k} for every interior node i (a slice of the padded array), and the result is
the pair of one-sided derivative approximations (phi_x^-, phi_x^+) at every node. Writing the
schemes this way lets XLA fuse every stencil of every dimension, the Hamiltonian and the
Runge-Kutta update into one loop over the grid (see shared/notes/fast-level-sets-on-xla-cpu.md).

The formulas are those of Osher & Fedkiw, *Level Set Methods and Dynamic Implicit Surfaces*,
sections 3.3-3.4 (ENO, WENO5), with the WENO epsilon of hj_reachability (1e-6, absolute) so that
both solvers compute the same values.
"""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp
from jax import lax

__all__ = ["SCHEMES", "Scheme", "ghost_width", "get_scheme"]

Shift = Callable[[int], jnp.ndarray]
Scheme = Callable[[Shift, float], tuple[jnp.ndarray, jnp.ndarray]]

WENO_EPS = 1e-6


def _differences(shift: Shift, inv_dx: float, lo: int, hi: int) -> dict[int, jnp.ndarray]:
    """D^- phi_{i+j} = (phi_{i+j} - phi_{i+j-1}) / dx for j in [lo, hi]."""
    values = {k: shift(k) for k in range(lo - 1, hi + 1)}
    return {j: (values[j] - values[j - 1]) * inv_dx for j in range(lo, hi + 1)}


def first_order(shift: Shift, inv_dx: float):
    d = _differences(shift, inv_dx, 0, 1)
    return d[0], d[1]


def eno2(shift: Shift, inv_dx: float):
    """Second-order ENO: the first difference plus the smaller second difference."""
    d = _differences(shift, inv_dx, -1, 2)
    dd = {j: d[j + 1] - d[j] for j in (-1, 0, 1)}  # (phi_{j+1} - 2 phi_j + phi_{j-1}) / dx at i + j
    left = d[0] + 0.5 * jnp.where(jnp.abs(dd[0]) < jnp.abs(dd[-1]), dd[0], dd[-1])
    right = d[1] - 0.5 * jnp.where(jnp.abs(dd[1]) < jnp.abs(dd[0]), dd[1], dd[0])
    return left, right


def _rescale(b: list[jnp.ndarray]) -> list[jnp.ndarray]:
    """Multiply the b_k by the power of two nearest 1 / max(b): exact, and no division.

    The product-form WENO weights below multiply two or three smoothness indicators; this keeps
    those products finite in float32 for indicators up to about 1e13 (gradients up to ~1e6).
    """
    m = b[0]
    for x in b[1:]:
        m = jnp.maximum(m, x)
    bits = lax.bitcast_convert_type(m.astype(jnp.float32), jnp.int32)
    scale = lax.bitcast_convert_type(jnp.int32(0x7F000000) - (bits & jnp.int32(0x7F800000)), jnp.float32)
    return [x * scale for x in b]


def _weno_combine(candidates, indicators, linear_weights):
    """sum_k w_k phi_k with w_k = d_k / (S_k + eps)^2 normalised, in product form (one reciprocal)."""
    b = _rescale([s + WENO_EPS for s in indicators])
    a = [x * x for x in b]
    if len(a) == 2:
        u = [linear_weights[0] * a[1], linear_weights[1] * a[0]]
    else:
        u = [linear_weights[0] * a[1] * a[2], linear_weights[1] * a[0] * a[2], linear_weights[2] * a[0] * a[1]]
    numerator = sum(uk * ck for uk, ck in zip(u, candidates, strict=True))
    return numerator * (1.0 / sum(u))


def _weno3_side(v1, v2, v3):
    candidates = (0.5 * (3.0 * v2 - v1), 0.5 * (v2 + v3))
    indicators = ((v2 - v1) ** 2, (v3 - v2) ** 2)
    return _weno_combine(candidates, indicators, (1.0 / 3.0, 2.0 / 3.0))


def weno3(shift: Shift, inv_dx: float):
    d = _differences(shift, inv_dx, -1, 2)
    return _weno3_side(d[-1], d[0], d[1]), _weno3_side(d[2], d[1], d[0])


def _weno5_side(v1, v2, v3, v4, v5):
    candidates = (
        v1 * (1.0 / 3.0) - v2 * (7.0 / 6.0) + v3 * (11.0 / 6.0),
        v2 * (-1.0 / 6.0) + v3 * (5.0 / 6.0) + v4 * (1.0 / 3.0),
        v3 * (1.0 / 3.0) + v4 * (5.0 / 6.0) - v5 * (1.0 / 6.0),
    )
    s1a, s2a, s3a = v1 - 2.0 * v2 + v3, v2 - 2.0 * v3 + v4, v3 - 2.0 * v4 + v5
    s1b, s2b, s3b = v1 - 4.0 * v2 + 3.0 * v3, v2 - v4, 3.0 * v3 - 4.0 * v4 + v5
    c13, c14 = 13.0 / 12.0, 0.25
    indicators = (
        c13 * s1a * s1a + c14 * s1b * s1b,
        c13 * s2a * s2a + c14 * s2b * s2b,
        c13 * s3a * s3a + c14 * s3b * s3b,
    )
    return _weno_combine(candidates, indicators, (0.1, 0.6, 0.3))


def weno5(shift: Shift, inv_dx: float):
    d = _differences(shift, inv_dx, -2, 3)
    left = _weno5_side(d[-2], d[-1], d[0], d[1], d[2])
    right = _weno5_side(d[3], d[2], d[1], d[0], d[-1])
    return left, right


SCHEMES: dict[str, tuple[Scheme, int]] = {
    "first_order": (first_order, 1),
    "eno2": (eno2, 2),
    "weno3": (weno3, 2),
    "weno5": (weno5, 3),
}


def get_scheme(name: str) -> Scheme:
    if name not in SCHEMES:
        raise ValueError(f"unknown upwind scheme {name!r}; expected one of {sorted(SCHEMES)}")
    return SCHEMES[name][0]


def ghost_width(name: str) -> int:
    get_scheme(name)
    return SCHEMES[name][1]
