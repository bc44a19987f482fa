"""sin and cos of float32 arrays as plain arithmetic, so that XLA vectorises them.

On XLA:CPU ``jnp.sin`` lowers to a scalar routine, about 15x slower than the polynomial below,
which XLA vectorises as PyTorch's sine is (bench/RESULTS.md, the neural training step). Used by
the sine networks (`hjgym.reach.neural.network`) and by the sampling MPC's rollouts
(`hjgym.baselines.polytrig`).

Cody-Waite range reduction by pi in three parts, then Taylor polynomials on [-pi/2, pi/2]: the
absolute error is below 2e-7 for |x| up to about 1e4 (the inputs of a SIREN layer stay within a
few hundred). Plain jnp arithmetic, so it differentiates (``round`` has derivative zero, which is
right: the reduction is piecewise constant) and runs on any backend.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["sincos"]

_INV_PI = np.float32(1.0 / np.pi)
_PI_A = np.float32(3.140625)  # exact in 8 bits: k * _PI_A is exact for |k| < 2^16
_PI_B = np.float32(np.pi - 3.140625)
_PI_C = np.float32(np.pi - float(_PI_A) - float(_PI_B))


def sincos(x):
    """(sin x, cos x) elementwise."""
    k = jnp.round(x * _INV_PI)
    r = ((x - k * _PI_A) - k * _PI_B) - k * _PI_C  # r in [-pi/2, pi/2]
    r2 = r * r
    s = r * (1.0 + r2 * (-1.0 / 6 + r2 * (1.0 / 120 + r2 * (-1.0 / 5040 + r2 * (1.0 / 362880
                                                                                + r2 * (-1.0 / 39916800))))))
    c = 1.0 + r2 * (-0.5 + r2 * (1.0 / 24 + r2 * (-1.0 / 720 + r2 * (1.0 / 40320 + r2 * (
        -1.0 / 3628800 + r2 * (1.0 / 479001600))))))
    sign = 1.0 - 2.0 * (k - 2.0 * jnp.floor(0.5 * k))  # (-1)^k
    return s * sign, c * sign
