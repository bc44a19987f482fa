"""The boards as a static web site: every Markdown page under ``leaderboards/`` as HTML, sortable.

`write_site` renders the pages the boards already write (``leaderboards/README.md``, each board's
``README.md`` and any other ``*.md`` beside it, such as a board's notes page) with
Python-Markdown, so the site and the READMEs are one text: the tables, the figures, the paper's
findings and each entry's ``hjgym evaluate`` command. Links between pages point at the HTML pages;
every file a page links or shows (figures, ``verification.json``) is copied beside it, and so are
each board's ``manifest.json``, ``summary.json`` and results file, linked from its page's foot.
Nothing is fetched at view time (no server, no network): the pages open from the file system, and
a few lines of inline JavaScript sort any table by the column whose header is clicked.

A link whose target does not exist, or lies outside the leaderboards folder, is not copied: it is
listed in the returned `Site`'s ``unresolved`` (the command line prints each one).
"""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from urllib.parse import unquote, urlsplit

from hjgym._files import atomic_write_bytes

__all__ = ["Site", "write_site"]

#: the files of a board folder that its page links from its foot, when they exist
_BOARD_FILES = ("manifest.json", "summary.json", "results.jsonl", "results.parquet")

_STYLE = """
body { font: 15px/1.5 system-ui, sans-serif; margin: 0; color: #1b1b1b; background: #fff; }
nav { padding: 0.6em 2em; background: #f3f4f6; border-bottom: 1px solid #ddd; }
main { max-width: 100em; padding: 1em 2em; }
footer { max-width: 100em; padding: 1em 2em 3em; color: #555; font-size: 0.9em; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.92em; display: block; overflow-x: auto; }
th, td { border: 1px solid #d0d0d0; padding: 0.25em 0.6em; vertical-align: top; }
th { background: #f6f8fa; cursor: pointer; user-select: none; white-space: nowrap; }
th[aria-sort="ascending"]::after { content: " \\25B2"; }
th[aria-sort="descending"]::after { content: " \\25BC"; }
tbody tr:nth-child(even) { background: #fafafa; }
td:first-child { min-width: 11em; }
img { max-width: 100%; border: 1px solid #eee; }
pre { background: #f6f8fa; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
code { background: #f6f8fa; padding: 0 0.2em; }
pre code { padding: 0; }
details { margin: 0.5em 0 1em; }
summary { cursor: pointer; color: #0550ae; }
"""

# Sorting: a cell's key is its leading number ("3/10" -> 0.3, "+0.012 (-0.003)" -> 0.012, "12%" -> 12,
# "1.2e+03"); cells without one (n/a, blocked, text) sort after the numbers, among themselves by text.
# A first click sorts ascending, the next descending; the sort is stable.
_SCRIPT = r"""
(function () {
  function key(text) {
    var t = text.trim(), m = t.match(/^(\d+)\s*\/\s*(\d+)$/);
    if (m && +m[2] > 0) return +m[1] / +m[2];
    m = t.match(/^[+-]?(\d+\.?\d*|\.\d+)(e[+-]?\d+)?/i);
    return m ? parseFloat(m[0]) : null;
  }
  function sortBy(table, col, th) {
    var body = table.tBodies[0];
    if (!body) return;
    var up = th.getAttribute("aria-sort") !== "ascending";
    var rows = Array.prototype.slice.call(body.rows);
    rows.sort(function (a, b) {
      var x = a.cells[col] ? a.cells[col].textContent : "", y = b.cells[col] ? b.cells[col].textContent : "";
      var kx = key(x), ky = key(y), d;
      if (kx !== null && ky !== null) d = kx - ky;
      else if (kx !== null) return -1;
      else if (ky !== null) return 1;
      else d = x.localeCompare(y);
      return up ? d : -d;
    });
    rows.forEach(function (r) { body.appendChild(r); });
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (c) { c.removeAttribute("aria-sort"); });
    th.setAttribute("aria-sort", up ? "ascending" : "descending");
  }
  Array.prototype.forEach.call(document.querySelectorAll("table"), function (table) {
    if (!table.tHead) return;
    Array.prototype.forEach.call(table.tHead.rows[0].cells, function (th, col) {
      th.title = "sort by this column";
      th.addEventListener("click", function () { sortBy(table, col, th); });
    });
  });
})();
"""


@dataclass
class Site:
    """What `write_site` wrote: the index page, every page, every copied file, and the links it
    could not resolve as ``(page, target, why)``."""

    index: Path
    pages: list[Path] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    unresolved: list[tuple[str, str, str]] = field(default_factory=list)


def _html_name(md: PurePosixPath) -> PurePosixPath:
    return md.with_name("index.html") if md.name == "README.md" else md.with_suffix(".html")


