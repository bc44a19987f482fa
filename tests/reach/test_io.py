"""Saving and verified loading of value functions, fingerprints, and the problem cache."""

from __future__ import annotations

import io as _io
import json
import math
import os
import warnings
from dataclasses import replace

import numpy as np
import pytest

from hjgym import _files, problems
from hjgym._files import ValueFunctionFileError
from hjgym.dynamics import Dubins3D
from hjgym.problems import ReachProblem
from hjgym.reach import Convergence, Grid, GridValueFunction, SolverSettings
from hjgym.reach.grid import io
from hjgym.sets import Sphere

GRID = Grid((0.0, -1.0), (1.0, 2.0), (5, 6))


def small_vf():
    rng = np.random.default_rng(0)
    return GridValueFunction(GRID, rng.standard_normal((2, 5, 6)), [0.0, 1.5],
                             metadata={"mode": "safety", "stats": {"steps": 3}, "nested": [1, 2.5, None]})


def assert_same(a, b, recomputed=False):
    """Identical value functions; a recomputed one differs only in its timing statistics."""
    np.testing.assert_array_equal(np.asarray(a.values), np.asarray(b.values))
    np.testing.assert_array_equal(np.asarray(a.times), np.asarray(b.times))
    assert a.grid == b.grid
    if recomputed:
        strip = [{**m, "stats": {**m["stats"], "wall_time_s": None}} for m in (a.metadata, b.metadata)]
        assert strip[0] == strip[1]
    else:
        assert a.metadata == b.metadata
    assert a.is_time_invariant == b.is_time_invariant


def test_round_trip(tmp_path):
    vf = small_vf()
    path = io.save(vf, tmp_path / "sub" / "v.npz", fingerprint="f" * 64)
    assert path == tmp_path / "sub" / "v.npz" and path.exists()
    assert sorted(p.name for p in path.parent.iterdir()) == ["v.npz"]  # no temporary file left behind
    loaded = io.load(path)
    assert_same(vf, loaded)
    assert not loaded.is_time_invariant
    assert io.load(path, expected_fingerprint="f" * 64).metadata == vf.metadata
    # constructor options are passed through
    clamp = io.load(path, out_of_domain="clamp", gradient_scheme="left")
    assert (clamp.out_of_domain, clamp.gradient_scheme) == ("clamp", "left")
    # a periodic grid and a time-invariant value function round-trip too
    grid = Grid((0.0, -math.pi), (1.0, math.pi), (4, 8), periodic_dims=(1,))
    vf2 = GridValueFunction(grid, np.ones((4, 8)), [0.0], time_invariant=True)
    assert_same(vf2, io.load(io.save(vf2, tmp_path / "p.npz")))


def test_overwrite_is_atomic_and_replaces(tmp_path):
    path = tmp_path / "v.npz"
    io.save(small_vf(), path)
    other = GridValueFunction(GRID, np.zeros((5, 6)), [0.0])
    io.save(other, path)
    assert_same(other, io.load(path))


def test_wrong_fingerprint_raises(tmp_path):
    path = io.save(small_vf(), tmp_path / "v.npz", fingerprint="a" * 64)
    with pytest.raises(ValueFunctionFileError, match="another problem"):
        io.load(path, expected_fingerprint="b" * 64)
    unfingerprinted = io.save(small_vf(), tmp_path / "w.npz")
    with pytest.raises(ValueFunctionFileError, match="another problem"):
        io.load(unfingerprinted, expected_fingerprint="b" * 64)


def load_outcome(path, reference):
    """'error' for a ValueFunctionFileError, 'same' when the file still loads to identical content."""
    try:
        vf = io.load(path)
    except ValueFunctionFileError:
        return "error"
    assert_same(vf, reference)
    return "same"


@pytest.mark.slow  # 4 s on 2 cores: past the fast loop's budget of 3 s a test
def test_every_flipped_byte_is_detected_or_harmless(tmp_path):
    """Flip each byte of a file (and every fifth one completely): loading raises ValueFunctionFileError (never
    another exception) or, for bytes zip does not use (timestamps, ...), gives the same content."""
    vf = small_vf()
    data = io.save(vf, tmp_path / "v.npz").read_bytes()
    bad = tmp_path / "bad.npz"
    outcomes = {"error": 0, "same": 0}
    for mask, positions in ((0x01, range(len(data))), (0xFF, range(0, len(data), 5))):
        for i in positions:
            b = bytearray(data)
            b[i] ^= mask
            bad.write_bytes(bytes(b))
            outcomes[load_outcome(bad, vf)] += 1
    assert outcomes["error"] > 0.7 * sum(outcomes.values())


