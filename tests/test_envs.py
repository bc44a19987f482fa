"""hjgym's environments: conformance (Gymnasium and SB3 checkers, bare and filtered), the
integrator against the Dynamics object, pymunk against l(x), episode ends, info, rendering."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import gymnasium as gym
import jax.numpy as jnp
import matplotlib
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hjgym
from hjgym.envs import ENVIRONMENTS
from hjgym.problems import BLIMP_LAYOUT, DUBINS_LAYOUT
from hjgym.wrappers import SafetyFilterWrapper

matplotlib.use("Agg")
IDS = list(ENVIRONMENTS)
DUBINS_IDS = ["hjgym/DubinsClutter-v0", "hjgym/DubinsClutterPhysics-v0"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    folder = tmp_path_factory.getbasetemp() / "hjgym-envs-cache"  # shared with test_envs_vector.py
    folder.mkdir(exist_ok=True)
    return folder


@pytest.fixture(scope="module")
def dubins_vf(cache):
    return hjgym.value_function("dubins", grid_shape=(21, 51, 31), progress=False, directory=cache,
                                out_of_domain="clamp")


@pytest.fixture(scope="module")
def blimp_vf(cache):
    return hjgym.value_function("blimp", grid_shape=(21, 21, 11, 9), progress=False, directory=cache,
                                out_of_domain="clamp")


def small_vf(env_id, dubins_vf, blimp_vf):
    return {"hjgym/Blimp-v0": blimp_vf, "hjgym/RocketLanding-v0": None}.get(env_id, dubins_vf)


class _WithoutTiming(gym.Wrapper):
    """Drops the wall-clock ``solve_time_s`` from the filter's report: Gymnasium's checker
    compares the infos of two identical steps exactly, and a timing never repeats."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["safety_filter"] = {k: v for k, v in info["safety_filter"].items() if k != "solve_time_s"}
        return obs, reward, terminated, truncated, info


