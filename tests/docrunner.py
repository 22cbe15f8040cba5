"""The runner of the documents' examples: every console, toml and python block, as the docs' convention says.

Built on sybil: its Markdown lexer finds the fenced blocks (nested fences, blocks in lists and
quotes), and this module's parser (:func:`parse_blocks`) turns each runnable block into a sybil
``Region`` whose evaluator runs it; a page's examples share the page's namespace (the python
blocks, notebook style) and one temporary folder (a copy of ``examples/`` and ``tests/data/``).

The convention (README and ``docs/``):

- ```` ```console ````: ``$ `` starts a command (a trailing backslash continues it), the lines
  after it are its output (stdout and stderr together), matched line by line and in full; a line
  ``...`` matches any number of lines, ``...`` inside a line any text; a last line ``[exit N]``
  is the exit code expected (0 otherwise); a command with no output lines asserts only its exit
  code. Commands run in ``bash`` with the venv's ``bin`` first on PATH and ``HETDAT_STEP_CHECK``
  unset, as a user would have it.
- ```` ```toml ````: a whole scenario, checked with ``hetdat check``; after
  ``<!-- doc: fragment of examples/NAME.toml -->``, merged over that file (tables merged key by
  key, every other value replaced) and checked; after ``<!-- doc: file NAME -->``, written to NAME
  in the page's folder (any block but console may be a file; it is not run).
- ```` ```python ````: run in order in one namespace per page, in the page's folder.
- ``<!-- doc: long -->``: run only when ``HETDAT_DOCS_LONG=1`` (``make docs-check``), skipped
  with that reason otherwise. ``<!-- doc: not run: REASON -->``: a test that passes when the
  reason is given, fails when it is empty.
- A directive that names nothing the convention knows, or precedes no fenced block, is a failing
  test of its own line, never ignored.

``python -m tests.docrunner`` lists every block of the collected pages with what will be done with it.
"""

from __future__ import annotations

import difflib
import os
import re
import shutil
import signal
import subprocess
import sys
import tomllib
import traceback
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from sybil import Document, Example, Region
from sybil.example import SybilFailure
from sybil.parsers.markdown.lexers import RawFencedCodeBlockLexer

ROOT = Path(__file__).resolve().parents[1]
LANGUAGES = ("console", "toml", "python")
LONG_ENV = "HETDAT_DOCS_LONG"
# Pages that hold reports and records, no runnable examples (a test checks they hold none).
EXCLUDED = ("docs/study/", "docs/decisions.md")
COMMAND_TIMEOUT_S = 240.0  # under pytest-timeout's 300 s for one test
LONG_TIMEOUT_S = 3000.0
SHOWN_LINES = 40  # of a command's output in a failure, first and last halves

FENCE_INFO = re.compile(r"(?P<language>[^\s`{]*)[^\n]*$\n", re.MULTILINE)
DIRECTIVE = re.compile(r"<!--\s*doc:(?P<args>(?:(?!-->).)*?)-->", re.DOTALL)
TRAILING_DIRECTIVE = re.compile(r"<!--\s*doc:(?P<args>(?:(?!-->).)*?)-->\s*\Z", re.DOTALL)
EXIT_LINE = re.compile(r"\[exit (\d+)\]")
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
KNOWN = "long, not run: REASON, fragment of examples/NAME.toml, file NAME"


@dataclass(frozen=True)
class Block:
    """One fenced block of a page and what its directives say to do with it."""

    lang: str
    source: str
    line: int  # the opening fence's line, 1-based
    long: bool = False
    not_run: str | None = None  # the reason, when the block is not run
    fragment_of: str | None = None
    file: str | None = None
    error: str | None = None  # a directive the convention does not allow here

    @property
    def body_line(self) -> int:
        """The line of the block's first line of text."""
        return self.line + 1

    @property
    def label(self) -> str:
        """The kind of test: the language, and ``long``, ``not-run``, ``file`` or ``fragment``."""
        extra = "-not-run" if self.not_run is not None else "-long" if self.long else ""
        extra += "-file" if self.file else "-fragment" if self.fragment_of else ""
        return f"{self.lang or 'block'}{extra}"