def test_flipped_bytes_in_the_arrays_are_detected(tmp_path):
    vf = small_vf()
    data = io.save(vf, tmp_path / "v.npz").read_bytes()
    start = data.index(np.asarray(vf.values).tobytes()[:16])
    bad = tmp_path / "bad.npz"
    for i in (start, start + 7, start + 100):
        b = bytearray(data)
        b[i] ^= 0x40
        bad.write_bytes(bytes(b))
        with pytest.raises(ValueFunctionFileError, match="corrupted"):
            io.load(bad)


def test_truncated_files_raise(tmp_path):
    data = io.save(small_vf(), tmp_path / "v.npz").read_bytes()
    bad = tmp_path / "bad.npz"
    for n in [*range(0, len(data) - 64, 5), *range(len(data) - 64, len(data))]:
        bad.write_bytes(data[:n])
        with pytest.raises(ValueFunctionFileError):
            io.load(bad)


@pytest.mark.parametrize("size", [0, 1, 22, 100, 5000])
def test_junk_and_missing_files_raise(tmp_path, size):
    bad = tmp_path / "junk.npz"
    bad.write_bytes(np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes())
    with pytest.raises(ValueFunctionFileError):
        io.load(bad)
    with pytest.raises(ValueFunctionFileError, match="no value-function file"):
        io.load(tmp_path / "missing.npz")


def rewrite(path, **changes):
    """Rewrite a value-function archive with some members replaced (a valid zip, so no CRC error)."""
    with np.load(path) as archive:
        members = {k: archive[k] for k in archive.files}
    members.update(changes)
    buffer = _io.BytesIO()
    np.savez(buffer, **members)
    path.write_bytes(buffer.getvalue())


def header_of(path):
    with np.load(path) as archive:
        return json.loads(bytes(archive["header"]).decode())


def test_tampered_but_well_formed_files_raise(tmp_path):
    vf = small_vf()
    path = io.save(vf, tmp_path / "v.npz")
    rewrite(path, values=np.asarray(vf.values) + 1e-3)  # values changed, checksum not
    with pytest.raises(ValueFunctionFileError, match="checksum"):
        io.load(path)
    path = io.save(vf, tmp_path / "v.npz")
    rewrite(path, times=np.array([0.0, 2.0], np.float32))
    with pytest.raises(ValueFunctionFileError, match="checksum"):
        io.load(path)
    path = io.save(vf, tmp_path / "v.npz")
    header = header_of(path)
    header["format"] = io.FORMAT_VERSION + 1
    rewrite(path, header=np.frombuffer(json.dumps(header).encode(), np.uint8))
    with pytest.raises(ValueFunctionFileError, match="format"):
        io.load(path)
    path = io.save(vf, tmp_path / "v.npz")
    with np.load(path) as archive:
        members = {k: archive[k] for k in archive.files if k != "header"}
    buffer = _io.BytesIO()
    np.savez(buffer, **members)
    path.write_bytes(buffer.getvalue())
    with pytest.raises(ValueFunctionFileError):
        io.load(path)


def test_an_edited_header_is_caught(tmp_path):
    """The header's grid, time_invariant and metadata are covered by its own SHA-256: an edited
    grid.hi with the fingerprint intact moved V at a state and loaded silently before."""
    vf = small_vf()
    for edit in (lambda h: h["grid"]["hi"].__setitem__(0, h["grid"]["hi"][0] * 0.8),
                 lambda h: h.__setitem__("time_invariant", not h["time_invariant"]),
                 lambda h: h["metadata"].__setitem__("note", "edited")):
        path = io.save(vf, tmp_path / "v.npz")
        header = header_of(path)
        edit(header)
        rewrite(path, header=np.frombuffer(json.dumps(header).encode(), np.uint8))
        with pytest.raises(ValueFunctionFileError, match="checksum"):
            io.load(path)
    # and with both checksums recomputed, the grid is still compared with the problem's
    path = io.save(vf, tmp_path / "v.npz")
    other = Grid(vf.grid.lo, tuple(h * 0.8 for h in vf.grid.hi), vf.grid.shape, vf.grid.periodic_dims)
    io.save(GridValueFunction(other, vf.values, vf.times, vf.time_invariant, vf.metadata), path)
    with pytest.raises(ValueFunctionFileError, match="not the problem's"):
        io.load(path, expected_grid=vf.grid)
    assert io.load(path, expected_grid=other).grid.describe() == other.describe()


