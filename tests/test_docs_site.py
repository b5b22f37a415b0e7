"""The documentation site builds from the repository: ``mkdocs build --strict`` (mkdocs.yml at the
root, plain MkDocs, no plugins) with no warning, every page of docs/ in the navigation, and the
strict configuration really refuses a broken link, a missing anchor and a page left out of the
navigation (checked on a damaged copy).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _build(config, site):
    """Run ``mkdocs build --strict`` for ``config`` into ``site``; (exit code, output)."""
    try:
        import mkdocs  # noqa: F401
    except ImportError:
        pytest.fail("mkdocs is not installed: pip install -e '.[test]' (the test extra has mkdocs>=1.6)")
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config), "-d", str(site)],
                       capture_output=True, text=True, timeout=300, cwd=config.parent)
    return r.returncode, r.stdout + r.stderr


def _nav_files(nav):
    """The page files named in a mkdocs nav (nested lists of {title: file or list})."""
    out = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        out += _nav_files(value) if isinstance(value, list) else [value]
    return out


def test_nav_lists_every_page_once():
    import yaml

    config = yaml.safe_load((ROOT / "mkdocs.yml").read_text())
    pages = _nav_files(config["nav"])
    assert len(pages) == len(set(pages)), f"a page is twice in the nav: {pages}"
    assert set(pages) == {p.name for p in DOCS.glob("*.md")}
    assert pages[0] == "index.md"
    assert not config.get("plugins"), "the site is plain MkDocs (no plugins that may need the network)"


def test_site_builds_strict_without_warnings(tmp_path):
    code, out = _build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert code == 0, out[-3000:]
    assert "WARNING" not in out, out[-3000:]
    for page in DOCS.glob("*.md"):
        html = tmp_path / "site" / page.with_suffix(".html").name
        assert html.is_file(), f"{page.name} was not rendered"
    index = (tmp_path / "site" / "index.html").read_text()
    assert "lpvcert" in index and 'href="api.html"' in index


def test_strict_build_refuses_broken_links_anchors_and_orphans(tmp_path):
    shutil.copy(ROOT / "mkdocs.yml", tmp_path / "mkdocs.yml")
    shutil.copytree(DOCS, tmp_path / "docs")
    with open(tmp_path / "docs" / "index.md", "a") as f:
        f.write("\n[gone](no-such-page.md) [anchor](cli.md#no-such-anchor)\n")
    (tmp_path / "docs" / "orphan.md").write_text("# Not in the nav\n")
    code, out = _build(tmp_path / "mkdocs.yml", tmp_path / "site")
    assert code != 0
    for what in ("no-such-page.md", "no-such-anchor", "orphan.md"):
        assert what in out, f"the strict build did not report {what}: {out[-2000:]}"
