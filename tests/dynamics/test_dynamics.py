"""Control-affine dynamics: Hamiltonian, optimal inputs, dissipation bounds, parameters as data."""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hjgym.dynamics import MODES, Blimp4D, ControlAffineDynamics, Dubins3D, Rocket6D, mode_sign, param
from hjgym.sets import Ball, Box

SYSTEMS = {
    "dubins": Dubins3D,
    "dubins_drift": lambda: Dubins3D(disturbance_set=Ball.centered(2, 0.04)),
    "blimp": Blimp4D,
    "rocket_box": Rocket6D,
    "rocket_disk": Rocket6D.with_disk_control,
}

# states drawn from these boxes (angles over a full turn)
STATE_BOXES = {
    "dubins": ([-2.0, -2.0, -math.pi], [2.0, 2.0, math.pi]),
    "dubins_drift": ([-2.0, -2.0, -math.pi], [2.0, 2.0, math.pi]),
    "blimp": ([0.0, 0.0, 0.0, -math.pi], [10.0, 10.0, 5.0, math.pi]),
    "rocket_box": ([-10.0, 0.0, -math.pi, -5.0, -5.0, -2.0], [10.0, 50.0, math.pi, 5.0, 5.0, 2.0]),
    "rocket_disk": ([-10.0, 0.0, -math.pi, -5.0, -5.0, -2.0], [10.0, 50.0, math.pi, 5.0, 5.0, 2.0]),
}


def sample_set(s, n: int, rng) -> np.ndarray:
    """Points of an input set: for a box its vertices and uniform samples, for a ball points on the
    sphere (where the extremes are) and inside."""
    if isinstance(s, Box):
        lo, hi = np.asarray(s.lo), np.asarray(s.hi)
        vertices = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
        return np.concatenate([vertices, lo + (hi - lo) * rng.random((n, s.dim))])
    assert isinstance(s, Ball)
    c, r = np.asarray(s.center), float(s.radius)
    d = rng.standard_normal((n, s.dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.concatenate([c + r * d, c + r * d * rng.random((n, 1))])


def random_points(name: str, n: int, seed: int):
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b) for b in STATE_BOXES[name])
    x = lo + (hi - lo) * rng.random((n, lo.size))
    p = rng.standard_normal((n, lo.size)) * rng.choice([0.1, 1.0, 10.0], size=(n, 1))
    return x.astype(np.float32), p.astype(np.float32)


def model(dyn, x):
    """f1, f2, f3 at a batch of states, as float64 numpy arrays."""
    f1 = np.asarray(jax.vmap(dyn.drift)(x), np.float64)
    f2 = np.asarray(jax.vmap(dyn.control_matrix)(x), np.float64)
    f3 = np.asarray(jax.vmap(dyn.disturbance_matrix)(x), np.float64)
    return f1, f2, f3


def batched(dyn, mode):
    def one(x, p):
        return (dyn.hamiltonian(x, p, mode), dyn.optimal_control(x, p, mode), dyn.optimal_disturbance(x, p, mode),
                dyn(x, dyn.optimal_control(x, p, mode), dyn.optimal_disturbance(x, p, mode)))

    return jax.jit(jax.vmap(one))


@pytest.mark.slow  # 9 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_hamiltonian_is_attained_by_optimal_inputs(name, mode):
    dyn = SYSTEMS[name]()
    x, p = random_points(name, 200, seed=1)
    h, u, d, f = (np.asarray(a, np.float64) for a in batched(dyn, mode)(x, p))
    scale = np.abs(p).sum(axis=1) * (1 + np.abs(f).max(axis=1))
    assert np.all(np.abs(h - np.einsum("bi,bi->b", p, f)) <= 1e-5 * scale)
    assert np.all(np.asarray(dyn.control_set.contains(u, atol=1e-4)))
    if dyn.disturbance_set is None:
        assert d.shape == (200, 0)
    else:
        assert np.all(np.asarray(dyn.disturbance_set.contains(d, atol=1e-4)))


