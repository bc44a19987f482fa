"""The paper's per-episode metrics (its sections IV-E and V-E) and the episode record.

* `hjgym.metrics.metrics` -- the metrics on plain arrays (pure numpy): minimum signed distance,
  total cost, control and jerk energy, per-step computation times, success, violations,
  intervention fraction.
* `hjgym.metrics.episode` -- `Trace` (one episode's arrays) and `run_episode` (one controller on
  one environment, scored by those metrics).

The harness that runs many episodes into rows is `hjgym.harness`; the boards that publish them
are `hjgym.boards`. Importing this package loads numpy only.
"""

from __future__ import annotations

from hjgym.metrics.episode import Trace, run_episode
from hjgym.metrics.metrics import (
    EpisodeMetrics,
    TimingStats,
    control_energy,
    episode_metrics,
    jerk_energy,
    min_distance,
    timing_stats,
)

__all__ = [
    "EpisodeMetrics",
    "TimingStats",
    "Trace",
    "control_energy",
    "episode_metrics",
    "jerk_energy",
    "min_distance",
    "run_episode",
    "timing_stats",
]
