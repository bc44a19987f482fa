"""The per-episode metrics on hand-computed trajectories (hjgym.metrics.metrics)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from hjgym.metrics.metrics import (
    EpisodeMetrics,
    TimingStats,
    control_energy,
    episode_metrics,
    jerk_energy,
    min_distance,
    timing_stats,
)

DT = 0.1


def test_control_energy_is_sum_of_squared_norms_times_delta():
    u = np.array([[1.0, 0.0], [0.0, 2.0], [3.0, 4.0]])
    # ||u||^2 = 1, 4, 25 -> 30 * 0.1
    assert control_energy(u, DT) == pytest.approx(3.0)
    assert control_energy(np.array([1.0, -1.0, 2.0]), 0.5) == pytest.approx((1 + 1 + 4) * 0.5)  # (K,) for one control


def test_jerk_energy_uses_differences_over_delta():
    u = np.array([0.0, 0.5, 0.5, -0.5])
    # (u_k - u_{k-1}) / dt = 5, 0, -10 -> (25 + 0 + 100) * 0.1 = 12.5
    assert jerk_energy(u, DT) == pytest.approx(12.5)
    two = np.array([[0.0, 0.0], [0.1, -0.2]])
    assert jerk_energy(two, 0.05) == pytest.approx(((0.1 / 0.05) ** 2 + (0.2 / 0.05) ** 2) * 0.05)
    assert jerk_energy(np.array([[1.0]]), DT) == 0.0  # one action: no jerk
    assert jerk_energy(np.full((5, 1), 0.3), DT) == 0.0  # constant control: no jerk


def test_min_distance_and_timing():
    assert min_distance([0.5, 0.2, -0.1, 0.3]) == pytest.approx(-0.1)
    t = timing_stats(np.arange(1, 101) * 1e-3)  # 1..100 ms
    assert t.mean == pytest.approx(50.5e-3)
    assert t.p95 == pytest.approx(95.05e-3)  # numpy's linear interpolation
    assert t.max == pytest.approx(0.1)
    assert timing_stats([]) == TimingStats(0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="at least one"):
        min_distance([])


def _episode(**overrides):
    # three steps of a safety episode: x_0..x_3 with l = 0.4, 0.1, -0.05, 0.2
    kwargs = dict(dt=DT, mode="safety", signed_distance=[0.4, 0.1, -0.05, 0.2], step_cost=[1.0, 0.5, 0.25],
                  actions=[[0.2], [0.4], [0.4]], reached=[False, False, True], constraint_cost=[0.0, 1.0, 0.0],
                  nominal_times=[0.001, 0.003, 0.002], filter_times=[1e-4, 2e-4, 3e-4],
                  intervened=[False, True, True], fallback=[False, True, False])
    kwargs.update(overrides)
    return episode_metrics(**kwargs)


def test_episode_metrics_by_hand():
    m = _episode()
    assert m.steps == 3 and m.duration_s == pytest.approx(0.3)
    assert m.min_distance == pytest.approx(-0.05)
    assert m.total_cost == pytest.approx(1.75)
    assert m.control_energy == pytest.approx((0.04 + 0.16 + 0.16) * DT)
    assert m.jerk_energy == pytest.approx((0.2 / DT) ** 2 * DT)
    assert m.violations == 1
    assert not m.success  # safety: reached the goal, but after a violation
    assert m.intervention_fraction == pytest.approx(2 / 3)
    assert m.fallback_fraction == pytest.approx(1 / 3)
    assert m.nominal_time.mean == pytest.approx(0.002) and m.nominal_time.max == pytest.approx(0.003)
    assert m.filter_time.max == pytest.approx(3e-4)
    assert _episode(constraint_cost=[0.0, 0.0, 0.0]).success
    # liveness: success is reaching the target, whatever the constraint cost
    assert _episode(mode="liveness").success
    assert not _episode(mode="liveness", reached=[False] * 3).success


def test_missing_optional_series_default_to_zero():
    m = _episode(nominal_times=None, filter_times=None, intervened=None, fallback=None)
    assert m.nominal_time == TimingStats(0.0, 0.0, 0.0)
    assert m.intervention_fraction == 0.0 and m.fallback_fraction == 0.0


def test_round_trip_through_a_flat_dict():
    m = _episode()
    flat = m.to_dict()
    assert {"nominal_time_mean_s", "nominal_time_p95_s", "filter_time_max_s"} <= set(flat)
    assert "nominal_time" not in flat
    assert EpisodeMetrics.from_dict(flat) == m


@pytest.mark.parametrize("bad, match", [
    (dict(mode="reach"), "unknown mode"),
    (dict(dt=0.0), "delta must be > 0"),
    (dict(signed_distance=[0.1, 0.2, 0.3]), "K \\+ 1 = 4"),
    (dict(step_cost=[1.0, 2.0]), "step_cost needs K = 3"),
    (dict(actions=np.zeros((3, 1, 1))), "actions must have shape"),
])
def test_bad_inputs_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        _episode(**bad)


def test_pure_layer_imports_no_gymnasium_jax_or_torch():
    code = ("import sys; import hjgym.metrics.metrics, hjgym.harness.specs, hjgym.harness.rows; "
            "bad = [m for m in ('jax', 'torch', 'matplotlib', 'ray') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
