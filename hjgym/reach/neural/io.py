"""Saving and loading `NeuralValueFunction`s with their problem's fingerprint.

One ``.npz`` archive: the network's weights and biases and a JSON header (the network's shape,
the form, value scale, domain, horizon, mode, level, the training metadata, the fingerprint of
the problem and config that produced it, and SHA-256s of the arrays and of the header itself). Written atomically
(`hjgym.reach.io.atomic_write_bytes`). `load` needs the `NeuralProblem` (it supplies l(x), which
is code, not data); it checks the checksum, that the file was trained for this problem (the
fingerprint recomputed from the problem and the stored config), and optionally an expected
fingerprint. Any mismatch raises `ValueFunctionFileError`.

`write_archive` and `read_archive` are the container both this file and the training
checkpoints (`hjgym.reach.neural.training`) use: arrays plus a JSON header carrying the format,
the kind, the arrays' SHA-256 and the header's own SHA-256, written atomically and checked on
reading.
"""

from __future__ import annotations

import io as _io
import json
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hjgym.reach import io
from hjgym.reach.neural.network import SineNetwork
from hjgym.reach.neural.problem import NeuralProblem
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["header_digest", "load", "read_archive", "save", "write_archive"]

KIND = "neural"


def _arrays(vf: NeuralValueFunction) -> dict[str, np.ndarray]:
    out = {}
    for i, (w, b) in enumerate(zip(vf.network.weights, vf.network.biases, strict=True)):
        out[f"w{i}"] = np.asarray(w, np.float32)
        out[f"b{i}"] = np.asarray(b, np.float32)
    return out


def header_digest(header: dict) -> str:
    """SHA-256 of the header's canonical JSON without its own ``header_sha256`` entry."""
    import hashlib

    body = {k: v for k, v in header.items() if k != "header_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def write_archive(path: str | os.PathLike, header: dict, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` and ``header`` as one ``.npz`` atomically; the header written is
    ``header`` plus ``sha256`` (of the arrays, in name order) and ``header_sha256`` (of the
    rest of the header). ``header`` must not use the name "header" for an array."""
    if "header" in arrays:
        raise ValueError("an array may not be named 'header' (the archive's JSON header)")
    header = {**header, "sha256": io.array_digest(*[arrays[k] for k in sorted(arrays)])}
    header["header_sha256"] = header_digest(header)
    buf = _io.BytesIO()
    np.savez(buf, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(), np.uint8), **arrays)
    io.atomic_write_bytes(path, buf.getvalue())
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
        raise io.ValueFunctionFileError(f"no {what} at {path}")
    try:
        with np.load(path, allow_pickle=False) as archive:
            header = json.loads(bytes(archive["header"]).decode())
            arrays = {k: archive[k] for k in archive.files if k != "header"}
    except Exception as exc:  # a damaged zip fails in many ways (BadZipFile, ValueError, RuntimeError, ...)
        raise io.ValueFunctionFileError(f"{what} {path} is unreadable or corrupted: {exc}") from exc
    if not isinstance(header, dict):
        raise io.ValueFunctionFileError(f"{what} {path} has a malformed header (not a JSON object)")
    if header.get("kind") != kind or header.get("format") != io.FORMAT_VERSION:
        raise io.ValueFunctionFileError(
            f"{what} {path} is not a format-{io.FORMAT_VERSION} {kind} file "
            f"(kind {header.get('kind')!r}, format {header.get('format')!r})")
    has_digest = "header_sha256" in header
    if (io.array_digest(*[arrays[k] for k in sorted(arrays)]) != header.get("sha256")
            or (require_header_digest and not has_digest)
            or (has_digest and header_digest(header) != header["header_sha256"])):
        raise io.ValueFunctionFileError(f"{what} {path} is corrupted: its checksum does not match")
    return header, arrays


def save(vf: NeuralValueFunction, path: str | os.PathLike, fingerprint: str | None = None) -> Path:
    """Save ``vf`` atomically; ``fingerprint`` defaults to the one in its training metadata."""
    arrays = _arrays(vf)
    meta = vf.metadata
    header = {
        "format": io.FORMAT_VERSION,
        "kind": KIND,
        "fingerprint": fingerprint if fingerprint is not None else meta.get("fingerprint"),
        "network": {"in_dim": vf.network.in_dim, "width": vf.network.width, "depth": vf.network.depth,
                    "w0": vf.network.w0},
        "form": vf.form,
        "value_scale": vf.value_scale,
        "horizon": vf.horizon,
        "mode": vf.mode,
        "angle_dims": list(vf.angle_dims),
        "lo": np.asarray(vf.lo).tolist(),
        "hi": np.asarray(vf.hi).tolist(),
        "level": float(vf.level),
        "metadata": meta,
    }
    return write_archive(path, header, arrays)


def load(path: str | os.PathLike, problem: NeuralProblem, expected_fingerprint: str | None = None,
         ) -> NeuralValueFunction:
    """Load a neural value function trained for ``problem`` (see the module docstring)."""
    from hjgym.reach.neural.config import TrainConfig
    from hjgym.reach.neural.training import fingerprint as _fingerprint

    path = Path(path)
    header, arrays = read_archive(path, KIND, "value-function file")
    stored = header.get("fingerprint")
    config = header.get("metadata", {}).get("config")
    if config is not None and stored != _fingerprint(problem, TrainConfig.from_dict(config)):
        raise io.ValueFunctionFileError(
            f"value-function file {path} was trained for another problem than {problem.name!r} "
            f"(fingerprint {str(stored)[:12]}... does not match)")
    if expected_fingerprint is not None and stored != expected_fingerprint:
        raise io.ValueFunctionFileError(
            f"value-function file {path} has fingerprint {str(stored)[:12]}..., "
            f"expected {expected_fingerprint[:12]}...")
    try:
        net = header["network"]
        depth = int(net["depth"])
        weights = tuple(jnp.asarray(arrays[f"w{i}"]) for i in range(depth + 1))
        biases = tuple(jnp.asarray(arrays[f"b{i}"]) for i in range(depth + 1))
        network = SineNetwork(weights, biases, float(net["w0"]))
        vf = NeuralValueFunction(
            network=network, target=problem.target, lo=jnp.asarray(header["lo"], jnp.float32),
            hi=jnp.asarray(header["hi"], jnp.float32), level=jnp.asarray(header["level"], jnp.float32),
            horizon=float(header["horizon"]), value_scale=float(header["value_scale"]), mode=header["mode"],
            form=header["form"], angle_dims=tuple(header["angle_dims"]),
            metadata_json=json.dumps(header.get("metadata", {}), sort_keys=True))
    except (KeyError, TypeError, ValueError) as exc:
        raise io.ValueFunctionFileError(f"value-function file {path} has a malformed header: {exc!r}") from exc
    if (vf.mode != problem.mode or abs(vf.horizon - problem.horizon) > 1e-9
            or not np.allclose(np.asarray(vf.lo), problem.lo) or not np.allclose(np.asarray(vf.hi), problem.hi)):
        raise io.ValueFunctionFileError(f"value-function file {path} does not match problem {problem.name!r} "
                                        "(mode, horizon or domain differ)")
    return vf