# ---- fingerprints ----------------------------------------------------------------------------------------


def small_problem(**changes) -> ReachProblem:
    grid = Grid((-1.5, -1.5, -math.pi), (1.5, 1.5, math.pi), (21, 21, 16), periodic_dims=(2,))
    base = ReachProblem("tiny", Dubins3D.with_turn_rate(1.0, speed=1.0), grid, Sphere((0.0, 0.0), 0.55, dims=(0, 1)),
                        horizon=0.5, mode="safety", settings=SolverSettings(scheme="eno2", integrator="rk2"))
    return replace(base, **changes)


def test_fingerprint_is_deterministic_and_sensitive():
    fp = small_problem().fingerprint()
    assert fp == small_problem().fingerprint() and len(fp) == 64
    variants = {
        "speed": small_problem(dynamics=Dubins3D.with_turn_rate(1.0, speed=1.01)),
        "turn rate": small_problem(dynamics=Dubins3D.with_turn_rate(0.9, speed=1.0)),
        "grid": small_problem().with_grid((21, 23, 16)),
        "domain": small_problem(grid=Grid((-1.5, -1.5, -math.pi), (1.6, 1.5, math.pi), (21, 21, 16), (2,))),
        "target": small_problem(target=Sphere((0.0, 0.0), 0.6, dims=(0, 1))),
        "target centre": small_problem(target=Sphere((0.1, 0.0), 0.55, dims=(0, 1))),
        "horizon": small_problem(horizon=0.6),
        "mode": small_problem(mode="liveness"),
        "convergence": small_problem(convergence=Convergence(1e-3, 0.1)),
        "times": small_problem(times=3),
        "settings": small_problem(settings=SolverSettings(scheme="eno2", integrator="rk2", cfl=0.5)),
        "accuracy": small_problem().with_accuracy("low"),
    }
    fingerprints = {name: p.fingerprint() for name, p in variants.items()}
    for name, other in fingerprints.items():
        assert other != fp, name
    assert len(set(fingerprints.values())) == len(fingerprints)
    assert _files.fingerprint({"a": 1, "b": [1, 2]}) == _files.fingerprint({"b": [1, 2], "a": 1})


def test_with_accuracy_keeps_the_other_settings():
    p = small_problem(settings=SolverSettings(cfl=0.5, semantics="hj_reachability")).with_accuracy("high")
    assert (p.settings.scheme, p.settings.integrator, p.settings.cfl, p.settings.semantics) == (
        "weno3", "rk3", 0.5, "hj_reachability")
    with pytest.raises(ValueError, match="grid shape"):
        small_problem().with_grid((21, 21))


# ---- the cache ---------------------------------------------------------------------------------------------


class SolveCounter:
    def __init__(self, monkeypatch):
        self.calls = 0
        original = ReachProblem.solve

        def counting(problem, progress=True):
            self.calls += 1
            return original(problem, progress=False)

        monkeypatch.setattr(ReachProblem, "solve", counting)


