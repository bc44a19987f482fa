"""Saving and loading `NeuralValueFunction`s with their problem's fingerprint.

One ``.npz`` archive: the network's weights and biases and a JSON header (the network's shape,
the form, value scale, domain, horizon, mode, level, the training metadata, the fingerprint of
the problem and config that produced it, and SHA-256s of the arrays and of the header itself). Written atomically
(`hjgym._files.atomic_write_bytes`). `load` needs the `NeuralProblem` (it supplies l(x), which
is code, not data); it checks the checksum, that the file was trained for this problem (the
fingerprint recomputed from the problem and the stored config), and optionally an expected
fingerprint. Any mismatch raises `ValueFunctionFileError`.

The container is `hjgym._files`'s `write_archive` / `read_archive`, the one archive format of
grid value functions, neural ones and training checkpoints.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from hjgym import _files as io
from hjgym.reach.neural.network import SineNetwork
from hjgym.reach.neural.problem import NeuralProblem
from hjgym.reach.neural.value_function import NeuralValueFunction

__all__ = ["load", "save"]

KIND = "neural"


def _arrays(vf: NeuralValueFunction) -> dict[str, np.ndarray]:
    out = {}
    for i, (w, b) in enumerate(zip(vf.network.weights, vf.network.biases, strict=True)):
        out[f"w{i}"] = np.asarray(w, np.float32)
        out[f"b{i}"] = np.asarray(b, np.float32)
    return out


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
    return io.write_archive(path, header, arrays)


def load(path: str | os.PathLike, problem: NeuralProblem, expected_fingerprint: str | None = None,
         ) -> NeuralValueFunction:
    """Load a neural value function trained for ``problem`` (see the module docstring)."""
    from hjgym.reach.neural.config import TrainConfig
    from hjgym.reach.neural.training import fingerprint as _fingerprint

    path = Path(path)
    header, arrays = io.read_archive(path, KIND, "value-function file")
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
