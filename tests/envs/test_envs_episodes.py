"""Episodes of hjgym's environments: collisions, success, leaving the arena, the horizon, the
pymunk world against l(x), the physics variant, starts, bad actions and lazy value functions."""

from __future__ import annotations

import math

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest

from hjgym.envs import ENVIRONMENTS
from hjgym.problems import BLIMP_LAYOUT, DUBINS_LAYOUT
from hjgym.wrappers import SafetyFilterWrapper, VectorSafetyFilterWrapper

IDS = list(ENVIRONMENTS)
DUBINS_IDS = ["hjgym/DubinsClutter-v0", "hjgym/DubinsClutterPhysics-v0"]


def test_pymunk_clearance_matches_l_of_the_solver():
    env = gym.make("hjgym/DubinsClutter-v0").unwrapped
    core, lay, target = env.core, DUBINS_LAYOUT, env.target_function
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, lay.width, 4000), rng.uniform(0, lay.length, 4000), np.zeros(4000)])
    clearance = core.world.clearances(core.space, pts[:, :2])
    l_values = np.asarray(target(jnp.asarray(pts, jnp.float32)), np.float64)
    r = lay.robot_radius

    # l(x) inflates every obstacle by the robot's radius exactly (a box gets rounded corners), so it
    # equals pymunk's clearance everywhere but in the arena's corners, where both are negative
    # (inside a wall) with different magnitudes.
    corner = np.minimum(pts[:, 0], lay.width - pts[:, 0]) < r
    corner &= np.minimum(pts[:, 1], lay.length - pts[:, 1]) < r
    assert corner.mean() < 0.05
    np.testing.assert_allclose(clearance[~corner], l_values[~corner], atol=1e-5)
    assert np.all((clearance <= 0) == (l_values <= 0))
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


def test_the_effective_heading_takes_the_commanded_turn_without_lag():
    """In model_state's coordinates (heading + heading_lead x lagged turn rate) one held turn rate u
    turns the heading by exactly dt u, as Dubins3D has it, while the body's own heading lags."""
    env = gym.make("hjgym/DubinsClutterPhysics-v0", terminate_on_collision=False).unwrapped
    env.reset(options={"state": (1.0, 2.4, 0.3)})
    assert np.array_equal(env.model_state, env.state), "at rest in the actuator, the two agree"
    lagged = []
    for u in (0.75, 0.75, -0.75, 0.75, -0.75, 0.2, 0.0):
        before, true_before = env.model_state.astype(np.float64), env.state.astype(np.float64)
        env.step(np.array([u], np.float32))
        turn = math.remainder(float(env.model_state[2]) - before[2], 2 * math.pi)
        assert turn == pytest.approx(0.05 * u, abs=1e-5)
        lagged.append(abs(math.remainder(float(env.state[2]) - true_before[2], 2 * math.pi) - 0.05 * u))
    assert max(lagged) > 0.03, "the body's heading itself lags the command by a lot after a reversal"
    core = env.core
    assert env.model_state[2] == pytest.approx(env.state[2] + core.heading_lead * core.turn_rates[0], abs=1e-6)


def test_the_measured_mismatch_is_within_the_problem_s_disturbance_bound():
    """What the model still misses in those coordinates is a planar velocity error below the
    disturbance bound the "dubins_physics" value function is solved with, and near it (the bound is
    not vacuous); the heading takes no error beyond float32 rounding."""
    from hjgym.envs.dubins_physics import measure_mismatch
    from hjgym.problems import DUBINS_PHYSICS_MISMATCH, get_problem

    m = measure_mismatch(num_envs=32, steps=60, seed=1)
    assert len(m.heading_rate_error) > 1000
    assert 0.6 * DUBINS_PHYSICS_MISMATCH < m.max_velocity_error <= DUBINS_PHYSICS_MISMATCH
    assert m.max_heading_rate_error < 1e-4
    dyn = get_problem("dubins_physics").dynamics
    assert float(dyn.disturbance_set.radius) == pytest.approx(DUBINS_PHYSICS_MISMATCH)
    env = gym.make("hjgym/DubinsClutterPhysics-v0").unwrapped
    assert env.dynamics is not None and float(env.dynamics.disturbance_set.radius) == pytest.approx(
        DUBINS_PHYSICS_MISMATCH)
    assert env.model_mismatch is None
    assert "turn_lag" in gym.make("hjgym/DubinsClutterPhysics-v0", turn_lag=0.2).unwrapped.model_mismatch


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


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_rocket_value_function_is_the_shipped_network():
    from hjgym.problems.shipped import shipped_value_function

    env = gym.make("hjgym/RocketLanding-v0")
    vf = env.unwrapped.value_function()
    x = np.array([60.0, 60.0, 0.0, 0.0, 0.0, 0.0], np.float32)
    assert float(vf.value(x, 0.0)) == pytest.approx(float(shipped_value_function("rocket").value(x, 0.0)))
    env = SafetyFilterWrapper(env, filter="smooth_blending", gamma=1.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert np.all(np.abs(info["safety_filter"]["action"]) <= 250.0)
    assert env.unwrapped.reach_mode == "liveness"
    assert float(env.unwrapped.target_function(np.array([0.0, 10.0, 0, 0, 0, 0]))) == pytest.approx(-10.0)
    marker = object()
    assert gym.make("hjgym/RocketLanding-v0", value_function=marker).unwrapped.value_function() is marker


def test_value_function_is_solved_lazily_through_the_cache(envs_cache, monkeypatch, dubins_vf):
    monkeypatch.setenv("HJGYM_CACHE_DIR", str(envs_cache))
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


@pytest.mark.slow
@pytest.mark.parametrize("name,params", [("least_restrictive", {}), ("smooth_blending", {"gamma": 1.0})],
                         ids=["lr", "sb1"])
def test_liveness_filters_land_from_inside_the_verified_set(name, params):
    """The rocket's liveness filters at their defaults, from 64 starts drawn inside the shipped
    network's verified set (the env's default level), under a nominal that never lands by itself
    (zero thrust): they land from at least 90% of them (bench/rocket_liveness.py runs 1,000 per
    filter; issue 15's target is 99%, which this network does not reach)."""
    from hjgym.problems import get_problem
    from hjgym.problems.shipped import shipped_value_function

    vf = shipped_value_function("rocket")
    lo, hi = (np.asarray(b, np.float32) for b in get_problem("rocket").verification_box)
    x = (lo + (hi - lo) * np.random.default_rng(0).uniform(size=(20_000, 6))).astype(np.float32)
    starts = x[np.asarray(vf.value(x, 0.0)) <= 0.0][:64]
    assert len(starts) == 64  # the verified set is about 11% of the box
    venv = gym.make_vec("hjgym/RocketLanding-v0", num_envs=len(starts), vectorization_mode="vector_entry_point")
    env = VectorSafetyFilterWrapper(venv, name, report_time=False, **params)
    env.reset(seed=0, options={"state": starts})
    landed, over = np.zeros(len(starts), bool), np.zeros(len(starts), bool)
    while not over.all():
        _, _, term, trunc, info = env.step(np.zeros((len(starts), 2), np.float32))
        landed |= ~over & np.asarray(info["is_success"], bool)
        over |= term | trunc
    assert landed.mean() >= 0.9, f"{name} landed from {landed.sum()} of {len(starts)} verified starts"
