"""The l2 projection operator onto (control set) intersected with a half-space or hyperplane.

    minimise ||u - u0||^2  subject to  u in U,  a . u <= c   (or a . u = c)

with U a box or a ball. Through the one-dimensional dual: for a multiplier lambda the minimiser
over U is u(lambda) = P_U(u0 - lambda a), and g(lambda) = a . u(lambda) - c is continuous and
nonincreasing. For a box g is piecewise linear with its kinks at the 2m points where a component
meets a bound, so its root is found exactly (up to rounding) by evaluating g at the kinks and
interpolating on the one linear piece that brackets zero; for a ball the solution has a closed
form. No iteration, so no iteration limit to hit, and it is batched with vmap.

`solve_projection` returns the action and whether the set was non-empty. Callers fall back to
another action when it is empty; the returned action always lies in U.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from hjgym.sets import Ball, Box, InputSet

__all__ = ["ProjectionResult", "project_ball", "project_box", "solve_projection"]

_TINY = 1e-12


class ProjectionResult(eqx.Module):
    action: jnp.ndarray  # (m,), always in U
    feasible: jnp.ndarray  # bool: the projection set was non-empty
    multiplier: jnp.ndarray  # the dual variable lambda (>= 0 for a half-space)


def _box_root(u0, a, c, lo, hi, equality: bool):
    """The root of g(lambda) = a . clip(u0 - lambda a, lo, hi) - c over the kinks of g."""
    def g(lam):
        return jnp.dot(a, jnp.clip(u0 - lam * a, lo, hi)) - c

    safe_a = jnp.where(a == 0, 1.0, a)
    kinks = jnp.concatenate([(u0 - lo) / safe_a, (u0 - hi) / safe_a])
    active = jnp.concatenate([a != 0, a != 0])
    kinks = jnp.where(active, kinks, 0.0)
    candidates = jnp.sort(jnp.concatenate([kinks, jnp.zeros((1,), kinks.dtype)]))
    if not equality:
        candidates = jnp.maximum(candidates, 0.0)
    values = jax.vmap(g)(candidates)  # nonincreasing along the sorted candidates
    # g at -inf and +inf: the largest and smallest a . u over the box
    g_max = jnp.sum(jnp.maximum(a * lo, a * hi)) - c
    g_min = jnp.sum(jnp.minimum(a * lo, a * hi)) - c
    g0 = g(0.0)
    # the first candidate where g <= 0; the root lies between it and the one before
    k = jnp.argmax(values <= 0)
    k = jnp.where(jnp.any(values <= 0), k, candidates.shape[0] - 1)
    k_prev = jnp.maximum(k - 1, 0)
    # on the bracketing piece g is linear: the free components (strictly inside their bounds at
    # the piece's midpoint) move with lambda, the others sit at a bound; solve g = 0 on it.
    mid = 0.5 * (candidates[k] + candidates[k_prev])
    w = u0 - mid * a
    free = (w > lo) & (w < hi) & (a != 0)
    fixed = jnp.clip(w, lo, hi)
    slope = jnp.sum(jnp.where(free, a * a, 0.0))
    offset = jnp.sum(jnp.where(free, a * u0, a * fixed)) - c
    lam_piece = offset / jnp.where(slope > 0, slope, 1.0)
    lam = jnp.where(slope > 0, jnp.clip(lam_piece, candidates[k_prev], candidates[k]), candidates[k])
    lam = jnp.where(values[0] <= 0, candidates[0], lam)
    # relative to the constraint's scale, with an absolute floor of 1e-6 (in dV/dt units for the
    # filters): a constraint violated by less than that counts as satisfied
    scale = jnp.sum(jnp.abs(a) * jnp.maximum(jnp.abs(lo), jnp.abs(hi))) + jnp.abs(c) + 1.0
    tol = 1e-6 * scale
    if equality:
        feasible = (g_min <= tol) & (g_max >= -tol)
    else:
        feasible = g_min <= tol
        lam = jnp.where(g0 <= 0, 0.0, lam)
    return lam, feasible


def project_box(u0, a, c, box: Box, equality: bool = False) -> ProjectionResult:
    """Exact l2 projection of u0 onto {lo <= u <= hi} intersected with {a . u <= c} (or = c)."""
    u0, a, c = jnp.asarray(u0, jnp.float32), jnp.asarray(a, jnp.float32), jnp.asarray(c, jnp.float32)
    lam, feasible = _box_root(u0, a, c, box.lo, box.hi, equality)
    return ProjectionResult(jnp.clip(u0 - lam * a, box.lo, box.hi), feasible, lam)


def project_ball(u0, a, c, ball: Ball, equality: bool = False) -> ProjectionResult:
    """Exact l2 projection of u0 onto {||u - z|| <= r} intersected with {a . u <= c} (or = c)."""
    u0, a, c = jnp.asarray(u0, jnp.float32), jnp.asarray(a, jnp.float32), jnp.asarray(c, jnp.float32)
    z, r = ball.center, ball.radius
    a2 = jnp.dot(a, a)
    a_norm = jnp.sqrt(a2)
    safe_a2 = jnp.where(a2 > _TINY, a2, 1.0)
    # the constraint is inactive: the projection onto the ball
    p_ball = ball.project(u0)
    inactive = jnp.dot(a, p_ball) <= c
    # the constraint is active: the projection onto the ball intersected with the hyperplane
    lam_plane = (jnp.dot(a, u0) - c) / safe_a2
    on_plane = u0 - lam_plane * a  # projection of u0 onto the hyperplane
    inside = jnp.linalg.norm(on_plane - z) <= r
    z_plane = z - ((jnp.dot(a, z) - c) / safe_a2) * a  # centre of the circle ball ∩ plane
    dist = jnp.abs(jnp.dot(a, z) - c) / jnp.where(a_norm > 0, a_norm, 1.0)
    rho = jnp.sqrt(jnp.maximum(r * r - dist * dist, 0.0))
    offset = on_plane - z_plane
    off_norm = jnp.linalg.norm(offset)
    # if u0 projects onto the circle's centre every point of the circle is optimal: pick one
    perp = jnp.roll(a, 1) * jnp.where(jnp.arange(a.shape[0]) == 0, -1.0, 1.0)
    perp = perp - (jnp.dot(perp, a) / safe_a2) * a
    perp_norm = jnp.linalg.norm(perp)
    direction = jnp.where(off_norm > _TINY, offset / jnp.where(off_norm > 0, off_norm, 1.0),
                          perp / jnp.where(perp_norm > 0, perp_norm, 1.0))
    on_circle = z_plane + rho * direction
    active_solution = jnp.where(inside, on_plane, on_circle)
    scale = a_norm * (jnp.linalg.norm(z) + r) + jnp.abs(c) + 1.0
    tol = 1e-6 * scale
    zero_a = a2 <= _TINY
    if equality:
        feasible = jnp.where(zero_a, jnp.abs(c) <= tol, dist <= r + tol / jnp.where(a_norm > 0, a_norm, 1.0))
        u = jnp.where(zero_a, p_ball, active_solution)
        lam = jnp.where(zero_a, 0.0, lam_plane)
    else:
        feasible = jnp.where(zero_a, c >= -tol, (jnp.dot(a, z) - a_norm * r) <= c + tol)
        u = jnp.where(inactive | zero_a, p_ball, active_solution)
        lam = jnp.where(inactive | zero_a, 0.0, jnp.maximum(lam_plane, 0.0))
    return ProjectionResult(ball.project(u), feasible, lam)


def solve_projection(u0, a, c, control_set: InputSet, equality: bool = False) -> ProjectionResult:
    """Dispatch on the control set's type (a static choice: it does not trace)."""
    if isinstance(control_set, Box):
        return project_box(u0, a, c, control_set, equality)
    if isinstance(control_set, Ball):
        return project_ball(u0, a, c, control_set, equality)
    raise TypeError(f"exact projection supports Box and Ball control sets; got {type(control_set).__name__}")
