"""The evaluation harness: `evaluate` one filter x controller pair, or `sweep` many, into rows.

A sweep is split into chunks (up to ``chunk_size`` consecutive episodes of one entry). Each chunk
builds its own environment, filter and controller in whatever process runs it, so the rows do
not depend on the executor (local processes or Ray) nor on how many workers there are; the
wall-clock timings are the only fields that differ between runs (`Row.results` leaves them out).
With a store, finished chunks are written as they complete and skipped by the next run.

Value functions are solved (or loaded) once in the calling process before any chunk runs -- with
a progress bar -- so the workers only load them from the cache (`hjgym.problems.cache_dir`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from hjgym.harness.executors import Executor, make_executor
from hjgym.harness.rows import EvalConfig, ResultStore, Row, software_version
from hjgym.harness.specs import FilterSpec, NominalSpec, SpecError
from hjgym.metrics.episode import Trace

__all__ = ["Blocked", "SweepResult", "evaluate", "prepare", "remember_value_function", "sweep"]


class Blocked(RuntimeError):
    """An entry cannot run here (for instance, its environment has no value function yet)."""


@dataclass(frozen=True)
class _Chunk:
    config: EvalConfig
    episodes: tuple[int, ...]
    record: tuple[bool, ...]
    version: str


@dataclass
class SweepResult:
    """``rows`` in sweep order (entry, then episode); ``traces`` by row key for the recorded
    episodes; ``blocked`` maps an entry's index to the reason it did not run; ``computed`` and
    ``reused`` count the distinct episodes run now and those found in the store."""

    rows: list[Row] = field(default_factory=list)
    traces: dict[str, Trace] = field(default_factory=dict)
    blocked: dict[int, str] = field(default_factory=dict)
    computed: int = 0
    reused: int = 0

    def rows_of(self, config: EvalConfig) -> list[Row]:
        """The rows of one entry, in episode order (once each, also where entries share episodes)."""
        by_key = {r.key: r for r in self.rows}
        return [by_key[k] for k in config.keys() if k in by_key]


# ---- in the worker ------------------------------------------------------------------------------
_VALUE_FUNCTIONS: dict[tuple, object] = {}  # per process: (env id, env kwargs) -> value function


def _env_key(config: EvalConfig) -> tuple:
    import json

    return config.env_id, json.dumps(config.env_kwargs, sort_keys=True)


def _make_env(config: EvalConfig, value_progress: bool | None = None):
    """``gym.make`` with the config's arguments, given the value function this process already has
    (and, where the environment takes one, ``value_progress``: a progress bar while solving)."""
    import gymnasium as gym

    import hjgym  # noqa: F401 - registers the environments

    kwargs = dict(config.env_kwargs)
    cached = _VALUE_FUNCTIONS.get(_env_key(config))
    if cached is not None and "value_function" not in kwargs:
        kwargs["value_function"] = cached
    try:
        if value_progress is not None and "value_progress" not in kwargs:
            try:
                return gym.make(config.env_id, disable_env_checker=True, value_progress=value_progress, **kwargs)
            except TypeError:  # an environment without a grid solve (the rocket)
                pass
        return gym.make(config.env_id, disable_env_checker=True, **kwargs)
    except gym.error.Error as exc:
        raise SpecError(f"cannot make environment {config.env_id!r}: {exc}") from exc
    except TypeError as exc:
        raise SpecError(f"environment {config.env_id!r} rejects the arguments {sorted(kwargs)}: {exc}") from exc


def remember_value_function(config: EvalConfig, vf) -> None:
    """Give this process's chunks of ``config``'s environment the value function ``vf`` (one the
    caller already holds), instead of loading it from the cache again."""
    _VALUE_FUNCTIONS[_env_key(config)] = vf


def _needs_value_function(config: EvalConfig) -> bool:
    return config.filter.needs_value_function or config.env_kwargs.get("disturbance") == "adversarial"


def _value_function_of(env, config: EvalConfig):
    """Solve or load the environment's value function once per process (Blocked if it has none)."""
    key = _env_key(config)
    if key not in _VALUE_FUNCTIONS:
        try:
            _VALUE_FUNCTIONS[key] = env.unwrapped.value_function()
        except NotImplementedError as exc:
            raise Blocked(str(exc)) from exc
    return _VALUE_FUNCTIONS[key]