@dataclass(frozen=True)
class Command:
    """One ``$ `` command of a console block: its line, text, expected output and exit code."""

    line: int
    text: str
    expected: list[str]
    exit: int


def apply_directive(block: Block, args: str, line: int) -> Block:
    """``block`` with the directive ``args`` (the text after ``doc:``) of ``line`` applied."""
    args = " ".join(args.split())
    if args == "long":
        return replace(block, long=True)
    if args.startswith("not run"):
        reason = args.removeprefix("not run").strip()
        if not reason.startswith(":"):
            return replace(block, error=f"line {line}: write `not run: REASON` (the reason is required)")
        return replace(block, not_run=reason[1:].strip())
    if args.startswith("fragment of "):
        return replace(block, fragment_of=args.removeprefix("fragment of ").strip())
    if args.startswith("file "):
        return replace(block, file=args.removeprefix("file ").strip())
    return replace(block, error=f"line {line}: unknown directive `doc: {args}` (the convention's: {KNOWN})")


def check_directives(block: Block) -> Block:
    """``block`` with an ``error`` if its directives do not fit its language or each other."""
    if block.error:
        return block
    if block.lang == "console" and block.file:
        return replace(block, error="a console block cannot be a file (write the file in a toml or text block)")
    if block.fragment_of and (block.lang != "toml" or block.file):
        return replace(block, error="`fragment of` applies to a toml block that is not also a file")
    if block.lang not in LANGUAGES and not block.file and (block.long or block.not_run is not None):
        return replace(block, error=f"a ```{block.lang} block is never run: the directive applies to {LANGUAGES}")
    return block


def parse_blocks(document: Document) -> Iterator[Region]:
    """The sybil parser: a region for each runnable block, and for each misplaced directive."""
    text = document.text
    used: set[int] = set()
    fences = list(RawFencedCodeBlockLexer(info_pattern=FENCE_INFO)(document))
    spans = [(f.start, f.end) for f in fences]
    # a block shown inside a longer fence (a page showing the convention) is text, not an example
    outer = [f for f in fences if not any(a <= f.start and f.end <= b and (a, b) != (f.start, f.end) for a, b in spans)]
    for lexed in sorted(outer, key=lambda f: f.start):
        lang = lexed.lexemes["language"]
        line = text.count("\n", 0, lexed.start) + 1
        block = Block(lang=lang, source=str(lexed.lexemes["source"]), line=line)
        before = text[: lexed.start]
        while (m := TRAILING_DIRECTIVE.search(before)) is not None:
            used.add(m.start())
            block = apply_directive(block, m.group("args"), text.count("\n", 0, m.start()) + 1)
            before = before[: m.start()]
        block = check_directives(block)
        if lang in LANGUAGES or block.file or block.error:
            yield Region(lexed.start, lexed.end, parsed=block, evaluator=evaluate)
    for m in DIRECTIVE.finditer(text):
        inside = any(a <= m.start() < b for a, b in spans)  # a page may show the convention in a block
        if m.start() not in used and not inside:
            line = text.count("\n", 0, m.start()) + 1
            args = " ".join(m.group("args").split())
            error = f"line {line}: `doc: {args}` precedes no fenced block (only blank lines may be between them)"
            yield Region(m.start(), m.end(), parsed=Block("directive", "", line, error=error), evaluator=evaluate)


def parse_page(path: Path) -> Document:
    """The page at ``path`` parsed into its examples."""
    return Document.parse(str(Path(path).resolve()), parse_blocks)


def pages(root: Path = ROOT) -> list[Path]:
    """The pages whose examples the suite runs: README.md and docs/**/*.md but the EXCLUDED."""
    found = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    return [p for p in found if p.is_file() and not excluded(p, root)]


