"""Property tests of the exact l2 projection (hjgym.filters.projection) against float64 references.

References, all in float64 on the same float32-rounded inputs:

* box: an independent bisection on the 1-D dual g(lambda) = a . clip(u0 - lambda a) - c
  (nonincreasing; 200 halvings) and DAQP through qpsolvers (when installed; an active-set method,
  exact to its tolerances 1e-10, `hjgym.filters.qp.DAQP_SETTINGS`; checked against the bisection
  to 1e-8). ProxQP is not a reference here: it is an iterative method that can stop at a wrong
  point while reporting success (measured on an AMD EPYC: (1.0, -0.5) where the bisection, DAQP and
  hjgym give (0.5, -0.5)); tests/filters/test_qp.py checks hjgym's guarded ProxQP path against exact ones;
* ball: the same bisection with the ball's projection (the closed form of `project_ball` is not
  used as its own reference).

Tolerances. The exact solver computes in float32. Its u = clip(u0 - lambda a) is compared to the
references within ``1e-6 * (1 + max|u0| + max|bound| + |lambda| max|a|)``: about 1e-6 times the
magnitudes it combines, 1e-6 being ~10 float32 ulps. That is 5e-6 for the magnitudes drawn here
(values up to 3; agreement is usually ~1e-7). A band then allows for the float32 rounding of
the constraint itself (a shift of c by 4 ulps of its terms). The box projection is monotone in
c, so the exact answer must lie between the references for c -/+ that shift. Ill-conditioned
problems, where a component of a of ~1e-3 carries the constraint, get the forward error that
this rounding really causes and no more. Constraint checks use 1e-5 times the same scale. The
feasibility verdict is skipped within 1e-7..1e-4 (relative) of the boundary, where the two
sides may round differently. Exactly tight problems (c at an end of the range of a . u) are
built on purpose and checked. Subnormal floats are not drawn: XLA on CPU flushes them to zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from hjgym.filters.projection import project_ball, project_box, solve_projection
from hjgym.filters.qp import default_solver_options
from hjgym.sets import Ball, Box

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
HAVE_DAQP = "daqp" in qpsolvers.available_solvers

jit_box = jax.jit(project_box, static_argnames="equality")
jit_ball = jax.jit(project_ball, static_argnames="equality")
jit_dispatch = jax.jit(solve_projection, static_argnames="equality")
vmap_box = jax.jit(jax.vmap(project_box, in_axes=(0, 0, 0, None, None)), static_argnums=4)
vmap_ball = jax.jit(jax.vmap(project_ball, in_axes=(0, 0, 0, None, None)), static_argnums=4)


# ---- float64 references ---------------------------------------------------------------------

def _bisect(u_of, a, c, equality, lam_hi=1.0):
    """Root of g(lam) = a . u_of(lam) - c (nonincreasing); lam >= 0 unless equality."""
    def g(lam):
        return a @ u_of(lam) - c

    if not equality and g(0.0) <= 0:
        return 0.0
    sign = 1.0 if g(0.0) > 0 else -1.0
    lo, hi = 0.0, sign * lam_hi
    while sign * g(hi) > 0:
        lo, hi = hi, 2 * hi
        if abs(hi) > 1e12:
            raise AssertionError("bisection bracket diverged (infeasible reference?)")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if sign * g(mid) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def box_reference_bisect(u0, a, c, lo, hi, equality):
    lam = _bisect(lambda lam: np.clip(u0 - lam * a, lo, hi), a, c, equality)
    return np.clip(u0 - lam * a, lo, hi), lam


def box_reference_qp(u0, a, c, lo, hi, equality, solver):
    m = u0.shape[0]
    rows = (None, None, a[None], np.array([c])) if equality else (a[None], np.array([c]), None, None)
    problem = qpsolvers.Problem(np.eye(m), -u0, *rows, lo, hi)
    sol = qpsolvers.solve_problem(problem, solver=solver, **default_solver_options(solver))
    assert sol.x is not None and np.all(np.isfinite(sol.x)), f"{solver} gave no solution"
    return np.asarray(sol.x)


def ball_project64(u, z, r):
    d = u - z
    n = np.linalg.norm(d)
    return u if n <= r else z + d * (r / n)


def ball_reference(u0, a, c, z, r, equality):
    lam = _bisect(lambda lam: ball_project64(u0 - lam * a, z, r), a, c, equality)
    return ball_project64(u0 - lam * a, z, r), lam


def box_range(a, lo, hi):
    """min and max of a . u over the box."""
    return np.sum(np.minimum(a * lo, a * hi)), np.sum(np.maximum(a * lo, a * hi))


def scale_of(u0, a, bound, lam):
    return 1.0 + np.max(np.abs(u0)) + bound + abs(lam) * np.max(np.abs(a), initial=0.0)


# ---- strategies -----------------------------------------------------------------------------

f32 = np.float32
values = st.floats(-3, 3, width=32, allow_subnormal=False)
# components of a: exact zeros, O(1) values and small ones (not below 1e-3: a constraint row of
# norm ~1e-12 is a scaling question, not a projection one)
coefficient = st.one_of(st.just(0.0), st.floats(-2, 2, width=32).filter(lambda v: abs(v) >= 1e-3),
                        st.sampled_from([1.0, -1.0, 1e-3, -2e-3]))


@st.composite
def box_problems(draw, dims=(1, 2, 3)):
    """(u0, a, c, lo, hi, equality, kind) with kind naming the regime c was drawn for."""
    m = draw(st.sampled_from(dims))
    lo = np.array(draw(st.lists(st.floats(-2, 1, width=32, allow_subnormal=False), min_size=m, max_size=m)), f32)
    side = st.floats(0.0625, 2, width=32, allow_subnormal=False)
    width = np.array([draw(side) if draw(st.integers(0, 5)) else 0.0 for _ in range(m)], f32)  # some lo == hi
    hi = (lo + width).astype(f32)
    u0 = np.array(draw(st.lists(values, min_size=m, max_size=m)), f32)
    if draw(st.booleans()):  # u0 far outside: the optimum tends to a corner
        u0 = (u0 * f32(4)).astype(f32)
    a = np.array(draw(st.lists(coefficient, min_size=m, max_size=m)), f32)
    equality = draw(st.booleans())
    kind = draw(st.sampled_from(["free", "interior", "interior", "tight_min", "tight_max", "corner", "inactive",
                                 "empty", "zero_a"]))
    a64, lo64, hi64, u064 = (x.astype(np.float64) for x in (a, lo, hi, u0))
    gmin, gmax = box_range(a64, lo64, hi64)
    if kind == "zero_a":
        a = np.zeros(m, f32)
        c = f32(draw(st.sampled_from([0.0, 0.5, 2.0, -0.5, -2.0])))
    elif kind == "free":
        c = f32(draw(values))
    elif kind == "interior":  # strictly inside the range of a . u over the box
        c = f32(gmin + draw(st.floats(0.05, 0.95)) * (gmax - gmin))
    elif kind == "tight_min":  # the feasible set is the face of the box where a . u is smallest
        c = f32(gmin)
    elif kind == "tight_max":
        c = f32(gmax)
    elif kind == "corner":  # the hyperplane through a vertex of the box
        signs = np.array(draw(st.lists(st.booleans(), min_size=m, max_size=m)))
        c = f32(a64 @ np.where(signs, hi64, lo64))
    elif kind == "inactive":  # the clipped u0 satisfies the constraint
        c = f32(a64 @ np.clip(u064, lo64, hi64) + draw(st.floats(0.01, 2)))
    else:  # empty: below the smallest value of a . u over the box
        c = f32(gmin - draw(st.floats(0.01, 2)))
    return u0, a, c, lo, hi, equality, kind


@st.composite
def ball_problems(draw, dims=(1, 2, 3)):
    m = draw(st.sampled_from(dims))
    z = np.array(draw(st.lists(st.floats(-1, 1, width=32, allow_subnormal=False), min_size=m, max_size=m)), f32)
    r = f32(draw(st.floats(0.125, 2, width=32, allow_subnormal=False)))
    u0 = np.array(draw(st.lists(values, min_size=m, max_size=m)), f32)
    a = np.array(draw(st.lists(coefficient, min_size=m, max_size=m)), f32)
    equality = draw(st.booleans())
    # c = a . z + t r |a|: the plane cuts the ball for |t| < 1; t < -1 leaves the half-space empty
    t = draw(st.one_of(st.floats(-0.95, 0.95), st.floats(-3, -1.05), st.floats(1.05, 3), st.just(0.0)))
    a64 = a.astype(np.float64)
    c = f32(a64 @ z + t * r * np.linalg.norm(a64))
    if draw(st.integers(0, 9)) == 0:
        a = np.zeros(m, f32)
        c = f32(draw(st.sampled_from([0.0, 1.0, -1.0])))
    return u0, a, c, z, r, equality


# ---- checks ---------------------------------------------------------------------------------

def expected_box(u0, a, c, lo, hi, equality):
    """(feasible, u_ref, lam_ref) in float64 for the float32 inputs, or None near the boundary."""
    u0, a, lo, hi = (x.astype(np.float64) for x in (u0, a, lo, hi))
    c = float(c)
    gmin, gmax = box_range(a, lo, hi)
    scale = 1.0 + np.sum(np.abs(a) * np.maximum(np.abs(lo), np.abs(hi))) + abs(c)
    margin = 1e-4 * scale
    below, above = gmin - c, c - gmax  # > 0: c lies below the box's range of a . u / above it
    viol = max(below, above) if equality else below  # with a = 0: -c, or |c| for an equality
    if viol > margin:
        return False, None, None
    if viol > 1e-7 * scale:
        return None  # within the rounding band of the boundary: no verdict either way
    c = min(max(c, gmin), gmax) if equality else max(c, gmin)  # a tight c rounded off the range: put it back
    u_ref, lam = box_reference_bisect(u0, a, c, lo, hi, equality)
    return True, u_ref, lam


EPS32 = float(np.finfo(np.float32).eps)


def rounding_of(a, c, bound):
    """A bound on float32's rounding in evaluating a . u - c over the set (4 ulps of its terms)."""
    return 4 * EPS32 * (1.0 + abs(float(c)) + float(np.sum(np.abs(a))) * bound)


