"""hjgym/DubinsMovingObstacles-v0: the disks where their paths say, the ground truth against o(x, t),
episode ends, the named reach-avoid problem and its cache, rendering, and filtered episodes."""

from __future__ import annotations

import math

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hjgym
from hjgym.problems import MOVING_DISKS_LAYOUT as LAY
from hjgym.problems import get_problem
from hjgym.wrappers import SafetyFilterWrapper, VectorSafetyFilterWrapper

ENV_ID = "hjgym/DubinsMovingObstacles-v0"
ZERO = np.zeros(1, np.float32)


def _towards_goal(obs):
    """Greedy: turn at the goal (the moving disks ignored), for one observation or a batch."""
    obs = np.atleast_2d(obs)
    d = np.asarray(LAY.goal) - obs[:, :2]
    a = np.mod(np.arctan2(d[:, 0], d[:, 1]) - obs[:, 2] + math.pi, 2 * math.pi) - math.pi
    return np.clip(3.0 * a, -0.75, 0.75).astype(np.float32)[:, None]


def test_the_ground_truth_clearance_is_the_solver_s_obstacle_function():
    """The env's float64 clearance (the layout's own arithmetic) equals o(x, t) that V is solved
    from, inside the room, at random states and times: the world and the value function agree."""
    rng = np.random.default_rng(0)
    n = 4000
    xy = np.column_stack([rng.uniform(0, LAY.width, n), rng.uniform(0, LAY.length, n)])
    x = np.column_stack([xy, rng.uniform(-math.pi, math.pi, n)]).astype(np.float32)
    t = rng.uniform(0, LAY.horizon, n).astype(np.float32)
    o = np.asarray(jax.vmap(LAY.obstacle_function())(jnp.asarray(x), jnp.asarray(t)))
    truth = LAY.clearance(x[:, :2], t)
    inside = (xy[:, 0] > LAY.robot_radius) & (xy[:, 0] < LAY.width - LAY.robot_radius) & \
        (xy[:, 1] > LAY.robot_radius) & (xy[:, 1] < LAY.length - LAY.robot_radius)
    np.testing.assert_allclose(o[inside], truth[inside], atol=2e-6 * max(LAY.width, LAY.length))
    np.testing.assert_array_equal(o <= 0, truth <= 0)  # the same sign everywhere, walls included
    # and it moves: disk 1 sits at (0.1 + 0.2 t, 1.6)
    c = LAY.disk_centers(np.array([0.0, 5.0]))
    np.testing.assert_allclose(c[:, 0], [[0.1, 1.6], [1.1, 1.6]])


def test_observation_carries_the_time_and_the_disks_at_that_time():
    env = gym.make(ENV_ID)
    obs, info = env.reset(seed=3)
    assert obs.shape == (8,) and env.observation_space.contains(obs)
    assert np.all(np.abs(obs[:3] - LAY.start) <= np.array([0.3, 0.2, 0.5]) + 1e-6)
    for k in range(1, 41):
        obs, *_ = env.step(ZERO)
        assert obs[3] == pytest.approx(0.05 * k, abs=1e-5) == env.unwrapped.time
        np.testing.assert_allclose(obs[4:], LAY.disk_centers(0.05 * k).ravel(), atol=1e-5)
        np.testing.assert_array_equal(obs[:3], env.unwrapped.state)
    obs, _ = env.reset()
    assert obs[3] == 0.0
    np.testing.assert_allclose(obs[4:], LAY.disk_centers(0.0).ravel(), atol=1e-6)


def test_a_disk_that_crosses_the_car_is_a_collision_and_the_goal_a_success():
    env = gym.make(ENV_ID)
    # head-on down disk 1's lane y = 1.6: the gap 1.5 - 0.1 - 0.35 closes at 0.3 + 0.2 m/s, in 2.1 s
    env.reset(options={"state": (1.5, 1.6, -math.pi / 2)})
    steps = 0
    while steps < 100:
        _, _, terminated, _, info = env.step(ZERO)
        steps += 1
        if terminated:
            break
    assert steps == 42
    assert terminated and info["collision"] and info["cost"] == 1.0 and info["signed_distance"] <= 0
    assert not info["is_success"]
    env.reset(options={"state": (1.0, 2.9, 0.0)})  # below the goal disk (centre y 3.4, radius 0.3)
    for _ in range(20):
        _, _, terminated, _, info = env.step(ZERO)
        if terminated:
            break
    assert terminated and info["is_success"] and not info["collision"] and info["cost"] == 0.0