def excluded(path: Path, root: Path = ROOT) -> bool:
    """Whether ``path`` is a page of reports or records, not run."""
    rel = path.relative_to(root).as_posix()
    return any(rel.startswith(e) if e.endswith("/") else rel == e for e in EXCLUDED)


def long_enabled() -> bool:
    """Whether the long examples run (``make docs-check``)."""
    return os.environ.get(LONG_ENV, "") == "1"


# ------------------------------------------------------------------ a page's folder and its order


@dataclass
class Page:
    """A page being run: its examples, its folder, which ran and which failed."""

    document: Document
    folder: Path
    examples: list[Example] = field(default_factory=list)
    done: dict[int, str | None] = field(default_factory=dict)  # index -> failure or None

    @classmethod
    def make(cls, path: Path, folder: Path, root: Path = ROOT) -> Page:
        """The page at ``path`` with ``folder`` set up as a user's: ``examples/`` and ``tests/data/`` copied."""
        document = parse_page(path)
        folder.mkdir(parents=True, exist_ok=True)
        shutil.copytree(root / "examples", folder / "examples", dirs_exist_ok=True)
        shutil.copytree(root / "tests" / "data", folder / "tests" / "data", dirs_exist_ok=True)
        page = cls(document, folder, list(document.examples()))
        document.page = page  # type: ignore[attr-defined]  # the evaluators find the folder here
        return page

    def skipped(self, index: int) -> str | None:
        """Why example ``index`` is not run now (a long one without HETDAT_DOCS_LONG=1), or None."""
        block: Block = self.examples[index].parsed
        if block.long and not long_enabled() and block.not_run is None:
            return f"long example: run by `make docs-check` ({LONG_ENV}=1)"
        return None

    def run(self, index: int) -> str | None:
        """Run example ``index`` after every earlier one not yet run (in order); its failure or None."""
        for i in range(index):
            if i not in self.done and self.skipped(i) is None:
                self.done[i] = self.evaluate(i)
        earlier = [self.where(i) for i in range(index) if self.done.get(i)]
        failure = self.evaluate(index)
        self.done[index] = failure
        if failure and earlier:
            failure += "\n(earlier examples of this page failed too: " + ", ".join(earlier) + ")"
        return failure

    def evaluate(self, index: int) -> str | None:
        """Example ``index`` evaluated: sybil's failure text (file, line, what differed) or None."""
        try:
            self.examples[index].evaluate()
        except SybilFailure as exc:
            return str(exc)
        return None

    def where(self, index: int) -> str:
        """``page:line`` of example ``index``."""
        ex = self.examples[index]
        return f"{Path(ex.path).name}:{ex.line}"


# ------------------------------------------------------------------ the evaluators


def evaluate(example: Example) -> str | None:
    """Sybil's evaluator of every block: what differed, or None when the block holds."""
    block: Block = example.parsed
    page: Page = example.document.page  # type: ignore[attr-defined]
    where = f"{rel(example.path)}:{block.line}"
    if block.error:
        return f"{where}: {block.error}"
    if block.not_run is not None:
        return None if block.not_run else f"{where}: `doc: not run:` needs its reason"
    if block.file:
        target = page.folder / block.file
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(block.source)
        return None
    if block.lang == "console":
        return run_console(block, page.folder, where)
    if block.lang == "toml":
        return check_toml(block, page.folder, where)
    return run_python(block, example.namespace, page.folder, str(Path(example.path)))


def rel(path: str | Path) -> str:
    """``path`` relative to the repository when inside it."""
    p = Path(path).resolve()
    return p.relative_to(ROOT).as_posix() if p.is_relative_to(ROOT) else str(p)


def user_env() -> dict[str, str]:
    """The environment of a user's shell: the venv's bin first, HETDAT_STEP_CHECK unset, no width set."""
    env = dict(os.environ)
    for key in ("HETDAT_STEP_CHECK", "COLUMNS", "LINES", LONG_ENV):
        env.pop(key, None)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


