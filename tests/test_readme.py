"""Every Python snippet of the README runs as written, each in a fresh namespace (its own imports),
and prints what its comments say."""

from __future__ import annotations

import contextlib
import io
import re
import sys
import types
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippets() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_its_snippets():
    assert len(_snippets()) == 6


@pytest.mark.slow
@pytest.mark.parametrize("index", range(6), ids=["value_function", "wrapper", "own_problem", "air3d", "reach_avoid",
                                                 "jax_loop"])
def test_readme_snippet_runs_as_written(index, envs_cache, monkeypatch):
    monkeypatch.setenv("HJGYM_CACHE_DIR", str(envs_cache))
    code = _snippets()[index]
    module = types.ModuleType(f"readme_snippet_{index}")  # a module of its own, as a user's script
    monkeypatch.setitem(sys.modules, module.__name__, module)  # (dataclasses look their module up)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, f"README.md snippet {index}", "exec"), module.__dict__)  # noqa: S102
    printed = out.getvalue()
    assert printed.strip(), "every snippet shows its result"
    if index in (2, 3, 4):  # the own problem, Air3D and reach-avoid print a value their comments say is <= 0
        assert float(printed.split()[-1].strip("[]")) <= 0, printed
    if index == 5:  # the filtered jitted episodes: no collision, and the filter did act
        violations, intervened = (float(v) for v in printed.split())
        assert violations == 0 and 0.05 < intervened < 0.95, printed
