"""Progress bars off a terminal: a few plain lines, and a converged solve ends its bar at 100%."""

from __future__ import annotations

import io
import math
import time

import pytest

from hjgym._progress import progress_bar


@pytest.mark.parametrize("mininterval", [None, 0.0, 1.0], ids=lambda v: f"mininterval={v}")
def test_off_a_terminal_the_bar_is_a_few_plain_lines(mininterval, monkeypatch):
    """Also when the caller asks a terminal's redraw rate (the safe level's bar asks 1 s)."""
    clock = [0.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])  # the plain lines' clock
    monkeypatch.setattr("tqdm.std.time", lambda: clock[0])  # tqdm's
    out = io.StringIO()
    extra = {} if mininterval is None else {"mininterval": mininterval}
    bar = progress_bar(total=1000, desc="work", unit="it", file=out, **extra)
    for _ in range(1000):
        clock[0] += 0.02  # 20 s in all
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert 1 <= len(lines) <= 3, lines
    assert "100%" in lines[-1] and "1000/1000" in lines[-1]


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_a_solve_that_converges_early_ends_its_bar_there(capsys):
    from hjgym.dynamics import Dubins3D
    from hjgym.reach import Grid, solve
    from hjgym.reach.grid.solver import Convergence
    from hjgym.sets import Sphere

    grid = Grid((-1.5, -1.5, -math.pi), (1.5, 1.5, math.pi), (21, 21, 15), periodic_dims=(2,))
    vf = solve(Dubins3D.with_turn_rate(1.0, speed=1.0), grid, Sphere((0.0, 0.0), 0.5, dims=(0, 1)), 20.0, "safety",
               convergence=Convergence(tol=1e-3, window=0.1, band=0.05), progress=True, description="probe")
    converged = vf.metadata["stats"]["converged_at"]
    assert converged is not None and converged < 20.0
    err = capsys.readouterr().err
    assert "\r" not in err and len(err.splitlines()) <= 4
    assert "100%" in err.splitlines()[-1] and "converged" in err.splitlines()[-1]
