"""Every example of README.md and docs/ run as the docs' convention says (the runner: tests/docrunner.py).

One test per block, named ``PAGE:LINE-KIND``; a page's blocks run in order in one folder and one
namespace (a test run alone first runs the blocks before it). Long blocks run under
``make docs-check`` (``HETDAT_DOCS_LONG=1``) and are skipped, with that reason, otherwise.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests import docrunner
from tests.docrunner import LANGUAGES, ROOT, Page


def cases() -> list[object]:
    out = []
    for path in docrunner.pages():
        for i, ex in enumerate(docrunner.parse_page(path).examples()):
            block: docrunner.Block = ex.parsed
            marks = [pytest.mark.timeout(docrunner.LONG_TIMEOUT_S + 60)] if block.long else []
            out.append(pytest.param(path, i, id=f"{docrunner.rel(path)}:{block.line}-{block.label}", marks=marks))
    return out


@pytest.fixture(scope="module")
def running() -> dict[Path, Page]:
    """The pages begun in this session, by path (each with its folder)."""
    return {}


@pytest.mark.parametrize(("path", "index"), cases())
def test_example(path: Path, index: int, running: dict[Path, Page], tmp_path_factory: pytest.TempPathFactory) -> None:
    if path not in running:
        running[path] = Page.make(path, tmp_path_factory.mktemp(f"doc-{path.stem}"))
    page = running[path]
    why = page.skipped(index)
    if why:
        pytest.skip(why)
    failure = page.run(index)
    if failure:
        pytest.fail(failure, pytrace=False)


def test_the_pages_not_run_hold_no_runnable_block() -> None:
    """docs/decisions.md and the study reports are not run: a runnable block there would go unchecked."""
    skipped = [p for p in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))] if docrunner.excluded(p)]
    assert ROOT / "docs" / "decisions.md" in skipped
    found = [
        f"{docrunner.rel(p)}:{ex.parsed.line} ```{ex.parsed.lang}"
        for p in skipped
        for ex in docrunner.parse_page(p).examples()
        if ex.parsed.lang in LANGUAGES or ex.parsed.error
    ]
    assert found == [], "runnable blocks on pages the suite does not run (move them or change EXCLUDED):\n" + "\n".join(
        found
    )
