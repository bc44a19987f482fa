"""GridValueFunction: interpolation, gradients, periodic seams, time dependence, domain policies."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.reach import Grid, GridValueFunction
from hjgym.reach.grid.value_function import node_gradients

GRID2 = Grid((-1.0, 0.0), (1.0, 3.0), (11, 16))


def bilinear(x, y):
    return 0.5 - 1.5 * x + 2.0 * y + 0.75 * x * y


def random_states(grid, n, seed=0, margin=0.0):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(grid.lo), np.asarray(grid.hi)
    return (lo + margin + (hi - lo - 2 * margin) * rng.random((n, grid.ndim))).astype(np.float32)


def on_grid(fn, grid):
    s = grid.states(np.float64)
    return fn(*[s[..., i] for i in range(grid.ndim)]).astype(np.float32)


def test_interpolation_is_exact_for_multilinear_functions():
    vf = GridValueFunction(GRID2, on_grid(bilinear, GRID2), times=[0.0])
    x = random_states(GRID2, 200)
    np.testing.assert_allclose(np.asarray(vf.value(x)), bilinear(x[:, 0], x[:, 1]), atol=1e-5)
    # also at the nodes and the corners of the domain
    corners = np.array([[-1.0, 0.0], [1.0, 3.0], [-1.0, 3.0], [1.0, 0.0], [0.2, 1.4]], np.float32)
    np.testing.assert_allclose(np.asarray(vf.value(corners)), bilinear(corners[:, 0], corners[:, 1]), atol=1e-5)


def test_trilinear_exact_in_3d():
    grid = Grid((0.0, -1.0, -2.0), (1.0, 1.0, 2.0), (5, 7, 9))

    def f(x, y, z):
        return 1.0 + x - 2 * y + 0.5 * z + 3 * x * y - x * z + 0.25 * y * z + 2 * x * y * z

    vf = GridValueFunction(grid, on_grid(f, grid), times=[0.0])
    x = random_states(grid, 200, seed=1)
    np.testing.assert_allclose(np.asarray(vf.value(x)), f(x[:, 0], x[:, 1], x[:, 2]), atol=1e-4)


def test_interpolation_is_not_exact_for_a_quadratic():
    """The interpolant is piecewise multilinear, so between nodes it overestimates a convex function."""
    vf = GridValueFunction(GRID2, on_grid(lambda x, y: x**2, GRID2), times=[0.0])
    h = GRID2.spacings[0]
    x = np.array([0.0 + h / 2, 1.0], np.float32)
    assert float(vf.value(x)) == pytest.approx((h / 2) ** 2 + h**2 / 4, abs=1e-6)


def test_central_gradients_exact_for_quadratics_in_the_interior():
    def q(x, y):
        return x**2 + 3 * x * y - 0.5 * y**2 + x - y

    vf = GridValueFunction(GRID2, on_grid(q, GRID2), times=[0.0])
    hx, hy = GRID2.spacings
    # states whose interpolation cell has no edge node (edge nodes use one-sided differences)
    lo, hi = np.asarray(GRID2.lo) + [hx, hy], np.asarray(GRID2.hi) - [hx, hy]
    x = (lo + (hi - lo) * np.random.default_rng(2).random((100, 2))).astype(np.float32)
    expected = np.stack([2 * x[:, 0] + 3 * x[:, 1] + 1, 3 * x[:, 0] - x[:, 1] - 1], axis=-1)
    np.testing.assert_allclose(np.asarray(vf.gradient(x)), expected, atol=1e-4)
    # at the first node of a non-periodic axis the forward difference is used
    g = np.asarray(node_gradients(on_grid(q, GRID2), GRID2))
    xs, ys = GRID2.coordinate_vector(0), GRID2.coordinate_vector(1)
    forward = (q(xs[1], ys[5]) - q(xs[0], ys[5])) / hx
    assert g[0, 0, 5] == pytest.approx(forward, rel=1e-4)
    backward = (q(xs[-1], ys[5]) - q(xs[-2], ys[5])) / hx
    assert g[0, -1, 5] == pytest.approx(backward, rel=1e-4)


@pytest.mark.parametrize(("scheme", "slope"), [("left", -1.0), ("right", 1.0), ("central", 0.0)])
def test_one_sided_gradients_at_a_kink(scheme, slope):
    grid = Grid((-1.0,), (1.0,), (21,))
    vf = GridValueFunction(grid, np.abs(grid.coordinate_vector(0)), times=[0.0], gradient_scheme=scheme)
    assert float(vf.gradient(np.array([0.0]))[0]) == pytest.approx(slope, abs=1e-5)
    # away from the kink all schemes see the slope
    assert float(vf.gradient(np.array([0.55]))[0]) == pytest.approx(1.0, abs=1e-5)
    assert float(vf.gradient(np.array([-0.55]))[0]) == pytest.approx(-1.0, abs=1e-5)


def test_unknown_gradient_scheme_raises():
    with pytest.raises(ValueError, match=r"gradient scheme 'upwind'.*central.*left.*right"):
        node_gradients(np.zeros(GRID2.shape), GRID2, "upwind")


def test_periodic_wrap_around():
    grid = Grid((0.0, -math.pi), (1.0, math.pi), (5, 12), periodic_dims=(1,))
    phi = grid.coordinate_vector(1)
    values = np.broadcast_to(np.sin(phi + 0.4) + 2.0, grid.shape).astype(np.float32)
    vf = GridValueFunction(grid, values, times=[0.0])
    # lo and hi are the same point
    assert float(vf.value(np.array([0.5, -math.pi]))) == pytest.approx(float(vf.value(np.array([0.5, math.pi]))),
                                                                        abs=1e-5)
    # across the seam: halfway between the last node and lo is the mean of the two
    h = grid.spacings[1]
    mid = float(vf.value(np.array([0.5, math.pi - h / 2])))
    assert mid == pytest.approx(0.5 * (values[0, -1] + values[0, 0]), abs=1e-5)
    # states beyond [lo, hi) wrap around (periodic dims are never out of the domain)
    for k in (-2, 1, 3):
        assert float(vf.value(np.array([0.5, 0.3 + 2 * math.pi * k]))) == pytest.approx(
            float(vf.value(np.array([0.5, 0.3]))), abs=1e-4)
    assert bool(vf.in_domain(np.array([0.5, 10.0])))
    # periodic central differences use the neighbour across the seam
    g = np.asarray(node_gradients(values, grid))
    assert g[1, 2, 0] == pytest.approx((values[2, 1] - values[2, -1]) / (2 * h), rel=1e-5)
    assert g[1, 2, -1] == pytest.approx((values[2, 0] - values[2, -2]) / (2 * h), rel=1e-5)
    np.testing.assert_allclose(g[1], np.broadcast_to(np.cos(phi + 0.4) * np.sin(h) / h, grid.shape), rtol=1e-4)


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_time_varying_value_is_linear_between_snapshots():
    times = [0.0, 1.0, 3.0]
    base = on_grid(bilinear, GRID2)
    values = np.stack([base, base + 2.0, base - 4.0])  # V(t) piecewise linear in t
    vf = GridValueFunction(GRID2, values, times=times)
    assert not vf.is_time_invariant
    x = random_states(GRID2, 20, seed=3)
    b = bilinear(x[:, 0], x[:, 1])
    value = jax.jit(lambda v, x, t: v.value(x, t))  # one compilation for all the times below
    time_derivative = jax.jit(lambda v, x, t: v.time_derivative(x, t))
    for t, offset, slope in [(0.0, 0.0, 2.0), (0.25, 0.5, 2.0), (0.9, 1.8, 2.0), (1.5, 0.5, -3.0), (2.75, -3.25, -3.0)]:
        np.testing.assert_allclose(np.asarray(value(vf, x, t)), b + offset, atol=1e-4)
        np.testing.assert_allclose(np.asarray(time_derivative(vf, x, t)), slope, atol=1e-4)
    # times outside [t_0, t_K] are clamped
    np.testing.assert_allclose(np.asarray(value(vf, x, -5.0)), b, atol=1e-4)
    np.testing.assert_allclose(np.asarray(vf.value(x, 7.0)), b - 4.0, atol=1e-4)  # (eager)
    # per-state times, broadcast over the batch
    ts = np.array([0.0, 0.5, 1.0, 2.0, 3.0], np.float32)
    per_state = np.asarray(vf.value(x[:5], ts))
    np.testing.assert_allclose(per_state, b[:5] + np.array([0.0, 1.0, 2.0, -1.0, -4.0]), atol=1e-4)
    # the gradient is interpolated in time too
    gradient = jax.jit(lambda v, x, t: v.gradient(x, t))
    np.testing.assert_allclose(np.asarray(gradient(vf, x, 0.5)), np.asarray(gradient(vf, x, 2.0)), atol=1e-4)


def test_time_invariant_value_ignores_t():
    vf = GridValueFunction(GRID2, on_grid(bilinear, GRID2), times=[0.0])
    assert vf.is_time_invariant
    x = np.array([0.1, 0.2], np.float32)
    assert float(vf.value(x, 5.0)) == float(vf.value(x, 0.0)) == float(vf.value(x))
    assert float(vf.time_derivative(x, 1.0)) == 0.0


def test_out_of_domain_error_and_clamp():
    values = on_grid(bilinear, GRID2)
    strict = GridValueFunction(GRID2, values, times=[0.0], out_of_domain="error")
    outside = np.array([1.5, 1.0], np.float32)
    with pytest.raises(Exception, match="outside"):
        jax.block_until_ready(strict.value(outside))
    with pytest.raises(Exception, match="outside"):
        jax.block_until_ready(jax.jit(lambda v, x: v.value(x))(strict, np.array([[0.0, 1.0], [0.0, -0.5]])))
    # just inside (within the 1e-6 relative tolerance) is fine
    assert np.isfinite(float(strict.value(np.array([1.0 + 1e-7, 3.0], np.float32))))
    clamp = strict.with_options(out_of_domain="clamp")
    assert clamp.out_of_domain == "clamp" and clamp.gradient_scheme == "central"
    assert float(clamp.value(outside)) == pytest.approx(bilinear(1.0, 1.0), abs=1e-5)
    assert float(clamp.value(np.array([-7.0, 9.0]))) == pytest.approx(bilinear(-1.0, 3.0), abs=1e-5)
    np.testing.assert_array_equal(np.asarray(strict.in_domain(np.array([[0.0, 1.0], [1.5, 1.0], [0.0, 3.01]]))),
                                  [True, False, False])


def test_check_domain_names_the_bad_state():
    vf = GridValueFunction(GRID2, on_grid(bilinear, GRID2), times=[0.0])
    vf.check_domain(np.array([[0.0, 1.0], [1.0, 3.0]]))  # fine
    with pytest.raises(ValueError, match=r"state \[0\.0, -0\.5\] lies outside.*lo=\[-1\.0, 0\.0\]"):
        vf.check_domain(np.array([[0.0, 1.0], [0.0, -0.5], [5.0, 5.0]]))


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
def test_jit_vmap_and_batch_shapes():
    vf = GridValueFunction(GRID2, on_grid(bilinear, GRID2), times=[0.0])
    x = random_states(GRID2, 12, seed=4)
    direct = np.asarray(vf.value(x))
    np.testing.assert_allclose(np.asarray(jax.jit(lambda v, s: v.value(s))(vf, x)), direct, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(vf.value)(x)), direct, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(vf.gradient)(x)), np.asarray(vf.gradient(x)), atol=1e-6)
    batch = x.reshape(3, 4, 2)
    assert vf.value(batch).shape == (3, 4)
    assert vf.gradient(batch).shape == (3, 4, 2)
    assert vf.time_derivative(batch).shape == (3, 4)
    np.testing.assert_allclose(np.asarray(vf.value(batch)).reshape(-1), direct, atol=1e-6)
    assert vf.value(x[0]).shape == () and vf.gradient(x[0]).shape == (2,)
    # differentiable: jax.grad of the interpolant equals the bilinear gradient inside a cell
    g = jax.grad(lambda s: vf.value(s))(jnp.array([0.05, 1.1]))
    np.testing.assert_allclose(np.asarray(g), [-1.5 + 0.75 * 1.1, 2.0 + 0.75 * 0.05], atol=1e-4)


@pytest.mark.parametrize("shape", [(3,), (4, 3), (2, 1)])
def test_wrong_state_shape_raises(shape):
    vf = GridValueFunction(GRID2, on_grid(bilinear, GRID2), times=[0.0])
    with pytest.raises(ValueError, match=r"state must have shape \(\.\.\., 2\)"):
        vf.value(np.zeros(shape))


@pytest.mark.parametrize(("kwargs", "pattern"), [
    ({"values": np.zeros((2, 11, 16)), "times": [0.0]}, "do not match"),
    ({"values": np.zeros((11, 15)), "times": [0.0]}, "do not match"),
    ({"values": np.zeros((2, 11, 16)), "times": [1.0, 1.0]}, "strictly increasing"),
    ({"values": np.zeros((2, 11, 16)), "times": [1.0, 0.0]}, "strictly increasing"),
    ({"values": np.full((11, 16), np.inf), "times": [0.0]}, "non-finite"),
    ({"values": np.zeros((11, 16)), "times": [0.0], "out_of_domain": "wrap"}, r"'wrap'.*error.*clamp"),
])
def test_constructor_validates(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        GridValueFunction(GRID2, **kwargs)


def test_brt_fraction_and_metadata():
    values = np.stack([on_grid(lambda x, y: x, GRID2), on_grid(lambda x, y: x + 10.0, GRID2)])
    vf = GridValueFunction(GRID2, values, times=[0.0, 1.0], metadata={"mode": "safety", "n": np.int64(3)})
    assert vf.brt_fraction(0) == pytest.approx(6 / 11)  # x <= 0 on 6 of 11 columns
    assert vf.brt_fraction(1) == 0.0
    assert vf.metadata == {"mode": "safety", "n": 3}
    assert vf.state_dim == 2
