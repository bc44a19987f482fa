"""``hjgym demo``, ``hjgym evaluate`` and ``hjgym leaderboard`` end to end, at reduced sizes."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from hjgym.boards.demo import DEMO_FILTERS
from hjgym.boards.leaderboard import load_manifest
from hjgym.boards.manifest import board_names
from hjgym.boards.tables import TERMINAL_COLUMNS
from hjgym.cli import main
from hjgym.harness import ResultStore

LEADERBOARDS = Path(__file__).resolve().parents[2] / "leaderboards"


@pytest.mark.slow
def test_demo_quick_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert f"{len(DEMO_FILTERS)} filters x 2 episodes" in text and "41x101x61 grid" in text
    # the session's cache folder (conftest.py): another test may have solved this grid already
    assert "value function solved and cached" in text or "value function loaded from the cache" in text
    for label, _, _ in DEMO_FILTERS:
        assert label in text
    table = _table(text)
    assert all(name in table.splitlines()[0] for name, _, _ in TERMINAL_COLUMNS)
    assert max(len(line) for line in table.splitlines()) <= 100, "the table fits a terminal"
    for name, _, definition in TERMINAL_COLUMNS:  # every column is defined under the table
        assert f"  {name}" in text and definition in text, name
    for name in ("trajectories.png", "controls.png", "metrics.png", "results.jsonl"):
        assert (out / name).stat().st_size > 0, name
    rows = ResultStore(out / "results.jsonl").load()
    assert len(rows) == 2 * len(DEMO_FILTERS)
    by_label = {}
    for r in rows.values():
        by_label.setdefault(r.label, []).append(r)
    # the unfiltered MPC drives through the obstacles; every filter at its defaults (sampled-data at
    # the env's step, the safe level) keeps the car outside them, and so do the paper's LR and SLR
    assert min(r.metrics.min_distance for r in by_label["none (MPC)"]) < 0
    defaults = [label for label, name, params in DEMO_FILTERS if name != "none" and "step" not in params]
    assert defaults == ["LR", "SLR", "SB gamma=2", "SB gamma=0.5", "pi*", "LR eps=0.05", "SLR eps=0.05",
                        "SB gamma=2 eps=0.05"]
    for label in [*defaults, "paper: LR eps=0.05", "paper: SLR eps=0.05"]:
        assert all(r.metrics.min_distance > 0 and r.metrics.violations == 0 for r in by_label[label]), label
    # with the paper's margin on top of the safe level the filters also reach the goal, as the
    # paper's do, and keep at least the margin's clearance (l >= V on a safety value function)
    for label in ["LR eps=0.05", "SLR eps=0.05", "SB gamma=2 eps=0.05", "paper: LR eps=0.05", "paper: SLR eps=0.05"]:
        assert all(r.metrics.success for r in by_label[label]), label
    for label in ["LR eps=0.05", "SLR eps=0.05", "SB gamma=2 eps=0.05"]:
        assert min(r.metrics.min_distance for r in by_label[label]) > 0.05, label
    assert all("step" not in r.config["filter"]["params"] for label in defaults for r in by_label[label])
    assert all(r.config["filter"]["params"]["step"] is None for r in by_label["paper: SB gamma=2"])
    # warm: the value function comes from the cache (and --resume reuses the rows in --out)
    assert main(["demo", "--quick", "--resume", "--out", str(out), "--quiet", "--no-figures"]) == 0
    warm = capsys.readouterr().out
    assert "loaded from the cache" in warm
    assert _table(warm) == table


def _table(text: str) -> str:
    """The metric table of the demo's output (header to last row, without the legend)."""
    start = text.index("\nfilter ") + 1
    return text[start:text.index("\n\n", start)]


PLUGIN = '''
import numpy as np

class Turn:
    def __init__(self, env, rate=0.2):
        self.rate = np.array([rate], np.float32)

    def __call__(self, obs):
        return self.rate
'''


