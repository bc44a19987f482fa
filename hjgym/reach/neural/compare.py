"""A learned value function against a grid one: BRT intersection over union and value errors."""

from __future__ import annotations

import numpy as np

from hjgym.reach.grid.value_function import GridValueFunction
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["compare_with_grid"]


def compare_with_grid(nvf: NeuralValueFunction, gvf: GridValueFunction, time_index: int = 0, band: float | None = None,
                      batch_size: int = 65536) -> dict:
    """Compare at the grid's nodes at snapshot ``time_index`` (t = gvf.times[time_index]).

    Returns the BRT IoU (both BRTs are {V <= 0}; for safety the unsafe set, for liveness the
    reach set), the mean, RMS and largest |V_neural - V_grid|, the same mean within ``band`` of
    the grid's zero level set (default: 5% of the grid value's range), and the BRT fractions.
    """
    grid = gvf.grid
    t = float(np.asarray(gvf.times)[time_index])
    nodes = grid.states().reshape(-1, grid.ndim).astype(np.float32)
    v_grid = np.asarray(gvf.values[time_index]).reshape(-1)
    v_nn = np.concatenate([np.asarray(nvf.value(nodes[i:i + batch_size], t))
                           for i in range(0, nodes.shape[0], batch_size)])
    a, b = v_nn <= 0, v_grid <= 0
    union = np.sum(a | b)
    err = np.abs(v_nn - v_grid)
    if band is None:
        band = 0.05 * float(np.ptp(v_grid))
    near = np.abs(v_grid) < band
    return {
        "t": t,
        "iou": float(np.sum(a & b) / union) if union else 1.0,
        "mae": float(np.mean(err)),
        "rmse": float(np.sqrt(np.mean(err ** 2))),
        "max_abs": float(np.max(err)),
        "band": float(band),
        "band_mae": float(np.mean(err[near])) if np.any(near) else float("nan"),
        "brt_fraction_neural": float(np.mean(a)),
        "brt_fraction_grid": float(np.mean(b)),
        "nodes": int(nodes.shape[0]),
    }
