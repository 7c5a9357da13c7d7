"""The docs are reference: a README a newcomer reads in minutes, no issue numbers or earlier values in code or docs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("forestgen", "templates", "firmware_sim", "examples", "benchmarks", "fuzz", "tests", "docs", ".ci")
SUFFIXES = {".py", ".md", ".c", ".h", ".j2", ".sh", ".txt", ".mk", ".cmake", ".ld"}
HISTORY = re.compile(r"\b[Ii]ssues? ?#?\d+\b|\((?:was|before):? [-+]?\d")


def _files():
    yield ROOT / "README.md"
    for folder in SOURCES:
        for p in sorted((ROOT / folder).rglob("*")):
            if p.is_file() and (p.suffix in SUFFIXES or p.name == "Makefile") and "_vendor" not in p.parts:
                yield p


def test_the_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 120, f"README.md has {len(lines)} lines: explanations belong in docs/*.md"


def test_no_issue_numbers_or_earlier_values_in_code_or_docs():
    me = Path(__file__).resolve()
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()[:100]}" for p in _files() if p.resolve() != me
            for i, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
            if HISTORY.search(line)]
    assert not hits, "history belongs in git:\n" + "\n".join(hits)


def test_the_history_pattern_catches_what_it_is_for():
    assert HISTORY.search("see issue 12") and HISTORY.search("Issue 9's list") and HISTORY.search("20 % (was 50 %)")
    assert not HISTORY.search("the previous stride") and not HISTORY.search("was insertion sort")