def checked(fn, *args, **kwargs):
    """Run a checker; fail on any warning except the advice to normalise Box actions to [-1, 1]
    (the actions are physical units, as the paper states them) and to check unwrapped envs."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fn(*args, **kwargs)
    benign = ("normalized", "different from the unwrapped")
    bad = [str(w.message) for w in caught if not any(b in str(w.message) for b in benign)]
    assert not bad, bad


def test_import_registers_ids_without_loading_jax_or_pymunk():
    code = ("import sys, hjgym, gymnasium as gym; "
            f"assert all(i in gym.registry for i in {IDS!r}), 'not registered'; "
            "assert 'jax' not in sys.modules and 'pymunk' not in sys.modules, 'heavy import'")
    subprocess.run([sys.executable, "-c", code], check=True)
    for env_id in IDS:
        assert gym.spec(env_id).vector_entry_point is not None


@pytest.mark.parametrize("env_id", IDS)
def test_checkers_on_the_bare_environment(env_id):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id)
    checked(check_env, env.unwrapped)  # incl. both render modes, through env.spec
    checked(sb3_check_env, gym.make(env_id).unwrapped)
    assert env.unwrapped.core.cached_value_function is None, "a checker must not trigger a value-function solve"


@pytest.mark.parametrize("env_id", IDS)
def test_checkers_under_the_filter_wrapper(env_id, dubins_vf, blimp_vf):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    vf = small_vf(env_id, dubins_vf, blimp_vf)
    # the rocket has no value function yet: "none" needs none ("cbf" is safety-only)
    flt = dict(filter="none") if vf is None else dict(filter="smooth_blending", gamma=2.0)
    kwargs = {} if vf is None else {"value_function": vf}
    # render and close checks re-make the env from env.spec, which SafetyFilterWrapper (not a
    # RecordConstructorArgs) does not support; the bare checks above cover both
    checked(check_env, _WithoutTiming(SafetyFilterWrapper(gym.make(env_id, **kwargs), **flt)), skip_render_check=True,
            skip_close_check=True)
    checked(sb3_check_env, SafetyFilterWrapper(gym.make(env_id, **kwargs), **flt))


def test_filter_reads_the_true_state_and_time(dubins_vf):
    env = SafetyFilterWrapper(gym.make("hjgym/DubinsClutterPhysics-v0", value_function=dubins_vf, sensor_noise=0.05),
                              filter="least_restrictive", epsilon=0.05)
    obs, _ = env.reset(seed=3)
    x = env.unwrapped.state
    assert not np.allclose(obs, x) and np.allclose(obs, x, atol=0.3)
    _, _, _, _, info = env.step(np.array([0.2], np.float32))
    assert info["safety_filter"]["value"] == pytest.approx(float(dubins_vf.value(x)), abs=1e-6)
    assert env.unwrapped.time == pytest.approx(0.05)


@pytest.mark.parametrize("env_id,kwargs", [("hjgym/DubinsClutter-v0", {}),
                                           ("hjgym/DubinsClutterPhysics-v0", {"sensor_noise": 0.02}),
                                           ("hjgym/Blimp-v0", {"disturbance": "random"}),
                                           ("hjgym/RocketLanding-v0", {"action_repeat": 5})])
def test_determinism_under_a_seed(env_id, kwargs):
    def rollout(seed):
        env = gym.make(env_id, **kwargs)
        env.action_space.seed(seed)
        out = [env.reset(seed=seed)]
        for _ in range(30):
            out.append(env.step(env.action_space.sample()))
            if out[-1][2] or out[-1][3]:
                out.append(env.reset())
        return out

    a, b, c = rollout(7), rollout(7), rollout(8)
    assert repr(a) == repr(b)
    assert repr(a) != repr(c)


def rk4_reference(dynamics, x, u, d, h, steps):
    """RK4 of dynamics(x, u, d) in float64, computed independently of the environment."""
    def f(y):
        return np.asarray(dynamics(jnp.asarray(y, jnp.float32), jnp.asarray(u), None if d is None else jnp.asarray(d)),
                          np.float64)

    y = np.asarray(x, np.float64)
    for _ in range(steps):
        k1 = f(y)
        k2 = f(y + h / 2 * k1)
        k3 = f(y + h / 2 * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def wrapped(x, dims):
    x = np.array(x, np.float64)
    for i in dims:
        x[i] = (x[i] + math.pi) % (2 * math.pi) - math.pi
    return x


@pytest.mark.parametrize("env_id,kwargs,x0,u", [
    ("hjgym/DubinsClutter-v0", {}, (1.0, 0.6, 3.1), (0.7,)),
    ("hjgym/Blimp-v0", {"substeps": 3}, (2.0, 2.0, 2.0, 0.3), (0.5, -2.0)),
    ("hjgym/RocketLanding-v0", {"action_repeat": 4}, (60.0, 70.0, 0.2, -5.0, 3.0, 0.5), (120.0, -80.0)),
])
def test_one_step_is_rk4_of_the_dynamics_object(env_id, kwargs, x0, u):
    env = gym.make(env_id, **kwargs).unwrapped
    obs, _ = env.reset(seed=0, options={"state": x0})
    np.testing.assert_allclose(obs, wrapped(x0, env.dynamics.angle_dims), atol=1e-5)
    obs, *_ = env.step(np.asarray(u, np.float32))
    core = env.core
    d = np.zeros(env.dynamics.disturbance_dim) if env.dynamics.disturbance_dim else None
    expected = wrapped(rk4_reference(env.dynamics, x0, u, d, core.dt / core.substeps, core.substeps),
                       env.dynamics.angle_dims)
    np.testing.assert_allclose(env.state, expected, rtol=2e-6, atol=2e-5)
    np.testing.assert_array_equal(obs, env.state)
    assert env.time == pytest.approx(core.dt)


def test_blimp_adversarial_disturbance_is_d_star_of_the_value_gradient(blimp_vf):
    env = gym.make("hjgym/Blimp-v0", disturbance="adversarial", value_function=blimp_vf).unwrapped
    x0, u = np.array([3.0, 2.0, 2.5, 0.8]), np.array([0.2, 1.0], np.float32)
    env.reset(options={"state": x0})
    env.step(u)
    dyn = env.dynamics
    d_star = np.asarray(dyn.optimal_disturbance(jnp.asarray(x0, jnp.float32), blimp_vf.gradient(x0), "safety"))
    assert np.linalg.norm(d_star) == pytest.approx(0.5, abs=1e-5)
    expected = rk4_reference(dyn, x0, u, d_star, env.core.dt / env.core.substeps, env.core.substeps)
    np.testing.assert_allclose(env.state, wrapped(expected, (3,)), rtol=2e-6, atol=2e-5)
    calm = gym.make("hjgym/Blimp-v0").unwrapped
    calm.reset(options={"state": x0})
    calm.step(u)
    assert np.linalg.norm(calm.state[:2] - env.state[:2]) > 0.01


def test_random_disturbance_stays_in_the_ball_and_moves_the_blimp():
    env = gym.make("hjgym/Blimp-v0", disturbance="random").unwrapped
    calm = gym.make("hjgym/Blimp-v0").unwrapped
    x0 = np.array([2.0, 2.0, 2.0, 0.0])
    for e in (env, calm):
        e.reset(seed=1, options={"state": x0})
    ds = [env.core.disturbances([np.random.default_rng(i)], np.ones(1, bool))[0] for i in range(200)]
    assert max(np.linalg.norm(ds, axis=1)) <= 0.5 + 1e-6 and np.mean(np.linalg.norm(ds, axis=1)) > 0.25
    env.step(np.zeros(2, np.float32))
    calm.step(np.zeros(2, np.float32))
    assert not np.allclose(env.state, calm.state)
    assert np.linalg.norm(env.state[:2] - calm.state[:2]) <= 0.5 * env.core.dt + 1e-5


def test_pymunk_clearance_matches_l_of_the_solver():
    env = gym.make("hjgym/DubinsClutter-v0").unwrapped
    core, lay, target = env.core, DUBINS_LAYOUT, env.target_function
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, lay.width, 4000), rng.uniform(0, lay.length, 4000), np.zeros(4000)])
    clearance = core.world.clearances(core.space, pts[:, :2])
    l_values = np.asarray(target(jnp.asarray(pts, jnp.float32)), np.float64)
    r = lay.robot_radius

    def beside_a_box_corner(p):
        """Where the solver's square inflation of a box is the nearest obstacle and differs from
        pymunk's (a disk touching a box's corner: a rounded inflation)."""
        out = np.zeros(len(p), bool)
        for k, (x0, y0, x1, y1) in enumerate(lay.boxes):
            dx, dy = np.maximum(x0 - p[:, 0], p[:, 0] - x1), np.maximum(y0 - p[:, 1], p[:, 1] - y1)
            part = target.parts[len(lay.circles) + k]
            nearest = np.asarray(part(jnp.asarray(p, jnp.float32))) <= l_values + 1e-6
            out |= (dx > 0) & (dy > 0) & nearest
        wall = np.minimum(p[:, 0], lay.width - p[:, 0]) < r
        wall &= np.minimum(p[:, 1], lay.length - p[:, 1]) < r
        return out | wall  # in an arena corner both are negative, with different magnitudes

    exact = ~beside_a_box_corner(pts)
    assert exact.mean() > 0.75
    np.testing.assert_allclose(clearance[exact], l_values[exact], atol=1e-5)
    assert np.all(l_values <= clearance + 1e-5), "l(x) must be conservative where it differs"
    assert np.all((clearance <= 0) <= (l_values <= 0))
    x = np.array([0.65, 1.9 - 0.25 - r - 0.01, 0.0])  # 1 cm from the first disk
    env.reset(options={"state": x})
    _, _, terminated, _, info = env.step(np.zeros(1, np.float32))
    assert terminated and info["collision"] and info["cost"] == 1.0 and info["signed_distance"] <= 0


@pytest.mark.parametrize("env_id", DUBINS_IDS)
def test_dubins_collision_and_success(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(options={"state": (0.65, 1.0, 0.0)})  # below the first disk, heading at it
    assert info["signed_distance"] == pytest.approx(1.9 - 0.25 - 0.17 - 1.0, abs=1e-6) and info["cost"] == 0.0
    assert set(info) == {"signed_distance", "cost", "is_success", "collision", "out_of_arena"}
    total = 0.0
    for _ in range(200):
        obs, reward, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        total += reward
        if terminated:
            break
    assert terminated and info["collision"] and info["cost"] == 1.0 and not info["is_success"]
    assert obs[1] == pytest.approx(1.9 - 0.25 - 0.17, abs=0.03)
    assert reward == pytest.approx(-0.05 * math.dist(obs[:2], DUBINS_LAYOUT.goal), rel=1e-5)
    assert total < reward * 30
    env.reset(options={"state": (1.0, 4.6, 0.0)})
    for _ in range(60):
        _, reward, terminated, truncated, info = env.step(np.zeros(1, np.float32))
        if terminated:
            break
    assert terminated and info["is_success"] and info["cost"] == 0.0 and not info["collision"]
    assert reward == pytest.approx(-0.05 * DUBINS_LAYOUT.goal_radius, rel=0.1)


def test_physics_variant_lags_slides_and_keeps_true_state():
    kin = gym.make("hjgym/DubinsClutter-v0").unwrapped
    phys = gym.make("hjgym/DubinsClutterPhysics-v0", terminate_on_collision=False).unwrapped
    for e in (kin, phys):
        e.reset(options={"state": (1.0, 0.6, 0.0)})
        e.step(np.array([0.75], np.float32))
    assert 0.0 < phys.state[2] < 0.75 * kin.state[2], "the actuator lag slows the first turn"
    phys.reset(options={"state": (0.75, 1.0, 0.0)})  # heading at the first disk, a little off its centre
    costs, clearances = [], []
    for _ in range(120):
        _, _, terminated, _, info = phys.step(np.zeros(1, np.float32))
        costs.append(info["cost"])
        clearances.append(info["signed_distance"])
    assert not terminated and sum(costs) > 10, "in contact with the disk, not through it"
    assert min(clearances) > -0.01
    assert phys.state[0] > 0.8, "pymunk lets it slide around the disk"


def test_blimp_collision_success_and_leaving():
    env = gym.make("hjgym/Blimp-v0")
    env.reset(options={"state": (2.0, 2.0, 2.5, math.pi / 4)})  # straight at the big central sphere
    for _ in range(100):
        _, _, terminated, _, info = env.step(np.zeros(2, np.float32))
        if terminated:
            break
    assert info["collision"] and info["cost"] == 1.0 and info["signed_distance"] <= 0
    assert info["signed_distance"] == pytest.approx(float(env.unwrapped.target_function(env.unwrapped.state)), abs=1e-5)
    env.reset(options={"state": (6.0, 7.0, 3.0, 0.0)})
    for _ in range(20):
        _, _, terminated, _, info = env.step(np.zeros(2, np.float32))
        if terminated:
            break
    assert info["is_success"] and np.linalg.norm(env.unwrapped.state[:3] - BLIMP_LAYOUT.goal) <= 0.5
    env.reset(options={"state": (0.3, 5.0, 2.0, math.pi)})
    for _ in range(5):
        obs, _, terminated, _, info = env.step(np.zeros(2, np.float32))
        if terminated:
            break
    assert terminated and info["out_of_arena"] and info["cost"] == 0.0
    assert env.unwrapped.state[0] < 0 and obs[0] == 0.0 and env.observation_space.contains(obs)


def test_rocket_landing_crash_and_horizon():
    env = gym.make("hjgym/RocketLanding-v0", action_repeat=10)
    _, info = env.reset(options={"state": (0.0, 25.0, 0.0, 0.0, -50.0, 0.0)})
    assert info["signed_distance"] == pytest.approx(5.0)
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0], np.float32))
        if terminated:
            break
    assert terminated and info["is_success"] and info["cost"] == 0.0 and info["signed_distance"] <= 0
    env.reset(options={"state": (60.0, 5.0, 0.0, 0.0, -50.0, 0.0)})
    for _ in range(40):
        obs, _, terminated, _, info = env.step(np.array([0.0, -250.0], np.float32))
        if terminated:
            break
    assert env.unwrapped.state[1] <= 0 and obs[1] == 0.0
    assert terminated and info["collision"] and info["cost"] == 1.0
    env.reset(options={"state": (60.0, 60.0, 0.0, 0.0, 0.0, 0.0)})
    u = np.array([30.0, 40.0], np.float32)
    _, reward, *_ = env.step(u)
    y, z = env.unwrapped.state[:2]
    assert reward == pytest.approx(-(50.0 + math.hypot(abs(y) - 20, abs(z) - 20)) * 0.005, rel=1e-4)
    steps = 1
    while True:
        _, _, terminated, truncated, info = env.step(np.array([0.0, 9.81], np.float32))
        steps += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and steps == 200 and info["cost"] == 1.0
    assert env.unwrapped.time == pytest.approx(1.0)


def test_rocket_value_function_is_not_shipped_yet(dubins_vf):
    env = gym.make("hjgym/RocketLanding-v0")
    with pytest.raises(NotImplementedError, match="DeepReach"):
        env.unwrapped.value_function()
    with pytest.raises(NotImplementedError, match="value_function="):
        SafetyFilterWrapper(env, filter="smooth_blending")
    assert env.unwrapped.reach_mode == "liveness"
    assert float(env.unwrapped.target_function(np.array([0.0, 10.0, 0, 0, 0, 0]))) == pytest.approx(-10.0)
    marker = object()
    assert gym.make("hjgym/RocketLanding-v0", value_function=marker).unwrapped.value_function() is marker


def test_value_function_is_solved_lazily_through_the_cache(cache, monkeypatch, dubins_vf):
    monkeypatch.setenv("HJGYM_CACHE_DIR", str(cache))
    env = gym.make("hjgym/DubinsClutter-v0", value_grid=(21, 51, 31), value_progress=False)
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
    assert env.unwrapped.core.cached_value_function is None
    vf = env.unwrapped.value_function()  # a cache hit: the fixture solved this grid
    assert vf.grid.shape == (21, 51, 31) and vf.out_of_domain == "clamp"
    np.testing.assert_allclose(vf.values, dubins_vf.values)
    assert env.unwrapped.value_function() is vf


def test_starts_follow_the_documented_distributions():
    rng = np.random.default_rng(0)
    starts = {k: [] for k in ("d", "b", "r")}
    envs = {"d": gym.make("hjgym/DubinsClutter-v0").unwrapped, "b": gym.make("hjgym/Blimp-v0").unwrapped,
            "r": gym.make("hjgym/RocketLanding-v0").unwrapped}
    for _ in range(50):
        for k, e in envs.items():
            starts[k].append(e.core.sample_start(rng))
    d, b, r = (np.array(starts[k]) for k in "dbr")
    assert np.all(np.abs(d - DUBINS_LAYOUT.start) <= [0.1, 0.1, 0.3])
    lo, hi = BLIMP_LAYOUT.start_region
    assert np.all((b[:, :3] >= lo) & (b[:, :3] <= hi))
    assert np.all(np.abs(b[:, 3] - np.arctan2(7 - b[:, 1], 7 - b[:, 0])) <= math.pi / 6)
    assert np.all((np.abs(r[:, 0]) >= 40) & (np.abs(r[:, 0]) <= 100) & (r[:, 1] >= 40) & (r[:, 1] <= 100))
    assert (r[:, 0] > 0).any() and (r[:, 0] < 0).any() and np.all(r[:, 2:] == 0)


@pytest.mark.parametrize("env_id", IDS)
def test_bad_actions_raise_naming_the_value(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    m = env.action_space.shape[0]
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(m, np.nan, np.float32))
    with pytest.raises(ValueError, match=r"outside the action space"):
        env.step(env.action_space.high * 1.5)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(m + 1, np.float32))
    env.step(env.action_space.high)  # the bounds themselves are fine


@pytest.mark.parametrize("env_id", IDS)
def test_rgb_array_is_a_real_picture(env_id, dubins_vf, blimp_vf):
    def frame(**kwargs):
        env = gym.make(env_id, render_mode="rgb_array", **kwargs)
        env.reset(seed=0)
        for _ in range(8):
            env.step(env.action_space.high * 0.3)
        return env.render()

    plain = frame()
    assert plain.dtype == np.uint8 and plain.ndim == 3 and plain.shape[2] == 3 and min(plain.shape[:2]) >= 300
    assert plain.std() > 20 and len(np.unique(plain.reshape(-1, 3), axis=0)) > 50
    vf = small_vf(env_id, dubins_vf, blimp_vf)
    if vf is not None:  # the BRT slice appears once a value function is at hand
        shown = frame(value_function=vf)
        assert shown.shape == plain.shape and np.mean(np.any(shown != plain, axis=2)) > 0.01
