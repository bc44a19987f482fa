"""The pure JAX environments (hjgym.envs.functional) against the Gymnasium environments of the same ids."""

from __future__ import annotations

import math

import equinox as eqx
import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.envs.functional import EnvState, first_episode, make, reset, rollout, step

EVENTS = ("is_success", "collision", "out_of_arena")
_reset = jax.jit(reset)


def _compare_with_gymnasium(env_id, params, n, steps, seed, **kwargs):
    """Step the native vector env (autoreset off) and the vmapped functional env from the same
    starts with the same random in-bounds actions; return the largest state difference relative to
    the state's scale, and the numbers of steps where an event, the cost or the end differs."""
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode="Disabled",
                        **kwargs)
    rng = np.random.default_rng(seed)
    lo, hi = venv.unwrapped.core.obs_low, venv.unwrapped.core.obs_high
    # starts all over the middle of the arena: some inside or beside an obstacle, so events happen
    venv.reset(seed=seed, options={"state": rng.uniform(lo + 0.25 * (hi - lo), hi - 0.25 * (hi - lo), (n, len(lo)))})
    core = venv.unwrapped.core
    state = EnvState(jnp.asarray(core.states), jnp.zeros(n, jnp.int32))
    step_env = jax.jit(jax.vmap(params.step_env))
    lo, hi = core.action_low, core.action_high
    live = np.ones(n, bool)
    worst, differ, compared = 0.0, {k: 0 for k in (*EVENTS, "cost", "done")}, 0
    seen = dict.fromkeys(EVENTS, 0)
    for _ in range(steps):
        a = rng.uniform(lo, hi, (n, len(lo))).astype(np.float32)
        _, reward, term, trunc, info = venv.step(a)
        keys = jax.random.split(jax.random.key(0), n)
        _, state, r, cost, t2, tr2, info2 = step_env(keys, state, jnp.asarray(a))
        x, y = core.states[live], np.asarray(state.x)[live]
        # float32 rounding of the two compiled programs, on the state's own scale (the rocket's
        # velocities reach hundreds of m/s)
        scale = 1.0 + np.abs(x)
        worst = max(worst, float(np.max(np.abs(x - y) / scale, initial=0.0)))
        # events are compared off the obstacles' edges: within float32 rounding of l = 0 the two
        # programs (and pymunk's float64 clearance, for the Dubins car) may round either way
        clear = live & (np.abs(info["signed_distance"]) > 1e-5)
        for key in EVENTS:
            differ[key] += int(np.sum((np.asarray(info2[key]) != info[key])[clear]))
            seen[key] += int(np.sum(info[key][clear]))
        differ["cost"] += int(np.sum((np.asarray(cost) != info["cost"])[clear]))
        differ["done"] += int(np.sum((np.asarray(t2 | tr2) != (term | trunc))[clear]))
        np.testing.assert_allclose(np.asarray(r)[live], reward[live], rtol=1e-5, atol=1e-6 * (1 + np.abs(reward).max()))
        compared += int(live.sum())
        live &= ~(term | trunc)
        state = EnvState(jnp.asarray(core.states), state.steps)  # both continue from the Gymnasium state
        if not live.any():
            break
    return worst, differ, compared, seen


@pytest.mark.slow  # 21 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("env_id, kwargs, events", [
    ("hjgym/DubinsClutter-v0", {}, ("collision",)),
    ("hjgym/Blimp-v0", {}, ("collision",)),
    ("hjgym/BlimpWalls-v0", {}, ("collision",)),
    ("hjgym/RocketLanding-v0", {"action_repeat": 20}, ("out_of_arena",)),  # 60 steps of 10 ms
], ids=["dubins", "blimp", "blimp_walls", "rocket"])
def test_functional_step_moves_states_as_the_gymnasium_env(env_id, kwargs, events):
    params = make(env_id, **kwargs)
    worst, differ, compared, seen = _compare_with_gymnasium(env_id, params, 32, 60, 3, **kwargs)
    assert compared > 32 * 10 and all(seen[e] > 0 for e in events), (compared, seen)
    # float32 rounding at most: the step is the same function (held_step) in two compiled programs
    assert worst <= 8 * np.finfo(np.float32).eps, worst
    assert all(v == 0 for v in differ.values()), differ


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_adversarial_wind_is_d_star_of_the_value_function_as_in_the_gymnasium_env(blimp_vf):
    params = make("hjgym/Blimp-v0", disturbance="adversarial", value_function=blimp_vf)
    worst, differ, compared, seen = _compare_with_gymnasium("hjgym/Blimp-v0", params, 16, 40, 5,
                                                            disturbance="adversarial", value_function=blimp_vf)
    assert compared > 16 * 10 and seen["collision"] > 0, (compared, seen)
    assert worst <= 8 * np.finfo(np.float32).eps, worst
    assert all(v == 0 for v in differ.values()), differ
    # and the wind it plays has the bound's full strength (d* lies on the disk's edge)
    d = jax.jit(lambda p: step(jax.random.key(1), reset(jax.random.key(0), p)[1], jnp.zeros(2), p)[-1]["disturbance"])
    assert float(jnp.linalg.norm(d(params))) == pytest.approx(0.5, rel=1e-5)