def parse_console(block: Block) -> list[Command] | str:
    """The commands of a console block, or what is wrong with it."""
    lines = block.source.splitlines()
    commands: list[Command] = []
    i = 0
    while i < len(lines):
        line = lines[i]
        if not line.startswith("$ "):
            if line.strip():
                return f"line {block.body_line + i}: output before the first `$ ` command"
            i += 1
            continue
        start, text = block.body_line + i, line[2:]
        while text.endswith("\\") and i + 1 < len(lines):
            i += 1
            text += "\n" + lines[i]
        i += 1
        out: list[str] = []
        while i < len(lines) and not lines[i].startswith("$ "):
            out.append(lines[i].rstrip())
            i += 1
        while out and not out[-1]:
            out.pop()
        code = 0
        if out and (m := EXIT_LINE.fullmatch(out[-1].strip())):
            code = int(m.group(1))
            out.pop()
        commands.append(Command(start, text, out, code))
    return commands


def shown(output: str) -> list[str]:
    """The lines a terminal would show of ``output``: colours dropped, a carriage return overwrites."""
    lines = [ANSI.sub("", ln).rsplit("\r", 1)[-1].rstrip() for ln in output.split("\n")]
    while lines and not lines[-1]:
        lines.pop()
    return lines


def line_matches(pattern: str, line: str) -> bool:
    """Whether output ``line`` is the expected ``pattern`` (``...`` inside it matches any text)."""
    if "..." not in pattern:
        return pattern == line
    return re.fullmatch(".*".join(re.escape(part) for part in pattern.split("...")), line, re.DOTALL) is not None


def output_matches(expected: list[str], actual: list[str]) -> bool:
    """Whether ``actual`` is ``expected`` line by line, a line ``...`` matching any number of lines."""
    prev = [True] + [False] * len(actual)  # prev[j]: the expected lines so far match actual[:j]
    for e in expected:
        cur = [False] * (len(actual) + 1)
        if e.strip() == "...":
            cur[0] = prev[0]
            for j in range(1, len(actual) + 1):
                cur[j] = prev[j] or cur[j - 1]
        else:
            for j in range(1, len(actual) + 1):
                cur[j] = prev[j - 1] and line_matches(e, actual[j - 1])
        prev = cur
    return prev[-1]


def clipped(lines: list[str]) -> list[str]:
    """At most SHOWN_LINES of ``lines``: the first and last halves."""
    if len(lines) <= SHOWN_LINES:
        return lines
    half = SHOWN_LINES // 2
    return [*lines[:half], f"[... {len(lines) - SHOWN_LINES} lines ...]", *lines[-half:]]


def run_shell(text: str, folder: Path, timeout: float) -> tuple[int, str]:
    """``text`` run by bash in ``folder`` (its own process group, killed on timeout): exit code and output."""
    with subprocess.Popen(
        ["bash", "-c", text],
        cwd=folder,
        env=user_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        errors="replace",
        start_new_session=True,
    ) as proc:
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
            return -1, out + f"\n[the runner killed it after {timeout:g} s]"
        return proc.returncode, out


def run_console(block: Block, folder: Path, where: str) -> str | None:
    """Each command of a console block, its output and exit code checked; the first failure or None."""
    commands = parse_console(block)
    if isinstance(commands, str):
        return f"{where}: {commands}"
    page = where.rsplit(":", 1)[0]
    for cmd in commands:
        code, out = run_shell(cmd.text, folder, LONG_TIMEOUT_S if block.long else COMMAND_TIMEOUT_S)
        actual = shown(out)
        same = not cmd.expected or output_matches(cmd.expected, actual)
        if code == cmd.exit and same:
            continue
        msg = [f"{page}:{cmd.line}: $ {cmd.text}"]
        if code != cmd.exit:
            msg.append(f"exit code {code}, the page expects {cmd.exit}")
        if not same:
            msg.append("expected output (the page):")
            msg += [f"  | {ln}" for ln in clipped(cmd.expected)]
        msg.append("actual output:")
        msg += [f"  | {ln}" for ln in clipped(actual)] or ["  (nothing)"]
        if not same:
            diff = difflib.unified_diff(cmd.expected, actual, "expected", "actual", n=1, lineterm="")
            msg += ["diff (a `...` line or `...` inside a line matches anything):", *clipped(list(diff))]
        return "\n".join(msg)
    return None