def assert_box_close(u, problem, atol, delta):
    """u is the projection for some c' within delta of c, to atol.

    Each component of the box projection is monotone in c (u = clip(u0 - lambda a), lambda
    nonincreasing in c), so the projections for all c' in [c - delta, c + delta] lie between those
    at the two ends: the forward error that float32 rounding of the constraint (a backward error
    of about delta) may cause, however ill-conditioned the problem, and no more.
    """
    u0, a, c, lo, hi, equality, _ = problem
    u0, a, lo, hi = (x.astype(np.float64) for x in (u0, a, lo, hi))
    gmin, gmax = box_range(a, lo, hi)
    ends = []
    for cc in (float(c) - delta, float(c) + delta):
        cc = min(max(cc, gmin), gmax) if equality else max(cc, gmin)
        ends.append(box_reference_bisect(u0, a, cc, lo, hi, equality)[0])
    low, high = np.minimum(*ends), np.maximum(*ends)
    assert np.all(u >= low - atol) and np.all(u <= high + atol), (
        f"u={u} outside [{low}, {high}] +- {atol:.2g} (the projections for c within {delta:.2g} of c)")


def check_box_result(res, problem):
    u0, a, c, lo, hi, equality, _ = problem
    u = np.asarray(res.action, np.float64)
    assert u.shape == u0.shape
    assert np.all(np.isfinite(u)) and np.isfinite(float(res.multiplier))
    assert np.all(u >= lo) and np.all(u <= hi), "the action must lie in the box"
    expected = expected_box(u0, a, c, lo, hi, equality)
    assume(expected is not None)
    feasible, u_ref, lam_ref = expected
    assert bool(res.feasible) == feasible, f"feasible={bool(res.feasible)}, expected {feasible}"
    if not feasible:
        return None
    bound = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
    scale = scale_of(u0, a, bound, lam_ref)
    assert_box_close(u, problem, 1e-6 * scale, rounding_of(a, c, bound))
    slack = float(a.astype(np.float64) @ u - float(c))
    tol = 1e-5 * (1.0 + abs(float(c)) + float(np.sum(np.abs(a))) * scale)
    if equality:
        assert abs(slack) <= tol
    else:
        assert slack <= tol
        assert float(res.multiplier) >= 0
    return u_ref


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
@SETTINGS
@given(box_problems())
def test_box_matches_float64_references(problem):
    u0, a, c, lo, hi, equality, kind = problem
    res = jit_box(u0, a, c, Box(lo, hi), equality=equality)
    u_ref = check_box_result(res, problem)
    event(f"m={u0.shape[0]} {kind} {'equality' if equality else 'inequality'}")
    if u_ref is None:
        event("empty set")
        return
    # the qpsolvers references on the same float64 problem (left out for the nudged-to-tight ones)
    u0_, a_, lo_, hi_ = (x.astype(np.float64) for x in (u0, a, lo, hi))
    gmin, gmax = box_range(a_, lo_, hi_)
    if not np.any(a_) or gmin > float(c) or (equality and gmax < float(c)):
        return
    u = np.asarray(res.action, np.float64)
    bound = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
    scale = scale_of(u0, a, bound, float(res.multiplier))
    # the exact solver against each float64 reference: as close as against the bisection (the
    # same c-perturbation band), and the references against the bisection
    delta = rounding_of(a, c, bound)
    event("compared with daqp" if HAVE_DAQP else "daqp not installed")
    if HAVE_DAQP:  # DAQP (an active-set method, tolerances 1e-10) is exact
        u_daqp = box_reference_qp(u0_, a_, float(c), lo_, hi_, equality, "daqp")
        np.testing.assert_allclose(u_daqp, u_ref, rtol=0, atol=1e-8 * scale, err_msg="daqp vs bisection")
        assert_box_close(u, (u0, a, c, lo, hi, equality, None), 1e-6 * scale, delta)


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
@settings(max_examples=25, deadline=None)
@given(box_problems(dims=(1, 2)))
def test_box_eager_matches_jit(problem):
    u0, a, c, lo, hi, equality, _ = problem
    box = Box(lo, hi)
    eager = project_box(u0, a, c, box, equality)
    jitted = jit_box(u0, a, c, box, equality=equality)
    # the two programs may round differently (fused or not); the tolerance is float32's, on the
    # scale of the magnitudes they combine (a coefficient of 1e-3 carrying the constraint makes
    # lambda, and so the rounding of lambda * a, large)
    bound = float(np.max(np.maximum(np.abs(lo), np.abs(hi))))
    scale = scale_of(u0, a, bound, max(abs(float(eager.multiplier)), abs(float(jitted.multiplier))))
    np.testing.assert_allclose(np.asarray(eager.action), np.asarray(jitted.action), rtol=0, atol=1e-6 * scale)
    assert bool(eager.feasible) == bool(jitted.feasible)
    check_box_result(eager, problem)


