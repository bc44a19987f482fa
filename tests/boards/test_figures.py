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


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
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


def test_each_environment_draws_its_own_arena_in_the_figures(monkeypatch, tmp_path):
    """The figures draw an arena through the environment's core (`Core.draw_plan`, one place per
    environment), found from the registry: every hjgym id (and its short name) maps to the core
    its single and vector classes run, and what the figure's legend names is what that core drew
    (the walled blimp arena has walls, the open one none)."""
    import importlib

    import matplotlib.pyplot as plt

    from hjgym.envs import ENV_ALIASES, ENVIRONMENTS, env_core_class
    from hjgym.envs.base import Core

    for env_id, (module, single, vector) in ENVIRONMENTS.items():
        mod = importlib.import_module(module)
        core = env_core_class(env_id)
        assert core is getattr(mod, single).core_class is getattr(mod, vector).core_class, env_id
        assert core.draw_plan.__func__ is not Core.draw_plan.__func__, f"{env_id} draws no arena of its own"
    for alias, env_id in ENV_ALIASES.items():
        assert env_core_class(alias) is env_core_class(env_id)
    assert env_core_class("NoSuchEnv-v0") is None and env_core_class("CartPole-v1") is None

    def labels(env_id):
        fig, ax = plt.subplots()
        try:
            return [h.get_label() for h in (env_core_class(env_id) or Core).draw_plan(ax)[1]]
        finally:
            plt.close(fig)

    assert any("walls" in t for t in labels("blimp_walls")) and not any("walls" in t for t in labels("blimp"))
    assert any("moving disk" in t for t in labels("dubins_moving"))
    assert labels("CartPole-v1") == []
    drawn = []
    monkeypatch.setattr(env_core_class("blimp_walls"), "draw_plan",
                        classmethod(lambda cls, ax: drawn.append(cls) or ((0, 1), [])))
    k = 5
    trace = Trace(time=np.arange(k + 1) * 0.1, state=np.ones((k + 1, 4)), action=np.zeros((k, 2)),
                  nominal_action=np.zeros((k, 2)), intervened=np.zeros(k, bool), value=np.zeros(k + 1),
                  signed_distance=np.ones(k + 1))
    figures.plot_trajectories({"a": trace, "b": trace}, "hjgym/BlimpWalls-v0", tmp_path / "t.png")
    assert len(drawn) == 2  # one arena per panel, drawn by the environment's core
