"""The README stays short and every relative link in it reaches a file of the repository.

The reference lives in the guide (docs/guide/); the README is what a newcomer reads first, so it is
held to at most :data:`MAX_LINES` lines, and a link that no longer resolves (a page renamed or moved)
fails here, as MkDocs --strict fails on the guide's own links.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_LINES = 250
# [text](target) outside fenced blocks; the target up to a space (a title) or the closing parenthesis
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)[^)]*\)")
FENCE = re.compile(r"^```.*?^```", re.S | re.M)


def relative_links(text: str) -> list[str]:
    """The relative link targets of a Markdown text, without their #fragment, fenced blocks left out."""
    targets = [m.group(1) for m in LINK.finditer(FENCE.sub("", text))]
    # a scheme (https:, mailto:) or a fragment alone is not a file of the repository
    return [t.split("#", 1)[0] for t in targets if not re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", t) and t[0] != "#"]


def test_readme_is_short() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_LINES, f"README.md has {len(lines)} lines, at most {MAX_LINES}: move it to docs/guide/"


def test_every_relative_link_resolves() -> None:
    links = relative_links(README.read_text(encoding="utf-8"))
    assert links, "the README links the guide"
    missing = [t for t in links if not (README.parent / t).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_the_link_finder_sees_what_it_must() -> None:
    text = (
        '[a](docs/x.md) [b](https://e.org) [c](#top) [d](docs/y.md#part) [e](z.md "title")\n'
        "```sh\n[f](in/a/fence.md)\n```\n"
    )
    assert relative_links(text) == ["docs/x.md", "docs/y.md", "z.md"]
