"""Leaderboards: a JSON manifest per environment -> harness rows -> Markdown tables and figures.

A manifest (``leaderboards/<board>/manifest.json``) holds::

    {"kind": "evaluate", "board": "dubins", "title": "...", "description": "...", "notes": "...",
     "defaults": {"env_id": "hjgym/DubinsClutter-v0", "nominal": "mpc", "episodes": 10, "seed": 0,
                  "env_kwargs": {...}},
     "quick": {"episodes": 2, "env_kwargs": {"value_grid": [41, 101, 61]}},
     "groups": [{"name": "kinematic", "title": "...", "env_id": "...", "env_kwargs": {...},
                 "figures": ["trajectories", "controls", "metrics"],
                 "entries": [{"label": "SB gamma=2", "filter": "smooth_blending", "params": {"gamma": 2},
                              "nominal": "mpc", "nominal_kwargs": {}, "env_kwargs": {}, "episodes": 10,
                              "blocked": "reason (optional: the entry is listed, not run)"}, ...]}]}

The header (``kind`` to ``notes``) is every board's (`hjgym.boards.manifest`). Settings merge from
``defaults`` to the group to the entry; ``quick`` (``hjgym leaderboard --quick``)
overrides the episode count and environment arguments last, for a reduced run. Figures per group:
``trajectories``, ``controls``, ``metrics``, ``gamma_sweep`` (``"baseline": "pi*"`` normalises the
total cost) and ``timestep``. `run_board` writes ``results.jsonl`` (exactly the rows of the board,
or ``results.parquet`` with ``format="parquet"``;
resumable), ``README.md``, ``figures/`` and ``summary.json`` next to the manifest (a ``--quick``
run into ``quick/`` below it, so that a preview never replaces the full board), then the index
``leaderboards/README.md``. An entry whose value function does not exist yet (the rocket's) or
whose agent is not shipped is reported as blocked with the reason, never faked.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import subprocess
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from hjgym._files import atomic_write_bytes
from hjgym.boards.index import write_index
from hjgym.boards.manifest import HEADER_KEYS, manifest_path, read_manifest
from hjgym.boards.tables import COLUMNS, markdown_table, summarize
from hjgym.envs import resolve_env_id
from hjgym.harness.rows import FORMATS, EvalConfig, ResultStore, software_version
from hjgym.harness.specs import SpecError, is_import_path
from hjgym.harness.sweep import sweep

__all__ = ["FIGURES", "Board", "Entry", "Group", "load_manifest", "run_board"]

FIGURES = ("trajectories", "controls", "metrics", "gamma_sweep", "timestep")
_ENTRY_KEYS = {"label", "filter", "params", "nominal", "nominal_kwargs", "env_kwargs", "episodes", "seed", "blocked",
               "max_steps", "note"}
_GROUP_KEYS = {"name", "title", "description", "env_id", "env_kwargs", "nominal", "nominal_kwargs", "episodes",
               "seed", "figures", "entries", "baseline", "control_names"}



@dataclass(frozen=True)
class Entry:
    label: str
    config: EvalConfig
    blocked: str = ""
    note: str = ""


@dataclass(frozen=True)
class Group:
    name: str
    title: str
    description: str
    env_id: str
    entries: tuple[Entry, ...]
    figures: tuple[str, ...]
    baseline: str = "pi*"
    control_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class Board:
    name: str
    title: str
    description: str
    folder: Path
    groups: tuple[Group, ...]
    quick: bool
    settings: dict = field(default_factory=dict)

    @property
    def out(self) -> Path:
        """Where the board's outputs go: next to the manifest, or ``quick/`` below it for a
        ``--quick`` run (a local preview that never replaces the full board)."""
        return self.folder / "quick" if self.quick else self.folder

    def configs(self) -> list[EvalConfig]:
        return [e.config for g in self.groups for e in g.entries if not e.blocked]


def _check_keys(data: dict, allowed: set, where: str) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise SpecError(f"{where}: unknown keys {unknown}; allowed {sorted(allowed)}")


def load_manifest(path: str | os.PathLike, *, quick: bool = False, allow_code: Iterable[str] = ()) -> Board:
    """Parse and validate a manifest into a `Board` (every entry's specs are checked here).

    An import path in a manifest (a nominal or filter ``module:attribute``) is code that runs when
    the board runs, and a manifest may come from anyone: it is refused unless its top-level module
    is in ``allow_code`` (``hjgym leaderboard --allow-code MODULE``). Nothing is imported here."""
    allowed = {str(m).split(".")[0] for m in allow_code}
    path = Path(path)
    data = read_manifest(path, kind="evaluate")
    _check_keys(data, {*HEADER_KEYS, "defaults", "quick", "groups", "paper"}, str(path))
    if not isinstance(data.get("groups"), list) or not data["groups"]:
        raise SpecError(f"{path}: an evaluate board needs 'groups', a list of groups of entries")
    defaults = dict(data.get("defaults") or {})
    quick_over = dict(data.get("quick") or {}) if quick else {}
    groups = []
    for gi, g in enumerate(data.get("groups") or []):
        where = f"{path}: group {g.get('name', gi)!r}"
        _check_keys(g, _GROUP_KEYS, where)
        figures = tuple(g.get("figures", ("trajectories", "controls", "metrics")))
        bad = sorted(set(figures) - set(FIGURES))
        if bad:
            raise SpecError(f"{where}: unknown figures {bad}; expected some of {list(FIGURES)}")
        entries = []
        for ei, e in enumerate(g.get("entries") or []):
            ewhere = f"{where}, entry {e.get('label', ei)!r}"
            _check_keys(e, _ENTRY_KEYS, ewhere)

            def pick(key, default=None, e=e, g=g):
                for source in (e, g, defaults):
                    if key in source:
                        return source[key]
                return default

            env_kwargs = {**defaults.get("env_kwargs", {}), **g.get("env_kwargs", {}), **e.get("env_kwargs", {}),
                          **quick_over.get("env_kwargs", {})}
            episodes = quick_over.get("episodes", pick("episodes", 10))
            try:
                config = EvalConfig.make(resolve_env_id(pick("env_id")), pick("nominal", "mpc"),
                                         e.get("filter", "none"), filter_params=e.get("params") or {},
                                         nominal_kwargs=pick("nominal_kwargs") or {}, episodes=episodes,
                                         seed=pick("seed", 0), env_kwargs=env_kwargs, max_steps=e.get("max_steps"),
                                         label=e.get("label", ""))
            except SpecError as exc:
                raise SpecError(f"{ewhere}: {exc}") from exc
            for spec in (config.nominal, config.filter):
                module = spec.name.split(":")[0] if is_import_path(spec.name) else None
                if module is not None and module.split(".")[0] not in allowed:
                    raise SpecError(f"{ewhere}: names the code {spec.name!r}, which would run when the board runs; a "
                                    f"manifest's import paths run only if you allow their module: --allow-code "
                                    f"{module.split('.')[0]} (hjgym.boards.leaderboard.load_manifest(..., "
                                    f"allow_code=[{module.split('.')[0]!r}]))")
            entries.append(Entry(config.display_label, config, str(e.get("blocked", "")), str(e.get("note", ""))))
        env_id = resolve_env_id(g.get("env_id", defaults.get("env_id", "")))
        groups.append(Group(g.get("name", f"group{gi}"), g.get("title", g.get("name", "")), g.get("description", ""),
                            env_id, tuple(entries), figures, g.get("baseline", "pi*"),
                            tuple(g.get("control_names", ()))))
    settings = {"defaults": defaults, "quick": quick_over, "notes": data.get("notes", ""),
                "paper": _paper_findings(data.get("paper") or [], groups, str(path))}
    return Board(data.get("board", path.parent.name), data.get("title", path.parent.name),
                 data.get("description", ""), path.parent, tuple(groups), quick, settings)


#: a finding's verdict in a board's "paper" table
VERDICTS = ("holds", "partly", "differs")
_FINDING_KEYS = {"section", "finding", "cells", "verdict", "why"}


def _paper_findings(findings, groups, where: str) -> tuple[dict, ...]:
    """A manifest's ``"paper"`` list: the paper's findings the board checks, each with its section,
    its words, the board's cells that measure it (``[group, entry label, column]``: the numbers come
    from the board's rows when its README is written), a verdict and why."""
    columns = {c[0] for c in COLUMNS}
    labels = {g.name: {e.label for e in g.entries} for g in groups}
    out = []
    for i, f in enumerate(findings):
        fwhere = f"{where}: paper finding {i}"
        _check_keys(f, _FINDING_KEYS, fwhere)
        if f.get("verdict") not in VERDICTS:
            raise SpecError(f"{fwhere}: verdict must be one of {list(VERDICTS)}; got {f.get('verdict')!r}")
        for cell in f.get("cells", []):
            if not (isinstance(cell, list) and len(cell) == 3):
                raise SpecError(f"{fwhere}: a cell is [group, entry label, column]; got {cell!r}")
            group, label, column = cell
            if group not in labels:
                raise SpecError(f"{fwhere}: unknown group {group!r}; expected one of {sorted(labels)}")
            if label not in labels[group]:
                raise SpecError(f"{fwhere}: group {group!r} has no entry {label!r}; it has {sorted(labels[group])}")
            if column not in columns:
                raise SpecError(f"{fwhere}: unknown column {column!r}; expected one of {sorted(columns)}")
        out.append({k: f.get(k, "") for k in ("section", "finding", "verdict", "why")} | {"cells": f.get("cells", [])})
    return tuple(out)


def _paper_table(findings, summaries: dict) -> list[str]:
    """The README's table of the paper's findings, each with the board's numbers beside it."""
    cell_of = dict(COLUMNS)
    lines = ["## What this board reproduces", "",
             "The paper's findings this board measures, in the paper's words, with this board's numbers (from the "
             "tables below) and whether the finding holds here.", "",
             "| paper | finding | this board | verdict | why |", "|---|---|---|---|---|"]
    for f in findings:
        cells = []
        for group, label, column in f["cells"]:
            s = summaries.get((group, label))
            cells.append(f"{label} ({group}): {column} {cell_of[column](s) if s is not None else 'not run'}")
        lines.append(f"| {f['section']} | {f['finding']} | {'; '.join(cells)} | {f['verdict']} | {f['why']} |")
    return lines + [""]


def _agent_missing(config: EvalConfig) -> str:
    """Why an ``agent`` nominal cannot load (its folder is missing), else ''."""
    if config.nominal.name != "agent":
        return ""
    path = dict(config.nominal.kwargs).get("path")
    try:
        from hjgym.baselines.sb3 import AGENTS_DIR, find_agent
    except ImportError as exc:  # pragma: no cover - baselines always ships with hjgym
        return f"hjgym.baselines cannot be imported ({exc})"
    if find_agent(str(path)) is not None:
        return ""
    return (f"no trained agent {path!r} (looked in {AGENTS_DIR}); train one with `hjgym train` and ship it "
            "there to put this entry on the board")


def _git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def run_board(board: Board | str | os.PathLike, *, quick: bool = False, root: str | os.PathLike = "leaderboards",
              workers: int = 1, backend: str = "local", address: str | None = None, figures: bool = True,
              progress: bool = True, echo=print, format: str = "jsonl", recompute: bool = False,  # noqa: A002
              allow_code: Iterable[str] = ()) -> dict:
    """Run a board through the harness (resuming from its ``results.<format>``, ``"jsonl"`` or
    ``"parquet"``) and write its README, figures and summary.json, then the index. Returns the
    summary. ``recompute`` drops the stored rows and traces first, so every episode runs again
    (rows are keyed by configuration and hjgym version: after retraining a value function the old
    rows would otherwise be reused)."""
    if not isinstance(board, Board):
        board = load_manifest(manifest_path(str(board), root), quick=quick, allow_code=allow_code)
    if figures:
        from hjgym._extras import require

        require("plot", f"board {board.name}'s figures (or run it with --no-figures)")
    started = time.perf_counter()
    folder = board.out
    folder.mkdir(parents=True, exist_ok=True)
    if format not in FORMATS:
        raise ValueError(f"unknown results format {format!r}; expected one of {FORMATS}")
    store = ResultStore(folder / f"results.{format}", format=format)
    other = folder / f"results.{'jsonl' if format == 'parquet' else 'parquet'}"
    if other.exists():
        echo(f"note: {other} is not read by this run (it keeps its rows in {store.path.name})")
    if recompute:
        store.prune(())
    entries = [e for g in board.groups for e in g.entries]
    blocked: dict[int, str] = {}
    for i, e in enumerate(entries):
        reason = e.blocked or _agent_missing(e.config)
        if reason:
            blocked[i] = reason
    runnable = [i for i in range(len(entries)) if i not in blocked]
    configs = [entries[i].config for i in runnable]
    echo(f"leaderboard {board.name}: {len(configs)} entries to run, {len(blocked)} blocked"
         f"{' (quick settings)' if board.quick else ''}")
    result = sweep(configs, store=store, workers=workers, backend=backend, address=address, record_traces=1,
                   progress=progress, on_blocked="skip", chunk_size=5)
    for j, reason in result.blocked.items():
        blocked[runnable[j]] = reason
    # the store keeps exactly this board's rows (and traces)
    keep = {r.key for r in result.rows}
    store.prune(keep)
    elapsed = time.perf_counter() - started

    rows_by_entry = {}
    for i in runnable:
        if i not in blocked:
            rows_by_entry[i] = result.rows_of(entries[i].config)
    summary = {
        "board": board.name, "title": board.title, "generated": _dt.datetime.now(_dt.timezone.utc).strftime(
            "%Y-%m-%d %H:%M UTC"), "hjgym": software_version(), "commit": _git_commit(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()}", "quick": board.quick,
        "elapsed_s": round(elapsed, 1), "computed": result.computed, "reused": result.reused,
        # the time spent running episodes, over the runs that made the stored rows (a run that only
        # reuses rows adds nothing)
        "total_compute_s": round((elapsed if result.computed else 0.0)
                                 + (_previous_compute(folder) if result.reused else 0.0), 1),
        "entries": len(entries), "blocked": {entries[i].label + f" [{_group_of(board, i)}]": r
                                              for i, r in blocked.items()},
        "settings": board.settings,
    }
    summary["results"] = store.path.name
    readme = _board_readme(board, entries, rows_by_entry, blocked, result, summary, figures, echo)
    atomic_write_bytes(folder / "README.md", readme.encode())
    atomic_write_bytes(folder / "summary.json", (json.dumps(summary, indent=2) + "\n").encode())
    write_index(board.folder.parent)
    echo(f"wrote {folder / 'README.md'}, {store.path} ({len(keep)} rows; {result.computed} computed, "
         f"{result.reused} reused) in {elapsed:.1f} s")
    return summary


def _previous_compute(folder: Path) -> float:
    """The compute time recorded by the board's last run (0 if none)."""
    try:
        return float(json.loads((folder / "summary.json").read_text()).get("total_compute_s", 0.0))
    except (OSError, ValueError, TypeError):
        return 0.0


def _group_of(board: Board, index: int) -> str:
    n = 0
    for g in board.groups:
        if index < n + len(g.entries):
            return g.name
        n += len(g.entries)
    return ""


def _group_settings(configs: list[EvalConfig]) -> str:
    """What the run entries of a group share (and in what they differ), in words."""

    def common(values):
        values = [json.dumps(v, sort_keys=True) for v in values]
        return json.loads(values[0]) if len(set(values)) == 1 else None

    envs = sorted({c.env_id for c in configs})
    keys = sorted({k for c in configs for k in c.env_kwargs})
    shared = {k: common([c.env_kwargs.get(k) for c in configs]) for k in keys}
    differ = [k for k in keys if shared[k] is None]
    kw = ", ".join(f"{k}={json.dumps(v)}" for k, v in shared.items() if v is not None)
    nominals = sorted({c.nominal.name for c in configs})
    episodes = sorted({c.episodes for c in configs})
    seeds = sorted({c.seed for c in configs})
    text = f"Environment {', '.join(f'`{e}`' for e in envs)}" + (f" ({kw})" if kw else "")
    if differ:
        text += f"; entries differ in {', '.join(differ)}"
    text += f"; nominal {', '.join(f'`{n}`' for n in nominals)}; {'/'.join(map(str, episodes))} episodes per entry"
    if len(episodes) == 1 and len(seeds) == 1:
        text += f", reset seeds {seeds[0]}..{seeds[0] + episodes[0] - 1}"
    return text + "."


def _board_readme(board, entries, rows_by_entry, blocked, result, summary, figures, echo) -> str:
    from hjgym.boards.figures import (
        plot_controls,
        plot_gamma_sweep,
        plot_metrics,
        plot_timestep,
        plot_trajectories,
    )

    fig_dir = board.out / "figures"
    lines = [f"# {board.title}", "", "<!-- generated by `hjgym leaderboard`: edit manifest.json, not this file -->", ""]
    if board.description:
        lines += [board.description, ""]
    cmd = (f"hjgym leaderboard {board.name}" + (" --quick" if board.quick else "")
           + (" --format parquet" if summary["results"].endswith(".parquet") else ""))
    lines += [f"Generated by `{cmd}` on {summary['generated']} with hjgym {summary['hjgym']}"
              + (f" (commit {summary['commit']})" if summary["commit"] else "")
              + f" on {summary['machine']}: {summary['computed']} episodes computed in this run "
              f"({summary['elapsed_s']} s), {summary['reused']} reused from `{summary['results']}` (computed earlier; "
              f"{summary['total_compute_s']} s of runs in all).", ""]
    if board.quick:
        lines += ["**Reduced settings (`--quick`)**: " + json.dumps(board.settings["quick"])
                  + " -- not the paper's; run `hjgym leaderboard " + board.name + "` for the full board.", ""]
    notes = board.settings.get("notes") or []
    for note in [notes] if isinstance(notes, str) else notes:
        lines += [note, ""]
    summary_of = {i: summarize(entries[i].label, rows) for i, rows in rows_by_entry.items()}
    if board.settings.get("paper"):
        by_cell, start = {}, 0
        for g in board.groups:
            for i in range(start, start + len(g.entries)):
                if i in summary_of:
                    by_cell[(g.name, entries[i].label)] = summary_of[i]
            start += len(g.entries)
        lines += _paper_table(board.settings["paper"], by_cell)
    index = 0
    for g in board.groups:
        lines += [f"## {g.title}", ""]
        if g.description:
            lines += [g.description, ""]
        group_entries = list(range(index, index + len(g.entries)))
        index += len(g.entries)
        done = [i for i in group_entries if i in rows_by_entry]
        if done:
            lines += [_group_settings([entries[i].config for i in done]), ""]
        summaries = [summary_of[i] for i in done]
        lines += [markdown_table(summaries, blocked=[(entries[i].label, blocked[i]) for i in group_entries
                                                     if i in blocked]), ""]
        notes = [f"- {entries[i].label}: {entries[i].note}" for i in group_entries if entries[i].note]
        if notes:
            lines += notes + [""]
        lines += _commands([(entries[i], blocked.get(i, "")) for i in group_entries])
        if not figures or not done:
            continue
        traces = {}
        for i in done:
            key = entries[i].config.key(0)
            if key in result.traces:
                traces[entries[i].label] = result.traces[key]
        made = []
        stem = f"{board.name}-{g.name}"
        try:
            if "trajectories" in g.figures and traces:
                made.append(plot_trajectories(traces, g.env_id, fig_dir / f"{stem}-trajectories.png",
                                              title=f"{g.title}: first episode (blue: nominal, red: filter)"))
            if "controls" in g.figures and traces:
                made.append(plot_controls(traces, fig_dir / f"{stem}-controls.png",
                                          control_names=list(g.control_names) or None,
                                          title=f"{g.title}: control profiles, first episode"))
            if "metrics" in g.figures and summaries:
                made.append(plot_metrics(summaries, fig_dir / f"{stem}-metrics.png", title=g.title))
            if "gamma_sweep" in g.figures:
                path = _gamma_figure(g, entries, done, summaries, fig_dir / f"{stem}-gamma.png", plot_gamma_sweep)
                if path is not None:
                    made.append(path)
            if "timestep" in g.figures and traces:
                made.append(plot_timestep(traces, g.env_id, fig_dir / f"{stem}-timestep.png", title=g.title))
        except ImportError as exc:
            echo(f"no figures: {exc}")
        for p in made:
            lines += [f"![{p.stem}](figures/{p.name})", ""]
    lines += ["## Columns", "",
              "Per episode (see `hjgym.metrics.metrics`), then the mean over episodes: **success** (safety and "
              "reach-avoid: the goal reached with no violating step; liveness: the target reached), **min l** (min "
              "over the episode's states of the signed distance to the obstacles -- negative inside one -- or, for "
              "liveness, to the target set; mean over episodes and the worst episode), **total cost** (minus the "
              "environment's return: its objective), **control energy** (sum ||u_k||^2 delta), **jerk energy** (sum"
              " ||(u_k - u_{k-1}) / delta||^2 delta), **nominal / filter ms/step** (wall-clock time of the nominal "
              "controller's call and of the filter, per step: mean and p95, averaged over episodes), **intervened**"
              " (the fraction of steps whose applied action differs from the nominal one), **violations/ep** (steps"
              " whose constraint cost `info['cost']` is positive).", "",
              f"Raw rows: `{summary['results']}` (one episode a "
              f"{'row' if summary['results'].endswith('.parquet') else 'line'}, with its configuration and "
              "fingerprint).", ""]
    return "\n".join(lines)


def _commands(entries) -> list[str]:
    """A folded block with each entry's ``hjgym evaluate`` command (`EvalConfig.command`: it runs
    the same episodes, the same row keys, as the board); ``entries`` are (entry, blocked reason)."""
    body = []
    for e, reason in entries:
        body += [f"# {e.label}" + (f" (blocked: {reason.splitlines()[0]})" if reason else ""), e.config.command()]
    return ['<details markdown="1"><summary>Each entry as one command</summary>', "",
            "`hjgym evaluate` runs the entry's episodes with the board's settings (the same rows):", "",
            "```sh", *body, "```", "", "</details>", ""]


def _gamma_figure(group, entries, done, summaries, path, plot):
    by_label = {s.label: s for s in summaries}
    base = by_label.get(group.baseline)
    if base is None or base.total_cost == 0:
        return None
    points, refs = [], {}
    for i, s in zip(done, summaries, strict=True):
        spec = entries[i].config.filter
        if spec.name == "smooth_blending" and "gamma" in spec.kwargs:
            points.append((float(spec.kwargs["gamma"]), s.total_cost / base.total_cost))
        elif s.label != group.baseline:
            refs[s.label] = s.total_cost / base.total_cost
    if not points:
        return None
    return plot(points, path, references=refs, title=f"{group.title}: total cost / {group.baseline}'s")
