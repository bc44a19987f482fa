"""The dynamics sampled on a grid as small broadcast arrays, with their sparsity.

For control-affine dynamics the Hamiltonian on the grid needs f1(x), f2(x), f3(x) and the
Lax-Friedrichs bounds at every node. Most entries depend on one or two coordinates only (the
Dubins drift depends on phi alone) and many are identically zero, so each entry is stored with
the shape (1, .., N_i, .., 1) of the axes it depends on, and zero entries are dropped from the
kernel altogether. Dependence is found from the Jacobian at random states and then checked
against a direct evaluation at random nodes; an entry that fails the check is sampled on the
full grid instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hjgym.dynamics.base import ControlAffineDynamics
from hjgym.reach.grid.grid import Grid

__all__ = ["GridCoefficients", "sample_dynamics"]


@dataclass(frozen=True)
class GridCoefficients:
    """f1, f2, f3 and the dissipation bound on a grid; ``None`` marks an identically zero entry."""

    drift: tuple  # n entries
    control: tuple  # n x m
    disturbance: tuple  # n x k
    dissipation: tuple  # n entries, per-node bounds |dH/dp_i|

    def pattern(self):
        """The static structure: which entries are present and their broadcast shapes."""
        def shape(a):
            return None if a is None else tuple(a.shape)
        return (
            tuple(shape(a) for a in self.drift),
            tuple(tuple(shape(a) for a in row) for row in self.control),
            tuple(tuple(shape(a) for a in row) for row in self.disturbance),
            tuple(shape(a) for a in self.dissipation),
        )

    def arrays(self):
        """The present entries as a flat tuple (the traced arguments of the kernel)."""
        flat = list(self.drift) + [a for row in self.control for a in row]
        flat += [a for row in self.disturbance for a in row] + list(self.dissipation)
        return tuple(jnp.asarray(a) for a in flat if a is not None)


def _all_entries(dynamics: ControlAffineDynamics, x):
    """f1(x), f2(x), f3(x) flattened into one vector (drift, then control, then disturbance)."""
    n, m, k = dynamics.state_dim, dynamics.control_dim, dynamics.disturbance_dim
    parts = [dynamics.drift(x).reshape(n), dynamics.control_matrix(x).reshape(n * m)]
    if k:
        parts.append(dynamics.disturbance_matrix(x).reshape(n * k))
    return jnp.concatenate(parts).astype(jnp.float32)


# module-level jits: the dynamics object is an argument, so repeated solves reuse the compilation
_entries_batch = jax.jit(jax.vmap(_all_entries, in_axes=(None, 0)))
_entries_jacobian = jax.jit(jax.vmap(jax.jacfwd(_all_entries, argnums=1), in_axes=(None, 0)))


def sample_dynamics(dynamics: ControlAffineDynamics, grid: Grid, seed: int = 0) -> GridCoefficients:
    if grid.ndim != dynamics.state_dim:
        raise ValueError(f"grid has {grid.ndim} dimensions but {type(dynamics).__name__} has "
                         f"{dynamics.state_dim} states")
    n, m, k = dynamics.state_dim, dynamics.control_dim, dynamics.disturbance_dim
    count = n + n * m + n * k
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    probe = (lo + (hi - lo) * rng.random((16, n))).astype(np.float32)
    jac = np.abs(np.asarray(_entries_jacobian(dynamics, jnp.asarray(probe)))).max(axis=0)  # (count, n)
    depends = jac > 0

    coords = grid.coordinate_vectors()
    center = np.array([c[len(c) // 2] for c in coords], dtype=np.float32)
    def eval_batch(states):
        return _entries_batch(dynamics, states)

    entries: list[np.ndarray] = [None] * count  # type: ignore[list-item]
    # Group entries by their dependence pattern and evaluate each group on its sub-grid.
    for pattern in {tuple(row) for row in depends}:
        sub_shape = [grid.shape[i] if pattern[i] else 1 for i in range(n)]
        mesh = np.meshgrid(*[coords[i] if pattern[i] else center[i:i + 1] for i in range(n)], indexing="ij")
        states = np.stack([g.reshape(-1) for g in mesh], axis=-1).astype(np.float32)
        values = np.asarray(eval_batch(jnp.asarray(states)))  # (prod(sub_shape), count)
        for e in range(count):
            if tuple(depends[e]) == pattern:
                entries[e] = values[:, e].reshape(sub_shape)
    # Check against a direct evaluation at random nodes; fall back to the full grid if needed.
    idx = [rng.integers(0, s, size=512) for s in grid.shape]
    states = np.stack([coords[i][idx[i]] for i in range(n)], axis=-1).astype(np.float32)
    direct = np.asarray(eval_batch(jnp.asarray(states)))
    for e in range(count):
        a = entries[e]
        approx = a[tuple(ix if a.shape[i] > 1 else np.zeros_like(ix) for i, ix in enumerate(idx))]
        if not np.allclose(approx, direct[:, e], rtol=1e-5, atol=1e-6):
            full = np.asarray(eval_batch(jnp.asarray(grid.states().reshape(-1, n))))[:, e]
            entries[e] = full.reshape(grid.shape)

    def squeeze_zero(a):
        return None if not np.any(a) else a.astype(np.float32)

    drift = tuple(squeeze_zero(entries[i]) for i in range(n))
    control = tuple(tuple(squeeze_zero(entries[n + i * m + j]) for j in range(m)) for i in range(n))
    base = n + n * m
    disturbance = tuple(tuple(squeeze_zero(entries[base + i * k + j]) for j in range(k)) for i in range(n))

    mu = np.asarray(dynamics.control_set.max_magnitudes())
    md = None if dynamics.disturbance_set is None else np.asarray(dynamics.disturbance_set.max_magnitudes())
    dissipation = []
    for i in range(n):
        bound = np.zeros([1] * n, np.float32)
        if drift[i] is not None:
            bound = bound + np.abs(drift[i])
        for j in range(m):
            if control[i][j] is not None:
                bound = bound + np.abs(control[i][j]) * mu[j]
        for j in range(k):
            if disturbance[i][j] is not None:
                bound = bound + np.abs(disturbance[i][j]) * md[j]
        dissipation.append(squeeze_zero(bound))
    return GridCoefficients(drift, control, disturbance, tuple(dissipation))