@pytest.mark.slow  # 16 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_optimal_inputs_form_a_saddle_point(name, mode):
    """Safety: p.f(u, d*) <= p.f(u*, d*) = H <= p.f(u*, d) for every sampled u, d (liveness: reversed)."""
    dyn = SYSTEMS[name]()
    rng = np.random.default_rng(2)
    x, p = random_points(name, 100, seed=3)
    h, u_opt, d_opt, _ = (np.asarray(a, np.float64) for a in batched(dyn, mode)(x, p))
    f1, f2, f3 = model(dyn, x)
    s = mode_sign(mode)
    base = np.einsum("bi,bi->b", p, f1)
    beta = np.einsum("bi,bij->bj", p, f2)  # p . f2(x) (the control's coefficients)
    us = sample_set(dyn.control_set, 2000, rng)
    tol = 1e-4 * (1 + np.abs(h))[:, None]
    # H against every sampled control, with the disturbance at d*
    dist_term = np.einsum("bi,bij,bj->b", p, f3, d_opt) if dyn.disturbance_dim else 0.0
    h_u = base[:, None] + beta @ us.T + np.asarray(dist_term)[..., None]
    assert np.all(s * (h_u - h[:, None]) <= tol), "a sampled control beats the optimal control"
    # the best sampled control comes close to u*: the sampling covers the set
    gap = (s * (h[:, None] - h_u)).min(axis=1)
    assert np.all(gap <= 0.05 * (1 + np.abs(beta).sum(1)))
    if dyn.disturbance_dim:
        gamma = np.einsum("bi,bij->bj", p, f3)
        ds = sample_set(dyn.disturbance_set, 2000, rng)
        h_d = base[:, None] + np.einsum("bj,bj->b", beta, u_opt)[:, None] + gamma @ ds.T
        assert np.all(s * (h[:, None] - h_d) <= tol), "a sampled disturbance beats the optimal disturbance"
        # brute force max_u min_d (safety) over the samples, which is separable: close to H
        brute = base + s * (s * beta @ us.T).max(axis=1) - s * (-s * gamma @ ds.T).max(axis=1)
        assert np.all(np.abs(brute - h) <= 0.05 * (1 + np.abs(beta).sum(1) + np.abs(gamma).sum(1)))


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), mode=st.sampled_from(MODES), speed=st.floats(0.05, 3.0))
def test_dubins_hamiltonian_closed_form(seed, mode, speed):
    """Dubins: H = p . (V sin phi, V cos phi, 0) +- w |p_phi| (safety +, liveness -)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-4, 4, 3).astype(np.float32)
    p = rng.standard_normal(3).astype(np.float32)
    dyn = Dubins3D.with_turn_rate(0.6, speed=speed)
    expected = speed * (p[0] * np.sin(x[2]) + p[1] * np.cos(x[2])) + mode_sign(mode) * 0.6 * abs(p[2])
    assert float(dyn.hamiltonian(x, p, mode)) == pytest.approx(expected, rel=1e-5, abs=1e-5)
    u = float(dyn.optimal_control(x, p, mode)[0])
    assert u == pytest.approx(mode_sign(mode) * 0.6 * np.sign(p[2]))


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_zero_costate_picks_the_centre_and_gives_zero():
    x = np.array([0.1, 0.2, 0.3, 0.4], np.float32)
    dyn = Blimp4D()
    p = np.zeros(4, np.float32)
    for mode in MODES:
        assert float(dyn.hamiltonian(x, p, mode)) == 0.0
        np.testing.assert_array_equal(np.asarray(dyn.optimal_control(x, p, mode)), [0.0, 0.0])
        np.testing.assert_array_equal(np.asarray(dyn.optimal_disturbance(x, p, mode)), [0.0, 0.0])


def test_blimp_disturbance_opposes_the_controller():
    """Blimp: the disturbance pushes along -p (safety) / +p (liveness) in (x, y) with norm 0.5."""
    dyn = Blimp4D()
    x = np.array([1.0, 2.0, 1.0, 0.3], np.float32)
    p = np.array([3.0, -4.0, 0.0, 0.0], np.float32)
    np.testing.assert_allclose(np.asarray(dyn.optimal_disturbance(x, p, "safety")), [-0.3, 0.4], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(dyn.optimal_disturbance(x, p, "liveness")), [0.3, -0.4], rtol=1e-6)
    drift = 2.0 * (3.0 * np.cos(0.3) - 4.0 * np.sin(0.3))
    assert float(dyn.hamiltonian(x, p, "safety")) == pytest.approx(drift - 0.5 * 5.0, rel=1e-6)
    assert float(dyn.hamiltonian(x, p, "liveness")) == pytest.approx(drift + 0.5 * 5.0, rel=1e-6)


@pytest.mark.slow  # 20 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_dissipation_bound_dominates_hamiltonian_gradient(name, mode):
    dyn = SYSTEMS[name]()
    x, p = random_points(name, 200, seed=4)
    grad = jax.jit(jax.vmap(jax.grad(lambda x, p: dyn.hamiltonian(x, p, mode), argnums=1)))(x, p)
    bound = jax.jit(jax.vmap(dyn.dissipation_bound))(x)
    grad, bound = np.asarray(grad), np.asarray(bound)
    assert np.all(np.isfinite(grad))
    assert np.all(np.abs(grad) <= bound * (1 + 1e-5) + 1e-5)
    # and dH/dp is the velocity at the optimal inputs (envelope theorem)
    _, _, _, f = batched(dyn, mode)(x, p)
    np.testing.assert_allclose(grad, np.asarray(f), rtol=1e-4, atol=1e-3)


def test_dissipation_bound_closed_form():
    x = np.array([0.0, 0.0, 0.7], np.float32)
    np.testing.assert_allclose(np.asarray(Dubins3D(speed=0.5).dissipation_bound(x)),
                               [0.5 * abs(np.sin(0.7)), 0.5 * abs(np.cos(0.7)), 0.75], rtol=1e-6)
    x6 = np.array([1.0, 2.0, 0.4, -3.0, 4.0, 0.5], np.float32)
    c, s = np.cos(0.4), np.sin(0.4)
    np.testing.assert_allclose(np.asarray(Rocket6D().dissipation_bound(x6)),
                               [3.0, 4.0, 0.5, 250 * (c + s), 9.81 + 250 * (s + c), 0.3 * 250], rtol=1e-5)


def test_parameters_are_data_not_compile_time_constants():
    @jax.jit
    def ham(dyn, x, p):
        return dyn.hamiltonian(x, p, "safety")

    x = jnp.array([0.0, 0.0, 0.3])
    p = jnp.array([1.0, 1.0, 1.0])
    a = ham(Dubins3D(), x, p)
    b = ham(Dubins3D(speed=0.5), x, p)
    c = ham(Dubins3D.with_turn_rate(1.5, speed=0.5), x, p)
    assert ham._cache_size() == 1
    vel = np.sin(0.3) + np.cos(0.3)
    assert float(a) == pytest.approx(0.3 * vel + 0.75, rel=1e-6)
    assert float(b) == pytest.approx(0.5 * vel + 0.75, rel=1e-6)
    assert float(c) == pytest.approx(0.5 * vel + 1.5, rel=1e-6)


def test_dynamics_vmap_over_parameters():
    speeds = jnp.array([0.1, 0.2, 0.4])
    x = jnp.array([0.0, 0.0, 0.0])
    out = jax.vmap(lambda v: Dubins3D(speed=v)(x, jnp.array([0.0])))(speeds)
    np.testing.assert_allclose(np.asarray(out), [[0.0, v, 0.0] for v in (0.1, 0.2, 0.4)], rtol=1e-6)


def test_call_adds_disturbance_only_when_given():
    dyn = Blimp4D()
    x = jnp.array([0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(dyn(x, jnp.array([0.5, 1.0]))), [2.0, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(np.asarray(dyn(x, jnp.array([0.5, 1.0]), jnp.array([0.1, -0.2]))),
                               [2.1, -0.2, 0.5, 1.0], rtol=1e-6)
    assert (dyn.state_dim, dyn.control_dim, dyn.disturbance_dim) == (4, 2, 2)
    assert (Dubins3D().state_dim, Dubins3D().control_dim, Dubins3D().disturbance_dim) == (3, 1, 0)
    drift = Dubins3D(disturbance_set=Ball.centered(2, 0.04))
    np.testing.assert_allclose(np.asarray(drift(jnp.zeros(3), jnp.array([0.5]), jnp.array([0.01, -0.02]))),
                               [0.01, 0.28, 0.5], rtol=1e-6)
    with pytest.raises(ValueError, match="velocity error.*3-dimensional"):
        Dubins3D(disturbance_set=Box.symmetric([0.1, 0.1, 0.1]))


@pytest.mark.parametrize("method", ["hamiltonian", "optimal_control", "optimal_disturbance"])
def test_unknown_mode_raises(method):
    x = jnp.zeros(4)
    with pytest.raises(ValueError, match=r"unknown mode 'reach'.*safety.*liveness"):
        getattr(Blimp4D(), method)(x, x, "reach")
    with pytest.raises(ValueError, match="safety"):
        mode_sign("Safety")


def test_user_defined_system_with_param():
    class Integrator(ControlAffineDynamics):
        gain: jnp.ndarray = param(2.0)
        control_set: Box = Box.symmetric(1.0)
        disturbance_set: Box | None = None
        state_names = ("x",)

        def drift(self, x):
            return jnp.zeros(1)

        def control_matrix(self, x):
            return jnp.reshape(self.gain, (1, 1))

    dyn = Integrator()
    assert dyn.gain.dtype == jnp.float32
    assert float(dyn.hamiltonian(jnp.array([0.0]), jnp.array([-3.0]), "liveness")) == pytest.approx(-6.0)
    assert float(Integrator(gain=0.5).hamiltonian(jnp.array([0.0]), jnp.array([-3.0]), "safety")) == pytest.approx(1.5)