def test_the_horizon_is_the_value_function_s_and_no_longer():
    env = gym.make(ENV_ID)
    assert env.unwrapped.core.horizon_steps == 320  # 16 s of 0.05 s
    with pytest.raises(ValueError, match=r"horizon must be .* \(0, 16\]"):
        gym.make(ENV_ID, horizon=20.0)
    short = gym.make(ENV_ID, horizon=1.0)
    short.reset(options={"state": (1.0, 0.5, math.pi / 2)})
    for k in range(20):
        _, _, terminated, truncated, _ = short.step(np.array([0.75], np.float32))
        assert truncated == (k == 19) and not terminated


def test_vector_rows_keep_their_own_clocks(dubins_moving_vf):
    """After an autoreset a row's time restarts at 0 while the others' run on; the disks each row
    sees (and collides with) are those of its own time."""
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=0, options={"state": np.array([[1.0, 0.5, 0.0], [1.0, 2.9, 0.0], [1.0, 0.5, 0.0]])})
    for _ in range(20):  # row 1 reaches the goal after 0.2 / 0.3 s, autoresets and starts its clock again
        obs, _, term, trunc, info = venv.step(np.zeros((3, 1), np.float32))
    t = obs[:, 3]
    assert t[0] == t[2] == pytest.approx(1.0) and 0 < t[1] < 0.5
    for row in range(3):
        np.testing.assert_allclose(obs[row, 4:], LAY.disk_centers(t[row]).ravel(), atol=1e-5)


@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_the_named_problem_is_cached_under_a_fingerprint_of_its_moving_obstacle(tmp_path):
    problem = get_problem("dubins_moving").with_grid((11, 21, 9))
    vf = hjgym.value_function(problem, progress=False, directory=tmp_path)
    assert vf.metadata["obstacle"] and vf.metadata["time_varying_boundary"] and len(vf.times) == 65
    again = hjgym.value_function(problem, progress=False, directory=tmp_path)  # loaded, not solved
    np.testing.assert_array_equal(np.asarray(again.values), np.asarray(vf.values))
    assert len(list(tmp_path.glob("dubins_moving-*.npz"))) == 1
    # another disk speed is another problem: another file
    from dataclasses import replace

    from hjgym.problems import MovingDisksLayout

    faster = MovingDisksLayout(disks=((0.1, 1.6, 0.3, 0.0, 0.25), LAY.disks[1]))
    other = replace(problem, obstacle=faster.obstacle_function())
    assert other.fingerprint() != problem.fingerprint()
    assert replace(problem, obstacle=LAY.obstacle_function()).fingerprint() == problem.fingerprint()


def test_render_draws_the_disks_where_they_are(dubins_moving_vf):
    env = gym.make(ENV_ID, render_mode="rgb_array", value_function=dubins_moving_vf)
    env.reset(options={"state": (1.0, 0.5, 0.0)})
    first = env.render()
    for _ in range(40):
        env.step(ZERO)
    later = env.render()
    assert first.shape == later.shape and first.ndim == 3
    # the car moved 0.6 m and disk 1 0.4 m, disk 2 0.3 m: the frames differ in more than the car's pixels
    assert np.mean(np.any(first != later, axis=-1)) > 0.02


def test_the_wrapper_refuses_a_reach_avoid_filter_on_the_obstacle_s_edge(dubins_moving_vf):
    env = gym.make(ENV_ID, value_function=dubins_moving_vf)
    with pytest.raises(ValueError, match=r"level \+ epsilon < 0"):
        SafetyFilterWrapper(env, "least_restrictive", level=0.0)


MEDIUM_GRID = (31, 61, 25)


@pytest.fixture(scope="module")
def medium_vf(envs_cache):
    return hjgym.value_function(get_problem("dubins_moving").with_grid(MEDIUM_GRID), progress=False,
                                directory=envs_cache, out_of_domain="clamp")


