"""hjgym.filters.level: the safe level of a sampled-data filter, against closed forms.

* A Dubins car at a straight wall (l = y). Its exact safety value function is known: a car heading
  at the wall with heading phi (measured from +y, |phi| > pi/2) and turning away at the largest
  rate reaches y - R (1 - sin|phi|), R = speed / turn rate. With that V the level is about one
  level step; with the optimistic V = l, which ignores the turn, a car heading straight at the
  wall from y < R hits it, so the level must come out at about R.
* Simple motion x' = u + d, ||u|| <= 1, ||d|| <= r around a disk: V = l (the distance) exactly,
  and pi* raises V by (1 - r) delta per step against the worst wind. The one-step certificate
  passes when that beats the between-node term, and cannot pass when r = 1 (V held constant).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from _systems import SimpleMotion

from hjgym.dynamics import Dubins3D
from hjgym.filters import LeastRestrictive, SmoothBlending
from hjgym.filters import level as level_module
from hjgym.filters.level import LevelFileError, LevelSettings, cached_safe_level, load_level, safe_level
from hjgym.reach import Grid
from hjgym.reach.grid.value_function import GridValueFunction
from hjgym.sets import Ball, Complement, Rectangle, Sphere

RADIUS = 0.3 / 0.75  # Dubins3D(): speed 0.3 m/s, turn rate 0.75 rad/s


@pytest.fixture(scope="module")
def wall():
    """The wall y = 0 (safe: y > 0), y in [-0.3, 1.2]; x (which l and V ignore) and phi periodic, so
    that no rollout leaves the domain sideways (the sampled-data pi* does not pick a control whose
    step leaves V's domain)."""
    grid = Grid((0.0, -0.3, -math.pi), (1.0, 1.2, math.pi), (3, 76, 72), periodic_dims=(0, 2))
    x, y, phi = np.meshgrid(*grid.coordinate_vectors(), indexing="ij")
    exact = y - np.where(np.abs(phi) > math.pi / 2, RADIUS * (1 - np.sin(np.abs(phi))), 0.0)
    target = Complement(Rectangle((-10.0, 0.0), (10.0, 10.0), dims=(0, 1)))  # l = y near the wall
    return grid, target, GridValueFunction(grid, exact, [0.0]), GridValueFunction(grid, y, [0.0])


@pytest.mark.slow
def test_exact_wall_value_function_needs_almost_no_level(wall):
    grid, target, exact, _ = wall
    found = safe_level(Dubins3D(), exact, target, 0.05, LevelSettings(max_level=0.6, resolution=0.01))
    assert found.level is not None and found.level <= 0.05, found.summary()
    assert found.returned_share == 1.0
    assert found.min_l > 0 and found.nodes_checked > 100
    assert found.failing_at_zero > 0  # at c = 0 the band reaches below V = 0: those rollouts start unsafe


@pytest.mark.slow
def test_optimistic_value_function_gets_the_turning_radius_as_level(wall):
    """V = l says a car 0.2 m from the wall heading straight at it is safe; it is not (it needs
    R = 0.4 m to turn). The level must cover that: about R, from the rollouts' geometry alone.

    A car heading at the wall turns away for up to pi / 0.75 = 4.2 s before V = y rises again: with
    the default horizon (10 s) every band rollout comes back to V >= c, with one of 2.5 s some do
    not."""
    grid, target, _, optimistic = wall
    found = safe_level(Dubins3D(), optimistic, target, 0.05, LevelSettings(max_level=0.6, resolution=0.01))
    assert found.level is not None, found.summary()
    assert RADIUS - 0.03 <= found.level <= RADIUS + 0.05, found.summary()
    assert found.certified_one_step is None  # V = l does not rise under pi* for a car heading along the wall
    assert found.returned_share == 1.0 and found.horizon == pytest.approx(10.0), found.summary()
    short = safe_level(Dubins3D(), optimistic, target, 0.05, LevelSettings(horizon=2.5, max_level=0.6, resolution=0.01))
    assert short.level is not None and short.returned_share < 1.0, short.summary()


@pytest.mark.parametrize("wind,certified", [(0.5, True), (1.0, False)],
                         ids=["wind-half-of-control", "wind-equal"])
@pytest.mark.slow  # the fast loop keeps this module's cheaper checks
def test_one_step_certificate_needs_v_to_rise(wind, certified):
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (101, 101))
    x, y = np.meshgrid(*grid.coordinate_vectors(), indexing="ij")
    vf = GridValueFunction(grid, np.hypot(x, y) - 0.5, [0.0])
    dyn = SimpleMotion(control_set=Ball.centered(2, 1.0), disturbance_set=Ball.centered(2, wind))
    found = safe_level(dyn, vf, Sphere((0.0, 0.0), 0.5, dims=(0, 1)), 0.2, LevelSettings(horizon=1.0, max_level=0.6,
                                                                          resolution=0.01))
    # L_i = 1 (a distance), h = 0.04, no drift: the between-node term is about 2 * 0.02
    assert found.one_step_cover == pytest.approx(0.04, rel=0.1)
    assert (found.certified_one_step is not None) == certified, found.summary()
    if certified:
        assert found.certified_one_step <= 0.1
        # the rollouts agree: pi* gains (1 - r) delta = 0.1 per step against the worst wind, so
        # every band node from V = -0.1 up is safe after one step; the band reaches band_below
        # (the wind's worst against a tangential nominal: 0.2) under the level
        assert found.level is not None and found.level <= found.band_below - 0.1 + 0.03


