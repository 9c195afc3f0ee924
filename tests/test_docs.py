"""The repository is self-contained: no reference to files outside it, and no broken links.

A clone must not depend on the project's shared files (the science specification and the data
contract that the documentation was first written against); what they held is in
``docs/decisions.md`` and ``docs/cube.md``. Cheap: reads text files, imports nothing of
shapecube.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: where a reference to outside files would matter
SCANNED = ("README.md", "docs", "src", "notebooks", "tests", "benchmarks", "scripts")
TEXT_SUFFIXES = {".py", ".md", ".ipynb", ".sh", ".toml", ".txt", ".cfg", ".ini", ".yaml", ".yml", ".json", ".rst"}
SKIPPED_DIRS = {"__pycache__", ".ipynb_checkpoints", ".pytest_cache"}

#: references to files that are not part of a clone
FORBIDDEN = {
    "a path into ../shared": re.compile(r"\.\./shared"),
    "SPEC.md": re.compile(r"SPEC\.md"),
    "CONTRACT.md": re.compile(r"CONTRACT\.md"),
    "SPEC section": re.compile(r"SPEC sections?\b"),
    "a citation of SPEC (cite a heading of docs/decisions.md)": re.compile(r"\bSPEC\b"),
    "a citation of CONTRACT (use docs/cube.md)": re.compile(r"\bCONTRACT\b"),
}

#: files allowed to keep such references, for now. This file names the patterns. The others are
#: being edited by another developer; their replacements are listed in that work's notes.
#: Remove each entry once its file cites docs/decisions.md instead.
ALLOWED = (
    "tests/test_docs.py",
)


def _scanned_files():
    for entry in SCANNED:
        path = ROOT / entry
        if path.is_file():
            yield path
        elif path.is_dir():
            for p in sorted(path.rglob("*")):
                if p.is_file() and p.suffix in TEXT_SUFFIXES and not SKIPPED_DIRS & set(p.relative_to(ROOT).parts):
                    yield p


def _allowed(rel: str) -> bool:
    return any(rel == a or (a.endswith("/") and rel.startswith(a)) for a in ALLOWED)


def test_no_reference_to_files_outside_the_repository():
    problems = []
    for path in _scanned_files():
        rel = path.relative_to(ROOT).as_posix()
        if _allowed(rel):
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            for what, pattern in FORBIDDEN.items():
                if pattern.search(line):
                    problems.append(f"{rel}:{lineno}: {what}: {line.strip()[:100]}")
    assert not problems, "references to files outside the repository:\n" + "\n".join(problems)


# --- links -----------------------------------------------------------------------------------

_FENCE = re.compile(r"^\s*(```|~~~)")
_CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+\"[^\"]*\")?\s*$")
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def _prose_lines(text: str):
    """(line number, line) outside fenced code blocks."""
    fenced = False
    for lineno, line in enumerate(text.splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield lineno, line


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: its text (links and code marks removed), lowercased,
    punctuation dropped except '-' and '_', spaces turned into '-'."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading: its text
    text = re.sub(r"<[^>]+>", "", text).strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The heading anchors of a Markdown file (repeated headings get -1, -2, ... as on GitHub)."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in _prose_lines(path.read_text(encoding="utf-8")):
        m = _HEADING.match(line)
        if not m:
            continue
        slug = github_slug(m.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def links(path: Path):
    """(line number, target) of every link and image in a Markdown file, code excluded."""
    for lineno, line in _prose_lines(path.read_text(encoding="utf-8")):
        prose = _CODE_SPAN.sub("``", line)
        for m in _LINK.finditer(prose):
            yield lineno, m.group(1)
        m = _REF_DEF.match(prose)
        if m:
            yield lineno, m.group(1)


def _markdown_files():
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_slug_rules():
    assert github_slug("Priors") == "priors"
    assert github_slug("m and c") == "m-and-c"
    assert github_slug('The Euclid zero point: three readings of "S/N 10 at 24.5"') == \
        "the-euclid-zero-point-three-readings-of-sn-10-at-245"
    assert github_slug("`aperture`: the instrument's depth definition (the default)") == \
        "aperture-the-instruments-depth-definition-the-default"
    assert github_slug("The readings of the paper, one setting each") == "the-readings-of-the-paper-one-setting-each"


@pytest.mark.parametrize("md", _markdown_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(md):
    problems = []
    for lineno, target in links(md):
        if _SCHEME.match(target) or target.startswith("//"):
            continue  # an external address
        file_part, _, anchor = target.partition("#")
        dest = md if not file_part else (md.parent / file_part).resolve()
        where = f"{md.relative_to(ROOT).as_posix()}:{lineno}: {target}"
        if not dest.exists():
            problems.append(f"{where}: no such file")
            continue
        if ROOT not in dest.parents and dest != ROOT:
            problems.append(f"{where}: points outside the repository")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{where}: no heading with anchor #{anchor} in {dest.relative_to(ROOT).as_posix()}")
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_docs_index_lists_every_page():
    index = (ROOT / "docs" / "README.md").read_text(encoding="utf-8")
    for page in sorted((ROOT / "docs").glob("*.md")):
        if page.name != "README.md":
            assert f"]({page.name})" in index, f"docs/README.md does not link {page.name}"


_DOC_CITATION = re.compile(r"\bdocs/([\w./-]+\.md)#([\w-]+)")


def test_citations_of_docs_anchors_resolve():
    """Code and text cite the docs as ``docs/decisions.md#priors``: each such anchor exists."""
    problems = []
    for path in _scanned_files():
        rel = path.relative_to(ROOT).as_posix()
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for lineno, line in enumerate(text.splitlines(), 1):
            for m in _DOC_CITATION.finditer(line):
                page = ROOT / "docs" / m.group(1)
                if not page.exists():
                    problems.append(f"{rel}:{lineno}: docs/{m.group(1)}: no such page")
                elif m.group(2) not in anchors(page):
                    problems.append(f"{rel}:{lineno}: docs/{m.group(1)}#{m.group(2)}: no such heading")
    assert not problems, "citations of missing docs anchors:\n" + "\n".join(problems)