BATCH = 8


@st.composite
def box_batches(draw):
    """BATCH problems sharing one box (the filter's case: one control set, many states)."""
    first = draw(box_problems())
    m = first[0].shape[0]
    lo, hi, equality = first[3], first[4], first[5]
    problems = [first]
    while len(problems) < BATCH:
        p = draw(box_problems(dims=(m,)))
        problems.append((p[0], p[1], p[2], lo, hi, equality, p[6]))
    return problems


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(box_batches())
def test_box_under_vmap(problems):
    lo, hi, equality = problems[0][3], problems[0][4], problems[0][5]
    u0 = np.stack([p[0] for p in problems])
    a = np.stack([p[1] for p in problems])
    c = np.array([p[2] for p in problems], f32)
    box = Box(lo, hi)
    batched = vmap_box(u0, a, c, box, equality)
    for i, p in enumerate(problems):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], batched)
        single = jit_box(p[0], p[1], p[2], box, equality=equality)
        np.testing.assert_allclose(np.asarray(one.action), np.asarray(single.action), rtol=0, atol=1e-6)
        assert bool(one.feasible) == bool(single.feasible)
        expected = expected_box(*p[:6])
        if expected is not None:
            check_box_result(one, p)


@pytest.mark.parametrize("equality", [False, True])
def test_box_zero_constraint(equality):
    """beta = a = 0: the set is the whole box when c >= 0 (c = 0 for equality), else empty."""
    box = Box([-1.0, 0.0], [1.0, 2.0])
    u0 = np.array([3.0, -1.0], f32)
    for c, ok in [(0.0, True), (0.7, not equality), (-0.7, False), (-1e-3, False)]:
        res = jit_box(u0, np.zeros(2, f32), f32(c), box, equality=equality)
        assert bool(res.feasible) == ok, (c, equality)
        np.testing.assert_array_equal(np.asarray(res.action), [1.0, 0.0])  # clip(u0): in the box either way
        assert float(res.multiplier) == 0.0


