"""Harness rows as a parquet file: the same flat rows as the JSON-lines store, as typed columns.

Layout: one row per episode and one column per field of `Row.to_dict` (key, label, the
configuration, mode, dt, outcome, the metrics). Scalars are typed columns (int64, float64, bool,
string) so that pandas, polars or DuckDB read the metrics directly; the nested configuration
fields (``env_kwargs``, ``nominal``, ``filter``, ``start_state``) are canonical JSON text. The
file's key-value metadata ``hjgym`` holds the software version, the row schema, the row count and
a SHA-256 of the rows' canonical JSON; data pages carry CRC checksums. Reading checks all of
them, so a truncated, damaged or edited file raises `ResultFileError` instead of being read.

pyarrow is an optional dependency (``pip install 'hjgym[parquet]'``), imported on first use.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from dataclasses import fields
from pathlib import Path

from hjgym.metrics.metrics import EpisodeMetrics, TimingStats

__all__ = ["JSON_COLUMNS", "PARQUET_FORMAT", "ResultFileError", "read_records", "write_records"]

#: bump when the column layout changes
PARQUET_FORMAT = 1
#: row fields stored as canonical JSON text
JSON_COLUMNS = ("env_kwargs", "nominal", "filter", "start_state")
_META_KEY = b"hjgym"


class ResultFileError(ValueError):
    """A results file that cannot be trusted: truncated, damaged, edited, or not hjgym's."""


def _pyarrow():
    from hjgym._extras import require

    require("parquet", "parquet results")
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pa, pq


def _columns(pa) -> list[tuple[str, object]]:
    """(name, arrow type) of every column, in `Row.to_dict` order."""
    cols = [("key", pa.string()), ("label", pa.string()), ("schema", pa.int64()), ("version", pa.string()),
            ("env_id", pa.string()), ("env_kwargs", pa.string()), ("nominal", pa.string()), ("filter", pa.string()),
            ("seed", pa.int64()), ("episode", pa.int64()), ("start_state", pa.string()), ("max_steps", pa.int64()),
            ("mode", pa.string()), ("dt", pa.float64()), ("outcome", pa.string())]
    by_annotation = {"int": pa.int64(), "float": pa.float64(), "bool": pa.bool_()}
    for f in fields(EpisodeMetrics):
        annotation = f.type if isinstance(f.type, str) else f.type.__name__
        if annotation == TimingStats.__name__:
            cols += [(f"{f.name}_{k}_s", pa.float64()) for k in ("mean", "p95", "max")]
        else:
            cols.append((f.name, by_annotation[annotation]))
    return cols


def _digest(records: list[dict]) -> str:
    text = json.dumps(records, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _decode(table) -> list[dict]:
    """The row dicts of a table written by `write_records` (JSON columns parsed back)."""
    records = table.to_pylist()
    for r in records:
        for name in JSON_COLUMNS:
            r[name] = json.loads(r[name])
    return records


def _table(records: list[dict], pa):
    columns = _columns(pa)
    names = [n for n, _ in columns]
    for r in records:
        if set(r) != set(names):
            missing, extra = sorted(set(names) - set(r)), sorted(set(r) - set(names))
            raise ValueError(f"row {str(r.get('key'))[:12]} does not have the parquet columns (missing {missing}, "
                             f"unexpected {extra})")
    arrays = []
    for name, kind in columns:
        values = [r[name] for r in records]
        if name in JSON_COLUMNS:
            values = [json.dumps(v, sort_keys=True, separators=(",", ":"), allow_nan=False) for v in values]
        arrays.append(pa.array(values, type=kind))
    return pa.Table.from_arrays(arrays, schema=pa.schema(columns))


def write_records(path: str | os.PathLike, records: list[dict], version: str, row_schema: int) -> None:
    """Write the flat row dicts ``records`` (`Row.to_dict`) to ``path`` atomically (a temporary
    file in the same folder, fsync, rename: `hjgym._files.atomic_write_bytes`)."""
    from hjgym._files import atomic_write_bytes

    pa, pq = _pyarrow()
    table = _table(records, pa)
    meta = {"format": PARQUET_FORMAT, "version": version, "row_schema": row_schema, "rows": len(records),
            "sha256": _digest(_decode(table))}  # of what a reader will decode, so the check is exact
    table = table.replace_schema_metadata({_META_KEY: json.dumps(meta).encode()})
    buffer = io.BytesIO()
    pq.write_table(table, buffer, compression="zstd", write_page_checksum=True)
    atomic_write_bytes(path, buffer.getvalue())


def read_records(path: str | os.PathLike) -> tuple[list[dict], dict]:
    """The row dicts and the ``hjgym`` metadata of a file written by `write_records`; a
    `ResultFileError` naming the file if it is truncated, damaged or was not written by hjgym."""
    pa, pq = _pyarrow()
    path = Path(path)
    try:
        table = pq.read_table(path, page_checksum_verification=True)
    except Exception as exc:  # noqa: BLE001 - a damaged file fails in many ways (ArrowInvalid, OSError, ...)
        raise ResultFileError(f"results file {path} is truncated or corrupted and cannot be read ({exc}); move it "
                              "away or delete it to recompute its rows") from exc
    raw = (table.schema.metadata or {}).get(_META_KEY)
    try:
        meta = json.loads(raw.decode()) if raw is not None else None
    except (UnicodeDecodeError, json.JSONDecodeError):
        meta = None
    if not isinstance(meta, dict) or "sha256" not in meta:
        raise ResultFileError(f"results file {path} has no hjgym metadata: it was not written by hjgym's harness")
    if meta.get("format") != PARQUET_FORMAT:
        raise ResultFileError(f"results file {path} has parquet layout {meta.get('format')!r}; this hjgym reads "
                              f"{PARQUET_FORMAT}")
    expected = [n for n, _ in _columns(pa)]
    if table.schema.names != expected:
        raise ResultFileError(f"results file {path} has columns {table.schema.names}; expected {expected}")
    try:
        records = _decode(table)
    except (TypeError, ValueError) as exc:
        raise ResultFileError(f"results file {path} has malformed configuration columns: {exc}") from exc
    if len(records) != meta.get("rows") or _digest(records) != meta["sha256"]:
        raise ResultFileError(f"results file {path} is corrupted: its rows do not match their checksum (edited or "
                              "damaged); move it away or delete it to recompute its rows")
    return records, meta