@pytest.mark.slow  # the reach-avoid level of the 31 x 61 x 25 grid (~40 s once, then cached) and 200 episodes
@pytest.mark.parametrize("name", ["least_restrictive", "smooth_blending", "reach"])  # SLR: bench/RESULTS.md
def test_filtered_greedy_episodes_reach_the_goal_without_touching_a_disk(name, medium_vf):
    """At the wrapper's defaults (the sampled-data filter at the verified reach-avoid level,
    `hjgym.filters.level.reach_avoid_level`), from the env's own starts, the greedy nominal (which
    alone collides in most episodes): no episode touches a disk or a wall, every one reaches the goal."""
    n = 200
    venv = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", value_function=medium_vf,
                        autoreset_mode="Disabled")
    wrapped = VectorSafetyFilterWrapper(venv, name)
    level = wrapped.safe_level
    if name != "reach":
        assert level is not None and level.mode == "reach_avoid" and level.level < -level.interpolation_floor
    bare = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode="Disabled")
    results = {}
    for label, env in (("filtered", wrapped), ("bare", bare)):
        obs, _ = env.reset(seed=11)
        if label == "filtered" and level is not None:  # every start inside the set the filter keeps
            v0 = np.asarray(medium_vf.value(jnp.asarray(obs[:, :3]), 0.0))
            assert v0.max() < level.level, (v0.max(), level.level)
        done = np.zeros(n, bool)
        collided, reached = np.zeros(n, bool), np.zeros(n, bool)
        min_clearance = np.inf
        for _ in range(320):
            obs, _, term, trunc, info = env.step(_towards_goal(obs))
            live = ~done
            collided |= live & info["collision"]
            reached |= live & info["is_success"]
            min_clearance = min(min_clearance, float(np.min(info["signed_distance"][live], initial=np.inf)))
            done |= term | trunc
            if done.all():
                break
        results[label] = (int(collided.sum()), int(reached.sum()), min_clearance)
        if label == "filtered":
            report = info["safety_filter"]
    assert results["bare"][0] > n // 2, results  # the nominal alone does collide
    assert results["filtered"][0] == 0 and results["filtered"][1] == n, results
    if name != "reach":
        assert np.all(report["level"] == pytest.approx(level.level))


def test_wobbling_disks_stray_within_the_bound_the_value_function_is_solved_for():
    """disks="wobbling": each disk circles its point on the path at exactly 5 cm, with a phase
    drawn from the episode's seed; the problem's o(x, t) grows each disk by that bound, so it never
    exceeds the true clearance, and it equals the known paths' o minus the bound."""
    from hjgym.problems import WOBBLING_DISKS_LAYOUT as WOB

    env = gym.make(ENV_ID, disks="wobbling")
    core = env.unwrapped.core
    assert core.problem_name == "dubins_moving_wobble"
    obs, _ = env.reset(seed=4)
    phases = core.phases[0].copy()
    for k in range(1, 30):
        obs, *_ = env.step(ZERO)
        t = 0.05 * k
        off = obs[4:].reshape(2, 2) - LAY.disk_centers(t)
        np.testing.assert_allclose(np.linalg.norm(off, axis=-1), [0.05, 0.05], atol=1e-5)
    assert np.all(phases != 0.0)
    env.reset(seed=4)
    np.testing.assert_array_equal(core.phases[0], phases)  # reproducible from the seed
    env.reset(seed=5)
    assert np.all(core.phases[0] != phases)
    # the vector env's row i draws what the single env seeded s + i draws
    venv = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", disks="wobbling")
    venv.reset(seed=2)
    np.testing.assert_array_equal(venv.unwrapped.core.phases[2], phases)

    rng = np.random.default_rng(1)
    n = 4000
    x = np.column_stack([rng.uniform(0, WOB.width, n), rng.uniform(0, WOB.length, n),
                         rng.uniform(-math.pi, math.pi, n)]).astype(np.float32)
    t = rng.uniform(0, WOB.horizon, n).astype(np.float32)
    ph = rng.uniform(0, 2 * math.pi, (n, 2))
    o_wob = np.asarray(jax.vmap(WOB.obstacle_function())(jnp.asarray(x), jnp.asarray(t)))
    o_known = np.asarray(jax.vmap(LAY.obstacle_function())(jnp.asarray(x), jnp.asarray(t)))
    truth = WOB.clearance(x[:, :2], t, ph)
    assert np.all(o_wob <= truth + 1e-5)
    walls = np.minimum.reduce([x[:, 0], 2 - x[:, 0], x[:, 1], 4 - x[:, 1]]) - LAY.robot_radius
    near = LAY.clearance(x[:, :2], t) < walls - 0.06  # a disk, not a wall, is the nearest by more than the bound
    np.testing.assert_allclose(o_wob[near], o_known[near] - 0.05, atol=1e-5)
    with pytest.raises(ValueError, match="disks must be one of"):
        gym.make(ENV_ID, disks="random")


@pytest.mark.slow  # a solve and a level on an 11 x 21 x 9 grid: 16 s
def test_hjgym_solve_prints_the_reach_avoid_level(tmp_path, capsys):
    from hjgym.cli import main

    args = ["solve", "dubins_moving", "--grid", "11,21,9", "--cache-dir", str(tmp_path), "--quiet", "--step", "0.1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "the target reachable unharmed, at t = 0" in out and "reach-avoid level c = -" in out, out
    assert len(list(tmp_path.glob("safe-level-*.json"))) == 1
