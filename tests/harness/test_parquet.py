"""Harness rows in parquet: round trip into the same typed rows, resuming, and damaged files reported."""

from __future__ import annotations

import json
import math
import sys
import textwrap

import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

import hjgym  # noqa: E402
from hjgym.harness import EvalConfig, ResultFileError, ResultStore, Row, store_format, sweep  # noqa: E402
from hjgym.metrics.metrics import episode_metrics  # noqa: E402

ENV = "hjgym/DubinsClutter-v0"
SHORT = {"horizon": 1.0}  # 20 steps; the "none" filter needs no value function

PLUGIN = '''
import os
import numpy as np

class Turn:
    def __init__(self, env, rate=0.2):
        self.rate = np.array([rate], np.float32)

    def __call__(self, obs):
        if os.environ.get("HJGYM_PARQUET_FAIL_SEED") == str(self.seed):
            raise RuntimeError("interrupted")
        return self.rate

    def reset(self, seed=None):
        self.seed = seed
'''


def _rows() -> list[Row]:
    """Rows made by hand (no episodes run): nested configs, start states, None and NaN values."""
    configs = [EvalConfig.make(ENV, "zero", "sb", filter_params={"gamma": 2.0}, episodes=2,
                               env_kwargs={"value_grid": [21, 51, 31], "terminate_on_collision": False}),
               EvalConfig.make("hjgym/RocketLanding-v0", "mpc", "lr", filter_params={"epsilon": -0.1},
                               start_states=[[50.0, 60.0, 0.0, 0.0, 0.0, 0.0]], max_steps=7, label="LR eps=-0.1")]
    rows = []
    for c in configs:
        for i in range(c.episodes):
            m = episode_metrics(dt=0.05, mode="safety", signed_distance=[0.5, 0.25 - i, 0.75],
                                step_cost=[1.0, 2.5], actions=[[0.1], [-0.3 * i]], reached=[False, i == 1],
                                constraint_cost=[0.0, float(i)], nominal_times=[1e-3, 2e-3], filter_times=[0.0, 5e-4],
                                intervened=[False, True], fallback=[False, False])
            config = c.row_config(i)
            rows.append(Row(c.key(i), config, "safety", 0.05, "success" if i else "truncated", m, c.display_label))
    nan = Row(rows[0].key, rows[0].config, rows[0].mode, rows[0].dt, rows[0].outcome,
              type(rows[0].metrics)(**{**rows[0].metrics.__dict__, "jerk_energy": math.nan}), rows[0].label)
    return [nan, *rows[1:]]


def test_formats_are_chosen_by_suffix_or_by_name(tmp_path):
    assert store_format("a/results.parquet") == "parquet" == store_format("x.PQ")
    assert store_format("results.jsonl") == "jsonl" == store_format("rows")  # no suffix: JSON lines
    assert store_format("rows", "parquet") == "parquet"
    assert ResultStore(tmp_path / "r", format="parquet").format == "parquet"
    with pytest.raises(ValueError, match="'csv'"):
        store_format("rows.csv", "csv")
    with pytest.raises(ValueError, match="results.jsonl"):
        ResultStore(tmp_path / "results.jsonl", format="parquet")


def test_round_trip_gives_the_same_typed_rows_as_json_lines(tmp_path):
    rows = _rows()
    ResultStore(tmp_path / "r.parquet").add(rows)
    ResultStore(tmp_path / "r.jsonl").add(rows)
    from_parquet = ResultStore(tmp_path / "r.parquet").rows()
    from_jsonl = ResultStore(tmp_path / "r.jsonl").rows()
    assert [r.key for r in from_parquet] == [r.key for r in rows]
    for a, b, c in zip(from_parquet, from_jsonl, rows, strict=True):
        assert a.config == b.config == c.config and a.label == c.label and a.outcome == c.outcome
        same = [json.dumps(r.to_dict(), sort_keys=True) for r in (a, b, c)]
        assert same[0] == same[1] == same[2]  # every value, NaN included
        assert type(a.metrics.steps) is int and type(a.metrics.success) is bool
    assert math.isnan(from_parquet[0].metrics.jerk_energy)
    assert from_parquet[2].config["start_state"] == [50.0, 60.0, 0.0, 0.0, 0.0, 0.0]
    assert from_parquet[0].config["max_steps"] is None and from_parquet[2].config["max_steps"] == 7

    # a typed, self-describing file: metric columns as numbers, the version and config in it
    table = pq.read_table(tmp_path / "r.parquet")
    assert table.schema.field("total_cost").type == pa.float64() and table.schema.field("steps").type == pa.int64()
    meta = json.loads(table.schema.metadata[b"hjgym"])
    assert meta["version"] == hjgym.__version__ and meta["rows"] == 3
    assert set(table.column("version").to_pylist()) == {hjgym.__version__}
    assert json.loads(table.column("filter")[0].as_py()) == {"name": "smooth_blending", "params": {"gamma": 2.0}}
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically: no temporary file left