def forbid_solve(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("solve was called: the cache was not used")

    monkeypatch.setattr(ReachProblem, "solve", fail)


def cached_files(folder):
    """The cache files in ``folder`` (not the ``.lock`` files of `hjgym._files.fill_lock`)."""
    return sorted(p.name for p in folder.iterdir() if p.suffix != ".lock")


def test_value_function_computes_once_then_loads(tmp_path, monkeypatch):
    counter = SolveCounter(monkeypatch)
    problem = small_problem()
    first = problems.value_function(problem, directory=tmp_path, progress=False)
    assert counter.calls == 1
    files = cached_files(tmp_path)
    assert files == [f"tiny-{problem.fingerprint()[:16]}.npz"]
    forbid_solve(monkeypatch)
    second = problems.value_function(problem, directory=tmp_path, progress=False, out_of_domain="clamp")
    assert_same(first, second)
    assert second.out_of_domain == "clamp"
    # a different problem is a different file, and is computed
    monkeypatch.undo()
    counter = SolveCounter(monkeypatch)
    problems.value_function(small_problem(horizon=0.4), directory=tmp_path, progress=False)
    assert counter.calls == 1 and len(cached_files(tmp_path)) == 2
    # recompute=True ignores the cache
    problems.value_function(problem, directory=tmp_path, progress=False, recompute=True)
    assert counter.calls == 2


def corrupt_data(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x55
    path.write_bytes(bytes(data))


def set_encryption_flag(path):
    """Mark the first member 'encrypted' in the zip central directory (zipfile: RuntimeError)."""
    data = bytearray(path.read_bytes())
    data[data.index(b"PK\x01\x02") + 8] |= 0x01
    path.write_bytes(bytes(data))


def truncate(path):
    path.write_bytes(path.read_bytes()[:100])


@pytest.mark.parametrize("damage", [corrupt_data, set_encryption_flag, truncate])
def test_corrupted_cache_is_reported_and_recomputed(tmp_path, monkeypatch, damage):
    problem = small_problem()
    reference = problems.value_function(problem, directory=tmp_path, progress=False)
    (path,) = tmp_path.glob("*.npz")
    damage(path)
    counter = SolveCounter(monkeypatch)
    with pytest.warns(RuntimeWarning, match="recomputing"):
        again = problems.value_function(problem, directory=tmp_path, progress=False)
    assert counter.calls == 1
    assert_same(reference, again, recomputed=True)
    # the file was rewritten: the next call loads it silently
    forbid_solve(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_same(again, problems.value_function(problem, directory=tmp_path, progress=False))


def test_cache_file_of_another_problem_is_not_used(tmp_path, monkeypatch):
    """A file at the expected path with another fingerprint (e.g. a 16-hex prefix collision)."""
    problem = small_problem()
    path = tmp_path / f"tiny-{problem.fingerprint()[:16]}.npz"
    io.save(GridValueFunction(problem.grid, np.zeros(problem.grid.shape), [0.0]), path, fingerprint="0" * 64)
    counter = SolveCounter(monkeypatch)
    with pytest.warns(RuntimeWarning, match="another problem"):
        vf = problems.value_function(problem, directory=tmp_path, progress=False)
    assert counter.calls == 1
    assert np.any(np.asarray(vf.values) != 0)


def test_cache_dir_follows_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("HJGYM_CACHE_DIR", str(tmp_path / "cache"))
    assert problems.cache_dir() == tmp_path / "cache"
    monkeypatch.delenv("HJGYM_CACHE_DIR")
    assert "hjgym" in str(problems.cache_dir())


@pytest.mark.slow
def test_named_dubins_problem_on_a_small_grid(tmp_path, monkeypatch):
    vf = problems.value_function("dubins", grid_shape=(21, 51, 16), directory=tmp_path, progress=False)
    assert vf.grid.shape == (21, 51, 16)
    assert vf.metadata["mode"] == "safety"
    assert 0.0 < vf.brt_fraction() < 1.0
    # near the walls and inside obstacles is unsafe, the start state of the layout is safe
    lay = problems.DUBINS_LAYOUT
    assert float(vf.value(np.array([*lay.start[:2], lay.start[2]]))) > 0
    assert float(vf.value(np.array([lay.circles[0][0], lay.circles[0][1], 0.0]))) < 0
    forbid_solve(monkeypatch)
    assert_same(vf, problems.value_function("dubins", grid_shape=(21, 51, 16), directory=tmp_path, progress=False))


def test_unknown_problem_lists_names():
    with pytest.raises(ValueError, match=r"unknown problem 'car'.*blimp.*dubins"):
        problems.get_problem("car")


def test_written_files_respect_the_umask(tmp_path):
    """mkstemp makes 0600 files; what the library writes gets a new file's usual permissions."""
    old = os.umask(0o027)
    try:
        _files.atomic_write_bytes(tmp_path / "a.bin", b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "a.bin").stat().st_mode & 0o777 == 0o640


def test_a_grid_shape_that_is_not_integers_is_named():
    with pytest.raises(ValueError, match=r"dubins: a grid shape is 3 integers >= 3.*got '41,101,61'"):
        problems.get_problem("dubins").with_grid("41,101,61")
    with pytest.raises(ValueError, match="must have 3 entries"):
        problems.get_problem("dubins").with_grid((41, 101))


_FILL = """
import os, sys, time
from hjgym._files import atomic_write_bytes, fill_lock
path, log, ready = sys.argv[1], sys.argv[2], sys.argv[3]
open(os.path.join(ready, str(os.getpid())), "w").close()
while len(os.listdir(ready)) < 3:  # all three started: they reach the cache at the same moment
    time.sleep(0.01)
with fill_lock(path):
    if not os.path.exists(path):
        with open(log, "a") as f:
            f.write(f"{os.getpid()}\\n")
        time.sleep(1.5)  # long enough that, unlocked, every process has looked before one writes
        atomic_write_bytes(path, b"result")
"""


@pytest.mark.slow
def test_processes_filling_one_cache_file_at_once_compute_it_once(tmp_path):
    """`fill_lock`: three processes that each would compute a missing file, started together,
    compute it once (the others wait and find it); the solve and safe-level caches take it."""
    import inspect
    import shutil
    import subprocess
    import sys

    from hjgym.filters import level
    from hjgym.problems import grid

    def run(script):
        ready = tmp_path / "ready"
        shutil.rmtree(ready, ignore_errors=True)
        ready.mkdir()
        procs = [subprocess.Popen([sys.executable, "-c", script, str(path), str(log), str(ready)]) for _ in range(3)]
        assert [p.wait(timeout=60) for p in procs] == [0, 0, 0]

    path, log = tmp_path / "result.bin", tmp_path / "computed.txt"
    run(_FILL)
    assert path.read_bytes() == b"result" and len(log.read_text().split()) == 1, log.read_text()
    # without the lock each process would compute: the same script with fill_lock a no-op
    path.unlink()
    log.unlink()
    run(_FILL.replace("with fill_lock(path):", "if True:"))
    assert len(log.read_text().split()) == 3
    for fn in (grid.load_or_solve, level.cached_safe_level):
        assert "io.fill_lock(path)" in inspect.getsource(fn)


@pytest.mark.slow  # 6 s on 2 cores: past the fast loop's budget of 3 s a test
def test_solve_command_says_whether_it_solved_or_loaded(tmp_path, capsys):
    from hjgym.cli import main

    # --step 0: no safe level (tests/envs/test_dubins_moving.py checks the one it prints)
    args = ["solve", "dubins", "--grid", "11,21,11", "--cache-dir", str(tmp_path), "--quiet", "--step", "0"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "solved and cached in" in out and "level" not in out
    assert main(args) == 0
    assert "loaded from" in capsys.readouterr().out
    assert main(["solve", "dubins", "--grid", "11,21", "--cache-dir", str(tmp_path), "--quiet"]) == 2
    assert "must have 3 entries" in capsys.readouterr().err


def test_a_failed_cache_write_returns_the_solve_with_a_warning(tmp_path, monkeypatch):
    """A read-only or full cache folder: the solve is returned with a warning, not thrown away by a
    PermissionError (simulated: the tests may run as root, who can write anywhere)."""
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(_files, "atomic_write_bytes", refuse)
    with pytest.warns(RuntimeWarning, match="could not be cached"):
        vf = problems.value_function(small_problem(), directory=tmp_path, progress=False)
    assert vf.values.shape[1:] == small_problem().grid.shape and not cached_files(tmp_path)


def test_the_fingerprint_evaluates_the_target_once_per_target_and_grid(monkeypatch):
    """Fingerprinting evaluated l(x) on the whole grid every time (1-3 s per gym.make with a filter at
    the paper's grids): now once per (target, grid) in a process, with the same fingerprint."""
    calls = []
    from hjgym.problems import grid as gp

    original = gp.evaluate_target
    monkeypatch.setattr(gp, "evaluate_target", lambda target, grid: calls.append(1) or original(target, grid))
    monkeypatch.setattr(gp, "_TARGET_DIGESTS", {})
    first = small_problem().fingerprint()
    assert small_problem().fingerprint() == first and len(calls) == 1  # a new, equal problem object
    moved = small_problem(target=Sphere((0.1, 0.0), 0.55, dims=(0, 1)))
    assert moved.fingerprint() != first and len(calls) == 2
    assert small_problem().with_grid((21, 21, 18)).fingerprint() != first and len(calls) == 3
