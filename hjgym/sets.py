"""Control and disturbance sets, and signed-distance target functions.

Two kinds of objects live here, all immutable JAX pytrees (equinox modules):

* Input sets (`Box`, `Ball`) bound the control u or the disturbance d. What the solver, the
  filters and the optimal controllers need from them is the support function
  ``max_{u in S} c . u`` and its maximiser.
* Target functions (`Sphere`, `Rectangle`, `Union`, ...) map one state x to a scalar l(x) whose
  sub-zero level set is the target set L = {x : l(x) <= 0} of the paper (section III).
  Time-varying ones (`MovingSpheres`, `TimeUnion`) map (x, t) to l(x, t): the moving targets and
  obstacles of a reach-avoid solve (`hjgym.reach.solve(..., obstacle=o)`).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = [
    "Ball",
    "Box",
    "Complement",
    "InputSet",
    "Intersection",
    "MovingSpheres",
    "Offset",
    "Rectangle",
    "Sphere",
    "TargetFunction",
    "TimeUnion",
    "TimeVaryingTarget",
    "Union",
]


def _vector(x) -> jnp.ndarray:
    return jnp.atleast_1d(jnp.asarray(x, dtype=jnp.float32))


def _scalar(x) -> jnp.ndarray:
    return jnp.asarray(x, dtype=jnp.float32)


class InputSet(eqx.Module):
    """A compact convex set of inputs (controls or disturbances)."""

    @property
    def dim(self) -> int:
        raise NotImplementedError

    def support_terms(self, c: Sequence) -> jnp.ndarray:
        """``max_{u in S} sum_j c[j] u_j`` for a list of coefficient arrays (any common shape).

        The list form lets the grid solver pass one array per input component, broadcast over
        the grid, without stacking them into one large array.
        """
        raise NotImplementedError

    def support(self, c) -> jnp.ndarray:
        """The support function ``max_{u in S} c . u`` for ``c`` of shape ``(..., dim)``."""
        c = jnp.asarray(c)
        return self.support_terms([c[..., j] for j in range(self.dim)])

    def argmax(self, c) -> jnp.ndarray:
        """A maximiser of ``c . u`` over the set (the centre where ``c`` is zero)."""
        raise NotImplementedError

    def max_magnitudes(self) -> jnp.ndarray:
        """Per component, the largest ``|u_j|`` over the set (the Lax-Friedrichs bound)."""
        raise NotImplementedError

    def contains(self, u, atol: float = 1e-6) -> jnp.ndarray:
        raise NotImplementedError

    def extreme_points(self) -> jnp.ndarray:
        """A fixed set of extreme actions, shape ``(k, dim)``: the candidates of a bang-bang
        choice (the sampled-data reachability controller of `hjgym.filters` compares them)."""
        raise NotImplementedError

    def project(self, u) -> jnp.ndarray:
        """The Euclidean projection of ``u`` onto the set."""
        raise NotImplementedError


class Box(InputSet):
    """The axis-aligned box ``{u : lo <= u <= hi}``."""

    lo: jnp.ndarray = eqx.field(converter=_vector)
    hi: jnp.ndarray = eqx.field(converter=_vector)

    def __check_init__(self):
        if self.lo.shape != self.hi.shape:
            raise ValueError(f"Box bounds differ in shape: lo {self.lo.shape}, hi {self.hi.shape}")
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"Box needs finite bounds with lo <= hi; got lo={lo}, hi={hi}")

    @classmethod
    def symmetric(cls, bound) -> Box:
        bound = np.atleast_1d(np.asarray(bound, dtype=np.float32))
        return cls(-bound, bound)

    @property
    def dim(self) -> int:
        return self.lo.shape[0]

    def support_terms(self, c):
        center = (self.lo + self.hi) / 2
        half = (self.hi - self.lo) / 2
        return sum(c[j] * center[j] + jnp.abs(c[j]) * half[j] for j in range(self.dim))

    def argmax(self, c):
        c = jnp.asarray(c)
        return jnp.where(c > 0, self.hi, jnp.where(c < 0, self.lo, (self.lo + self.hi) / 2))

    def max_magnitudes(self):
        return jnp.maximum(jnp.abs(self.lo), jnp.abs(self.hi))

    def contains(self, u, atol=1e-6):
        u = jnp.asarray(u)
        return jnp.all((u >= self.lo - atol) & (u <= self.hi + atol), axis=-1)

    def project(self, u):
        return jnp.clip(u, self.lo, self.hi)

    def extreme_points(self):
        """The 2^dim vertices."""
        corners = np.array(list(itertools.product((0.0, 1.0), repeat=self.dim)), np.float32)
        return self.lo + corners * (self.hi - self.lo)


class Ball(InputSet):
    """The Euclidean ball ``{u : ||u - center|| <= radius}``."""

    center: jnp.ndarray = eqx.field(converter=_vector)
    radius: jnp.ndarray = eqx.field(converter=_scalar)

    def __check_init__(self):
        r = float(np.asarray(self.radius))
        if not (np.isfinite(r) and r >= 0):
            raise ValueError(f"Ball radius must be finite and >= 0; got {r}")

    @classmethod
    def centered(cls, dim: int, radius) -> Ball:
        return cls(np.zeros(dim, np.float32), radius)

    @property
    def dim(self) -> int:
        return self.center.shape[0]

    def support_terms(self, c):
        linear = sum(c[j] * self.center[j] for j in range(self.dim))
        sq = sum(c[j] * c[j] for j in range(self.dim))
        positive = sq > 0  # the norm with a finite gradient at c = 0 (as `_norm`): a bare sqrt's is NaN
        return linear + self.radius * jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)

    def argmax(self, c):
        c = jnp.asarray(c)
        norm = jnp.linalg.norm(c, axis=-1, keepdims=True)
        safe = jnp.where(norm > 0, norm, 1.0)
        return self.center + self.radius * jnp.where(norm > 0, c / safe, 0.0)

    def max_magnitudes(self):
        return jnp.abs(self.center) + self.radius

    def contains(self, u, atol=1e-6):
        return jnp.linalg.norm(jnp.asarray(u) - self.center, axis=-1) <= self.radius + atol

    def project(self, u):
        offset = jnp.asarray(u) - self.center
        norm = jnp.linalg.norm(offset, axis=-1, keepdims=True)
        scale = jnp.where(norm > self.radius, self.radius / jnp.where(norm > 0, norm, 1.0), 1.0)
        return self.center + offset * scale

    def extreme_points(self):
        """The 2 dim boundary points on the axes and, for dim <= 3, the 2^dim on the diagonals."""
        eye = np.eye(self.dim, dtype=np.float32)
        dirs = [eye, -eye]
        if self.dim <= 3:
            dirs.append(np.array(list(itertools.product((-1.0, 1.0), repeat=self.dim)), np.float32)
                        / np.sqrt(self.dim))
        return self.center + self.radius * np.concatenate(dirs)


# --------------------------------------------------------------------------------------------
# Target functions l(x)


class TargetFunction(eqx.Module):
    """A function l(x) of one state; the target set is ``{x : l(x) <= 0}``."""

    def __call__(self, x) -> jnp.ndarray:
        raise NotImplementedError


def _dims(dims) -> tuple[int, ...]:
    return tuple(int(d) for d in dims)


def _norm(v):
    """``||v||`` over the last axis with a finite gradient everywhere (0 at v = 0, where
    ``jnp.linalg.norm``'s is NaN -- and a NaN gradient survives a ``jnp.where`` around it)."""
    sq = jnp.sum(v * v, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


class Sphere(TargetFunction):
    """Signed distance to a sphere (a disk in 2D) in the state components ``dims``."""

    center: jnp.ndarray = eqx.field(converter=_vector)
    radius: jnp.ndarray = eqx.field(converter=_scalar)
    dims: tuple[int, ...] = eqx.field(static=True, converter=_dims)

    def __check_init__(self):
        if len(self.dims) != self.center.shape[0]:
            raise ValueError(f"Sphere: {len(self.dims)} dims {self.dims} for a centre of size "
                             f"{self.center.shape[0]}")

    def __call__(self, x):
        p = jnp.asarray(x)[..., list(self.dims)]
        return _norm(p - self.center) - self.radius


class Rectangle(TargetFunction):
    """The box ``lo <= x[dims] <= hi`` as a target.

    With ``exact=True`` l is the Euclidean signed distance; with ``exact=False`` it is the
    Chebyshev form ``max_i max(lo_i - x_i, x_i - hi_i)`` (the rocket's landing pad in the paper,
    l = max(|y| - 20, z - 20, -z)). Both have the same zero level set.
    """

    lo: jnp.ndarray = eqx.field(converter=_vector)
    hi: jnp.ndarray = eqx.field(converter=_vector)
    dims: tuple[int, ...] = eqx.field(static=True, converter=_dims)
    exact: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if not (len(self.dims) == self.lo.shape[0] == self.hi.shape[0]):
            raise ValueError(f"Rectangle: dims {self.dims}, lo {self.lo.shape}, hi {self.hi.shape} differ")
        if not np.all(np.asarray(self.lo) <= np.asarray(self.hi)):
            raise ValueError(f"Rectangle needs lo <= hi; got lo={self.lo}, hi={self.hi}")

    def __call__(self, x):
        p = jnp.asarray(x)[..., list(self.dims)]
        q = jnp.maximum(self.lo - p, p - self.hi)  # per axis: > 0 outside
        inside = jnp.max(q, axis=-1)
        if not self.exact:
            return inside
        outside = _norm(jnp.maximum(q, 0.0))
        return jnp.where(inside > 0, outside, inside)


class Offset(TargetFunction):
    """``l = l_part - margin``: the part inflated by ``margin`` (exactly, for a signed distance:
    a box inflated by a disk's radius gets rounded corners)."""

    part: TargetFunction
    margin: jnp.ndarray = eqx.field(converter=_scalar)

    def __call__(self, x):
        return self.part(x) - self.margin


class Union(TargetFunction):
    """The union of targets: ``l = min_i l_i``."""

    parts: tuple[TargetFunction, ...]

    def __init__(self, *parts: TargetFunction):
        if not parts:
            raise ValueError("Union needs at least one target")
        self.parts = tuple(parts)

    def __call__(self, x):
        values = jnp.stack([p(x) for p in self.parts], axis=-1)
        return jnp.min(values, axis=-1)


class Intersection(TargetFunction):
    """The intersection of targets: ``l = max_i l_i``."""

    parts: tuple[TargetFunction, ...]

    def __init__(self, *parts: TargetFunction):
        if not parts:
            raise ValueError("Intersection needs at least one target")
        self.parts = tuple(parts)

    def __call__(self, x):
        values = jnp.stack([p(x) for p in self.parts], axis=-1)
        return jnp.max(values, axis=-1)


class Complement(TargetFunction):
    """The complement of a target: ``l = -l_part``."""

    part: TargetFunction

    def __call__(self, x):
        return -self.part(x)


class TimeVaryingTarget(eqx.Module):
    """A function l(x, t) of one state and the time; the target (or obstacle) at time t is
    ``{x : l(x, t) <= 0}``. The solver tells it from a `TargetFunction` by its two arguments."""

    def __call__(self, x, t) -> jnp.ndarray:
        raise NotImplementedError


def _matrix(x) -> jnp.ndarray:
    return jnp.atleast_2d(jnp.asarray(x, jnp.float32))


class MovingSpheres(TimeVaryingTarget):
    """Signed distance to the nearest of k spheres (disks in 2D) in the components ``dims`` whose
    centres move at constant velocities: c_i(t) = ``centers[i]`` + ``velocities[i]`` t,
    l(x, t) = min_i ||x[dims] - c_i(t)|| - ``radii[i]``."""

    centers: jnp.ndarray = eqx.field(converter=_matrix)  # (k, len(dims))
    velocities: jnp.ndarray = eqx.field(converter=_matrix)
    radii: jnp.ndarray = eqx.field(converter=_vector)  # (k,)
    dims: tuple[int, ...] = eqx.field(static=True, converter=_dims)

    def __check_init__(self):
        k, d = self.centers.shape
        if self.velocities.shape != (k, d) or self.radii.shape != (k,) or len(self.dims) != d:
            raise ValueError(f"MovingSpheres: centres {self.centers.shape}, velocities {self.velocities.shape}, "
                             f"radii {self.radii.shape} and dims {self.dims} must describe k spheres in "
                             f"{len(self.dims)} dimensions: (k, {len(self.dims)}), (k, {len(self.dims)}), (k,)")
        if not np.all(np.asarray(self.radii) >= 0):
            raise ValueError(f"MovingSpheres: radii must be >= 0; got {np.asarray(self.radii).tolist()}")

    def centers_at(self, t) -> jnp.ndarray:
        """The centres (k, len(dims)) at time t."""
        return self.centers + self.velocities * jnp.asarray(t, jnp.float32)

    def __call__(self, x, t):
        p = jnp.asarray(x)[..., list(self.dims)]
        return jnp.min(_norm(p[..., None, :] - self.centers_at(t)) - self.radii, axis=-1)


class TimeUnion(TimeVaryingTarget):
    """The union of targets of (x, t) and of x alone: ``l(x, t) = min_i l_i``."""

    parts: tuple[TargetFunction | TimeVaryingTarget, ...]

    def __init__(self, *parts: TargetFunction | TimeVaryingTarget):
        if not parts:
            raise ValueError("TimeUnion needs at least one target")
        bad = [p for p in parts if not isinstance(p, TargetFunction | TimeVaryingTarget)]
        if bad:
            raise ValueError(f"TimeUnion takes TargetFunction and TimeVaryingTarget parts; got {bad}")
        self.parts = tuple(parts)

    def __call__(self, x, t):
        values = [p(x, t) if isinstance(p, TimeVaryingTarget) else p(x) for p in self.parts]
        return jnp.min(jnp.stack(values, axis=-1), axis=-1)
