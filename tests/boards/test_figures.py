"""The figures' data paths: slices are oriented as contour plots take them, and every figure draws
(with a legend, a negative bar, a V = 0 contour) without error."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from hjgym.boards import figures  # noqa: E402
from hjgym.boards.tables import Summary  # noqa: E402
from hjgym.metrics.episode import Trace  # noqa: E402
from hjgym.reach import Grid  # noqa: E402


def test_grid_slice_is_oriented_for_contour_plots():
    grid = Grid((0.0, 0.0, -1.0), (1.0, 2.0, 1.0), (5, 7, 3))
    x, y, z = np.meshgrid(*grid.coordinate_vectors(), indexing="ij")
    values = x + 10 * y + 100 * z
    xs, ys, v = figures.grid_slice(values, grid, {2: 1.0})
    assert v.shape == (len(ys), len(xs)) == (7, 5)
    np.testing.assert_allclose(v, xs[None, :] + 10 * ys[:, None] + 100.0)
    zs, xs2, v2 = figures.grid_slice(values, grid, {1: 0.0}, dims=(2, 0))  # z across, x up
    np.testing.assert_allclose(v2, 100 * zs[None, :] + xs2[:, None])


def _summary(label, min_distance, successes=1):
    return Summary(label, 2, successes, min_distance, min_distance, 30.0, 1.0, 10.0, 0.1, 0.2, 0.3, 0.4, 0.2,
                   0.0 if min_distance > 0 else 5.0, 100)


def test_every_figure_draws(tmp_path, dubins_vf):
    from hjgym.problems import get_problem

    problem = get_problem("dubins")
    k = 20
    t = np.linspace(0, 1, k + 1)
    state = np.column_stack([np.full(k + 1, 1.0), np.linspace(0.6, 2.0, k + 1), np.zeros(k + 1)])
    trace = Trace(time=t, state=state, action=np.zeros((k, 1)), nominal_action=np.zeros((k, 1)),
                  intervened=np.arange(k) % 3 == 0, value=np.zeros(k + 1), signed_distance=np.ones(k + 1))
    traces = {"MPC": trace, "SB gamma=2": trace}
    made = [
        figures.plot_trajectories(traces, "hjgym/DubinsClutter-v0", tmp_path / "t.png", value_function=dubins_vf,
                                  fixed={2: 0.0}, dynamics=problem.dynamics),
        figures.plot_controls(traces, tmp_path / "c.png", control_names=["u [rad/s]"]),
        figures.plot_metrics([_summary("MPC", -0.002, 0), _summary("SB", 0.05)], tmp_path / "m.png"),
        figures.plot_value_slice(dubins_vf, problem.target, problem.dynamics, tmp_path / "s.png", {2: 0.0}),
    ]
    assert all(p.stat().st_size > 10_000 for p in made)
