"""The documentation holds together: every relative link in README.md, ROADMAP.md,
benchmarks/README.md and docs/**/*.md points at a file that exists, and a link with a
``#fragment`` into a Markdown file at one of its headings (GitHub's anchor slugs). The README
stays a landing page of at most 250 lines."""

from __future__ import annotations

import re
import unicodedata
from functools import lru_cache
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_LINES = 250

FENCE = re.compile(r"^\s*(```|~~~)")
INLINE_CODE = re.compile(r"`[^`\n]*`")
LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...


def documentation_files() -> list[Path]:
    files = [ROOT / "README.md", ROOT / "ROADMAP.md", ROOT / "benchmarks" / "README.md"]
    files += sorted((ROOT / "docs").rglob("*.md"))
    return [path for path in files if path.is_file()]


def _prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks."""
    lines, inside = [], False
    for number, line in enumerate(text.splitlines(), start=1):
        if FENCE.match(line):
            inside = not inside
            continue
        if not inside:
            lines.append((number, line))
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: the rendered text lower-cased, every character that is
    not a letter, digit, space, hyphen or underscore dropped, spaces turned into hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # links and images -> their text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "").lower()
    kept = "".join(ch for ch in text
                   if ch in " -_" or unicodedata.category(ch)[0] in ("L", "N"))
    return kept.replace(" ", "-")


@lru_cache(maxsize=None)
def anchors(path: Path) -> frozenset[str]:
    seen: dict[str, int] = {}
    result = set()
    for _, line in _prose_lines(path.read_text(encoding="utf-8")):
        match = HEADING.match(line)
        if not match:
            continue
        base = slug(match.group(2))
        count = seen.get(base, 0)
        seen[base] = count + 1
        result.add(base if count == 0 else f"{base}-{count}")
    return frozenset(result)


def links(path: Path) -> list[tuple[int, str]]:
    found = []
    for number, line in _prose_lines(path.read_text(encoding="utf-8")):
        # a link may wrap inline code in its text ([`x`](y)); code outside links is no link
        for match in LINK.finditer(INLINE_CODE.sub(lambda m: "x" * len(m.group(0)), line)):
            target = line[match.start(1):match.end(1)]
            found.append((number, target))
    return found


def broken_links(path: Path) -> list[str]:
    problems = []
    for number, target in links(path):
        if EXTERNAL.match(target):
            continue
        file_part, _, fragment = target.partition("#")
        destination = (path.parent / unquote(file_part)).resolve() if file_part else path
        where = f"{path.relative_to(ROOT)}:{number}: {target}"
        if not destination.exists():
            problems.append(f"{where} (no such file)")
        elif fragment and destination.suffix == ".md" and unquote(fragment).lower() not in anchors(destination):
            problems.append(f"{where} (no heading with anchor #{fragment} in {destination.name})")
    return problems


@pytest.mark.parametrize("path", documentation_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []


def test_the_readme_is_a_landing_page():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"


def test_the_checker_sees_what_it_should(tmp_path):
    """The checker itself: it finds links outside code, ignores code, and computes GitHub's
    slugs (punctuation dropped, unicode letters kept, duplicates numbered)."""
    assert slug("Table II (fruit3d, detection rate in %, higher is better)") == \
        "table-ii-fruit3d-detection-rate-in--higher-is-better"
    assert slug("The `offripp` command: τ sweep §8.1") == "the-offripp-command-τ-sweep-81"
    page = tmp_path / "page.md"
    page.write_text("# Top\n\n## Top\n\n[ok](#top-1) [bad](#nowhere) [gone](missing.md) `[code](x.md)`\n"
                    "```\n[fenced](y.md)\n```\n[web](https://example.org) [`self`](page.md#top)\n",
                    encoding="utf-8")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        problems = broken_links(page)
    finally:
        ROOT = saved
    assert [p.split(": ", 1)[1].split(" (")[0] for p in problems] == ["#nowhere", "missing.md"]
