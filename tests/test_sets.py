"""Input sets (support functions, maximisers, projections) and target functions."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hjgym.sets import Ball, Box, Complement, Intersection, Rectangle, Sphere, Union

SETTINGS = settings(max_examples=30, deadline=None)


@st.composite
def boxes(draw):
    dim = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    lo = rng.uniform(-3, 1, dim)
    hi = lo + rng.uniform(0, 3, dim) * (rng.random(dim) > 0.1)  # some degenerate (lo == hi) sides
    return Box(lo.astype(np.float32), hi.astype(np.float32)), rng


@st.composite
def balls(draw):
    dim = draw(st.integers(1, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    return Ball(rng.uniform(-2, 2, dim).astype(np.float32), float(rng.uniform(0, 3))), rng


def directions(rng, dim, n=8):
    c = rng.standard_normal((n, dim)) * rng.choice([0.01, 1.0, 100.0], size=(n, 1))
    c[0] = 0.0
    if dim > 1:
        c[1, 0] = 0.0  # one zero component
    return c.astype(np.float32)


@pytest.mark.slow  # 8 s on 2 cores: past the fast loop's budget of 3 s a test
@SETTINGS
@given(boxes())
def test_box_support_argmax_vs_vertices(box_rng):
    box, rng = box_rng
    lo, hi = np.asarray(box.lo, np.float64), np.asarray(box.hi, np.float64)
    vertices = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    inside = lo + (hi - lo) * rng.random((500, box.dim))
    c = directions(rng, box.dim)
    h = np.asarray(box.support(c), np.float64)
    scale = 1e-5 * (1 + np.abs(h))
    assert np.all(np.abs(h - (c @ vertices.T).max(axis=1)) <= scale)
    assert np.all(c @ inside.T <= (h + 10 * scale)[:, None])
    u = np.asarray(box.argmax(c), np.float64)
    assert np.all(np.asarray(box.contains(u)))
    assert np.all(np.abs(np.einsum("ij,ij->i", u, c) - h) <= scale)
    # the centre where c is zero
    np.testing.assert_allclose(np.asarray(box.argmax(np.zeros(box.dim))), (lo + hi) / 2, rtol=1e-6)
    assert float(box.support(c[2])) == pytest.approx(h[2], rel=1e-6, abs=1e-6)  # one direction
    np.testing.assert_allclose(np.asarray(box.max_magnitudes()), np.maximum(abs(lo), abs(hi)), rtol=1e-6)


@pytest.mark.slow  # 7 s on 2 cores: past the fast loop's budget of 3 s a test
@SETTINGS
@given(balls())
def test_ball_support_argmax_vs_samples(ball_rng):
    ball, rng = ball_rng
    center, r = np.asarray(ball.center, np.float64), float(ball.radius)
    d = rng.standard_normal((20000, ball.dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    surface = center + r * d
    c = directions(rng, ball.dim)
    h = np.asarray(ball.support(c), np.float64)
    cn = np.linalg.norm(c.astype(np.float64), axis=1)
    scale = 1e-5 * (1 + np.abs(h))
    assert np.all(np.abs(h - (c @ center + r * cn)) <= scale)
    best = (c @ surface.T).max(axis=1)
    assert np.all(best <= h + 10 * scale)
    assert np.all(best >= h - 0.2 * r * cn - scale)  # the samples get close
    u = np.asarray(ball.argmax(c), np.float64)
    assert np.all(np.asarray(ball.contains(u, atol=1e-4)))
    assert np.all(np.abs(np.einsum("ij,ij->i", u, c) - h) <= scale)
    assert float(ball.support(c[2])) == pytest.approx(h[2], rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(np.asarray(ball.argmax(np.zeros(ball.dim))), center, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ball.max_magnitudes()), abs(center) + r, rtol=1e-6)


@pytest.mark.slow
@SETTINGS
@given(st.one_of(boxes(), balls()))
def test_project_is_the_nearest_point(set_rng):
    s, rng = set_rng
    u = rng.uniform(-6, 6, (50, s.dim)).astype(np.float32)
    q = np.asarray(s.project(u))
    assert np.all(np.asarray(s.contains(q, atol=1e-4)))
    # points of the set: none is nearer to u than its projection
    if isinstance(s, Box):
        lo, hi = np.asarray(s.lo), np.asarray(s.hi)
        others = lo + (hi - lo) * rng.random((300, s.dim))
    else:
        d = rng.standard_normal((300, s.dim))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        others = np.asarray(s.center) + float(s.radius) * d * rng.random((300, 1)) ** (1 / s.dim)
    dist_q = np.linalg.norm(u - q, axis=1)
    dist_others = np.linalg.norm(u[:, None] - others[None], axis=2).min(axis=1)
    assert np.all(dist_q <= dist_others + 1e-4)
    # points inside do not move
    np.testing.assert_allclose(np.asarray(s.project(others.astype(np.float32))), others, atol=1e-5)


def test_contains_boundary_and_outside():
    box = Box([-1.0, 0.0], [1.0, 2.0])
    pts = np.array([[1.0, 2.0], [0.0, 1.0], [1.001, 1.0], [0.0, -0.01], [1.0 + 5e-7, 2.0]], np.float32)
    np.testing.assert_array_equal(np.asarray(box.contains(pts)), [True, True, False, False, True])
    ball = Ball([1.0, 1.0], 2.0)
    pts = np.array([[3.0, 1.0], [1.0, 1.0], [3.01, 1.0], [2.5, 2.5]], np.float32)
    np.testing.assert_array_equal(np.asarray(ball.contains(pts)), [True, True, False, False])
    assert bool(ball.contains(np.array([3.01, 1.0]), atol=0.02))


def test_symmetric_and_centered_constructors():
    box = Box.symmetric([1.0, 2.0])
    np.testing.assert_array_equal(np.asarray(box.lo), [-1.0, -2.0])
    np.testing.assert_array_equal(np.asarray(box.hi), [1.0, 2.0])
    assert Box.symmetric(0.5).dim == 1
    ball = Ball.centered(3, 2.0)
    assert ball.dim == 3
    assert float(ball.support(np.array([0.0, 3.0, 4.0]))) == pytest.approx(10.0)


def test_sets_are_jittable_pytrees():
    @jax.jit
    def support(s, c):
        return s.support(c)

    c = jnp.array([1.0, -2.0])
    assert float(support(Box([-1.0, -1.0], [2.0, 1.0]), c)) == pytest.approx(4.0)
    assert float(support(Box([-1.0, -3.0], [2.0, 1.0]), c)) == pytest.approx(8.0)
    assert support._cache_size() == 1


# ---- target functions --------------------------------------------------------------------------


def test_sphere_values_and_dims():
    s = Sphere((1.0, 2.0), 0.5, dims=(0, 1))
    assert float(s(np.array([4.0, 6.0, 9.0]))) == pytest.approx(4.5)  # distance 5 minus 0.5
    assert float(s(np.array([1.0, 2.0, -3.0]))) == pytest.approx(-0.5)
    s3 = Sphere((1.0,), 0.25, dims=(2,))
    assert float(s3(np.array([9.0, 9.0, 0.0]))) == pytest.approx(0.75)
    batch = np.array([[[4.0, 6.0, 0.0], [1.0, 2.5, 0.0]]])
    np.testing.assert_allclose(np.asarray(s(batch)), [[4.5, 0.0]], atol=1e-6)


@pytest.mark.parametrize(
    ("point", "exact", "chebyshev"),
    [
        ((0.5, 1.0), -0.5, -0.5),  # inside: minus the distance to the nearest face (x faces)
        ((0.9, 1.0), -0.1, -0.1),
        ((0.5, 1.8), -0.2, -0.2),
        ((2.0, 1.0), 1.0, 1.0),  # outside a face
        ((2.0, 3.0), np.sqrt(2.0), 1.0),  # outside a corner: Euclidean vs Chebyshev
        ((-3.0, -4.0), 5.0, 4.0),
        ((1.0, 0.5), 0.0, 0.0),  # on the boundary
    ],
)
def test_rectangle_exact_and_chebyshev(point, exact, chebyshev):
    lo, hi = (0.0, 0.0), (1.0, 2.0)
    x = np.array(point, np.float32)
    assert float(Rectangle(lo, hi, dims=(0, 1))(x)) == pytest.approx(exact, abs=1e-6)
    assert float(Rectangle(lo, hi, dims=(0, 1), exact=False)(x)) == pytest.approx(chebyshev, abs=1e-6)


def test_rectangle_on_selected_dims_and_batches():
    r = Rectangle((-1.0,), (1.0,), dims=(1,))
    xs = np.array([[100.0, 0.0], [0.0, 3.0], [-7.0, -1.5]], np.float32)
    np.testing.assert_allclose(np.asarray(r(xs)), [-1.0, 2.0, 0.5], atol=1e-6)


def test_union_intersection_complement():
    a = Sphere((0.0, 0.0), 1.0, dims=(0, 1))
    b = Sphere((3.0, 0.0), 1.0, dims=(0, 1))
    x = np.array([[0.0, 0.0], [3.0, 0.0], [1.5, 0.0], [5.0, 0.0]], np.float32)
    la, lb = np.array([-1.0, 2.0, 0.5, 4.0]), np.array([2.0, -1.0, 0.5, 1.0])
    np.testing.assert_allclose(np.asarray(Union(a, b)(x)), np.minimum(la, lb), atol=1e-6)
    np.testing.assert_allclose(np.asarray(Intersection(a, b)(x)), np.maximum(la, lb), atol=1e-6)
    np.testing.assert_allclose(np.asarray(Complement(a)(x)), -la, atol=1e-6)
    np.testing.assert_allclose(np.asarray(Union(a)(x)), la, atol=1e-6)
    # the free space between two obstacles inside a wall: nesting works
    inner = Rectangle((-2.0, -2.0), (6.0, 2.0), dims=(0, 1))
    obstacles = Union(a, b, Complement(inner))
    np.testing.assert_allclose(np.asarray(obstacles(x)), [-1.0, -1.0, 0.5, 1.0], atol=1e-6)
    # targets are jittable and vmappable
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(obstacles))(x)), [-1.0, -1.0, 0.5, 1.0], atol=1e-6)


@pytest.mark.parametrize(("make", "match"), [
    pytest.param(lambda: Box([1.0, 0.0], [0.0, 1.0]), "lo", id="box-lo-above-hi"),
    pytest.param(lambda: Box([0.0, 0.0], [1.0, 1.0, 1.0]), "shape", id="box-shapes-differ"),
    pytest.param(lambda: Box([0.0], [np.inf]), "finite", id="box-infinite"),
    pytest.param(lambda: Box([np.nan], [1.0]), "finite", id="box-nan"),
    pytest.param(lambda: Ball([0.0, 0.0], -1.0), "radius", id="ball-negative-radius"),
    pytest.param(lambda: Ball([0.0, 0.0], np.nan), "radius", id="ball-nan-radius"),
    pytest.param(lambda: Sphere((0.0, 0.0), 1.0, dims=(0,)), "dims", id="sphere-dims-short"),
    pytest.param(lambda: Sphere((0.0, 0.0), 1.0, dims=(0, 1, 2)), "dims", id="sphere-dims-long"),
    pytest.param(lambda: Rectangle((0.0, 0.0), (1.0,), dims=(0, 1)), "differ", id="rectangle-corners-differ"),
    pytest.param(lambda: Rectangle((0.0, 0.0), (1.0, 1.0), dims=(0,)), "dims", id="rectangle-dims-short"),
    pytest.param(lambda: Rectangle((0.0, 2.0), (1.0, 1.0), dims=(0, 1)), "lo", id="rectangle-lo-above-hi"),
    pytest.param(lambda: Union(), "at least one target", id="empty-union"),
    pytest.param(lambda: Intersection(), "at least one target", id="empty-intersection"),
])
def test_bad_inputs_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
def test_target_gradients_are_finite_and_match_finite_differences():
    """jax.grad of every target is finite everywhere -- inside a box (where the exact distance's
    outside part is the norm of a zero vector), at a sphere's centre, on faces -- and equals central
    differences away from the kinks. (The CBF baseline differentiates l; a NaN gradient there
    made it hold u = 0 and drive through the Dubins arena's walls.)"""
    from hjgym.problems import DUBINS_LAYOUT
    from hjgym.sets import Offset

    targets = {
        "dubins arena": DUBINS_LAYOUT.obstacle_function(),
        "sphere": Sphere((0.5, 0.5), 0.3, dims=(0, 1)),
        "rectangle": Rectangle((0.2, 0.2), (0.8, 0.6), dims=(0, 1)),
        "rounded box": Offset(Rectangle((0.2, 0.2), (0.8, 0.6), dims=(0, 1)), 0.1),
    }
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(-0.5, 2.5, 3000), rng.uniform(-0.5, 6.0, 3000),
                         rng.uniform(-3, 3, 3000)]).astype(np.float32)
    special = np.array([[0.5, 0.5, 0.0], [0.5, 0.4, 0.0], [0.2, 0.4, 0.0], [1.0, 0.6, 0.0], [1.0, 4.1, 0.0]],
                       np.float32)  # centre, box centre, a face, the demo start, inside the arena box
    x = np.concatenate([x, special])
    h = 1e-3
    for name, target in targets.items():
        grad = np.asarray(jax.jit(jax.vmap(jax.grad(target)))(jnp.asarray(x)))
        assert np.all(np.isfinite(grad)), f"{name}: non-finite gradient at {x[~np.isfinite(grad).all(1)][:3]}"
        x64 = x.astype(np.float64)
        values = jax.jit(jax.vmap(target))  # one compilation for the six shifted batches
        fd = np.stack([(np.asarray(values(jnp.asarray(x64 + h * e))) - np.asarray(values(jnp.asarray(x64 - h * e))))
                       / (2 * h)
                       for e in np.eye(3)], axis=1)
        # away from kinks the one-sided slopes agree, and there the gradient is the derivative
        smooth = np.all(np.abs(fd - grad) < 0.05, axis=1) | ~np.all(np.isfinite(fd), axis=1)
        assert smooth.mean() > 0.97, f"{name}: gradient differs from differences at {(~smooth).sum()} points"


@pytest.mark.slow  # 3 s on 2 cores: past the fast loop's budget of 3 s a test
def test_ball_support_has_a_finite_gradient_at_zero():
    """The support function's gradient at c = 0 was NaN (a bare square root): a disk control set
    (Rocket6D.with_disk_control) then gave a non-finite training loss at step 0. Away from 0 it is
    the exact gradient, centre + radius c / |c|."""
    ball = Ball([1.0, -2.0], 0.5)
    grad = jax.grad(lambda c: ball.support(c))
    g0 = np.asarray(grad(jnp.zeros(2)))
    assert np.all(np.isfinite(g0))
    c = jnp.asarray([3.0, 4.0])
    np.testing.assert_allclose(np.asarray(grad(c)), np.array([1.0, -2.0]) + 0.5 * np.array([0.6, 0.8]), rtol=1e-6)
    batch = jnp.stack([jnp.zeros(2), c])
    assert np.all(np.isfinite(np.asarray(jax.vmap(grad)(batch))))