@pytest.mark.slow  # 18 s on 2 cores: past the fast loop's budget of 3 s a test
def test_evaluate_command_with_an_import_path(tmp_path, monkeypatch, capsys):
    (tmp_path / "hjgym_cli_plugin.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "rows.jsonl"
    args = ["evaluate", "dubins", "--nominal", "hjgym_cli_plugin:Turn", "--nominal-arg", "rate=-0.1", "--filter",
            "smooth_blending", "--gamma", "2", "--episodes", "2", "--value-grid", "21,51,31", "--env-arg",
            "horizon=2.0", "--out", str(out), "--quiet", "--per-episode"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "SB gamma=2" in text and "episode 1 (seed 1)" in text and "2 computed, 0 reused" in text
    rows = list(ResultStore(out).load().values())
    assert rows[0].config["nominal"] == {"name": "hjgym_cli_plugin:Turn", "kwargs": {"rate": -0.1}}
    assert rows[0].config["env_kwargs"] == {"horizon": 2.0, "value_grid": [21, 51, 31]}
    assert main(args) == 0 and "0 computed, 2 reused" in capsys.readouterr().out

    assert main(["evaluate", "dubins", "--filter", "smooth", "--quiet"]) == 2
    assert "unknown filter 'smooth'" in capsys.readouterr().err
    assert main(["evaluate", "dubins", "--nominal", "nowhere.at_all:Policy", "--quiet"]) == 2
    assert "cannot import module 'nowhere.at_all'" in capsys.readouterr().err
    assert main(["evaluate", "dubins", "--filter", "lr", "--gamma", "2", "--quiet"]) == 2
    assert "got unexpected ['gamma']" in capsys.readouterr().err


@pytest.mark.slow  # two board runs (the quick end-to-end demo test is slow too)
def test_leaderboard_from_a_manifest_resumes(tmp_path, capsys):
    root = tmp_path / "boards"
    (root / "tiny").mkdir(parents=True)
    manifest = {
        "board": "tiny", "title": "Tiny board",
        "defaults": {"env_id": "dubins", "nominal": "zero", "episodes": 2,
                     "env_kwargs": {"value_grid": [21, 51, 31], "horizon": 2.0, "terminate_on_collision": False}},
        "quick": {"episodes": 1, "env_kwargs": {"horizon": 1.5}},
        "groups": [
            {"name": "main", "title": "Main", "figures": ["trajectories", "controls", "metrics"],
             "entries": [{"label": "free", "filter": "none"},
                         {"label": "SB gamma=2", "filter": "sb", "params": {"gamma": 2.0}},
                         {"label": "later", "filter": "lr", "blocked": "waiting for something"},
                         {"label": "agent", "nominal": "agent", "nominal_kwargs": {"path": "no-such-agent"}}]},
            {"name": "gamma", "title": "Gamma", "figures": ["gamma_sweep"], "baseline": "pi*",
             "entries": [{"label": "pi*", "filter": "reach"},
                         {"label": "SB gamma=2", "filter": "sb", "params": {"gamma": 2.0}},
                         {"label": "SB gamma=0.5", "filter": "sb", "params": {"gamma": 0.5}}]},
        ],
        "paper": [{"section": "V-E", "finding": "SB keeps a positive distance", "verdict": "holds", "why": "w",
                   "cells": [["main", "SB gamma=2", "success"], ["main", "later", "success"]]}],
    }
    (root / "tiny" / "manifest.json").write_text(json.dumps(manifest))
    assert main(["leaderboard", "tiny", "--quick", "--root", str(root), "--quiet"]) == 0
    board = root / "tiny" / "quick"  # a preview never replaces the full board
    readme = (board / "README.md").read_text()
    assert "| free | 0/1 |" in readme and "blocked: waiting for something" in readme
    # the paper's findings with the board's own numbers: the same cell as the group's table
    sb_row = next(line for line in readme.splitlines() if line.startswith("| SB gamma=2 |"))
    success = sb_row.split("|")[2].strip()
    assert (f"| V-E | SB keeps a positive distance | SB gamma=2 (main): success {success}; later (main): success "
            "not run | holds | w |") in readme
    assert "blocked: no trained agent 'no-such-agent'" in readme and "Reduced settings" in readme
    free = load_manifest(root / "tiny" / "manifest.json", quick=True).groups[0].entries[0]
    assert "Each entry as one command" in readme and free.config.command() in readme
    for name in ("tiny-main-trajectories.png", "tiny-main-controls.png", "tiny-main-metrics.png",
                 "tiny-gamma-gamma.png"):
        assert (board / "figures" / name).is_file(), name
    assert len(ResultStore(board / "results.jsonl").load()) == 4  # SB gamma=2 is shared by both groups
    assert "[Tiny board](tiny/quick/README.md)" in (root / "README.md").read_text()
    capsys.readouterr()
    assert main(["leaderboard", "tiny", "--quick", "--root", str(root), "--quiet", "--no-figures"]) == 0
    assert "0 computed, 4 reused" in capsys.readouterr().out
    # the full board goes next to the manifest, and the index then links it
    assert main(["leaderboard", "tiny", "--root", str(root), "--quiet", "--no-figures"]) == 0
    assert "8 computed, 0 reused" in capsys.readouterr().out
    assert len(ResultStore(root / "tiny" / "results.jsonl").load()) == 8
    assert len(ResultStore(board / "results.jsonl").load()) == 4
    assert "[Tiny board](tiny/README.md)" in (root / "README.md").read_text()
    # --recompute runs every episode again; --format parquet keeps the rows in results.parquet (and resumes)
    assert main(["leaderboard", "tiny", "--root", str(root), "--quiet", "--no-figures", "--recompute"]) == 0
    assert "8 computed, 0 reused" in capsys.readouterr().out
    pytest.importorskip("pyarrow")
    for expected in ("8 computed, 0 reused", "0 computed, 8 reused"):
        assert main(["leaderboard", "tiny", "--root", str(root), "--quiet", "--no-figures", "--format", "parquet"]) == 0
        assert expected in capsys.readouterr().out
    parquet_rows = ResultStore(root / "tiny" / "results.parquet").load()
    assert sorted(parquet_rows) == sorted(ResultStore(root / "tiny" / "results.jsonl").load())
    readme = (root / "tiny" / "README.md").read_text()
    assert "Raw rows: `results.parquet`" in readme and "hjgym leaderboard tiny --format parquet" in readme
    assert main(["leaderboard", "nope", "--root", str(root)]) == 2
    assert "boards under" in capsys.readouterr().err


@pytest.mark.parametrize("quick", [False, True])
def test_shipped_manifests_are_valid(quick):
    names = board_names(LEADERBOARDS, kind="evaluate")
    assert {"dubins", "blimp", "rocket"} <= set(names)
    for name in names:
        board = load_manifest(LEADERBOARDS / name / "manifest.json", quick=quick)
        assert board.groups and all(g.entries for g in board.groups)
    # the rocket's filters run on the shipped network: the learned V (the paper's choice) unless an
    # entry asks for the verified level, and the manifest says so in the labels
    rocket = load_manifest(LEADERBOARDS / "rocket" / "manifest.json", quick=quick)
    filtered = [e for g in rocket.groups for e in g.entries if e.config.filter.needs_value_function]
    assert filtered and not any(e.blocked for e in filtered)
    levels = {e.label: e.config.env_kwargs["value_level"] for e in filtered}
    assert {lvl for label, lvl in levels.items() if "verified" not in label} == {"learned"}
    assert {lvl for label, lvl in levels.items() if "verified" in label} == {"verified"}


def test_the_example_policy_runs_as_the_readme_says(monkeypatch, capsys):
    """examples/my_policy.py through hjgym evaluate, with the README's arguments (one short episode)."""
    examples = Path(__file__).resolve().parents[2] / "examples"
    monkeypatch.syspath_prepend(str(examples))
    for nominal in ("my_policy:GoToGoal", "my_policy:wiggle"):
        args = ["evaluate", "dubins", "--nominal", nominal, "--filter", "lr", "--episodes", "1", "--value-grid",
                "21,51,31", "--env-arg", "horizon=2.0", "--quiet"]
        if nominal.endswith("GoToGoal"):
            args[4:4] = ["--nominal-arg", "gain=2"]
        assert main(args) == 0, capsys.readouterr().err
        assert "LR" in capsys.readouterr().out


def test_a_manifest_runs_no_code_unless_allowed(tmp_path, capsys):
    """A manifest naming 'logging:FileHandler' with mode 'w' emptied a chosen file before: now the
    import path is refused unless its module is allowed, and an allowed class that makes no
    controller is refused before it is constructed."""
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    root = tmp_path / "boards"
    (root / "evil").mkdir(parents=True)
    manifest = {"board": "evil", "title": "Evil", "defaults": {"env_id": "dubins", "episodes": 1,
                                                               "env_kwargs": {"horizon": 0.5}},
                "groups": [{"name": "main", "title": "Main", "entries": [
                    {"label": "handler", "nominal": "logging:FileHandler",
                     "nominal_kwargs": {"filename": str(victim), "mode": "w"}, "filter": "none"}]}]}
    (root / "evil" / "manifest.json").write_text(json.dumps(manifest))
    assert main(["leaderboard", "evil", "--root", str(root), "--quiet", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "names the code 'logging:FileHandler'" in err and "--allow-code logging" in err
    assert load_manifest(root / "evil" / "manifest.json", allow_code=["logging"]).groups
    assert main(["leaderboard", "evil", "--root", str(root), "--quiet", "--no-figures", "--allow-code", "logging"]) == 2
    assert "not controllers" in capsys.readouterr().err
    assert victim.read_text() == "keep me"


@pytest.mark.parametrize("finding,message", [
    ({"cells": [["nogroup", "free", "success"]]}, "unknown group 'nogroup'"),
    ({"cells": [["main", "nobody", "success"]]}, "group 'main' has no entry 'nobody'"),
    ({"cells": [["main", "free", "speed"]]}, "unknown column 'speed'"),
    ({"cells": [["main", "free"]]}, "a cell is \\[group, entry label, column\\]"),
    ({"verdict": "maybe"}, "verdict must be one of"),
    ({"source": "x"}, "source"),
], ids=["group", "entry", "column", "cell-shape", "verdict", "unknown-key"])
def test_a_bad_paper_finding_names_what_is_wrong(tmp_path, finding, message):
    from hjgym.harness.specs import SpecError

    manifest = {"board": "tiny", "defaults": {"env_id": "dubins", "nominal": "zero"},
                "groups": [{"name": "main", "entries": [{"label": "free", "filter": "none"}]}],
                "paper": [{"section": "V", "finding": "f", "verdict": "holds", "why": "", "cells": []} | finding]}
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(manifest))
    with pytest.raises(SpecError, match=message):
        load_manifest(path)


def test_the_shipped_boards_paper_findings_name_their_cells():
    """Every shipped board's findings name cells of that board (load_manifest checks them)."""
    counts = {name: len(load_manifest(LEADERBOARDS / name / "manifest.json").settings["paper"])
              for name in board_names(LEADERBOARDS, kind="evaluate")}
    assert counts["blimp"] >= 8, counts