def _run_chunk(chunk: _Chunk) -> list[tuple[Row, Trace | None]]:
    """Run the episodes of one chunk in a fresh environment (top level: workers import it)."""
    from hjgym.metrics.episode import run_episode, warm_up

    config = chunk.config
    env = _make_env(config)
    if _needs_value_function(config):
        _value_function_of(env, config)  # loads it into the environment, and keeps it for the next chunk
    # an action outside the action space is an error that names it, never clipped in silence
    filtered = config.filter.wrap(env)
    controller = config.nominal.build(env)
    base = filtered.unwrapped
    first = chunk.episodes[0]
    starts = config.start_states
    warm_up(filtered, controller, seed=config.seed + first, start_state=None if starts is None else starts[first])
    out = []
    for episode, record in zip(chunk.episodes, chunk.record, strict=True):
        metrics, outcome, trace = run_episode(filtered, controller, seed=config.seed + episode,
                                              start_state=None if starts is None else starts[episode],
                                              max_steps=config.max_steps, record=record)
        row_config = config.row_config(episode, chunk.version)
        from hjgym.harness.rows import fingerprint

        out.append((Row(fingerprint(row_config), row_config, getattr(base, "reach_mode", "safety"), float(base.dt),
                        outcome, metrics, config.display_label), trace))
    filtered.close()
    return out


# ---- in the caller ------------------------------------------------------------------------------
def prepare(configs: Sequence[EvalConfig], *, progress: bool = True) -> dict[int, str]:
    """Solve (or load) every value function the configs need, in this process; return the
    entries that cannot run, with the reason (``{index: reason}``)."""
    blocked: dict[int, str] = {}
    done: dict[tuple, str | None] = {}
    for i, config in enumerate(configs):
        if not _needs_value_function(config):
            continue
        key = _env_key(config)
        if key not in done:
            env = _make_env(config, value_progress=progress)
            try:
                _value_function_of(env, config)
                done[key] = None
            except Blocked as exc:
                done[key] = str(exc)
            env.close()
        if done[key] is not None:
            blocked[i] = done[key]
    return blocked


def _validate(configs: Sequence[EvalConfig]) -> None:
    """Fail early, in the caller, on import paths that do not resolve and on a missing extra."""
    from hjgym._extras import require

    for config in configs:
        if config.nominal.name == "agent":
            require("rl", f"the agent nominal of entry {config.display_label!r}")
        config.nominal.resolve()
        config.filter.resolve()