def _rewrite(path, table):
    pq.write_table(table, path)


def _column_index(name):
    from hjgym.harness.parquet import _columns

    return [n for n, _ in _columns(pa)].index(name)


@pytest.mark.parametrize("damage", ["truncated", "page header", "page data", "edited value", "no metadata"])
def test_a_damaged_parquet_file_is_reported_not_read(tmp_path, damage):
    path = tmp_path / "results.parquet"
    store = ResultStore(path)
    store.add(_rows())
    data = path.read_bytes()
    if damage == "truncated":
        path.write_bytes(data[: len(data) * 2 // 3])
    elif damage == "page header":  # flip bytes inside the first column chunk (after the 4-byte magic)
        damaged = bytearray(data)
        for i in range(8, 40):
            damaged[i] ^= 0xFF
        path.write_bytes(bytes(damaged))
    elif damage == "page data":  # one bit of the total-cost column's compressed values (caught by the page CRC)
        column = pq.ParquetFile(path).metadata.row_group(0).column(_column_index("total_cost"))
        damaged = bytearray(data)
        damaged[column.data_page_offset + column.total_compressed_size - 3] ^= 0x01
        path.write_bytes(bytes(damaged))
    else:
        table = pq.read_table(path)
        if damage == "edited value":  # a plausible edit: one total cost changed, metadata kept
            i = table.schema.get_field_index("total_cost")
            costs = table.column(i).to_pylist()
            table = table.set_column(i, "total_cost", pa.array([-1.0] + costs[1:], pa.float64()))
        else:
            table = table.replace_schema_metadata({})
        _rewrite(path, table)
    before = path.read_bytes()
    with pytest.raises(ResultFileError, match="results.parquet"):
        ResultStore(path).load()
    with pytest.raises(ResultFileError):  # and a sweep does not overwrite it
        ResultStore(path).add(_rows()[:1])
    assert path.read_bytes() == before


def test_sweeps_resume_from_a_parquet_store(tmp_path, monkeypatch):
    (tmp_path / "hjgym_parquet_plugin.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(tmp_path))
    path = tmp_path / "results.parquet"
    configs = [EvalConfig.make(ENV, "hjgym_parquet_plugin:Turn", "none", episodes=4, env_kwargs=SHORT)]
    monkeypatch.setenv("HJGYM_PARQUET_FAIL_SEED", "2")  # interrupted on the third episode
    with pytest.raises(RuntimeError, match="interrupted"):
        sweep(configs, store=path, chunk_size=2)
    assert len(ResultStore(path).load()) == 2
    monkeypatch.delenv("HJGYM_PARQUET_FAIL_SEED")
    resumed = sweep(configs, store=path, chunk_size=2)
    assert (resumed.computed, resumed.reused) == (2, 2)
    again = sweep(configs, store=path, chunk_size=2)
    assert (again.computed, again.reused) == (0, 4)
    assert [r.results() for r in again.rows] == [r.results() for r in sweep(configs).rows]

    # the CLI: --format parquet writes the same kind of file, and the next run reuses it
    from hjgym.cli import main

    out = tmp_path / "cli-rows"
    argv = ["evaluate", "dubins", "--nominal", "zero", "--episodes", "2", "--env-arg", "horizon=1.0", "--out",
            str(out), "--format", "parquet", "--quiet"]
    assert main(argv) == 0
    assert len(ResultStore(out, format="parquet").load()) == 2 and pq.read_table(out).num_rows == 2
    assert main(argv) == 0
    assert main(["evaluate", "dubins", "--nominal", "zero", "--episodes", "1", "--format", "parquet"]) == 2


def test_without_pyarrow_the_error_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if it were not installed
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r"hjgym\[parquet\]"):
        ResultStore(tmp_path / "r.parquet").add(_rows())
    assert not (tmp_path / "r.parquet").exists()
    ResultStore(tmp_path / "r.jsonl").add(_rows())  # JSON lines need nothing more


def test_a_parquet_file_read_as_json_lines_is_reported(tmp_path):
    ResultStore(tmp_path / "r.parquet").add(_rows())
    (tmp_path / "r.jsonl").write_bytes((tmp_path / "r.parquet").read_bytes())  # the wrong suffix
    with pytest.raises(ResultFileError, match="r.jsonl"):
        ResultStore(tmp_path / "r.jsonl").load()