@pytest.mark.slow  # 5 s on 2 cores: past the fast loop's budget of 3 s a test
def test_random_wind_is_uniform_in_the_disk():
    params = make("hjgym/Blimp-v0", disturbance="random")
    _, state = _reset(jax.random.key(0), params)
    keys = jax.random.split(jax.random.key(2), 20000)
    d = jax.jit(jax.vmap(lambda k: params.step_env(k, state, jnp.zeros(2))[-1]["disturbance"]))(keys)
    r = np.linalg.norm(np.asarray(d), axis=1)
    assert r.max() <= 0.5 * (1 + 1e-6)
    # uniform in the disk of radius R: P(r <= R/2) = 1/4, E[r] = 2R/3, and every direction
    assert np.mean(r <= 0.25) == pytest.approx(0.25, abs=0.015)
    assert r.mean() == pytest.approx(1 / 3, abs=0.005)
    angle = np.arctan2(d[:, 1], d[:, 0])
    assert np.histogram(angle, bins=8, range=(-math.pi, math.pi))[0].min() > 20000 / 8 * 0.9


@pytest.mark.slow  # 12 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("env_id", ["hjgym/DubinsClutter-v0", "hjgym/Blimp-v0", "hjgym/RocketLanding-v0"],
                         ids=["dubins", "blimp", "rocket"])
