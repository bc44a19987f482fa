"""The boards' commands (`EvalConfig.command`) and their static web site (`hjgym.boards.site`),
the site also in a real browser (headless Chromium through Selenium, where installed)."""

from __future__ import annotations

import json
import os
import shlex
import shutil
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from hjgym.boards.leaderboard import load_manifest
from hjgym.boards.manifest import board_names
from hjgym.boards.site import write_site
from hjgym.cli import main
from hjgym.cli.evaluate import config_from_args
from hjgym.cli.main import build_parser
from hjgym.harness.rows import EvalConfig

LEADERBOARDS = Path(__file__).resolve().parents[2] / "leaderboards"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


def _entries(quick: bool):
    for name in board_names(LEADERBOARDS, kind="evaluate"):
        board = load_manifest(LEADERBOARDS / name / "manifest.json", quick=quick)
        for group in board.groups:
            yield from ((name, group, e) for e in group.entries)


def _parse_back(command: str) -> EvalConfig:
    argv = shlex.split(command)
    assert argv[:2] == ["hjgym", "evaluate"], command
    return config_from_args(build_parser().parse_args(argv[1:]))


@pytest.mark.parametrize("quick", [False, True])
def test_every_board_entry_command_parses_back_to_the_entry(quick):
    """Each entry's command, read by `hjgym evaluate`'s own parser, is the same configuration:
    equal specs, arguments and label, so the same row keys (the same episodes)."""
    n = 0
    for _, _, entry in _entries(quick):
        back = _parse_back(entry.config.command())
        assert back == entry.config, entry.label
        assert back.keys() == entry.config.keys()
        n += 1
    assert n > 100


def test_command_spells_out_parameters_that_are_none_and_start_states(tmp_path):
    config = EvalConfig.make("hjgym/DubinsClutter-v0", "mppi", "lr", filter_params={"step": None, "epsilon": 0.05},
                             nominal_kwargs={"samples": 64}, episodes=3, seed=7,
                             env_kwargs={"value_grid": [21, 51, 31]}, max_steps=40, label="it's quoted")
    command = config.command()
    assert '"step": null' in command  # the continuous-time filter, not the default (sampled) one
    back = _parse_back(command)
    assert back == config and back.keys() == config.keys()
    starts = [[1.0, 0.6, 1.5], [1.2, 0.8, 1.4]]
    with_starts = EvalConfig.make("hjgym/DubinsClutter-v0", "zero", "none", start_states=starts)
    with pytest.raises(ValueError, match="2 start states"):
        with_starts.command()
    (tmp_path / "starts.json").write_text(json.dumps(starts))
    back = _parse_back(with_starts.command(start_states_file=str(tmp_path / "starts.json")))
    assert back == with_starts


def test_shipped_board_pages_list_every_entry_command():
    """The committed READMEs are current with their manifests: each entry's command is on its page."""
    for name in board_names(LEADERBOARDS, kind="evaluate"):
        readme = (LEADERBOARDS / name / "README.md").read_text()
        board = load_manifest(LEADERBOARDS / name / "manifest.json")
        missing = [e.label for g in board.groups for e in g.entries if e.config.command() not in readme]
        assert not missing, f"{name}/README.md lacks the commands of {missing}: run `hjgym leaderboard {name}`"


class _Links(HTMLParser):
    def __init__(self):
        super().__init__()
        self.links, self.images, self.tables, self.heads = [], [], 0, 0

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "a" and attrs.get("href"):
            self.links.append(attrs["href"])
        elif tag == "img":
            self.images.append(attrs.get("src", ""))
        elif tag == "table":
            self.tables += 1
        elif tag == "thead":
            self.heads += 1


def _local(target: str) -> str | None:
    parts = urlsplit(target)
    return None if parts.scheme or parts.netloc or not parts.path else parts.path


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("site")
    return write_site(LEADERBOARDS, out), out


def test_site_of_the_shipped_boards_is_complete(site):
    site, out = site
    assert not site.unresolved, site.unresolved
    sources = [p.relative_to(LEADERBOARDS) for pattern in ("*.md", "*/*.md", "*/quick/*.md")
               for p in LEADERBOARDS.glob(pattern)]  # quick/: a local preview, where one was made
    assert len(site.pages) == len(sources) >= 6
    for source in sources:
        page = out / (source.with_name("index.html") if source.name == "README.md" else source.with_suffix(".html"))
        assert page in site.pages, source
        parsed = _Links()
        parsed.feed(page.read_text())
        assert parsed.tables == parsed.heads, f"{page}: a table without a header row cannot be sorted"
        for target in parsed.links + parsed.images:
            path = _local(target)
            if path is None:
                continue
            assert not path.endswith(".md"), f"{page} links the Markdown {target}, not its page"
            assert (page.parent / path).is_file(), f"{page} links {target}, which is not in the site"
        assert all(_local(src) for src in parsed.images), f"{page} shows an image from outside the site"
    for name in board_names(LEADERBOARDS, kind="evaluate"):
        text = (out / name / "index.html").read_text()
        board = load_manifest(LEADERBOARDS / name / "manifest.json")
        assert text.count("hjgym evaluate hjgym/") == sum(len(g.entries) for g in board.groups)
        assert (out / name / "manifest.json").read_bytes() == (LEADERBOARDS / name / "manifest.json").read_bytes()
        figures = sorted(p.name for p in (LEADERBOARDS / name / "figures").glob("*.png"))
        assert figures and all(f'src="figures/{f}"' in text for f in figures), name


