"""The evaluation harness: nominal controllers through filters on environments, into rows.

* `evaluate` / `sweep` (`hjgym.harness.sweep`) -- run `EvalConfig` s on local processes or Ray
  (`hjgym.harness.executors`), resuming from a `ResultStore`.
* `hjgym.harness.rows` -- `EvalConfig`, `Row` and the `ResultStore` (JSON lines, or parquet with
  pyarrow installed: ``hjgym[parquet]``, `hjgym.harness.parquet`).
* `hjgym.harness.specs` -- `FilterSpec` and `NominalSpec`: filters and controllers by name or by
  import path (``package.module:attr``).
* `hjgym.harness.stress` -- many episodes at once on a vector environment under nominals that try
  to fail a filter.

Importing this package loads neither gymnasium, JAX, torch nor matplotlib; running an episode does.
"""

from __future__ import annotations

from hjgym.harness.parquet import ResultFileError
from hjgym.harness.rows import EvalConfig, ResultStore, Row, fingerprint, store_format
from hjgym.harness.specs import FilterSpec, NominalSpec, SpecError, load_object
from hjgym.harness.sweep import Blocked, SweepResult, evaluate, prepare, sweep

__all__ = [
    "Blocked",
    "EvalConfig",
    "FilterSpec",
    "NominalSpec",
    "ResultFileError",
    "ResultStore",
    "Row",
    "SpecError",
    "SweepResult",
    "evaluate",
    "fingerprint",
    "load_object",
    "prepare",
    "store_format",
    "sweep",
]
