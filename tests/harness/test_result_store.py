"""Two sweeps into one results file lose no row: ResultStore re-reads and merges under a lock."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from hjgym.harness import ResultStore

WRITER = textwrap.dedent('''
    import sys
    from hjgym.harness import EvalConfig, ResultStore, Row
    from hjgym.metrics.metrics import episode_metrics

    path, seed, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    config = EvalConfig.make("hjgym/DubinsClutter-v0", "zero", "none", episodes=count, seed=seed)
    store = ResultStore(path)
    store.load()  # both writers load before either writes: each one's copy lacks the other's rows
    print("ready", flush=True)
    sys.stdin.readline()  # start together
    for i in range(count):  # one row per add: every add rewrites the whole file
        m = episode_metrics(dt=0.05, mode="safety", signed_distance=[0.5, 0.4], step_cost=[1.0],
                            actions=[[0.1]], reached=[False], constraint_cost=[0.0], nominal_times=[1e-3],
                            filter_times=[0.0], intervened=[False], fallback=[False])
        store.add([Row(config.key(i), config.row_config(i), "safety", 0.05, "truncated", m, "")])
''')


@pytest.mark.slow  # six writer processes: the fast loop keeps the single-process store tests
@pytest.mark.parametrize("suffix", [".jsonl", ".parquet"])
def test_two_writers_into_one_file_keep_every_row(tmp_path, suffix):
    if suffix == ".parquet":
        pytest.importorskip("pyarrow")
    path = tmp_path / f"shared{suffix}"
    writers = [subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(seed), "40"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for seed in (0, 100)]
    for w in writers:
        assert w.stdout.readline().strip() == "ready", w.stderr.read()
    for w in writers:
        w.stdin.write("go\n")
        w.stdin.flush()
    for w in writers:
        _, err = w.communicate(timeout=300)
        assert w.returncode == 0, err[-3000:]
    rows = ResultStore(path).load()
    assert len(rows) == 80, f"{80 - len(rows)} of 80 rows lost"
    assert sorted({r.config["seed"] for r in rows.values()}) == [0, 100]
