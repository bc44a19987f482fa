"""Per-episode metrics and the evaluation harness (paper, sections IV-E and V-E).

* `hjgym.metrics.metrics` -- the metrics on plain arrays (pure numpy): minimum signed distance,
  total cost, control and jerk energy, per-step computation times, success, violations,
  intervention fraction.
* `evaluate` / `sweep` -- run nominal controllers through filters on environments into typed
  `Row` s, on local processes or Ray, resuming from a `ResultStore` (JSON lines, or parquet with
  pyarrow installed: ``hjgym[parquet]``).
* `hjgym.metrics.leaderboard` and `hjgym.metrics.demo` -- the boards under ``leaderboards/`` and
  ``hjgym demo`` (they load matplotlib only when drawing).

Importing this package loads neither gymnasium, JAX, torch nor matplotlib; running an episode does.
"""

from __future__ import annotations

from hjgym.metrics.episode import Trace, run_episode
from hjgym.metrics.harness import Blocked, SweepResult, evaluate, prepare, sweep
from hjgym.metrics.metrics import (
    EpisodeMetrics,
    TimingStats,
    control_energy,
    episode_metrics,
    jerk_energy,
    min_distance,
    timing_stats,
)
from hjgym.metrics.parquet import ResultFileError
from hjgym.metrics.rows import EvalConfig, ResultStore, Row, fingerprint, store_format
from hjgym.metrics.specs import FilterSpec, NominalSpec, SpecError, load_object

__all__ = [
    "Blocked",
    "EpisodeMetrics",
    "EvalConfig",
    "FilterSpec",
    "NominalSpec",
    "ResultFileError",
    "ResultStore",
    "Row",
    "SpecError",
    "SweepResult",
    "TimingStats",
    "Trace",
    "control_energy",
    "episode_metrics",
    "evaluate",
    "fingerprint",
    "jerk_energy",
    "load_object",
    "min_distance",
    "prepare",
    "run_episode",
    "store_format",
    "sweep",
    "timing_stats",
]
