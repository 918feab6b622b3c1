"""The results record: benchmarks/results/MANIFEST.md cites every file kept there and nothing else,
docs/results.md stays a page of current tables, and the docs link only result files that exist."""
import itertools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
MANIFEST = RESULTS / "MANIFEST.md"
#: the documents whose benchmarks/results/ links must resolve
LINKING_DOCS = ("README.md", "docs/results.md", "docs/fidelity.md")
MAX_RESULTS_LINES = 300


def manifest_entries(text: str) -> list[str]:
    """The files a manifest cites: one per list line that starts with a backticked path
    (``- `speed_run_12.md`: ...``), relative to benchmarks/results/."""
    return re.findall(r"^- `([^`]+)`", text, re.M)


def expand_braces(path: str) -> list[str]:
    """`a.{md,json}` -> [`a.md`, `a.json`] (the docs' shorthand for a report's two files)."""
    parts = re.split(r"\{([^{}]*)\}", path)
    choices = [[p] if i % 2 == 0 else p.split(",") for i, p in enumerate(parts)]
    return ["".join(c) for c in itertools.product(*choices)]


def result_links(text: str) -> list[str]:
    """Every `benchmarks/results/...` path a document names (code spans, links, commands),
    with the shorthand braces expanded and trailing punctuation dropped."""
    found = re.findall(r"benchmarks/results/[^\s`)\]\"'<>|]*", text)
    paths = []
    for raw in found:
        for p in expand_braces(raw.rstrip(".,;:")):
            paths.append(p)
    return paths


def kept_files() -> set[str]:
    return {p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*") if p.is_file() and p != MANIFEST}


# ------------------------------------------------------------------ the helpers themselves
def test_manifest_entries_reads_only_list_lines_that_start_with_a_path():
    text = "intro `not_me.md`\n- `a/b.json`: what it is\n- `c.md`\n  - `nested.md` is not an entry\n* `star.md`\n"
    assert manifest_entries(text) == ["a/b.json", "c.md"]


def test_result_links_expands_braces_and_drops_punctuation():
    text = ("see `benchmarks/results/x.{md,json}`, and [pic](../benchmarks/results/d/p.png). "
            '--results-dir benchmarks/results/staged" and benchmarks/results/y.md.')
    assert result_links(text) == ["benchmarks/results/x.md", "benchmarks/results/x.json",
                                  "benchmarks/results/d/p.png", "benchmarks/results/staged",
                                  "benchmarks/results/y.md"]


# ------------------------------------------------------------------ the record
def test_every_kept_file_is_cited_by_the_manifest():
    assert MANIFEST.is_file(), "benchmarks/results/MANIFEST.md is missing"
    cited = set(manifest_entries(MANIFEST.read_text()))
    missing = sorted(kept_files() - cited)
    assert not missing, f"files under benchmarks/results/ that MANIFEST.md does not cite: {missing}"


def test_the_manifest_cites_only_files_that_exist():
    entries = manifest_entries(MANIFEST.read_text())
    dupes = sorted({e for e in entries if entries.count(e) > 1})
    assert not dupes, f"MANIFEST.md cites these files twice: {dupes}"
    absent = sorted(e for e in entries if not (RESULTS / e).is_file())
    assert not absent, f"MANIFEST.md cites files that do not exist under benchmarks/results/: {absent}"


def test_results_page_is_at_most_300_lines():
    n = len((ROOT / "docs" / "results.md").read_text().splitlines())
    assert n <= MAX_RESULTS_LINES, f"docs/results.md has {n} lines (at most {MAX_RESULTS_LINES}); history goes to docs/history.md"


@pytest.mark.parametrize("doc", LINKING_DOCS)
def test_docs_link_only_result_files_that_exist(doc):
    path = ROOT / doc
    if not path.exists():
        pytest.skip(f"{doc} does not exist")
    broken = sorted({p for p in result_links(path.read_text()) if not (ROOT / p).exists()})
    assert not broken, f"{doc} names benchmarks/results/ paths that do not exist: {broken}"


def test_history_names_removed_files_only_as_git_revisions():
    """docs/history.md cites superseded records as `<commit>:benchmarks/results/...` (git show), so a
    link there may name a removed file only with its commit."""
    path = ROOT / "docs" / "history.md"
    if not path.exists():
        pytest.skip("docs/history.md does not exist")
    text = path.read_text()
    for m in re.finditer(r"benchmarks/results/[^\s`)\]\"'<>|]*", text):
        rel = m.group(0).rstrip(".,;:")
        before = text[max(0, m.start() - 41):m.start()]
        if not re.search(r"\b[0-9a-f]{7,40}:$", before):
            for p in expand_braces(rel):
                assert (ROOT / p).exists(), f"docs/history.md names {p} without the commit that holds it"
