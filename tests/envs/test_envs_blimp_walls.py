"""``hjgym/BlimpWalls-v0``: the blimp whose arena's walls, floor and ceiling are obstacles.

Conformance (Gymnasium's and SB3's checkers, bare and filtered), l(x) against v0's, what leaving
the arena costs in BlimpWalls-v0 and in Blimp-v0, and the invariant that a least-restrictive filter keeps a
wall-seeking policy inside the arena. The value function is the ``"blimp_walls"`` problem on the
small grid of conftest's ``blimp_vf`` (21 x 21 x 11 x 9), solved into the session's cache folder.
"""

from __future__ import annotations

import math

import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest
from _env_checks import checked
from gymnasium.utils.env_checker import check_env

from hjgym.problems import BLIMP_LAYOUT, get_problem
from hjgym.wrappers import SafetyFilterWrapper

V0, WALLS = "hjgym/Blimp-v0", "hjgym/BlimpWalls-v0"
SMALL_GRID = (21, 21, 11, 9)  # conftest's SMALL_BLIMP_GRID


def wall_distance(p) -> np.ndarray:
    """Signed Euclidean distance from positions (..., 3) to the arena's boundary, > 0 inside."""
    p, size = np.asarray(p, np.float64), np.asarray(BLIMP_LAYOUT.size)
    gaps = np.minimum(p, size - p)  # per axis, to the nearer of its two faces; < 0 outside
    return np.where(np.all(gaps >= 0, axis=-1), gaps.min(axis=-1), -np.linalg.norm(np.minimum(gaps, 0.0), axis=-1))


def towards_nearest_wall(x) -> np.ndarray:
    """The wall-seeking policy: full climb or descent at the floor or ceiling if that is nearest,
    else turn (proportionally, saturated) to head straight at the nearest wall."""
    px, py, pz, theta = (float(v) for v in x)
    sx, sy, sz = BLIMP_LAYOUT.size
    gaps = {"x0": px, "x1": sx - px, "y0": py, "y1": sy - py, "z0": pz, "z1": sz - pz}
    nearest = min(gaps, key=gaps.get)
    if nearest[0] == "z":
        return np.array([1.0 if nearest == "z1" else -1.0, 0.0], np.float32)
    heading = {"x0": math.pi, "x1": 0.0, "y0": -math.pi / 2, "y1": math.pi / 2}[nearest]
    error = math.remainder(heading - theta, 2 * math.pi)
    return np.array([0.0, np.clip(4.0 * error, -math.pi, math.pi)], np.float32)


@pytest.mark.slow  # 12 s on 2 cores: past the fast loop's budget of 3 s a test
def test_registered_with_a_native_vector_env_and_its_own_problem(blimp_walls_vf):
    assert gym.spec(WALLS).vector_entry_point is not None
    vec = gym.make_vec(WALLS, num_envs=2, vectorization_mode="vector_entry_point")
    assert type(vec.unwrapped).__name__ == "BlimpWallsVectorEnv" and vec.unwrapped.core.problem_name == "blimp_walls"
    obs, _ = vec.reset(seed=0)
    assert vec.observation_space.contains(obs)
    vec.close()
    env = gym.make(WALLS).unwrapped
    assert env.core.problem_name == "blimp_walls" and gym.make(V0).unwrapped.core.problem_name == "blimp"
    walls, spheres = get_problem("blimp_walls"), get_problem("blimp")
    assert walls.grid.shape == spheres.grid.shape == (81, 81, 41, 21)
    assert walls.convergence == spheres.convergence and walls.horizon == spheres.horizon
    # the grid covers the arena with room to spare, so l's zero level at the walls lies inside it
    assert np.all(np.asarray(walls.grid.lo[:3]) < 0) and np.all(np.asarray(walls.grid.hi[:3]) > BLIMP_LAYOUT.size)
    assert walls.fingerprint() != spheres.fingerprint()
    assert blimp_walls_vf.grid.shape == SMALL_GRID


