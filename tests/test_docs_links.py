"""Every relative link of the README and the docs resolves: the file exists, and a
``#section`` names a heading of that page (GitHub's anchors)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PAGES = sorted([REPO / "README.md", REPO / "benchmarks" / "README.md",
                *(REPO / "docs").glob("*.md")])

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~)")


def _prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code, where brackets are not links."""
    out, fenced = [], False
    for line in text.splitlines():
        if FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if not fenced:
            out.append(re.sub(r"`[^`]*`", "", line))
    return "\n".join(out)


def links(text: str) -> list[str]:
    """The targets of the Markdown links and images of ``text`` (outside code)."""
    return LINK.findall(_prose(text))


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    found, seen = set(), {}
    for line in _prose(page.read_text()).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            a = anchor(m.group(1))
            n = seen.get(a, 0)
            found.add(a if n == 0 else f"{a}-{n}")
            seen[a] = n + 1
    return found


def broken_links(page: Path) -> list[str]:
    """``target: why`` for every relative link of ``page`` that does not resolve."""
    bad = []
    for target in links(page.read_text()):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
            continue
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(f"{target}: no such file")
        elif frag and dest.suffix == ".md" and frag not in anchors(dest):
            bad.append(f"{target}: no heading #{frag} in {dest.name}")
    return bad


def test_the_checker_finds_links_files_and_headings(tmp_path):
    (tmp_path / "a.md").write_text("# Title\n\n## The UBO2014 layout (formats/x.py)\n"
                                   "## Title\n")
    page = tmp_path / "b.md"
    page.write_text("[ok](a.md) ![img](a.md#title-1) [sec](a.md#the-ubo2014-layout-formatsxpy)\n"
                    "[gone](missing.md) [bad](a.md#nope) [web](https://example.org/x)\n"
                    "`[code](not_a_link.md)`\n```\n[fenced](also_not.md)\n```\n[self](#nope)\n")
    assert broken_links(page) == ["missing.md: no such file", "a.md#nope: no heading #nope in a.md",
                                  "#nope: no heading #nope in b.md"]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_relative_link_resolves(page):
    assert broken_links(page) == []


def test_readme_keeps_table_1_in_one_block():
    """The README's one results table starts with its own line (replaced whole with new
    weights) and carries its command."""
    text = (REPO / "README.md").read_text()
    start = text.index("**Table 1 on our data**")
    block = text[start:].split("\n\n")
    assert "unibtf evaluate --db data/db" in block[0]
    assert block[1].startswith("| Method |") and block[1].count("\n| ") >= 5


def test_every_public_name_is_on_the_api_page():
    """docs/api.md names everything ``import unibtf`` exports (``__all__``)."""
    import unibtf

    page = (REPO / "docs" / "api.md").read_text()
    missing = [n for n in unibtf.__all__ if not re.search(rf"\b{re.escape(n)}\b", page)]
    assert missing == []
