"""Packaging metadata: SPDX license, a bounded build backend, and a constraints file that covers every dependency."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def pins() -> dict[str, Version]:
    out: dict[str, Version] = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r"([A-Za-z0-9._-]+)==([^\s;]+)", line)
        assert m, f"constraints.txt: {line!r} is not NAME==VERSION"
        name = canonicalize_name(m.group(1))
        assert name not in out, f"constraints.txt pins {name} twice"
        out[name] = Version(m.group(2))
    return out


def requirements() -> list[Requirement]:
    project = PYPROJECT["project"]
    reqs = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        reqs.extend(extra)
    return [Requirement(r) for r in reqs]


def test_license_is_an_spdx_expression() -> None:
    project = PYPROJECT["project"]
    assert project["license"] == "MIT"  # a string, not the deprecated {text = ...} table
    for f in project.get("license-files", []):
        assert list(ROOT.glob(f)), f"license-files names {f!r}, which matches no file"


def test_the_build_backend_is_pinned_to_a_range() -> None:
    (req,) = [Requirement(r) for r in PYPROJECT["build-system"]["requires"]]
    assert req.name == "setuptools"
    spec = req.specifier
    # 77 is the first setuptools to read an SPDX license string; the range must have an upper bound.
    assert not spec.contains("76.1.0") and spec.contains("77.0.3")
    assert any(s.operator in ("<", "<=", "~=", "==") for s in spec)


def test_constraints_pin_every_dependency_within_its_range() -> None:
    pinned = pins()
    for req in requirements():
        name = canonicalize_name(req.name)
        assert name in pinned, f"constraints.txt does not pin {req.name} ({req})"
        assert SpecifierSet(str(req.specifier)).contains(pinned[name], prereleases=True), (
            f"constraints.txt pins {name}=={pinned[name]}, outside pyproject's {req}"
        )
    assert "hetdat" not in pinned  # the project itself is never pinned


def test_make_installs_with_the_constraints() -> None:
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"pip install [^\n]*-e '\.\[test\]' -c constraints\.txt", make)


def test_the_repository_stands_alone() -> None:
    """The README points at nothing outside the repository, and every file it links is there."""
    readme = (ROOT / "README.md").read_text()
    assert "../shared" not in readme
    assert "(docs/ALGORITHMS.md)" in readme
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", readme)
    local = [link for link in links if "://" not in link]
    assert local, "the README links no file of the repository"
    missing = [link for link in local if not (ROOT / link).exists()]
    assert missing == [], f"the README links files that are not in the repository: {missing}"
    algorithms = (ROOT / "docs/ALGORITHMS.md").read_text()
    for label in ("u-single-i", "u-double-i", "u-euler-nofliter", "filter-double-i", "ucontrol-euler-nofliter"):
        assert label in algorithms, label  # the paper's equations, by the paper's names
    assert "../shared" not in algorithms
