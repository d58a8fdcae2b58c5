"""The repository explains itself: no file points outside the clone, and every citation of
docs/design.md names a section that exists.

A user's clone holds only what git tracks, so a reference to notes kept beside the repo during
development (a sibling folder, a design or style file that is not in the tree) is a dead link
for everyone else. The derivations the code relies on live in docs/design.md, in numbered
sections ("## N. Title") that docstrings, configs and the other docs cite as
"docs/design.md §N". The section sign is used for nothing else in the repository, so every
"§N" in it must be one of those sections.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DESIGN_DOC = ROOT / "docs" / "design.md"

# Built from pieces so that this file does not contain the phrases it looks for.
_SIBLING = "../" + "shared"
_FORBIDDEN = [
    re.compile(re.escape(_SIBLING)),
    re.compile(r"\b" + "DES" + r"IGN\.md\b"),
    re.compile(r"\b" + "STY" + r"LE\.md\b"),
    # shorthand citations of those notes: the capitalised name, a space, a section number
    re.compile(r"\b(?:" + "STY" + "LE|" + "DES" + r"IGN) \d"),
]
_SECTION = "\u00a7"
_CITATION = re.compile(_SECTION + r"+\s*(\d+)(?:\s*[-\u2013]\s*" + _SECTION + r"?\s*(\d+))?")
_HEADING = re.compile(r"^## (\d+)\. \S", re.MULTILINE)


def _repo_files() -> list[Path]:
    """Tracked files plus new ones git does not ignore (so a file counts before its commit)."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT,
                             check=True, capture_output=True).stdout
    except subprocess.CalledProcessError:
        pytest.skip("not a git checkout (e.g. an unpacked sdist)")
    paths = [ROOT / p for p in out.decode().split("\0") if p]
    return [p for p in paths if p.is_file()]


def _text_files() -> dict[str, str]:
    texts = {}
    for path in _repo_files():
        data = path.read_bytes()
        if b"\0" in data:
            continue  # binary (figures)
        try:
            texts[path.relative_to(ROOT).as_posix()] = data.decode("utf-8")
        except UnicodeDecodeError:
            continue
    return texts


def _line_of(text: str, pos: int) -> int:
    return text.count("\n", 0, pos) + 1


def test_no_file_refers_to_notes_outside_the_repo():
    hits = []
    for name, text in _text_files().items():
        for pattern in _FORBIDDEN:
            for m in pattern.finditer(text):
                hits.append(f"{name}:{_line_of(text, m.start())}: {m.group(0)!r}")
    assert not hits, ("these refer to files a clone does not have; cite docs/design.md §N "
                      "instead:\n" + "\n".join(hits))


def _design_sections() -> list[int]:
    return [int(n) for n in _HEADING.findall(DESIGN_DOC.read_text(encoding="utf-8"))]


def test_design_doc_sections_are_numbered_in_order():
    sections = _design_sections()
    assert sections, f"{DESIGN_DOC} has no '## N. Title' sections"
    assert sections == list(range(1, len(sections) + 1)), (
        f"docs/design.md sections must be numbered 1..N in order, got {sections}")


def test_every_section_citation_exists():
    sections = set(_design_sections())
    bad, cited = [], 0
    for name, text in _text_files().items():
        for m in _CITATION.finditer(text):
            for number in m.groups():
                if number is None:
                    continue
                cited += 1
                if int(number) not in sections:
                    bad.append(f"{name}:{_line_of(text, m.start())}: {m.group(0)!r}")
    assert cited > 0, "no docs/design.md citation found: is the pattern still right?"
    assert not bad, (f"cite sections that exist in docs/design.md ({sorted(sections)}):\n"
                     + "\n".join(bad))
