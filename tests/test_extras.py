"""A missing optional extra stops a command before it starts work, with the exact install line."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from hjgym import _extras
from hjgym._extras import EXTRAS, MissingExtra, install_line, require


def _hide(monkeypatch, *modules):
    real = importlib.util.find_spec
    monkeypatch.setattr(_extras, "_find_spec", lambda name: None if name in modules else real(name))


def test_install_lines_name_the_extra_and_cpu_torch_for_rl():
    assert install_line("plot") == "pip install 'hjgym[plot]'"
    assert install_line("rl").startswith("pip install torch --index-url https://download.pytorch.org/whl/cpu && ")
    assert install_line("rl").endswith("pip install 'hjgym[rl]'")
    with pytest.raises(ValueError, match="unknown extra 'gpu'.*parquet"):
        install_line("gpu")
    for extra in EXTRAS:  # the dev install has them all (CI installs .[dev])
        require(extra)


def test_missing_extra_names_what_needs_it(monkeypatch):
    _hide(monkeypatch, "stable_baselines3")
    with pytest.raises(MissingExtra, match=r"hjgym train needs the 'rl' extra \(stable_baselines3 not installed\)"):
        require("rl", "hjgym train")
    assert issubclass(MissingExtra, ImportError)


def test_train_and_solve_plot_stop_at_once_with_the_line(monkeypatch, capsys):
    from hjgym.cli import main

    _hide(monkeypatch, "stable_baselines3", "matplotlib")
    assert main(["train", "dubins", "--steps", "64"]) == 2
    err = capsys.readouterr().err
    assert "hjgym train: hjgym train needs the 'rl' extra" in err and "download.pytorch.org/whl/cpu" in err
    assert main(["solve", "dubins", "--grid", "11,11,11", "--plot", "x.png"]) == 2
    assert "pip install 'hjgym[plot]'" in capsys.readouterr().err
    assert main(["train-board", "no-such-manifest.json"]) == 2  # the extra is named before the file is read
    assert "hjgym train-board needs the 'rl' extra" in capsys.readouterr().err


def test_leaderboard_html_stops_before_any_board_runs(monkeypatch, capsys, tmp_path):
    from hjgym.cli import main

    _hide(monkeypatch, "markdown")
    assert main(["leaderboard", "no-such-board", "--html", str(tmp_path / "site")]) == 2
    assert "--html (the boards' web pages) needs the 'site' extra" in capsys.readouterr().err
    assert not (tmp_path / "site").exists()


def test_leaderboard_all_skips_the_training_board_without_the_rl_extra(monkeypatch, capsys, tmp_path):
    import shutil

    from hjgym.cli import main

    root = tmp_path / "boards"
    leaderboards = Path(__file__).resolve().parents[1] / "leaderboards"
    shutil.copytree(leaderboards / "training_under_filter", root / "training_under_filter")
    _hide(monkeypatch, "stable_baselines3")
    assert main(["leaderboard", "all", "--root", str(root), "--quiet"]) == 0
    assert "training_under_filter: train-then-evaluate, skipped: hjgym train-board needs the 'rl' extra" in \
        capsys.readouterr().out
    assert main(["leaderboard", "training_under_filter", "--root", str(root), "--quiet"]) == 2  # named: an error
    assert "needs the 'rl' extra" in capsys.readouterr().err


def test_an_agent_entry_fails_before_any_episode(monkeypatch):
    from hjgym.harness.rows import EvalConfig
    from hjgym.harness.sweep import sweep

    _hide(monkeypatch, "stable_baselines3")
    config = EvalConfig.make("hjgym/DubinsClutter-v0", "agent", "none", nominal_kwargs={"path": "dubins-ppo-none"},
                             episodes=1)
    with pytest.raises(MissingExtra, match="agent nominal.*'rl' extra"):
        sweep([config])


def test_parquet_store_and_demo_figures_need_their_extras(monkeypatch, tmp_path):
    from hjgym.boards.demo import run_demo
    from hjgym.harness.rows import ResultStore

    _hide(monkeypatch, "pyarrow", "matplotlib")
    with pytest.raises(MissingExtra, match="parquet"):
        ResultStore(tmp_path / "rows.parquet")
    with pytest.raises(MissingExtra, match="demo's figures.*--no-figures"):
        run_demo(tmp_path / "demo", quick=True)


def test_every_command_option_has_help_and_no_rst():
    """Each option of each hjgym command says what it is (and its default, where it has one); the
    help is plain text, not the docstrings' RST."""
    import argparse

    from hjgym.cli import build_parser

    parser = build_parser()
    assert "``" not in parser.format_help()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, command in sub.choices.items():
        bare = [a.dest for a in command._actions if not a.help and not isinstance(a, argparse._HelpAction)]
        assert not bare, f"hjgym {name}: options without help {bare}"
        text = command.format_help()
        assert "``" not in text, name
    assert "(default: 10)" not in sub.choices["evaluate"].format_help()  # None defaults are not printed
    assert "where the episodes run (default: local)" in " ".join(sub.choices["evaluate"].format_help().split())
