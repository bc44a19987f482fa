"""The package's layers (pyproject.toml's [tool.importlinter] contracts): no import from a lower
layer to a higher one, in-function imports included; no import cycle among siblings; the core
never imports gymnasium or torch."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept(capsys, monkeypatch):
    from importlinter.cli import EXIT_STATUS_SUCCESS, lint_imports

    monkeypatch.chdir(ROOT)
    status = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True, no_logo=True)
    out = capsys.readouterr().out
    assert status == EXIT_STATUS_SUCCESS, out
    assert "0 broken" in out and "3 kept" in out, out
