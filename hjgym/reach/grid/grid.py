"""Uniform Cartesian grids with periodic dimensions."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np

__all__ = ["Grid"]


def _floats(v) -> tuple[float, ...]:
    return tuple(float(x) for x in np.atleast_1d(np.asarray(v, dtype=np.float64)))


def _ints(v) -> tuple[int, ...]:
    return tuple(int(x) for x in np.atleast_1d(v))


class Grid(eqx.Module):
    """A uniform grid over the box [lo, hi] with ``shape`` nodes.

    In a periodic dimension the nodes are ``lo + k (hi - lo) / N`` for k = 0..N-1 (``hi`` is the
    same point as ``lo`` and is not repeated); elsewhere they include both ends, with spacing
    ``(hi - lo) / (N - 1)``. This is hj_reachability's convention, so grids agree node for node.
    """

    lo: tuple[float, ...] = eqx.field(static=True, converter=_floats)
    hi: tuple[float, ...] = eqx.field(static=True, converter=_floats)
    shape: tuple[int, ...] = eqx.field(static=True, converter=_ints)
    periodic_dims: tuple[int, ...] = eqx.field(static=True, converter=_ints, default=())

    def __check_init__(self):
        n = len(self.shape)
        if not (len(self.lo) == len(self.hi) == n):
            raise ValueError(f"Grid: lo {self.lo}, hi {self.hi} and shape {self.shape} differ in length")
        for i, (a, b, m) in enumerate(zip(self.lo, self.hi, self.shape, strict=True)):
            if not (np.isfinite(a) and np.isfinite(b) and a < b):
                raise ValueError(f"Grid dimension {i}: need finite lo < hi, got [{a}, {b}]")
            if m < 3:
                raise ValueError(f"Grid dimension {i}: need at least 3 nodes, got {m}")
        for d in self.periodic_dims:
            if not 0 <= d < n:
                raise ValueError(f"Grid: periodic dimension {d} is not in 0..{n - 1}")

    @classmethod
    def from_spacing(cls, lo: Sequence[float], hi: Sequence[float], spacing: Sequence[float],
                     periodic_dims: Sequence[int] = ()) -> Grid:
        """The grid whose spacing is (about) ``spacing`` in each dimension."""
        shape = []
        for i, (a, b, h) in enumerate(zip(lo, hi, spacing, strict=True)):
            cells = max(2, int(round((b - a) / h)))
            shape.append(cells if i in periodic_dims else cells + 1)
        return cls(lo, hi, tuple(shape), tuple(periodic_dims))

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacings(self) -> tuple[float, ...]:
        return tuple(
            (b - a) / (n if i in self.periodic_dims else n - 1)
            for i, (a, b, n) in enumerate(zip(self.lo, self.hi, self.shape, strict=True))
        )

    @property
    def is_periodic(self) -> tuple[bool, ...]:
        return tuple(i in self.periodic_dims for i in range(self.ndim))

    def coordinate_vector(self, i: int) -> np.ndarray:
        return self.lo[i] + self.spacings[i] * np.arange(self.shape[i], dtype=np.float64)

    def coordinate_vectors(self) -> list[np.ndarray]:
        return [self.coordinate_vector(i) for i in range(self.ndim)]

    def broadcast_coordinates(self, dtype=np.float32) -> list[np.ndarray]:
        """One array per dimension, shaped (1, .., N_i, .., 1) to broadcast over the grid."""
        out = []
        for i in range(self.ndim):
            shape = [1] * self.ndim
            shape[i] = self.shape[i]
            out.append(self.coordinate_vector(i).astype(dtype).reshape(shape))
        return out

    def states(self, dtype=np.float32) -> np.ndarray:
        """All nodes as an array of shape (*shape, ndim)."""
        mesh = np.meshgrid(*self.coordinate_vectors(), indexing="ij")
        return np.stack(mesh, axis=-1).astype(dtype)

    def cell_volume(self) -> float:
        return float(np.prod(self.spacings))

    def describe(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi), "shape": list(self.shape),
                "periodic_dims": list(self.periodic_dims)}
