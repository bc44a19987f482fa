"""DeepReach against the grid solver: a Dubins car avoiding a disk (DeepReach's Dubins3D avoid
case), the BRT {V(., 0) <= 0} of a trained network against a 51^3 WENO5 grid solution.

Measured on the project's 2-core CPU: 3 x 64, batch 4096, 3000 steps reaches an IoU of 0.96 or
more (a smaller run, 3 x 48, batch 2048, 1500 steps, 0.937 with mean |V - V_grid| 0.006; it was a
second test, folded into this one's run to save its 30 s). bench/neural.py --grid runs a larger version on a 101^3 grid.
"""

from __future__ import annotations

import pytest

from hjgym.problems.neural import dubins_disk
from hjgym.reach import Grid, solve
from hjgym.reach.neural import TrainConfig, train
from hjgym.reach.neural.compare import compare_with_grid


@pytest.fixture(scope="module")
def reference():
    problem = dubins_disk()
    grid = Grid(problem.lo, problem.hi, (51, 51, 51), periodic_dims=(2,))
    return problem, solve(problem.dynamics, grid, problem.target, problem.horizon, problem.mode, times=2,
                          progress=False)


def _trained(problem, width, batch, steps, lr):
    config = TrainConfig(width=width, depth=3, batch_size=batch, steps=steps, pretrain_steps=steps // 20,
                         curriculum_steps=steps * 6 // 10, learning_rate=lr, log_every=250,
                         checkpoint_every=10 ** 9)
    return train(problem, config, progress=False).value_function


@pytest.mark.slow
def test_neural_brt_matches_the_grid(reference):
    """One training run (3 x 64, batch 4096, 3000 steps) checked on everything: the BRT's IoU and
    size, V's error everywhere and near the boundary, and the exact boundary form at t = T."""
    problem, gvf = reference
    vf = _trained(problem, 64, 4096, 3000, 3e-4)
    m = compare_with_grid(vf, gvf)
    print(f"\nDubins avoid, 3 x 64, 3000 steps: IoU {m['iou']:.3f}, mean |dV| {m['mae']:.4f}, "
          f"near the boundary {m['band_mae']:.4f}, max {m['max_abs']:.3f}")
    assert m["iou"] >= 0.95
    assert m["mae"] < 0.012 and m["band_mae"] < 0.01
    assert abs(m["brt_fraction_neural"] - m["brt_fraction_grid"]) < 0.02
    # at t = T both are l(x) (the exact boundary form)
    end = compare_with_grid(vf, gvf, time_index=1)
    assert end["iou"] > 0.999 and end["max_abs"] < 1e-4