def test_checkers_on_the_bare_environment():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(WALLS)
    checked(check_env, env.unwrapped)
    checked(sb3_check_env, gym.make(WALLS).unwrapped)
    assert env.unwrapped.core.cached_value_function is None, "a checker must not trigger a value-function solve"


@pytest.mark.slow
def test_checkers_under_the_filter_wrapper(blimp_walls_vf):
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    checked(check_env, SafetyFilterWrapper(gym.make(WALLS, value_function=blimp_walls_vf), "least_restrictive",
                                           epsilon=0.12, step="env", level=0, report_time=False))
    checked(sb3_check_env, SafetyFilterWrapper(gym.make(WALLS, value_function=blimp_walls_vf), "smooth_blending",
                                               gamma=2.0, level=0))


@pytest.mark.slow
def test_default_filter_refuses_a_grid_without_a_safe_level(blimp_walls_vf):
    """On this coarse grid (0.55 m cells) no level up to half the largest V keeps the fallback safe
    from the band's states: the wrapper's default says so, and how to choose, instead of filtering
    with a level that is not one."""
    with pytest.raises(ValueError, match=r"no safe level .* Pass level=<number>"):
        SafetyFilterWrapper(gym.make(WALLS, value_function=blimp_walls_vf), "least_restrictive")


def test_l_is_v0s_inside_and_negative_outside_the_arena():
    l0, l1 = gym.make(V0).unwrapped.target_function, gym.make(WALLS).unwrapped.target_function
    rng = np.random.default_rng(0)
    size = np.asarray(BLIMP_LAYOUT.size)
    p = np.concatenate([rng.uniform(-2.0, size + 2.0, (3000, 3)), rng.uniform(0.0, size, (3000, 3))])
    x = jnp.asarray(np.column_stack([p, rng.uniform(-math.pi, math.pi, len(p))]), jnp.float32)
    a, b, wall = np.asarray(l0(x)), np.asarray(l1(x)), wall_distance(p)
    outside = wall < 0
    assert outside.sum() > 1000 and np.all(b[outside] < 0)
    assert np.allclose(b, np.minimum(a, wall), atol=1e-5), "l1 = min(spheres, distance to the walls)"
    far = wall > a + 1e-3  # inside, where a sphere is nearer than any wall
    assert far.sum() > 1000 and np.array_equal(b[far], a[far])
    assert np.asarray(l1(jnp.asarray([0.0, 5.0, 2.5, 0.0]))) == pytest.approx(0.0, abs=1e-6)  # on a wall


@pytest.mark.parametrize("start,action", [((9.0, 5.0, 2.5, 0.0), (0.0, 0.0)),         # out through x = 10
                                          ((5.0, 1.0, 2.0, -math.pi / 2), (0.0, 0.0)),  # through y = 0
                                          ((8.0, 2.0, 0.4, 0.0), (-1.0, 0.0))])        # through the floor
def test_flying_out_is_a_collision_in_blimp_walls_and_free_in_blimp_v0(start, action):
    def fly(env_id, **kwargs):
        env = gym.make(env_id, **kwargs)
        _, info = env.reset(seed=0, options={"state": start})
        assert info["signed_distance"] > 0 and not info["collision"]
        for _ in range(200):
            _, reward, terminated, truncated, info = env.step(np.asarray(action, np.float32))
            if terminated or truncated:
                return terminated, reward, info
        raise AssertionError(f"{env_id} from {start}: still flying after 200 steps")

    terminated, reward, info = fly(V0, violation_penalty=100.0)
    assert terminated and info["out_of_arena"] and not info["collision"] and info["cost"] == 0.0 and reward > -1
    terminated, reward, info = fly(WALLS, violation_penalty=100.0)
    assert terminated and info["collision"] and info["cost"] == 1.0 and info["signed_distance"] <= 0
    assert not info["is_success"] and reward < -100.0, "the violation penalty applies"
    # leaving the arena ends the episode even without termination on collision
    terminated, _, info = fly(WALLS, terminate_on_collision=False)
    assert terminated and info["out_of_arena"] and info["cost"] == 1.0


