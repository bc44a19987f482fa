"""The boards' one manifest format (`hjgym.boards.manifest`): its header, its kinds, the index."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hjgym.boards import index, leaderboard, rocket, training
from hjgym.boards.manifest import KINDS, board_names, manifest_kind, read_manifest
from hjgym.cli import main
from hjgym.harness.specs import SpecError

LEADERBOARDS = Path(__file__).resolve().parents[2] / "leaderboards"


def test_every_shipped_manifest_declares_its_kind_and_its_loader_reads_it():
    loaders = {"evaluate": leaderboard.load_manifest, "train-then-evaluate": training.load_manifest,
               "verification": rocket.load_manifest}
    assert set(loaders) == set(KINDS) == set(index.ROWS)  # every kind has its loader and its row in the index
    seen = set()
    for name in board_names(LEADERBOARDS):
        data = read_manifest(LEADERBOARDS / name / "manifest.json")
        assert "kind" in data and data["board"] == name and data["title"], name
        kind = manifest_kind(data)
        seen.add(kind)
        loaders[kind](LEADERBOARDS / name / "manifest.json")
        other = next(k for k in KINDS if k != kind)
        with pytest.raises(SpecError, match=f"is a '{kind}' board, not '{other}'"):
            loaders[other](LEADERBOARDS / name / "manifest.json")
    assert seen == set(KINDS)
    by_kind = [set(board_names(LEADERBOARDS, kind=k)) for k in KINDS]
    every = board_names(LEADERBOARDS)
    assert set().union(*by_kind) == set(every) and sum(map(len, by_kind)) == len(every)  # each board has one kind


@pytest.mark.parametrize(("text", "message"), [
    ("{", "not valid JSON"),
    ("[1, 2]", "a manifest is a JSON object; got list"),
    ('{"kind": "race"}', "unknown board kind 'race'; expected one of"),
    ('{"kind": "evaluate", "title": 3}', "'title' is a string; got 3"),
    ('{"kind": "evaluate", "notes": [1]}', "'notes' is a string or a list of strings"),
])
def test_the_header_is_checked_with_the_bad_value_named(tmp_path, text, message):
    path = tmp_path / "manifest.json"
    path.write_text(text)
    with pytest.raises(SpecError, match=message):
        read_manifest(path)


def test_the_index_lists_every_kind_and_names_an_unreadable_manifest(tmp_path):
    import shutil

    root = tmp_path / "boards"
    shutil.copytree(LEADERBOARDS, root, ignore=shutil.ignore_patterns("*.traces", "*.jsonl"))
    (root / "broken").mkdir()
    (root / "broken" / "manifest.json").write_text('{"kind": "race"}')
    text = index.write_index(root).read_text()
    rows = [line for line in text.splitlines() if line.startswith("| [")]
    assert len(rows) == len(board_names(LEADERBOARDS))
    assert sum("| evaluate |" in r for r in rows) == len(board_names(LEADERBOARDS, kind="evaluate"))
    assert "| train-then-evaluate | `hjgym/DubinsClutter-v0`, `hjgym/Blimp-v0` | 21 of 21 training runs finished |" \
        in text
    assert "| `broken/` | | | manifest not readable:" in text and "unknown board kind 'race'" in text
    assert "broken" not in board_names(root)
    # the committed index is what write_index writes from the committed boards
    assert [r for r in rows] == [r for r in (LEADERBOARDS / "README.md").read_text().splitlines()
                                 if r.startswith("| [")]


def test_leaderboard_runs_a_training_board_and_refuses_its_missing_options(capsys):
    assert main(["leaderboard", "training_under_filter", "--quick", "--root", str(LEADERBOARDS)]) == 2
    assert "has no --quick" in capsys.readouterr().err
    manifest = json.loads((LEADERBOARDS / "dubins" / "manifest.json").read_text())
    assert manifest["kind"] == "evaluate"


def test_the_verification_board_rewrites_its_committed_page_from_its_record(tmp_path, capsys):
    """`hjgym leaderboard rocket_verification` on a copy of the board: the shipped network is the one
    its record reports, so nothing is rolled out and the page and the record come back as committed
    (its entry for the previous network kept). --quick is refused by name."""
    import shutil

    root = tmp_path / "boards"
    shutil.copytree(LEADERBOARDS / "rocket_verification", root / "rocket_verification")
    assert main(["leaderboard", "rocket_verification", "--root", str(root)]) == 0
    assert "wrote" in capsys.readouterr().out
    board, committed = root / "rocket_verification", LEADERBOARDS / "rocket_verification"
    assert (board / "README.md").read_text() == (committed / "README.md").read_text()
    assert json.loads((board / "verification.json").read_text()) == json.loads(
        (committed / "verification.json").read_text())
    assert json.loads((board / "verification.json").read_text())["previous"]["fingerprint"]  # kept from the record
    assert main(["leaderboard", "rocket_verification", "--quick", "--root", str(root)]) == 2
    assert "has no --quick" in capsys.readouterr().err


def test_a_verification_manifest_is_checked_and_another_network_s_record_is_not_reused(tmp_path, capsys):
    import shutil

    board = tmp_path / "rocket_verification"
    shutil.copytree(LEADERBOARDS / "rocket_verification", board)
    manifest = json.loads((board / "manifest.json").read_text())
    for extra, message in (({"episodes": 3}, r"unknown keys \['episodes'\]"),
                           ({"problem": "dubins"}, "only the rocket has a verification report"),
                           ({"machine": None}, r"\['machine'\] must be given")):
        (board / "manifest.json").write_text(json.dumps({**manifest, **extra}))
        with pytest.raises(SpecError, match=message):
            rocket.run_verification_board(board / "manifest.json")
    # a stored record of another network: verified again (here refused at once, for its few samples)
    record = json.loads((board / "verification.json").read_text())
    (board / "verification.json").write_text(json.dumps({**record, "fingerprint": "0" * 64}))
    (board / "manifest.json").write_text(json.dumps({**manifest, "samples": 2000}))
    with pytest.raises(ValueError, match="2000 samples cannot certify"):
        rocket.run_verification_board(board / "manifest.json")
    assert "reports another network" in capsys.readouterr().out


def test_the_report_never_overwrites_another_board_s_page(tmp_path):
    import shutil

    shutil.copytree(LEADERBOARDS / "dubins", tmp_path / "dubins", ignore=shutil.ignore_patterns("*.traces", "*.jsonl"))
    record = LEADERBOARDS / "rocket_verification" / "verification.json"
    from hjgym.problems.shipped import WEIGHTS_DIR

    with pytest.raises(ValueError, match="holds a 'evaluate' board, whose README.md is its own page"):
        rocket.verify_and_report(WEIGHTS_DIR / "rocket.npz", command="c", machine="m", record=record,
                                 out_dir=tmp_path / "dubins")