def test_box_known_cases():
    box = Box([-1.0, -1.0], [1.0, 1.0])
    # the constraint cuts the corner u0 clips to: the optimum is on the constraint, inside the box
    res = jit_box(np.array([2.0, 2.0], f32), np.array([1.0, 1.0], f32), f32(1.0), box)
    np.testing.assert_allclose(np.asarray(res.action), [0.5, 0.5], atol=1e-6)
    assert bool(res.feasible) and abs(float(res.multiplier) - 1.5) < 1e-5
    # the optimum at a corner of the box, constraint inactive
    res = jit_box(np.array([5.0, -5.0], f32), np.array([1.0, 1.0], f32), f32(1.0), box)
    np.testing.assert_allclose(np.asarray(res.action), [1.0, -1.0])
    assert float(res.multiplier) == 0.0
    # the hyperplane touches the box only at the corner (-1, -1)
    res = jit_box(np.array([3.0, 0.5], f32), np.array([1.0, 1.0], f32), f32(-2.0), box)
    assert bool(res.feasible)
    np.testing.assert_allclose(np.asarray(res.action), [-1.0, -1.0], atol=1e-6)
    # empty: a . u >= -2 over the box
    res = jit_box(np.array([0.3, 0.2], f32), np.array([1.0, 1.0], f32), f32(-2.5), box)
    assert not bool(res.feasible)
    assert np.all(np.abs(np.asarray(res.action)) <= 1.0)
    # equality, 1-D: a . u = c pins u
    res = jit_box(np.array([0.9], f32), np.array([2.0], f32), f32(-1.0), Box([-1.0], [1.0]), equality=True)
    np.testing.assert_allclose(np.asarray(res.action), [-0.5], atol=1e-6)
    # equality out of reach
    res = jit_box(np.array([0.9], f32), np.array([2.0], f32), f32(3.0), Box([-1.0], [1.0]), equality=True)
    assert not bool(res.feasible)