def merged(base: Mapping[str, Any], fragment: Mapping[str, Any]) -> dict[str, Any]:
    """``fragment`` over ``base``: tables merged key by key, every other value (arrays too) replaced."""
    out = dict(base)
    for key, value in fragment.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def toml_text(doc: Mapping[str, Any]) -> str:
    """``doc`` as TOML, one top-level key a line (tables inline), read back equal by tomllib."""
    from sim.study.grid import toml_value

    return "".join(f"{key} = {toml_value(value)}\n" for key, value in doc.items())


def check_toml(block: Block, folder: Path, where: str) -> str | None:
    """A scenario block (or a fragment merged over its base) checked with ``hetdat check``; a failure or None."""
    if block.fragment_of:
        base = folder / block.fragment_of
        if not base.is_file():
            return f"{where}: the fragment's base {block.fragment_of} is not in the page's folder"
        try:
            fragment = tomllib.loads(block.source)
        except tomllib.TOMLDecodeError as exc:
            return f"{where}: the fragment is not TOML ({exc}; its line 1 is the page's line {block.body_line})"
        text = toml_text(merged(tomllib.loads(base.read_text()), fragment))
        path = base.parent / f".doc-{block.line}-fragment-{base.name}"  # beside its base: relative paths hold
    else:
        text, path = block.source, folder / f".doc-{block.line}-scenario.toml"
    path.write_text(text)
    cmd = f"{sys.executable} -m sim.cli check {path.relative_to(folder)}"
    code, out = run_shell(cmd, folder, COMMAND_TIMEOUT_S)
    if code == 0:
        return None
    what = f"merged over {block.fragment_of}" if block.fragment_of else "as a whole scenario"
    lines = [f"  | {ln}" for ln in clipped(shown(out))]
    return "\n".join([f"{where}: `hetdat check` of the block ({what}) exited {code}:", *lines])


def run_python(block: Block, namespace: dict[str, Any], folder: Path, path: str) -> str | None:
    """A python block run in the page's namespace and folder, as a user would (HETDAT_STEP_CHECK unset)."""
    code = compile("\n" * (block.body_line - 1) + block.source, path, "exec")  # tracebacks name the page's lines
    where = f"{rel(path)}:{block.line}"
    cwd, check = Path.cwd(), os.environ.pop("HETDAT_STEP_CHECK", None)
    try:
        os.chdir(folder)
        exec(code, namespace)
    except Exception as exc:
        tb = traceback.format_exception(type(exc), exc, exc.__traceback__.tb_next if exc.__traceback__ else None)
        return f"{where}: the python block raised:\n" + "".join(tb)
    finally:
        os.chdir(cwd)
        if check is not None:
            os.environ["HETDAT_STEP_CHECK"] = check
    return None


def describe(paths: Iterable[Path]) -> Iterator[str]:
    """One line per block of ``paths``: where it is and what the runner does with it."""
    for path in paths:
        for ex in parse_page(path).examples():
            b: Block = ex.parsed
            what = (
                f"ERROR {b.error}"
                if b.error
                else f"not run: {b.not_run or '(no reason: fails)'}"
                if b.not_run is not None
                else f"written to {b.file}"
                if b.file
                else ("long " if b.long else "") + {"console": "run", "toml": "checked", "python": "run"}[b.lang]
            )
            extra = f" (fragment of {b.fragment_of})" if b.fragment_of else ""
            yield f"{rel(path)}:{b.line}\t{b.lang}\t{what}{extra}"


if __name__ == "__main__":
    for row in describe(pages()):
        print(row)