def test_starts_have_the_gymnasium_env_distribution(env_id):
    """The same support and the same first two moments as the Gymnasium env's starts (NumPy and
    JAX random streams differ, so the states themselves do not)."""
    params = make(env_id)
    ours = np.asarray(jax.jit(jax.vmap(lambda k: params.reset(k)[1].x))(jax.random.split(jax.random.key(0), 4000)))
    venv = gym.make_vec(env_id, num_envs=4000, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    theirs = venv.unwrapped.core.states
    spread = theirs.std(axis=0) + 1e-9
    np.testing.assert_array_less(np.abs(ours.mean(axis=0) - theirs.mean(axis=0)), 0.1 * spread + 1e-6)
    np.testing.assert_allclose(ours.std(axis=0), theirs.std(axis=0), rtol=0.1, atol=1e-6)
    np.testing.assert_array_less(theirs.min(axis=0) - 0.05 * spread - 1e-6, ours.min(axis=0))
    np.testing.assert_array_less(ours.max(axis=0), theirs.max(axis=0) + 0.05 * spread + 1e-6)


def test_step_resets_an_ended_episode_and_keeps_its_last_observation():
    params = make("hjgym/DubinsClutter-v0")
    # straight at the wall on the left: the car leaves the arena (or touches the wall) within 10 s
    state = EnvState(jnp.array([0.3, 1.0, -math.pi / 2], jnp.float32), jnp.zeros((), jnp.int32))
    run = jax.jit(lambda k, s: step(k, s, jnp.zeros(1), params))
    for i in range(400):
        obs, state, reward, cost, done, info = run(jax.random.key(i), state)
        if bool(done):
            break
    assert bool(done) and bool(info["terminated"]) and not bool(info["truncated"])
    assert bool(info["collision"]) and float(cost) == 1.0  # the car's disk touches the wall first
    assert int(state.steps) == 0
    assert float(info["final_obs"][0]) < 0.3 and float(obs[1]) < 1.0  # a fresh start, near (1.0, 0.6)
    np.testing.assert_allclose(np.asarray(obs), np.asarray(state.x))


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_truncates_at_the_horizon():
    params = make("hjgym/DubinsClutter-v0", horizon=1.0)  # 20 steps of 0.05 s
    _, state = _reset(jax.random.key(0), params)
    _, trace = jax.jit(lambda k, s: rollout(params, lambda o, k: jnp.zeros(1), k, s, 45))(jax.random.key(1), state)
    done, truncated = np.asarray(trace[4]), np.asarray(trace[5]["truncated"])
    assert np.flatnonzero(done).tolist() == [19, 39] and np.array_equal(done, truncated)


@pytest.mark.slow  # 14 s on 2 cores: past the fast loop's budget of 3 s a test
def test_first_episode_summarises_the_steps_before_the_first_reset():
    params = make("hjgym/DubinsClutter-v0", horizon=1.0)  # episodes of 20 steps
    policy = lambda o, k: jnp.full(1, 0.75)  # noqa: E731  (circles: the clearance changes every step)
    summary = jax.jit(jax.vmap(lambda k: first_episode(params, policy, k, 45)))(jax.random.split(jax.random.key(3), 8))

    @jax.jit
    def by_hand(key):  # the same reset and rollout, kept whole
        k0, k1 = jax.random.split(key)
        _, state = reset(k0, params)
        return state.x, rollout(params, policy, k1, state, 45)[1]

    differs = 0
    for i, key in enumerate(jax.random.split(jax.random.key(3), 8)):
        start, trace = by_hand(key)
        done, info = np.asarray(trace[4]), trace[5]
        end = int(np.flatnonzero(done)[0]) + 1  # the first episode's steps, its last included
        clearance = np.asarray(info["signed_distance"])
        assert end == 20
        differs += clearance[:end].min() != clearance.min()
        # two compiled programs (vmapped and not): float32 rounding of metre-scale values over 20 steps
        # (~100 eps), far below what a wrong mask changes (the clearance moves centimetres per step)
        np.testing.assert_allclose(np.asarray(summary["start"][i]), np.asarray(start), rtol=0, atol=1e-5)
        assert float(summary["clearance"][i]) == pytest.approx(float(clearance[:end].min()), abs=1e-5)
        assert bool(summary["collided"][i]) == bool(np.asarray(info["collision"])[:end].any())
        assert bool(summary["reached"][i]) == bool(np.asarray(info["is_success"])[:end].any())
    assert differs > 0  # the later episodes would change the clearance: the mask matters


def test_out_of_bounds_and_nan_actions_are_reported():
    params = make("hjgym/DubinsClutter-v0")
    _, state = _reset(jax.random.key(0), params)
    run = jax.jit(lambda a: params.step_env(jax.random.key(1), state, a))
    *_, info = run(jnp.array([2.0]))
    assert bool(info["action_clipped"]) and not bool(info["action_invalid"])
    *_, info = run(jnp.array([0.75]))
    assert not bool(info["action_clipped"])
    obs, new, *_, info = run(jnp.array([jnp.nan]))
    assert bool(info["action_invalid"]) and np.isnan(np.asarray(new.x)).any()


@pytest.mark.parametrize("env_id, why", [("hjgym/DubinsClutterPhysics-v0", "pymunk"),
                                         ("hjgym/DubinsMovingObstacles-v0", "not yet")], ids=["physics", "moving"])
def test_envs_without_a_pure_jax_form_say_why(env_id, why):
    with pytest.raises(NotImplementedError, match=why):
        make(env_id)


def test_params_are_data_one_compilation_serves_other_values():
    """The module's arrays are arguments of the compiled step: another wind bound or speed is a new
    value, not a new program, and vmapping over them works."""
    a = make("hjgym/Blimp-v0", disturbance="random")
    b = eqx.tree_at(lambda p: p.wind, a, jnp.float32(0.0))
    traced = []

    @jax.jit
    def go(p, k):
        traced.append(1)
        _, s = p.reset(k)
        return p.step_env(k, s, jnp.zeros(2))[-1]["disturbance"]

    da, db = go(a, jax.random.key(0)), go(b, jax.random.key(0))
    assert len(traced) == 1
    assert float(jnp.linalg.norm(da)) > 0 and float(jnp.linalg.norm(db)) == 0.0