# ---- ball -----------------------------------------------------------------------------------

def check_ball_result(res, problem):
    u0, a, c, z, r, equality = problem
    u = np.asarray(res.action, np.float64)
    assert np.all(np.isfinite(u)) and np.isfinite(float(res.multiplier))
    scale_r = 1.0 + float(np.max(np.abs(z))) + float(r)
    assert np.linalg.norm(u - z) <= r * (1 + 1e-6) + 1e-6 * scale_r, "the action must lie in the ball"
    u0_, a_, z_ = (x.astype(np.float64) for x in (u0, a, z))
    c_, r_ = float(c), float(r)
    an = np.linalg.norm(a_)
    if an == 0:
        feasible = abs(c_) <= 1e-9 if equality else c_ >= 0
        assert bool(res.feasible) == feasible
        np.testing.assert_allclose(u, ball_project64(u0_, z_, r_), atol=1e-6 * (scale_r + np.abs(u0_).max()))
        return
    t = (c_ - a_ @ z_) / (r_ * an)  # where the plane sits: |t| < 1 cuts the ball
    assume(abs(abs(t) - 1) > 1e-3)  # leave out (near-)tangent planes: float32 cannot settle those
    feasible = abs(t) < 1 if equality else t > -1
    assert bool(res.feasible) == feasible, (t, equality)
    if not feasible:
        return
    u_ref, lam = ball_reference(u0_, a_, c_, z_, r_, equality)
    scale = scale_of(u0, a, scale_r, lam)
    # plus the float32 rounding of the constraint (a shift of c) over |a|: the plane's displacement
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-6 * scale + 2 * rounding_of(a, c, scale_r) / an)
    slack = a_ @ u - c_
    if equality:
        assert abs(slack) <= 1e-5 * an * scale
    else:
        assert slack <= 1e-5 * an * scale
        assert float(res.multiplier) >= 0


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
@SETTINGS
@given(ball_problems())
def test_ball_matches_bisection(problem):
    u0, a, c, z, r, equality = problem
    check_ball_result(jit_ball(u0, a, c, Ball(z, r), equality=equality), problem)


