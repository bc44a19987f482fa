"""Typed harness rows, their fingerprints, and the store (JSON lines or parquet) that lets sweeps resume.

A row is one episode: its configuration (environment id and arguments, nominal spec, filter spec,
seed, episode index, start state, software version) and its `EpisodeMetrics`. Its ``key`` is a
fingerprint of the configuration, so a sweep that finds a valid row with the key it wants skips
that episode, and a row written by another version of hjgym (or edited by hand) is never taken
for a valid one.
"""

from __future__ import annotations

import hashlib
import json
import numbers
import os
import shlex
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hjgym.harness.specs import FilterSpec, NominalSpec, SpecError, _plain
from hjgym.metrics.metrics import EpisodeMetrics

__all__ = ["FORMATS", "TIMING_FIELDS", "EvalConfig", "ResultStore", "Row", "fingerprint", "software_version",
           "store_format"]

#: bump when the meaning of a row changes: old rows then no longer match any key
ROW_SCHEMA = 1
TIMING_FIELDS = tuple(f"{who}_time_{stat}_s" for who in ("nominal", "filter") for stat in ("mean", "p95", "max"))


def software_version() -> str:
    import hjgym

    return hjgym.__version__


def fingerprint(config: dict) -> str:
    """sha256 of the configuration as canonical JSON (sorted keys), hex."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class EvalConfig:
    """One entry of a sweep: ``episodes`` episodes (or one per start state) of a nominal controller
    through a filter on an environment. Episode ``i`` resets with ``seed + i``."""

    env_id: str
    nominal: NominalSpec = field(default_factory=NominalSpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    episodes: int = 10
    seed: int = 0
    start_states: tuple[tuple[float, ...], ...] | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    max_steps: int | None = None
    label: str = ""

    @classmethod
    def make(cls, env_id: str, nominal="default", filter="none", *, filter_params: dict | None = None,
             nominal_kwargs: dict | None = None, episodes: int | None = None, start_states=None, seed: int = 0,
             env_kwargs: dict | None = None, max_steps: int | None = None, label: str = "") -> EvalConfig:
        """Validated construction from names (see `FilterSpec.make`, `NominalSpec.make`)."""
        if not isinstance(env_id, str) or not env_id:
            raise SpecError(f"env_id must be a Gymnasium id such as 'hjgym/DubinsClutter-v0'; got {env_id!r}")
        starts = None
        if start_states is not None:
            starts = tuple(tuple(float(v) for v in s) for s in start_states)
            if not starts:
                raise SpecError("start_states is empty")
            if episodes is not None and episodes != len(starts):
                raise SpecError(f"episodes={episodes} but {len(starts)} start states were given")
            episodes = len(starts)
        episodes = 10 if episodes is None else episodes
        if int(episodes) != episodes or episodes < 1:
            raise SpecError(f"episodes must be a positive integer; got {episodes}")
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
            raise SpecError(f"seed must be an integer >= 0 (episode i resets with seed + i); got {seed!r}")
        if max_steps is not None and (int(max_steps) != max_steps or max_steps < 1):
            raise SpecError(f"max_steps must be a positive integer or None; got {max_steps}")
        return cls(env_id, NominalSpec.make(nominal, nominal_kwargs), FilterSpec.make(filter, filter_params),
                   int(episodes), int(seed), starts, _plain(dict(env_kwargs or {}), "env_kwargs"),
                   None if max_steps is None else int(max_steps), label)

    @property
    def display_label(self) -> str:
        return self.label or (self.filter.label if self.filter.name != "none" else self.nominal.label)

    def row_config(self, episode: int, version: str | None = None) -> dict:
        """The fingerprinted configuration of episode ``episode``."""
        return {
            "schema": ROW_SCHEMA,
            "version": version or software_version(),
            "env_id": self.env_id,
            "env_kwargs": self.env_kwargs,
            "nominal": self.nominal.to_dict(),
            "filter": self.filter.to_dict(),
            "seed": self.seed,
            "episode": int(episode),
            "start_state": None if self.start_states is None else list(self.start_states[episode]),
            "max_steps": self.max_steps,
        }

    def key(self, episode: int, version: str | None = None) -> str:
        return fingerprint(self.row_config(episode, version))

    def keys(self) -> list[str]:
        return [self.key(i) for i in range(self.episodes)]

    def command(self, start_states_file: str | None = None) -> str:
        """The ``hjgym evaluate`` command line that runs exactly this entry (the same row keys),
        shell-quoted. Every setting is spelled out, defaults included, so the line still means the
        same after a default changes. Start states go in a file: pass its name as
        ``start_states_file`` (a `ValueError` if the entry has start states and no file)."""
        def obj(value: dict) -> str:
            return json.dumps(value, sort_keys=True, separators=(", ", ": "), allow_nan=False)

        argv = ["hjgym", "evaluate", self.env_id, "--nominal", self.nominal.name]
        if self.nominal.kwargs:
            argv += ["--nominal-arg", obj(dict(self.nominal.kwargs))]
        argv += ["--filter", self.filter.name]
        if self.filter.params:
            argv += ["--param", obj(dict(self.filter.params))]
        if self.start_states is not None:
            if start_states_file is None:
                raise ValueError(f"entry {self.display_label!r} has {len(self.start_states)} start states; "
                                 f"its command needs them in a file: pass start_states_file")
            argv += ["--start-states", str(start_states_file)]
        else:
            argv += ["--episodes", str(self.episodes)]
        argv += ["--seed", str(self.seed)]
        if self.env_kwargs:
            argv += ["--env-arg", obj(self.env_kwargs)]
        if self.max_steps is not None:
            argv += ["--max-steps", str(self.max_steps)]
        if self.label:
            argv += ["--label", self.label]
        return shlex.join(argv)


_CONFIG_FIELDS = ("schema", "version", "env_id", "env_kwargs", "nominal", "filter", "seed", "episode", "start_state",
                  "max_steps")


@dataclass(frozen=True)
class Row:
    """One evaluated episode: ``key``, its configuration, ``mode``/``dt`` of the environment, how
    it ended (``outcome``) and its metrics. ``label`` is for people and not part of the key."""

    key: str
    config: dict
    mode: str
    dt: float
    outcome: str
    metrics: EpisodeMetrics
    label: str = ""

    @property
    def episode(self) -> int:
        return int(self.config["episode"])

    @property
    def reset_seed(self) -> int:
        return int(self.config["seed"]) + self.episode

    def to_dict(self) -> dict:
        """Flat JSON-ready dict: key, label, the configuration fields, mode, dt, outcome, metrics."""
        return {"key": self.key, "label": self.label, **self.config, "mode": self.mode, "dt": self.dt,
                "outcome": self.outcome, **self.metrics.to_dict()}

    def results(self) -> dict:
        """`to_dict` without the wall-clock timings: what must agree between two runs of a sweep."""
        return {k: v for k, v in self.to_dict().items() if k not in TIMING_FIELDS}

    @classmethod
    def from_dict(cls, data: dict) -> Row:
        """Rebuild a row; a `ValueError` if it is malformed or its key does not match its config."""
        try:
            config = {k: data[k] for k in _CONFIG_FIELDS}
            row = cls(str(data["key"]), config, str(data["mode"]), float(data["dt"]), str(data["outcome"]),
                      EpisodeMetrics.from_dict(data), str(data.get("label", "")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed row: {exc!r}") from exc
        if fingerprint(config) != row.key:
            raise ValueError(f"row {row.key[:12]} does not match its configuration (edited or corrupted)")
        return row


FORMATS = ("jsonl", "parquet")
#: file suffixes and the format they choose (any other suffix: JSON lines, unless ``format`` says)
SUFFIXES = {".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl", ".parquet": "parquet", ".pq": "parquet"}


def store_format(path: str | os.PathLike, format: str | None = None) -> str:  # noqa: A002
    """The format of a results file: ``format`` if given (``"jsonl"`` or ``"parquet"``), else by
    suffix (``.parquet``/``.pq``: parquet; anything else: JSON lines). A ``format`` that
    contradicts a known suffix is an error."""
    by_suffix = SUFFIXES.get(Path(path).suffix.lower())
    if format is None:
        return by_suffix or "jsonl"
    if format not in FORMATS:
        raise ValueError(f"unknown results format {format!r}; expected one of {FORMATS}")
    if by_suffix is not None and by_suffix != format:
        raise ValueError(f"results file {str(path)!r} has the suffix of {by_suffix}, but format {format!r} was asked "
                         f"for; name it *.{'parquet' if format == 'parquet' else 'jsonl'} or drop the format")
    return format


class ResultStore:
    """Rows in a results file, rewritten atomically -- a temporary file, fsync, then a rename
    (`hjgym._files.atomic_write_bytes`) -- after every completed chunk, so an interrupted sweep
    leaves a valid file holding every finished chunk, and the next run resumes from it.

    Two formats (`store_format`: by suffix, or ``format=``): JSON lines (one row a line) or
    parquet (`hjgym.harness.parquet`: typed columns, the version and a checksum in its metadata;
    needs pyarrow). Both hold the same rows and both resume the same way: neither format appends,
    the whole file is rewritten per chunk. On load, rows whose key does not match their
    configuration and rows of another hjgym version are skipped (with a warning) and dropped at
    the next write; in JSON lines so are lines that do not parse, one by one, while a parquet file
    is one unit: a truncated or damaged one raises `ResultFileError` (nothing is read from it,
    and it is not overwritten). Traces (per-step data for figures) go to ``<stem>.traces/<key>.npz``.
    """

    def __init__(self, path: str | os.PathLike, format: str | None = None):  # noqa: A002
        self.path = Path(path)
        self.format = store_format(self.path, format)
        if self.format == "parquet":
            from hjgym._extras import require

            require("parquet", f"the results file {self.path}")
        self.trace_dir = self.path.with_name(self.path.stem + ".traces")
        self._rows: dict[str, Row] | None = None

    def _records(self) -> tuple[list, int]:
        """The stored row dicts (or, for JSON lines, their lines) and how many lines did not parse."""
        if self.format == "parquet":
            from hjgym.harness.parquet import read_records

            return read_records(self.path)[0], 0
        from hjgym.harness.parquet import ResultFileError

        records, bad = [], 0
        try:
            with open(self.path, encoding="utf-8") as fh:
                for line in fh:
                    if not line.strip():
                        continue
                    try:
                        records.append(json.loads(line))
                    except json.JSONDecodeError:
                        bad += 1
        except UnicodeDecodeError as exc:
            raise ResultFileError(f"results file {self.path} is not UTF-8 text (damaged, or not JSON lines): {exc}") \
                from None
        return records, bad

    def load(self) -> dict[str, Row]:
        """The valid rows of the current version, by key."""
        if self._rows is None:
            self._rows = self._read(warn=True)
        return dict(self._rows)

    def _lock(self):
        """An exclusive lock on the file (a ``.<name>.lock`` beside it), held while a writer
        re-reads, merges and rewrites, so that two sweeps into one file lose no row."""
        from filelock import FileLock

        self.path.parent.mkdir(parents=True, exist_ok=True)
        return FileLock(str(self.path.with_name(f".{self.path.name}.lock")))

    def _read(self, warn: bool) -> dict[str, Row]:
        rows: dict[str, Row] = {}
        bad, stale = 0, 0
        version = software_version()
        if self.path.exists():
            records, bad = self._records()
            for record in records:
                try:
                    row = Row.from_dict(record)
                except (ValueError, TypeError):
                    bad += 1
                    continue
                if row.config["version"] != version or row.config["schema"] != ROW_SCHEMA:
                    stale += 1
                    continue
                rows[row.key] = row
        if warn and (bad or stale):
            warnings.warn(f"{self.path}: skipped {bad} malformed or mismatched and {stale} stale rows "
                          f"(another hjgym version); they will be recomputed", RuntimeWarning, stacklevel=3)
        return rows

    def rows(self) -> list[Row]:
        """The valid rows, in file order."""
        return list(self.load().values())

    def __contains__(self, key: str) -> bool:
        return key in self.load()

    def get(self, key: str) -> Row | None:
        return self.load().get(key)

    def add(self, rows: Iterable[Row]) -> None:
        """Add rows (replacing rows of the same key) and rewrite the file atomically. Under the
        file's lock the rows on disk are read again first, so rows another process added since this
        store loaded are kept."""
        rows = list(rows)
        self.load()  # warns once about skipped rows
        with self._lock():
            current = self._read(warn=False)
            for row in rows:
                current[row.key] = row
            self._write(current.values())
        self._rows = current

    def prune(self, keep) -> None:
        """Keep only the rows (and traces) whose key is in ``keep``; rewrite the file (under its lock)."""
        keep = set(keep)
        self.load()
        with self._lock():
            current = {k: r for k, r in self._read(warn=False).items() if k in keep}
            self._write(current.values())
        self._rows = current
        if self.trace_dir.is_dir():
            wanted = {self.trace_path(k).name for k in keep}
            for f in self.trace_dir.glob("*.npz"):
                if f.name not in wanted:
                    f.unlink()

    def _write(self, rows) -> None:
        records = [row.to_dict() for row in rows]
        if self.format == "parquet":
            from hjgym.harness.parquet import write_records

            write_records(self.path, records, software_version(), ROW_SCHEMA)
            return
        from hjgym._files import atomic_write_bytes

        text = "".join(json.dumps(r, sort_keys=False, allow_nan=True) + "\n" for r in records)
        atomic_write_bytes(self.path, text.encode("utf-8"))

    def trace_path(self, key: str) -> Path:
        return self.trace_dir / f"{key[:32]}.npz"

    def save_trace(self, key: str, trace) -> None:
        trace.save(self.trace_path(key))

    def load_trace(self, key: str):
        """The trace of ``key``, or None if there is none (or it is unreadable)."""
        from hjgym.metrics.episode import Trace

        path = self.trace_path(key)
        if not path.exists():
            return None
        try:
            return Trace.load(path)
        except Exception:  # noqa: BLE001 - a truncated or foreign file: recompute rather than fail
            return None