def test_the_vector_env_reports_the_wall_collision():
    vec = gym.make_vec(WALLS, num_envs=2, vectorization_mode="vector_entry_point")
    vec.reset(seed=0, options={"state": np.array([[9.95, 5.0, 2.5, 0.0], [5.0, 5.0, 4.98, math.pi]])})
    _, _, terminated, _, info = vec.step(np.array([[0.0, 0.0], [1.0, 0.0]], np.float32))
    assert terminated.tolist() == [True, True] and info["collision"].tolist() == [True, True]
    assert info["cost"].tolist() == [1.0, 1.0]
    vec.close()


def test_the_value_function_has_a_band_along_the_walls(blimp_walls_vf):
    """Heading into a wall 0.3 m from it is unsafe, heading away safe; 1.5 m from it, safe."""
    x = jnp.asarray([[9.7, 5.0, 2.5, 0.0], [9.7, 5.0, 2.5, math.pi], [8.5, 5.0, 2.5, 0.0],
                     [5.0, 0.3, 2.5, -math.pi / 2], [5.0, 0.3, 2.5, math.pi / 2]], jnp.float32)
    v = np.asarray(blimp_walls_vf.value(x))
    assert v[0] < 0 < v[1] and v[2] > 0 and v[3] < 0 < v[4], v


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
@pytest.mark.parametrize("disturbance", ["random", "adversarial"])
def test_least_restrictive_keeps_a_wall_seeking_policy_inside(blimp_walls_vf, disturbance):
    """Under LR (epsilon = 0.12, sampled-data ``step="env"``) the policy that flies straight at the
    nearest wall stays inside for whole episodes, from the usual starts and from two near the
    walls (V > 0 there); without the filter it leaves."""
    starts = [None] * 4 + [(9.0, 5.0, 2.5, 0.0), (5.0, 5.0, 4.5, 0.0)]
    env = SafetyFilterWrapper(gym.make(WALLS, value_function=blimp_walls_vf, disturbance=disturbance),
                              "least_restrictive", epsilon=0.12, step="env", level=0)  # the margin tuned here
    bare = gym.make(WALLS, disturbance="random")
    for i, start in enumerate(starts):
        options = None if start is None else {"state": start}
        env.reset(seed=i, options=options)
        assert float(blimp_walls_vf.value(jnp.asarray(env.unwrapped.state))) > 0
        interventions, clearance = 0, np.inf
        while True:
            _, _, terminated, truncated, info = env.step(towards_nearest_wall(env.unwrapped.state))
            interventions += info["safety_filter"]["intervened"]
            clearance = min(clearance, info["signed_distance"])
            assert info["cost"] == 0.0 and not info["out_of_arena"], (start, env.unwrapped.state)
            if terminated or truncated:
                break
        assert truncated and not terminated and interventions > 0 and clearance > 0
        bare.reset(seed=i, options=options)
        while True:
            _, _, terminated, truncated, info = bare.step(towards_nearest_wall(bare.unwrapped.state))
            if terminated or truncated:
                break
        assert terminated and info["out_of_arena"] and info["cost"] == 1.0


def test_rgb_array_draws_the_brt_and_names_blimp_walls(blimp_walls_vf):
    env = gym.make(WALLS, render_mode="rgb_array", value_function=blimp_walls_vf)
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and min(frame.shape[:2]) >= 300
    titles = [ax.get_title() for ax in env.unwrapped.core._scene.scene.fig.axes]
    assert "BlimpWalls-v0" in titles and "Blimp-v0" not in titles
    blank = gym.make(WALLS, render_mode="rgb_array")  # no value function at hand: no BRT drawn
    blank.reset(seed=0)
    blank.step(np.zeros(2, np.float32))
    assert np.mean(np.any(blank.render() != frame, axis=2)) > 0.01


def test_bad_arguments_raise_naming_the_value():
    with pytest.raises(ValueError, match="'gusty'"):
        gym.make(WALLS, disturbance="gusty")
    with pytest.raises(ValueError, match="-1"):
        gym.make(WALLS, heading_noise=-1.0)
