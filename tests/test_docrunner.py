"""The docs' example runner (tests/docrunner.py) on small pages of its own (tests/data/docs/)."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from tests import docrunner
from tests.docrunner import Block, Page

PAGES = Path(__file__).parent / "data" / "docs"


def page(name: str, tmp_path: Path) -> Page:
    return Page.make(PAGES / name, tmp_path / name.removesuffix(".md"))


def line_of(name: str, text: str) -> int:
    """The 1-based line of ``name`` that starts with ``text``."""
    return next(i for i, ln in enumerate((PAGES / name).read_text().splitlines(), 1) if ln.startswith(text))


def run_all(p: Page) -> list[str | None]:
    return [None if p.skipped(i) else p.run(i) for i in range(len(p.examples))]


def test_console_blocks_that_hold_pass(tmp_path: Path) -> None:
    p = page("console.md", tmp_path)
    assert [ex.parsed.lang for ex in p.examples] == ["console"] * 3
    assert run_all(p) == [None, None, None]


def test_a_shown_output_that_differs_fails_naming_the_file_line_and_both_outputs(tmp_path: Path) -> None:
    p = page("console-wrong.md", tmp_path)
    failure = p.run(0)
    assert failure is not None
    assert f"console-wrong.md:{line_of('console-wrong.md', '$ printf')}: $ printf" in failure
    expected = failure.split("expected output (the page):")[1].split("actual output:")[0]
    actual = failure.split("actual output:")[1].split("diff")[0]
    assert "  | gamma" in expected and "gamma" not in actual
    assert "  | beta" in actual
    assert "-gamma" in failure and "+beta" in failure  # the diff


def test_a_wrong_exit_code_fails(tmp_path: Path) -> None:
    failure = page("console-wrong.md", tmp_path).run(1)
    assert failure is not None
    assert f"console-wrong.md:{line_of('console-wrong.md', '$ exit 3')}" in failure
    assert "exit code 3, the page expects 0" in failure


def test_the_output_matching() -> None:
    m = docrunner.output_matches
    assert m(["a", "...", "d"], ["a", "b", "c", "d"])
    assert m(["a", "...", "b"], ["a", "b"])  # ... matches no line too
    assert m(["took ... s"], ["took 1.5 s"])
    assert not m(["a"], ["a", "b"])  # the whole output is shown, or `...` says what is left out
    assert not m(["a", "...", "d"], ["a", "b", "c"])
    assert not m(["took ... s"], ["took 1.5 ms!"])
    assert not m(["a.b"], ["axb"])  # the rest of a line is literal


def test_a_console_block_is_read_as_commands_outputs_and_exit_codes() -> None:
    text = "$ echo a \\\n  b\na b\n$ false\n[exit 1]\n$ true\n"
    cmds = docrunner.parse_console(Block("console", text, 10))
    assert isinstance(cmds, list)
    assert [(c.line, c.text, c.expected, c.exit) for c in cmds] == [
        (11, "echo a \\\n  b", ["a b"], 0),
        (14, "false", [], 1),
        (16, "true", [], 0),
    ]
    assert (
        docrunner.parse_console(Block("console", "stray\n$ true\n", 1))
        == "line 2: output before the first `$ ` command"
    )


def test_a_terminal_line_is_what_a_carriage_return_leaves() -> None:
    assert docrunner.shown("10%\r50%\r100%\n\x1b[1mdone\x1b[0m\n\n") == ["100%", "done"]


def test_a_fragment_is_checked_merged_over_its_base_and_a_file_block_is_written(tmp_path: Path) -> None:
    p = page("toml.md", tmp_path)
    assert [(ex.parsed.lang, ex.parsed.label) for ex in p.examples] == [
        ("toml", "toml-fragment"),
        ("toml", "toml-file"),
        ("console", "console"),
        ("toml", "toml"),
    ]
    assert run_all(p) == [None, None, None, None]
    (merged,) = (p.folder / "examples").glob(".doc-*-fragment-paper.toml")
    base = tomllib.loads((p.folder / "examples" / "paper.toml").read_text())
    got = tomllib.loads(merged.read_text())
    assert got["run"] == {
        **base["run"],
        "T": 2.0,
        "tail_from": 1.0,
    }  # the fragment's key replaced, the base's others kept
    assert got["agents"] == base["agents"]
    assert (p.folder / "my-team.toml").read_text().startswith('name = "two-agents"')


def test_a_fragment_that_breaks_its_base_fails_with_the_checks_error(tmp_path: Path) -> None:
    failure = page("toml-wrong.md", tmp_path).run(0)
    assert failure is not None
    assert f"toml-wrong.md:{line_of('toml-wrong.md', '```toml')}: `hetdat check` of the block" in failure
    assert "merged over examples/paper.toml" in failure and "exited 2" in failure
    assert "dt" in failure.split("exited 2")[1]  # the check's own message, naming the field


def test_merging_replaces_values_and_merges_tables() -> None:
    base = {"a": {"x": 1, "y": [1, 2]}, "agents": [{"id": 1}], "name": "b"}
    assert docrunner.merged(base, {"a": {"y": [3]}, "agents": [{"id": 2}]}) == {
        "a": {"x": 1, "y": [3]},
        "agents": [{"id": 2}],
        "name": "b",
    }


def test_a_python_page_runs_in_order_in_one_namespace_and_folder(tmp_path: Path) -> None:
    p = page("python.md", tmp_path)
    assert p.run(2) is None  # run alone, it runs the blocks before it first
    assert (p.folder / "python-ran.txt").read_text() == "42"
    assert p.document.namespace["answer"] == 42
    failure = p.run(3)
    assert failure is not None
    raised = line_of("python.md", "raise ValueError")
    assert f"python.md:{raised - 1}: the python block raised" in failure
    assert f"line {raised}" in failure and "ValueError: the third block fails" in failure


def test_long_blocks_run_only_under_docs_check(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(docrunner.LONG_ENV, raising=False)
    p = page("long-not-run.md", tmp_path)
    assert p.skipped(0) is not None and "make docs-check" in p.skipped(0)
    assert p.run(1) is None
    assert not (p.folder / "long-ran.txt").exists()  # not run before the next block either
    monkeypatch.setenv(docrunner.LONG_ENV, "1")
    assert p.skipped(0) is None
    assert p.run(0) is None and (p.folder / "long-ran.txt").exists()


def test_not_run_blocks_need_their_reason_and_bad_directives_fail(tmp_path: Path) -> None:
    p = page("long-not-run.md", tmp_path)
    blocks = [ex.parsed for ex in p.examples]
    assert [b.label for b in blocks] == [
        "console-long",
        "console",
        "console-not-run",
        "console-not-run",
        "console",
        "directive",
    ]
    assert blocks[2].not_run == "it needs several hosts"
    assert p.run(2) is None
    assert "needs its reason" in (p.run(3) or "")
    assert "unknown directive `doc: sometimes`" in (p.run(4) or "")
    lines = (PAGES / "long-not-run.md").read_text().splitlines()
    dangling = max(i for i, ln in enumerate(lines, 1) if ln == "<!-- doc: long -->")
    assert f"line {dangling}: `doc: long` precedes no fenced block" in (p.run(5) or "")


def test_the_listing_names_every_block() -> None:
    rows = list(docrunner.describe([PAGES / "long-not-run.md"]))
    assert len(rows) == 6
    assert any("not run: it needs several hosts" in r for r in rows)
