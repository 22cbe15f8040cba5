"""The layers of docs/architecture.md hold: no import cycle, no private name across modules, imports go down.

Every module of ``agents/``, ``router/`` and ``sim/`` is parsed (not imported), and
every import it makes of the project counts, the ones inside functions too: a lazy
import hides a cycle from the interpreter, not from a reader.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "router", "sim")

# The layers, lowest first: a module may import its own layer and the ones before it.
LAYERS: tuple[tuple[str, ...], ...] = (
    # maths, no I/O: the impairment models and their draws, then the paper's equations and what one agent is
    ("agents.channel",),
    ("agents.model",),
    # the wire format and files an agent writes, then the transport (Zenoh or in memory)
    ("agents.wire",),
    ("agents.transport",),
    # the router and its access control
    ("router",),
    # the agent process
    ("agents.node",),
    # a whole run: the scenario file, then the engine, results, recording, the networked run
    ("sim.scenario", "sim.zenoh_args", "sim.args"),
    ("sim.engine",),
    ("sim.results",),
    # ``hetdat sim`` drives the engine and writes the results
    ("sim.engine.command", "sim.engine.autostep"),
    ("sim.record",),
    ("sim.net",),
    ("sim.study",),
    ("sim.bench",),
    ("sim.demo",),
    ("sim.cli", "sim.api"),
)
MATHS = 2  # the first MATHS layers are the maths: they import only each other
# Imports that run the other way on purpose, each with the reason.
EXCEPTIONS: dict[tuple[str, str], str] = {}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            out[module_name(p)] = p
    return out


MODULES = modules()


def resolve(name: str) -> str | None:
    """The project module ``name`` refers to (a module or a name inside one), or None."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(mod: str) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) for every project import of ``mod``."""
    tree = ast.parse(MODULES[mod].read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = resolve(a.name)
                if target:
                    out.append((target, None, node.lineno))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in MODULES:
                    out.append((sub, None, node.lineno))
                else:
                    target = resolve(node.module)
                    if target:
                        out.append((target, a.name, node.lineno))
    return out


def layer_of(mod: str) -> int:
    if mod == "sim":  # the package re-exports the public API of sim.api, lazily (PEP 562): the top
        return layer_of("sim.api")
    if mod == "agents":  # likewise
        return layer_of("agents.channel")
    best, rank = -1, -1
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if (mod == prefix or mod.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank >= 0, f"{mod} is in no layer of tests/test_architecture.py: add it (and to docs/architecture.md)"
    return rank


def test_every_module_has_a_layer() -> None:
    for mod in MODULES:
        layer_of(mod)


def test_no_private_name_is_imported_from_another_module() -> None:
    bad = []
    for mod in MODULES:
        for target, name, line in imports(mod):
            if name and name.startswith("_") and not name.startswith("__") and target != mod:
                bad.append(f"{MODULES[mod].relative_to(ROOT)}:{line}: {name} from {target}")
    assert bad == [], "private names imported across modules:\n" + "\n".join(bad)


def test_no_private_name_is_reached_through_a_module() -> None:
    bad = []
    for path in MODULES.values():
        tree = ast.parse(path.read_text())
        aliases: dict[str, str] = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname and resolve(a.name) == a.name:
                        aliases[a.asname] = a.name
            elif isinstance(node, ast.ImportFrom) and node.module:
                for a in node.names:
                    if f"{node.module}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value.id}.{node.attr}")
    assert bad == [], "private names reached through another module:\n" + "\n".join(bad)


def test_imports_go_down_the_layers() -> None:
    bad = []
    for mod in MODULES:
        for target, _name, line in imports(mod):
            if (mod, target) in EXCEPTIONS:
                continue
            if layer_of(target) > layer_of(mod):
                bad.append(f"{MODULES[mod].relative_to(ROOT)}:{line}: {mod} imports {target}, a higher layer")
    assert bad == [], "imports that go up the layers:\n" + "\n".join(bad)


def test_the_maths_modules_import_only_each_other() -> None:
    bad = []
    for mod in MODULES:
        if layer_of(mod) >= MATHS:
            continue
        for target, _name, line in imports(mod):
            if layer_of(target) >= MATHS:
                bad.append(f"{MODULES[mod].relative_to(ROOT)}:{line}: {mod} imports {target}")
    assert bad == [], "maths modules importing more than maths:\n" + "\n".join(bad)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a list of modules, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n) :] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_no_import_cycle() -> None:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for mod in MODULES:
        for target, _name, _line in imports(mod):
            # a package's __init__ is imported with each of its modules; it must not import them back
            if target != mod:
                graph[mod].add(target)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


@pytest.mark.parametrize(
    ("graph", "cycle"),
    [
        ({"a": {"b"}, "b": {"c"}, "c": set()}, None),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
        ({"a": {"a"}}, ["a", "a"]),
    ],
)
def test_the_cycle_finder_finds_cycles(graph: dict[str, set[str]], cycle: list[str] | None) -> None:
    assert find_cycle(graph) == cycle


def test_every_module_is_named_in_its_row_of_docs_architecture() -> None:
    """Each module's file name appears on a line of docs/architecture.md that names its folder."""
    lines = (ROOT / "docs" / "architecture.md").read_text().splitlines()
    missing = []
    for path in MODULES.values():
        if path.name == "__init__.py":
            continue
        folder = path.parent.relative_to(ROOT).as_posix()
        if not any(f"`{folder}/" in ln and (f"`{path.name}`" in ln or f"`{folder}/{path.name}`" in ln) for ln in lines):
            missing.append(path.relative_to(ROOT).as_posix())
    assert missing == [], "modules docs/architecture.md does not name in their folder's row:\n" + "\n".join(missing)