@pytest.mark.slow
def test_level_is_cached_and_damage_is_recomputed(wall, tmp_path, monkeypatch):
    grid, target, exact, _ = wall
    settings = LevelSettings(horizon=0.5, max_level=0.3, resolution=0.02)
    first = cached_safe_level(Dubins3D(), exact, target, 0.05, tmp_path, settings=settings)
    files = list(tmp_path.glob("safe-level-*.json"))
    assert len(files) == 1 and load_level(files[0], first.fingerprint) == first

    def fail(*args, **kwargs):
        raise AssertionError("recomputed although a valid file was there")

    with monkeypatch.context() as m:
        m.setattr(level_module, "safe_level", fail)
        assert cached_safe_level(Dubins3D(), exact, target, 0.05, tmp_path, settings=settings) == first
    # another step is another file; a damaged file is reported and recomputed
    other = cached_safe_level(Dubins3D(), exact, target, 0.1, tmp_path, settings=settings)
    assert other.fingerprint != first.fingerprint and len(list(tmp_path.glob("safe-level-*.json"))) == 2
    files[0].write_text(files[0].read_text().replace('"step": 0.05', '"step": 0.5'))
    with pytest.raises(LevelFileError, match="corrupted"):
        load_level(files[0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = cached_safe_level(Dubins3D(), exact, target, 0.05, tmp_path, settings=settings)
    assert again == first and any("recomputing" in str(w.message) for w in caught)


def test_level_is_refused_for_what_it_does_not_cover(wall):
    grid, target, exact, _ = wall
    two_times = GridValueFunction(grid, np.stack([np.asarray(exact.values[0])] * 2), [0.0, 1.0])
    with pytest.raises(ValueError, match="time-invariant GridValueFunction"):
        safe_level(Dubins3D(), two_times, target, 0.05)
    with pytest.raises(ValueError, match="control step must be a positive"):
        safe_level(Dubins3D(), exact, target, float("nan"))
    with pytest.raises(ValueError, match="horizon must be a positive"):
        LevelSettings(horizon=0.0)
    with pytest.raises(ValueError, match="screen must be a positive"):
        LevelSettings(screen=float("nan"))


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_filters_switch_and_settle_at_level_plus_epsilon(wall):
    """LR hands over to pi* at V <= level + epsilon (not at epsilon); SB's bound is
    -gamma (V - level - epsilon)."""
    grid, target, exact, _ = wall
    dyn = Dubins3D()
    xs = np.array([[0.5, 0.30, 0.0], [0.5, 0.17, 0.0], [0.5, 0.10, 0.0]], np.float32)  # heading away: V = y
    u_nom = np.full((3, 1), 0.5, np.float32)
    _, info = LeastRestrictive(dyn, exact, "safety", epsilon=0.05, level=0.15)(xs, u_nom)
    np.testing.assert_array_equal(np.asarray(info.branch), [0, 2, 2])  # V = 0.30 > 0.2 >= 0.17, 0.10
    _, base = LeastRestrictive(dyn, exact, "safety", epsilon=0.2)(xs, u_nom)
    np.testing.assert_array_equal(np.asarray(info.branch), np.asarray(base.branch))
    shifted, _ = SmoothBlending(dyn, exact, "safety", gamma=2.0, epsilon=0.05, level=0.15)(xs, u_nom)
    same, _ = SmoothBlending(dyn, exact, "safety", gamma=2.0, epsilon=0.2)(xs, u_nom)
    np.testing.assert_allclose(np.asarray(shifted), np.asarray(same), atol=1e-7)


@pytest.mark.slow
def test_the_screening_pass_changes_the_time_not_the_level():
    """A first pass of ``screen`` seconds, then the rest of the horizon for the bands that pass it:
    the same level, smallest l and returns as rolling every state out for the whole horizon."""
    grid = Grid((-2.0, -2.0), (2.0, 2.0), (41, 41))
    x, y = np.meshgrid(*grid.coordinate_vectors(), indexing="ij")
    # V optimistic by 0.15 near the disk: the fallback needs a level above 0 and some band states fail late
    vf = GridValueFunction(grid, np.hypot(x, y) - 0.35, [0.0])
    dyn = SimpleMotion(control_set=Ball.centered(2, 1.0), disturbance_set=Ball.centered(2, 0.9))
    target = Sphere((0.0, 0.0), 0.5, dims=(0, 1))
    results = [safe_level(dyn, vf, target, 0.2, LevelSettings(horizon=2.0, screen=screen, max_level=0.6,
                                                              resolution=0.01))
               for screen in (0.2, 2.0)]
    a, b = results
    assert a.level is not None and a.level > 0, a.summary()
    assert (a.level, a.min_l, a.returned_share, a.nodes_checked, a.failing_at_zero) == \
        (b.level, b.min_l, b.returned_share, b.nodes_checked, b.failing_at_zero)