@pytest.mark.slow
@settings(max_examples=25, deadline=None)
@given(ball_problems(dims=(2, 3)))
def test_ball_eager_and_dispatch(problem):
    u0, a, c, z, r, equality = problem
    ball = Ball(z, r)
    eager = project_ball(u0, a, c, ball, equality)
    via = jit_dispatch(u0, a, c, ball, equality=equality)
    np.testing.assert_allclose(np.asarray(eager.action), np.asarray(via.action), rtol=0, atol=1e-6)
    check_ball_result(eager, problem)


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(st.lists(ball_problems(dims=(2,)), min_size=BATCH, max_size=BATCH))
def test_ball_under_vmap(problems):
    z, r, equality = problems[0][3], problems[0][4], problems[0][5]
    ball = Ball(z, r)
    u0 = np.stack([p[0] for p in problems])
    a = np.stack([p[1] for p in problems])
    c = np.array([p[2] for p in problems], f32)
    batched = vmap_ball(u0, a, c, ball, equality)
    for i, p in enumerate(problems):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], batched)
        check_ball_result(one, (p[0], p[1], p[2], z, r, equality))


def test_ball_known_cases():
    ball = Ball([0.0, 0.0], 1.0)
    # the plane u1 = 0.5 cuts the unit disk; u0 = (2, 2) projects to the circle point above it
    res = jit_ball(np.array([2.0, 2.0], f32), np.array([1.0, 0.0], f32), f32(0.5), ball)
    np.testing.assert_allclose(np.asarray(res.action), [0.5, np.sqrt(0.75)], atol=1e-6)
    # inactive
    res = jit_ball(np.array([-0.2, 0.1], f32), np.array([1.0, 0.0], f32), f32(0.5), ball)
    np.testing.assert_allclose(np.asarray(res.action), [-0.2, 0.1], atol=1e-7)
    # empty half-space
    res = jit_ball(np.array([0.2, 0.1], f32), np.array([1.0, 0.0], f32), f32(-1.5), ball)
    assert not bool(res.feasible) and np.linalg.norm(np.asarray(res.action)) <= 1 + 1e-6
    # equality: u0's projection onto the plane u1 = 0.5 lies inside the disk, so it is the answer
    res = jit_ball(np.array([2.0, 0.0], f32), np.array([1.0, 0.0], f32), f32(0.5), ball, equality=True)
    np.testing.assert_allclose(np.asarray(res.action), [0.5, 0.0], atol=1e-6)
    assert abs(float(res.multiplier) - 1.5) < 1e-5


def test_dispatch_rejects_other_sets():
    with pytest.raises(TypeError):
        solve_projection(jnp.zeros(1), jnp.ones(1), 0.0, object())