def sweep(configs: Sequence[EvalConfig], *, store: ResultStore | str | os.PathLike | None = None, workers: int = 1,
          backend: str = "local", address: str | None = None, executor: Executor | None = None,
          chunk_size: int = 5, record_traces: int = 0, progress: bool = False, on_blocked: str = "raise",
          solve_progress: bool | None = None) -> SweepResult:
    """Run every episode of every config, resuming from ``store`` (a `ResultStore` or a path).

    Args:
        configs: the entries (`EvalConfig`).
        store: where rows are kept; finished rows are skipped and new chunks written as they end.
        workers, backend, address: the executor (`make_executor`): ``"local"`` processes (1:
            sequential in this process) or ``"ray"`` (``address`` of a cluster, else local).
        chunk_size: consecutive episodes run by one task.
        record_traces: record per-step traces of the first this-many episodes of each entry.
        progress: a progress bar over episodes. ``solve_progress``: over value-function solves
            (default: as ``progress``).
        on_blocked: ``"raise"`` a `Blocked` error for an entry that cannot run, or ``"skip"`` it
            (the reason goes to `SweepResult.blocked`).
    """
    if on_blocked not in ("raise", "skip"):
        raise ValueError(f"on_blocked must be 'raise' or 'skip'; got {on_blocked!r}")
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer; got {chunk_size}")
    configs = list(configs)
    for c in configs:
        if not isinstance(c, EvalConfig):
            raise TypeError(f"sweep takes EvalConfig entries; got {type(c).__name__}")
    if isinstance(store, (str, os.PathLike)):
        store = ResultStore(store)
    _validate(configs)
    result = SweepResult()
    version = software_version()
    have = store.load() if store is not None else {}
    pending_configs = [i for i, c in enumerate(configs) if any(k not in have for k in c.keys())]
    blocked = prepare([configs[i] for i in pending_configs],
                      progress=progress if solve_progress is None else solve_progress)
    result.blocked = {pending_configs[j]: reason for j, reason in blocked.items()}
    if result.blocked and on_blocked == "raise":
        i, reason = next(iter(result.blocked.items()))
        raise Blocked(f"entry {i} ({configs[i].display_label} on {configs[i].env_id}) cannot run: {reason}")

    tasks: list[_Chunk] = []
    scheduled: set[str] = set()
    for i, config in enumerate(configs):
        if i in result.blocked:
            continue
        todo = []
        for episode in range(config.episodes):
            key = config.key(episode, version)
            if key in scheduled:  # the same episode in another entry (a shared baseline)
                continue
            need_trace = episode < record_traces and (store is None or store.load_trace(key) is None)
            if key not in have or need_trace:
                todo.append((episode, episode < record_traces))
                scheduled.add(key)
        for s in range(0, len(todo), chunk_size):
            part = todo[s:s + chunk_size]
            tasks.append(_Chunk(config, tuple(e for e, _ in part), tuple(r for _, r in part), version))

    bar = None
    if progress and tasks:
        from hjgym._progress import progress_bar

        bar = progress_bar(total=sum(len(t.episodes) for t in tasks), desc="episodes", unit="ep")
    fresh: dict[str, Row] = {}
    executor = executor or make_executor(backend, workers=workers, address=address)
    try:
        for _, rows in executor.run(_run_chunk, tasks):
            for row, trace in rows:
                fresh[row.key] = row
                if trace is not None:
                    result.traces[row.key] = trace
                    if store is not None:
                        store.save_trace(row.key, trace)
            if store is not None:
                store.add(row for row, _ in rows)
            if bar is not None:
                bar.update(len(rows))
    finally:
        if bar is not None:
            bar.close()

    counted: set[str] = set()
    for i, config in enumerate(configs):
        if i in result.blocked:
            continue
        for episode in range(config.episodes):
            key = config.key(episode, version)
            row = fresh.get(key) or have.get(key)
            if row is None:  # pragma: no cover - every chunk either ran or raised
                raise RuntimeError(f"no row for episode {episode} of entry {i}")
            if key not in counted:  # an episode shared by two entries counts once
                counted.add(key)
                if key in fresh:
                    result.computed += 1
                else:
                    result.reused += 1
            result.rows.append(row)
            if episode < record_traces and key not in result.traces and store is not None:
                trace = store.load_trace(key)
                if trace is not None:
                    result.traces[key] = trace
    return result


def evaluate(env_id: str, nominal: str | NominalSpec = "default", filter: str | FilterSpec = "none", *,
             episodes: int | None = None, start_states=None, seed: int = 0, filter_params: dict | None = None,
             nominal_kwargs: dict | None = None, env_kwargs: dict | None = None, max_steps: int | None = None,
             label: str = "", store: ResultStore | str | Path | None = None, workers: int = 1,
             backend: str = "local", address: str | None = None, chunk_size: int = 5, progress: bool = False,
             **params) -> list[Row]:
    """Evaluate ``nominal`` through ``filter`` on ``env_id``: one `Row` per episode.

    ``episodes`` episodes (default 10) reset with seeds ``seed, seed + 1, ...``, or one episode per
    start state in ``start_states``. ``filter`` is a name of `hjgym.filters.make_filter` (``"none"``,
    ``"least_restrictive"``, ``"smooth_least_restrictive"``, ``"smooth_blending"``, ``"cbf"``,
    ``"reach"``; aliases ``"lr"``, ``"slr"``, ``"sb"``, ``"pi*"``) or an import path; its
    parameters come as keywords (``gamma=2.0``) or ``filter_params``. ``nominal`` is ``"default"``,
    ``"zero"``, a `hjgym.baselines` name or an import path (see `NominalSpec`).

    Example::

        rows = evaluate("hjgym/DubinsClutter-v0", "mpc", "smooth_blending", gamma=2.0, episodes=5)
        rows[0].metrics.min_distance, rows[0].metrics.jerk_energy
    """
    if params and filter_params:
        raise SpecError("give filter parameters either as keywords or as filter_params, not both")
    config = EvalConfig.make(env_id, nominal, filter, filter_params={**(filter_params or {}), **params},
                             nominal_kwargs=nominal_kwargs, episodes=episodes, start_states=start_states, seed=seed,
                             env_kwargs=env_kwargs, max_steps=max_steps, label=label)
    result = sweep([config], store=store, workers=workers, backend=backend, address=address, chunk_size=chunk_size,
                   progress=progress)
    return result.rows
