"""The files hjgym writes: fingerprints, atomic writes and the one archive format.

One archive format for every file hjgym writes with arrays (`write_archive`, `read_archive`): an
``.npz`` of the arrays and a JSON header carrying the format, the kind, the arrays' SHA-256 and the
header's own SHA-256. It is written to a temporary file in the same folder, flushed to disk and
renamed into place (`atomic_write_bytes`, which every other file hjgym writes goes through too), so
a reader sees either the old file or the whole new one, and read without pickle; any mismatch
raises `ValueFunctionFileError`. Each kind's own layout lives with its owner: grid value functions
in `hjgym.reach.grid.io`, neural ones in `hjgym.reach.neural.io`, training checkpoints in
`hjgym.reach.neural.training`.
"""

from __future__ import annotations

import hashlib
import io as _io
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import jax
import numpy as np

__all__ = ["FORMAT_VERSION", "ValueFunctionFileError", "array_digest", "atomic_write_bytes", "describe_pytree",
           "dynamics_fingerprint", "fill_lock", "fingerprint", "header_digest", "json_default", "read_archive",
           "write_archive"]

#: bump when the file layout or the solver's numerics change, so old caches are not reused
FORMAT_VERSION = 1


class ValueFunctionFileError(ValueError):
    """A file hjgym reads (a value function, a checkpoint) is missing, corrupted, or was produced by
    another problem."""


def describe_pytree(tree) -> dict:
    """A JSON-able description of a pytree: its structure and every leaf's values (a leaf that is
    not an array -- a plain function given as a target, say -- by its qualified name only, so a
    fingerprint must also digest what such a function computes)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return {
        "type": f"{type(tree).__module__}.{type(tree).__qualname__}",
        "treedef": str(treedef),
        "leaves": [_describe_leaf(leaf) for leaf in leaves],
    }


def _describe_leaf(leaf):
    if callable(leaf) and not hasattr(leaf, "__array__"):
        return f"{getattr(leaf, '__module__', '?')}.{getattr(leaf, '__qualname__', type(leaf).__qualname__)}"
    return np.asarray(leaf).astype(np.float64).round(12).tolist()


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


@contextmanager
def fill_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on filling the cache file ``path`` (``<path>.lock``, `fcntl.flock`).

    Processes that would compute the same cached result at once (the workers of a sweep, of a
    test session) take it in turn: the first computes and writes, the others wait, then find the
    file and load it, instead of all computing it. The lock is advisory and only for speed: where
    it cannot be had (no ``fcntl``, a read-only folder), the body runs unlocked, as it would
    without it. The lock file stays (removing it would let two processes lock different files).
    """
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    lock = Path(f"{path}.lock")
    try:
        lock.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        yield
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            import logging

            logging.getLogger("hjgym").info("waiting for another process computing %s", path)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def header_digest(header: dict) -> str:
    """SHA-256 of the header's canonical JSON without its own ``header_sha256`` entry."""
    body = {k: v for k, v in header.items() if k != "header_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def write_archive(path: str | os.PathLike, header: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` and ``header`` as one ``.npz`` atomically; the header written is
    ``header`` plus ``sha256`` (of the arrays, in name order) and ``header_sha256`` (of the
    rest of the header). ``header`` must not use the name "header" for an array."""
    if "header" in arrays:
        raise ValueError("an array may not be named 'header' (the archive's JSON header)")
    header = {**header, "sha256": array_digest(*[arrays[k] for k in sorted(arrays)])}
    header["header_sha256"] = header_digest(header)
    buf = _io.BytesIO()
    np.savez(buf, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(), np.uint8), **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def read_archive(path: str | os.PathLike, kind: str, what: str, require_header_digest: bool = True,
                 ) -> tuple[dict, dict[str, np.ndarray]]:
    """(header, arrays) of an archive written by `write_archive`, checked: it exists, reads, has
    this ``kind`` and the current format, and its arrays' and header's SHA-256s match. ``what``
    names the file in errors ("value-function file", "checkpoint"). ``require_header_digest``
    False accepts a header without ``header_sha256`` (checkpoints written before it existed;
    one that has it is still checked). Raises `ValueFunctionFileError`."""
    path = Path(path)
    if not path.exists():
        raise ValueFunctionFileError(f"no {what} at {path}")
    try:
        with np.load(path, allow_pickle=False) as archive:
            header = json.loads(bytes(archive["header"]).decode())
            arrays = {k: archive[k] for k in archive.files if k != "header"}
    except Exception as exc:  # a damaged zip fails in many ways (BadZipFile, ValueError, RuntimeError, ...)
        raise ValueFunctionFileError(f"{what} {path} is unreadable or corrupted: {exc}") from exc
    if not isinstance(header, dict):
        raise ValueFunctionFileError(f"{what} {path} has a malformed header (not a JSON object)")
    if header.get("kind") != kind or header.get("format") != FORMAT_VERSION:
        raise ValueFunctionFileError(
            f"{what} {path} is not a format-{FORMAT_VERSION} {kind} file "
            f"(kind {header.get('kind')!r}, format {header.get('format')!r})")
    has_digest = "header_sha256" in header
    if require_header_digest and not has_digest:
        raise ValueFunctionFileError(f"{what} {path} has no header checksum (written by an older hjgym, or edited)")
    if (array_digest(*[arrays[k] for k in sorted(arrays)]) != header.get("sha256")
            or (has_digest and header_digest(header) != header["header_sha256"])):
        raise ValueFunctionFileError(f"{what} {path} is corrupted: its checksum does not match")
    return header, arrays


def json_default(o):
    """``json.dumps``'s ``default`` for metadata holding NumPy scalars and arrays."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot serialise {type(o).__name__} in value-function metadata")
