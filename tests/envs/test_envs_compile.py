"""Environments of one kind share their compiled step (`hjgym.envs.compiled`): a second ``gym.make``
compiles nothing, the step is the per-core closure it replaced (to float32 rounding), and cores that share a
compilation but differ in parameter values (a Dubins speed, the blimp's obstacles) each compute
with their own values."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _env_checks import rk4_reference
from jax import lax

import hjgym.problems
from hjgym.dynamics import Dubins3D
from hjgym.envs import ENVIRONMENTS
from hjgym.envs.compiled import batched_summary, rk4_stepper
from hjgym.sets import Sphere, Union

IDS = list(ENVIRONMENTS)


EPS32 = float(np.finfo(np.float32).eps)


def assert_same_program_output(got, expected):
    """Two compilations of the same arithmetic (parameters as arguments vs as constants): XLA may
    fold constants or fuse differently, and CPUs round fused operations differently, so "the same"
    is within 8 float32 ulps of each value (measured: bitwise on the CPUs seen so far)."""
    got, expected = np.asarray(got), np.asarray(expected)
    assert got.dtype == expected.dtype == np.float32 and got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=8 * EPS32, atol=8 * EPS32)


def closure_stepper(dynamics, h, substeps, summary):
    """The step as every core compiled it before the shared cache: everything closed over, so the
    parameters are constants of its own compilation (the reference for bitwise equality)."""
    dims, pi = list(dynamics.angle_dims), np.float32(math.pi)

    def one(x, u, d):
        def f(y):
            return dynamics(y, u, d)

        def body(_, y):
            k1 = f(y)
            k2 = f(y + (0.5 * h) * k1)
            k3 = f(y + (0.5 * h) * k2)
            k4 = f(y + h * k3)
            return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

        y = lax.fori_loop(0, substeps, body, x)
        if dims:
            a = jnp.mod(y[jnp.array(dims)] + pi, 2 * pi) - pi
            y = y.at[jnp.array(dims)].set(jnp.where(a >= pi, -pi, a))
        return jnp.concatenate([y, summary(y, u)])

    return jax.jit(jax.vmap(one))





def random_batch(core, rng, n=64):
    """States in the observation box, actions in the action box, disturbances in [-0.5, 0.5]."""
    n_x = core.dynamics.state_dim  # the observation starts with the state
    x = rng.uniform(core.obs_low[:n_x], core.obs_high[:n_x], (n, n_x)).astype(np.float32)
    u = rng.uniform(core.action_low, core.action_high, (n, core.dynamics.control_dim)).astype(np.float32)
    d = rng.uniform(-0.5, 0.5, (n, core.dynamics.disturbance_dim)).astype(np.float32)
    return x, u, d


def compiled_of(core):
    """The shared jitted functions a core holds (the stepper's, if it has one, and the summary's)."""
    return [f.func for f in (core._step, core._summary_fn) if f is not None]


@pytest.mark.parametrize("env_id", IDS)
def test_a_second_env_of_one_id_shares_the_compilation_and_traces_nothing(env_id):
    def make_and_step():
        env = gym.make(env_id)
        env.reset(seed=0)
        env.step(np.asarray(env.action_space.high * 0.3, np.float32))
        return env.unwrapped.core

    first = make_and_step()
    traces = [f._cache_size() for f in compiled_of(first)]
    second = make_and_step()
    assert all(a is b for a, b in zip(compiled_of(first), compiled_of(second), strict=True))
    assert [f._cache_size() for f in compiled_of(second)] == traces, "the second environment traced again"
    vec = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point").unwrapped.core
    assert all(a is b for a, b in zip(compiled_of(first), compiled_of(vec), strict=True))


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("env_id", [i for i in IDS if i != "hjgym/DubinsClutterPhysics-v0"])
def test_shared_step_is_the_closure_it_replaced(env_id):
    core = gym.make(env_id).unwrapped.core
    reference = closure_stepper(core.dynamics, core.dt / core.substeps, core.substeps, core.summary)
    x, u, d = random_batch(core, np.random.default_rng(0))
    if not core.dynamics.disturbance_dim:
        d = d[:, :0]
    assert_same_program_output(core._step(x, u, d), reference(x, u, d))
    assert_same_program_output(core._summary_fn(x, u), jax.jit(jax.vmap(core.summary))(x, u))


@pytest.mark.parametrize("other_first", [False, True])
def test_dubins_cores_of_different_speeds_share_a_step_but_keep_their_speeds(monkeypatch, other_first):
    """A cached step that used the speed of the core it was compiled for would move the other
    car at the wrong speed: both orders of construction are checked."""
    paper = hjgym.problems.PROBLEMS["dubins"]

    def make(speed):
        with monkeypatch.context() as m:
            if speed != 0.3:
                m.setitem(hjgym.problems.PROBLEMS, "dubins",
                          lambda: dataclasses.replace(paper(), dynamics=Dubins3D(speed=speed)))
            return gym.make("hjgym/DubinsClutter-v0").unwrapped

    if other_first:
        fast = make(0.5)
        slow = make(0.3)
    else:
        slow = make(0.3)
        fast = make(0.5)
    assert float(fast.dynamics.speed) == pytest.approx(0.5) and float(slow.dynamics.speed) == pytest.approx(0.3)
    assert fast.core._step.func is slow.core._step.func
    x0, u = np.array([1.0, 0.6, 0.4]), np.array([0.3], np.float32)
    for env, speed in ((fast, 0.5), (slow, 0.3)):
        env.reset(options={"state": x0})
        env.step(u)
        core = env.core
        expected = rk4_reference(env.dynamics, x0, u, None, core.dt / core.substeps, core.substeps)
        np.testing.assert_allclose(env.state, expected, rtol=2e-6, atol=2e-5)
        assert np.linalg.norm(env.state[:2] - x0[:2]) == pytest.approx(speed * core.dt, rel=1e-3)
        reference = closure_stepper(env.dynamics, core.dt / core.substeps, core.substeps, core.summary)
        x, uu, d = random_batch(core, np.random.default_rng(1))
        assert_same_program_output(core._step(x, uu, d[:, :0]), reference(x, uu, d[:, :0]))


def test_blimp_cores_with_other_obstacles_share_a_step_but_report_their_own_l(monkeypatch):
    paper = hjgym.problems.PROBLEMS["blimp"]
    lay = hjgym.problems.BLIMP_LAYOUT
    moved = Union(*[Sphere((x + 1.0, y, z), 0.5 * r, dims=(0, 1, 2)) for x, y, z, r in lay.spheres])
    with monkeypatch.context() as m:
        m.setitem(hjgym.problems.PROBLEMS, "blimp", lambda: dataclasses.replace(paper(), target=moved))
        other = gym.make("hjgym/Blimp-v0", disturbance="random").unwrapped
    env = gym.make("hjgym/Blimp-v0").unwrapped
    assert other.core._step.func is env.core._step.func
    assert other.core._summary_fn.func is env.core._summary_fn.func
    x0 = np.array([4.5, 3.0, 2.5, 0.0])  # 0.2 m outside the paper's big sphere, 1.15 m from the moved ones
    for e, target in ((env, env.target_function), (other, moved)):
        _, info = e.reset(seed=0, options={"state": x0})
        assert info["signed_distance"] == pytest.approx(float(target(jnp.asarray(x0, jnp.float32))), abs=1e-6)
        _, _, _, _, info = e.step(np.zeros(2, np.float32))
        assert info["signed_distance"] == pytest.approx(float(target(jnp.asarray(e.state))), abs=1e-6)
    assert moved(jnp.asarray(x0, jnp.float32)) > 0.5 + env.target_function(jnp.asarray(x0, jnp.float32))


def test_the_cache_keys_on_the_static_part():
    """Other steps, substeps or layouts are other computations: they get their own compilation."""
    from hjgym.envs.dubins import DubinsSummary

    dyn, lay = Dubins3D(), hjgym.problems.DUBINS_LAYOUT
    base = rk4_stepper(dyn, 0.01, 5, DubinsSummary(lay)).func
    assert rk4_stepper(Dubins3D(speed=0.7), 0.01, 5, DubinsSummary(lay)).func is base
    assert rk4_stepper(dyn, 0.02, 5, DubinsSummary(lay)).func is not base
    assert rk4_stepper(dyn, 0.01, 4, DubinsSummary(lay)).func is not base
    wider = dataclasses.replace(lay, width=3.0)
    assert rk4_stepper(dyn, 0.01, 5, DubinsSummary(wider)).func is not base
    assert batched_summary(DubinsSummary(wider)).func is not batched_summary(DubinsSummary(lay)).func
    x = np.array([[2.5, 1.0, 0.0]], np.float32)  # outside the paper's arena, inside the wider one
    assert np.asarray(batched_summary(DubinsSummary(lay))(x, np.zeros((1, 1), np.float32)))[0, 3] == 1.0
    assert np.asarray(batched_summary(DubinsSummary(wider))(x, np.zeros((1, 1), np.float32)))[0, 3] == 0.0
