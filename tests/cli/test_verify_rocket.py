"""``hjgym verify-rocket``: the rocket verification report from the command line."""

from __future__ import annotations

import json
from pathlib import Path

from hjgym.cli import main
from hjgym.problems.shipped import WEIGHTS_DIR

ROOT = Path(__file__).resolve().parents[2]
RECORD = ROOT / "leaderboards" / "rocket_verification" / "verification.json"
SHIPPED = WEIGHTS_DIR / "rocket.npz"


def _args(tmp_path, *more):
    return ["verify-rocket", str(SHIPPED), "--command", "hjgym train-value rocket", "--machine", "test",
            "--out-dir", str(tmp_path / "out"), *more]


def test_too_few_samples_is_refused_before_any_rollout(tmp_path, capsys):
    assert main(_args(tmp_path, "--samples", "2000")) == 2
    err = capsys.readouterr().err
    assert err.startswith("hjgym verify-rocket:") and "2000 samples cannot certify" in err and "23015" in err
    assert not (tmp_path / "out").exists()


def test_a_record_of_the_same_network_is_reused_and_rewritten(tmp_path, capsys):
    """The shipped network's own record: no rollout, the same results in the written report."""
    assert main(_args(tmp_path, "--record", str(RECORD))) == 0
    assert "epsilon 0.001: delta" in capsys.readouterr().out
    written = json.loads((tmp_path / "out" / "verification.json").read_text())
    stored = json.loads(RECORD.read_text())
    assert written["fingerprint"] == stored["fingerprint"]
    assert written["verification"] == stored["verification"] and written["errors"] == stored["errors"]
    assert written["machine"] == "test" and written["command"] == "hjgym train-value rocket"
    assert "`hjgym verify-rocket`" in (tmp_path / "out" / "README.md").read_text()
    # a record of another network is refused, naming both files
    other = dict(stored, fingerprint="0" * 16)
    (tmp_path / "other.json").write_text(json.dumps(other))
    assert main(_args(tmp_path, "--record", str(tmp_path / "other.json"))) == 2
    err = capsys.readouterr().err
    assert "other.json reports another value function than" in err and "rocket.npz" in err
