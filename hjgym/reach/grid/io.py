"""The grid value-function file: an archive (`hjgym._files`) of kind ``"grid"``: values, times,
and a header with the grid, the solve's metadata and the fingerprint of the problem that produced
it. `load` checks both checksums and, when asked, the fingerprint and the grid."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from hjgym._files import FORMAT_VERSION, ValueFunctionFileError, read_archive, write_archive
from hjgym.reach.grid.grid import Grid
from hjgym.reach.grid.value_function import GridValueFunction

__all__ = ["load", "save"]


def save(vf, path: str | os.PathLike, fingerprint: str | None = None) -> Path:
    """Save a `GridValueFunction` to ``path`` atomically (`write_archive`); returns the path."""
    header = {
        "format": FORMAT_VERSION,
        "kind": "grid",
        "fingerprint": fingerprint,
        "grid": vf.grid.describe(),
        "time_invariant": vf.time_invariant,
        "metadata": vf.metadata,
    }
    arrays = {"values": np.asarray(vf.values, dtype=np.float32), "times": np.asarray(vf.times, dtype=np.float32)}
    return write_archive(path, header, arrays)


def load(path: str | os.PathLike, expected_fingerprint: str | None = None, expected_grid: Grid | None = None,
         **options):
    """Load a `GridValueFunction`, verifying the file (`read_archive`: the arrays' and the header's
    SHA-256, so an edited grid or metadata is caught like an edited value), and when asked its
    fingerprint and its grid; ``options`` go to its constructor."""
    header, arrays = read_archive(path, "grid", "value-function file")
    if expected_fingerprint is not None and header.get("fingerprint") != expected_fingerprint:
        raise ValueFunctionFileError(
            f"value-function file {path} was computed for another problem (fingerprint "
            f"{str(header.get('fingerprint'))[:12]}..., expected {expected_fingerprint[:12]}...)")
    try:
        g = header["grid"]
        grid = Grid(g["lo"], g["hi"], tuple(g["shape"]), tuple(g["periodic_dims"]))
        time_invariant, metadata = header["time_invariant"], header["metadata"]
        values, times = arrays["values"], arrays["times"]
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueFunctionFileError(f"value-function file {path} has a malformed header: {exc!r}") from exc
    if expected_grid is not None and grid.describe() != expected_grid.describe():
        raise ValueFunctionFileError(f"value-function file {path} holds the grid {grid.describe()}, not the "
                                     f"problem's {expected_grid.describe()}")
    if values.shape[1:] != tuple(grid.shape):
        raise ValueFunctionFileError(f"value-function file {path}: values of shape {values.shape[1:]} on a grid of "
                                     f"shape {tuple(grid.shape)}")
    return GridValueFunction(grid, values, times, time_invariant, metadata, **options)