def _sources(root: Path) -> list[PurePosixPath]:
    """The Markdown pages of the site, relative to ``root``: its README and each board folder's
    pages (the folder itself and its ``quick/`` preview)."""
    pages = [PurePosixPath("README.md")] if (root / "README.md").is_file() else []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and (p / "manifest.json").is_file()):
        for sub in (folder, folder / "quick"):
            pages += [PurePosixPath(p.relative_to(root).as_posix()) for p in sorted(sub.glob("*.md"))]
    return pages


def _link_rewriter(page: PurePosixPath, root: Path, wanted: dict, unresolved: list):
    """A Python-Markdown tree processor: ``*.md`` links -> the HTML pages; other local links and
    images -> recorded in ``wanted`` (path relative to ``root`` -> the first page linking it) to be
    copied."""
    from markdown.treeprocessors import Treeprocessor

    class Links(Treeprocessor):
        def run(self, tree):
            for element in tree.iter():
                attribute = {"a": "href", "img": "src"}.get(element.tag)
                target = element.get(attribute) if attribute else None
                if not target:
                    continue
                parts = urlsplit(target)
                if parts.scheme or parts.netloc or not parts.path:  # external, or an anchor on this page
                    continue
                resolved = Path(os.path.normpath(root / page.parent / unquote(parts.path)))
                try:
                    relative = PurePosixPath(resolved.relative_to(root.resolve()).as_posix())
                except ValueError:
                    unresolved.append((str(page), target, "outside the leaderboards folder"))
                    continue
                if not resolved.exists():
                    unresolved.append((str(page), target, "no such file"))
                    continue
                if relative.suffix == ".md":
                    new = PurePosixPath(parts.path)
                    element.set(attribute, str(_html_name(new)) + (f"#{parts.fragment}" if parts.fragment else ""))
                else:
                    wanted.setdefault(relative, str(page))
            return None

    return Links


def _page(title: str, body: str, up: str, foot: str) -> str:
    return (f'<!doctype html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f"<title>{html.escape(title)}</title>\n<style>{_STYLE}</style>\n</head>\n<body>\n"
            f'<nav><a href="{up}index.html">hjgym leaderboards</a></nav>\n<main>\n{body}\n</main>\n'
            f"<footer>{foot}</footer>\n<script>{_SCRIPT}</script>\n</body>\n</html>\n")


def write_site(root: str | os.PathLike = "leaderboards", out: str | os.PathLike = "site") -> Site:
    """Write the static site of the boards under ``root`` into ``out`` (created; files there that
    the site does not write are left as they are). Returns the `Site`."""
    from hjgym._extras import require

    require("site", "the boards' web pages")
    import markdown

    root, out = Path(root).resolve(), Path(out)
    if not root.is_dir():
        raise FileNotFoundError(f"no leaderboards folder {str(root)!r}")
    if out.resolve() == root or root in out.resolve().parents:
        raise ValueError(f"the site goes beside the boards, not into their folder: {str(out)!r} is inside "
                         f"{str(root)!r}")
    sources = _sources(root)
    if not sources:
        raise FileNotFoundError(f"{str(root)!r} holds no board pages (README.md); run `hjgym leaderboard BOARD` first")
    site = Site(index=out / "index.html")
    wanted: dict[PurePosixPath, str] = {}
    for source in sources:
        converter = markdown.Markdown(extensions=["tables", "fenced_code", "md_in_html", "sane_lists", "toc"])
        converter.treeprocessors.register(_link_rewriter(source, root, wanted, site.unresolved)(converter),
                                          "hjgym_links", 1)
        text = (root / source).read_text(encoding="utf-8")
        body = converter.convert(text)
        title = next((line[2:].strip() for line in text.splitlines() if line.startswith("# ")), source.stem)
        depth = len(source.parent.parts)
        foot = [f"Generated from <code>{html.escape(str(source))}</code> by <code>hjgym leaderboard --html</code>."]
        if source.name == "README.md" and depth:
            board_files = [name for name in _BOARD_FILES if (root / source.parent / name).is_file()]
            for name in board_files:
                wanted.setdefault(source.parent / name, str(source))
            if board_files:
                foot.append("This board's files: " + ", ".join(f'<a href="{n}">{n}</a>' for n in board_files) + ".")
        target = out / _html_name(source)
        atomic_write_bytes(target, _page(title, body, "../" * depth, " ".join(foot)).encode())
        site.pages.append(target)
    for relative, page in sorted(wanted.items()):
        source_path, target = root / relative, out / relative
        if source_path.is_dir():
            site.unresolved.append((page, str(relative), "a folder, not a file"))
            continue
        atomic_write_bytes(target, source_path.read_bytes())
        site.files.append(target)
    return site
