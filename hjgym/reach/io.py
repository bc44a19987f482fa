"""Fingerprints, atomic saving and verified loading of value functions.

A value-function file is one ``.npz`` archive: the arrays (values, times) and a JSON header with
the grid, the solve's metadata, the fingerprint of the problem that produced it and a SHA-256 of
the arrays. It is written to a temporary file in the same folder, flushed to disk and renamed
into place, so a reader sees either the old file or the whole new one. `load` checks the
checksum and, when asked, the fingerprint; any mismatch raises `ValueFunctionFileError`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import jax
import numpy as np

from hjgym.reach.grid.grid import Grid

__all__ = ["FORMAT_VERSION", "ValueFunctionFileError", "atomic_write_bytes", "describe_pytree", "dynamics_fingerprint",
           "fingerprint", "load", "save"]

#: bump when the file layout or the solver's numerics change, so old caches are not reused
FORMAT_VERSION = 1


class ValueFunctionFileError(ValueError):
    """A value-function file is missing, corrupted, or was produced by another problem."""


def describe_pytree(tree) -> dict:
    """A JSON-able description of a pytree: its structure and every leaf's values."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return {
        "type": f"{type(tree).__module__}.{type(tree).__qualname__}",
        "treedef": str(treedef),
        "leaves": [np.asarray(leaf).astype(np.float64).round(12).tolist() for leaf in leaves],
    }


def dynamics_fingerprint(dynamics) -> str:
    """The fingerprint of a Dynamics object alone (its type, structure and parameter values): a
    value function's metadata records the one it was solved for, so a filter can tell when its own
    model is another."""
    return fingerprint({"dynamics": describe_pytree(dynamics)})


def fingerprint(spec: dict) -> str:
    """SHA-256 of the canonical JSON of ``spec`` (with the format version)."""
    payload = json.dumps({"format": FORMAT_VERSION, **spec}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(payload.encode()).hexdigest()


def array_digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _umask() -> int:
    try:  # Linux states it; reading it elsewhere means setting it for a moment
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename), with the permissions
    of a newly created file under the process's umask (mkstemp alone would leave 0600)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save(vf, path: str | os.PathLike, fingerprint: str | None = None) -> Path:
    """Save a `GridValueFunction` to ``path`` atomically; returns the path."""
    import io

    values = np.asarray(vf.values, dtype=np.float32)
    times = np.asarray(vf.times, dtype=np.float32)
    header = {
        "format": FORMAT_VERSION,
        "kind": "grid",
        "fingerprint": fingerprint,
        "grid": vf.grid.describe(),
        "time_invariant": vf.time_invariant,
        "metadata": vf.metadata,
        "sha256": array_digest(values, times),
    }
    buffer = io.BytesIO()
    np.savez(buffer, values=values, times=times, header=np.frombuffer(json.dumps(header).encode(), np.uint8))
    atomic_write_bytes(path, buffer.getvalue())
    return Path(path)


def load(path: str | os.PathLike, expected_fingerprint: str | None = None, **options):
    """Load a `GridValueFunction`, verifying the file; ``options`` go to its constructor."""
    from hjgym.reach.value_function import GridValueFunction

    path = Path(path)
    if not path.exists():
        raise ValueFunctionFileError(f"no value-function file at {path}")
    try:
        with np.load(path, allow_pickle=False) as archive:
            header = json.loads(bytes(archive["header"]).decode())
            values = archive["values"]
            times = archive["times"]
    except Exception as exc:  # a damaged archive fails in many ways: zipfile also raises RuntimeError
        # (a set encryption flag) and NotImplementedError (an unknown compression method)
        raise ValueFunctionFileError(f"value-function file {path} is unreadable or corrupted: {exc}") from exc
    if header.get("format") != FORMAT_VERSION:
        raise ValueFunctionFileError(
            f"value-function file {path} has format {header.get('format')!r}; expected {FORMAT_VERSION}")
    if array_digest(values, times) != header.get("sha256"):
        raise ValueFunctionFileError(f"value-function file {path} is corrupted: its checksum does not match")
    if expected_fingerprint is not None and header.get("fingerprint") != expected_fingerprint:
        raise ValueFunctionFileError(
            f"value-function file {path} was computed for another problem (fingerprint "
            f"{str(header.get('fingerprint'))[:12]}..., expected {expected_fingerprint[:12]}...)")
    try:
        g = header["grid"]
        grid = Grid(g["lo"], g["hi"], tuple(g["shape"]), tuple(g["periodic_dims"]))
        time_invariant, metadata = header["time_invariant"], header["metadata"]
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueFunctionFileError(f"value-function file {path} has a malformed header: {exc!r}") from exc
    return GridValueFunction(grid, values, times, time_invariant, metadata, **options)
