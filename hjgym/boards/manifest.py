"""The boards' one manifest format: a header every board shares, and a kind that says what runs.

Every ``leaderboards/<board>/manifest.json`` opens with the same keys::

    {"kind": "evaluate", "board": "dubins", "title": "...", "description": "...", "notes": "...", ...}

and the rest is the kind's (`KINDS`, the only table of them):

* ``"evaluate"`` (`hjgym.boards.leaderboard`): groups of filter x nominal entries, scored by the
  harness; the default when a manifest has no ``kind`` (the boards' format before kinds).
* ``"train-then-evaluate"`` (`hjgym.boards.training`): RL agents trained with no filter and under
  each filter, then evaluated with and without it.
* ``"verification"`` (`hjgym.boards.rocket`): a learned value function's verification report
  (scenario certificates, rollouts of its policy, the error analysis of its learned set), from the
  network file and its training's provenance.

``hjgym leaderboard BOARD`` runs a board of any kind; the index (`hjgym.boards.index`) lists them all.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from hjgym.harness.specs import SpecError

__all__ = ["HEADER_KEYS", "KINDS", "board_names", "get_kind", "manifest_kind", "manifest_path", "read_manifest"]

#: kind -> what a board of that kind is
KINDS = {
    "evaluate": "groups of filter x nominal entries scored on the metric harness (hjgym.boards.leaderboard)",
    "train-then-evaluate": "RL agents trained under each filter, then evaluated (hjgym.boards.training)",
    "verification": "a learned value function's scenario verification and error analysis (hjgym.boards.rocket)",
}
#: the keys every manifest may have, whatever its kind
HEADER_KEYS = ("kind", "board", "title", "description", "notes")
DEFAULT_KIND = "evaluate"


def get_kind(name: str) -> str:
    """``name`` if it is a kind of board, else a `SpecError` listing the kinds."""
    if name not in KINDS:
        raise SpecError(f"unknown board kind {name!r}; expected one of {sorted(KINDS)}")
    return name


def manifest_kind(data: dict) -> str:
    """The kind a parsed manifest declares (`DEFAULT_KIND` if none)."""
    return get_kind(data.get("kind", DEFAULT_KIND))


def read_manifest(path: str | os.PathLike, kind: str | None = None) -> dict:
    """A manifest file as a dict, its header checked: valid JSON, a known kind (``kind``, if given,
    the one the caller reads), and ``board``, ``title``, ``description`` as strings and ``notes``
    as a string or a list of strings. The rest is the kind's to check."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SpecError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise SpecError(f"{path}: a manifest is a JSON object; got {type(data).__name__}")
    try:
        found = manifest_kind(data)
    except SpecError as exc:
        raise SpecError(f"{path}: {exc}") from exc
    if kind is not None and found != get_kind(kind):
        raise SpecError(f"{path} is a {found!r} board, not {kind!r}: run it with `hjgym leaderboard {path}`")
    for key in ("board", "title", "description"):
        if key in data and not isinstance(data[key], str):
            raise SpecError(f"{path}: {key!r} is a string; got {data[key]!r}")
    notes = data.get("notes", "")
    if not (isinstance(notes, str) or (isinstance(notes, list) and all(isinstance(n, str) for n in notes))):
        raise SpecError(f"{path}: 'notes' is a string or a list of strings; got {notes!r}")
    return data


def board_names(root: str | os.PathLike = "leaderboards", kind: str | None = None) -> list[str]:
    """The boards under ``root`` (folders holding a manifest.json of a known kind; of ``kind`` only,
    if given), in name order."""
    names = []
    for p in sorted(Path(root).iterdir()) if Path(root).is_dir() else []:
        if not (p / "manifest.json").is_file():
            continue
        try:
            found = manifest_kind(read_manifest(p / "manifest.json"))
        except (OSError, SpecError):  # unreadable, or not a manifest of a known kind: the index names why
            continue
        if kind is None or found == kind:
            names.append(p.name)
    return names


def manifest_path(board: str, root: str | os.PathLike = "leaderboards") -> Path:
    """``board`` as a manifest path: a JSON file, a folder holding manifest.json, or a board name
    under ``root``."""
    p = Path(board)
    if p.suffix == ".json" and p.is_file():
        return p
    if p.is_dir() and (p / "manifest.json").is_file():
        return p / "manifest.json"
    q = Path(root) / board / "manifest.json"
    if q.is_file():
        return q
    raise SpecError(f"no board manifest {board!r} (looked for {q}); boards under {root}: {board_names(root)} "
                    "(run from the repository root or pass --root)")