def test_site_reports_what_it_cannot_resolve(tmp_path):
    root = tmp_path / "boards"
    (root / "b").mkdir(parents=True)
    (root / "b" / "manifest.json").write_text("{}")
    (root / "b" / "runs").mkdir()
    (root / "b" / "a figure.png").write_bytes(b"not really a png")
    (root / "b" / "README.md").write_text("# B\n\n![gone](figures/gone.png) [up](../../elsewhere.md) [runs](runs)\n\n"
                                          "![spaced](a%20figure.png)\n\n| a | b |\n|---|---:|\n| x | 1 |\n")
    (root / "README.md").write_text("# Boards\n\n[B](b/README.md) [anchor](#boards)\n")
    site = write_site(root, tmp_path / "out")
    assert sorted(site.unresolved) == [("b/README.md", "../../elsewhere.md", "outside the leaderboards folder"),
                                       ("b/README.md", "b/runs", "a folder, not a file"),
                                       ("b/README.md", "figures/gone.png", "no such file")]
    assert (tmp_path / "out" / "b" / "a figure.png").read_bytes() == b"not really a png"  # a quoted name, unquoted
    assert 'href="b/index.html"' in (tmp_path / "out" / "index.html").read_text()
    assert 'href="#boards"' in (tmp_path / "out" / "index.html").read_text()
    with pytest.raises(ValueError, match="beside the boards"):
        write_site(root, root / "site")
    with pytest.raises(FileNotFoundError, match="no leaderboards folder"):
        write_site(tmp_path / "nothing", tmp_path / "out2")


def test_leaderboard_index_html_command(tmp_path, capsys):
    root = tmp_path / "boards"
    shutil.copytree(LEADERBOARDS, root, ignore=shutil.ignore_patterns("*.traces"))
    assert main(["leaderboard", "index", "--root", str(root), "--html", str(tmp_path / "site")]) == 0
    out = capsys.readouterr().out
    assert "warning" not in out and f"wrote {tmp_path / 'site' / 'index.html'}" in out
    assert (root / "README.md").read_text() == (LEADERBOARDS / "README.md").read_text()


def _chrome():
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("no Chromium and chromedriver on PATH (Debian: apt-get install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium is not installed (pip install selenium)")
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless=new", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1280,1000"):
        options.add_argument(arg)
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        options.add_argument("--no-sandbox")  # Chromium refuses to run as root with its sandbox
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)


def _number(text: str) -> float:
    text = text.strip()
    if "/" in text and text.replace("/", "").isdigit():
        a, b = text.split("/")
        return int(a) / int(b)
    return float(text.split()[0].split("/")[0].rstrip("%"))


@pytest.mark.slow  # 10 s on 2 cores: past the fast loop's budget of 3 s a test
def test_site_in_headless_chromium(site):
    """Every page loads with no console error and every figure decodes; clicking a column header
    sorts the table by it, ascending then descending, keeping its rows."""
    from selenium.webdriver.common.by import By

    site, out = site
    driver = _chrome()
    try:
        for page in site.pages:
            driver.get(page.resolve().as_uri())
            errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
            assert not errors, f"{page}: {errors}"
            for img in driver.find_elements(By.TAG_NAME, "img"):
                loaded = driver.execute_script("return arguments[0].complete && arguments[0].naturalWidth > 0", img)
                assert loaded, f"{page}: figure {img.get_attribute('src')} did not load"
        driver.get((out / "dubins" / "index.html").resolve().as_uri())
        table = next(t for t in driver.find_elements(By.TAG_NAME, "table")
                     if any(h.text == "total cost" for h in t.find_elements(By.TAG_NAME, "th")))
        heads = table.find_elements(By.TAG_NAME, "th")
        col = [h.text for h in heads].index("total cost")

        def column():
            rows = table.find_elements(By.CSS_SELECTOR, "tbody tr")
            return [r.find_elements(By.TAG_NAME, "td")[0].text for r in rows], [
                _number(r.find_elements(By.TAG_NAME, "td")[col].text) for r in rows]

        labels, before = column()
        assert len(before) > 3 and before != sorted(before), "the stored order is already sorted: pick another column"
        driver.execute_script("arguments[0].scrollIntoView()", heads[col])
        heads[col].click()
        up_labels, up = column()
        assert up == sorted(before) and sorted(up_labels) == sorted(labels)
        assert heads[col].get_attribute("aria-sort") == "ascending"
        heads[col].click()
        _, down = column()
        assert down == sorted(before, reverse=True) and heads[col].get_attribute("aria-sort") == "descending"
        assert not [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    finally:
        driver.quit()
