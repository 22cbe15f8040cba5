"""The scenario file as read: its TOML parsed and the ``--set`` overrides applied, not yet validated.

:func:`read_raw` reads the file (one-line errors for a folder, an unreadable file,
bytes that are not UTF-8, text that is not TOML); :func:`apply_override` applies one
``--set key=value`` to the raw mapping, in place.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from agents.channel.models import CHANNELS
from sim.scenario.fields import IN_SECONDS_TWIN, ScenarioError
from sim.scenario.network import KINDED


def read_raw(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The scenario file as parsed TOML, ``--set`` overrides applied, not yet validated.

    Raises
    ------
    ScenarioError
        When the file cannot be read, is not UTF-8 or not TOML, or an override is malformed.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except IsADirectoryError:
        raise ScenarioError(
            f"{path}: is a folder, not a scenario file; give a TOML file, e.g. examples/paper.toml"
        ) from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror or type(exc).__name__})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            f"{path}: not a text file (byte {data[exc.start]:#04x} at offset {exc.start} is not UTF-8); "
            "a scenario is a UTF-8 TOML file, e.g. examples/paper.toml"
        ) from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    for item in overrides:
        apply_override(raw, item)
    return raw


def apply_override(raw: dict[str, Any], item: str) -> None:
    """Apply one ``--set key=value`` to the raw scenario dict, in place.

    Missing tables on the way are created. A list is addressed by index:
    ``network.links.0.loss.p`` is the first ``[[network.links]]`` entry's loss (index
    ``len`` adds an entry). Since ``--set`` cannot delete keys, setting
    ``graph.kind`` drops the file's edge list (and ``graph.edges`` the generator's keys),
    setting an interval in seconds (``every_s``, ``period_s``, ``offset_s``) drops the same
    interval in steps beside it (and the other way round), and changing the kind of a
    ``network.<channel>.delay``, ``.loss`` or ``.noise`` table drops the keys the new kind
    does not have.
    """
    if "=" not in item:
        raise ScenarioError(f"--set {item!r}: expected key=value, e.g. --set run.dt=2e-4")
    key, _, text = item.partition("=")
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    parts = key.split(".")
    if not all(parts):
        raise ScenarioError(f"--set {item!r}: empty part in key {key!r}")
    node: Any = raw
    rooted = True
    if parts[0] == "agents" and len(parts) >= 3:
        try:
            want = int(parts[1])
        except ValueError:
            raise ScenarioError(f"--set {item!r}: agents.<id>.<field> needs a numeric id, got {parts[1]!r}") from None
        match = [a for a in raw.get("agents", []) if isinstance(a, dict) and a.get("id") == want]
        if not match:
            ids = [a.get("id") for a in raw.get("agents", []) if isinstance(a, dict)]
            raise ScenarioError(f"--set {item!r}: no agent with id {want}; ids are {ids}")
        node, parts, rooted = match[0], parts[2:], False
    walked: list[str] = []
    for part in parts[:-1]:
        node = _step_into(node, part, item, ".".join(walked))
        walked.append(part)
    if isinstance(node, list):
        n = _list_index(node, parts[-1], item, ".".join(walked))
        if n == len(node):
            node.append(value)
        else:
            node[n] = value
        return
    old = node.get(parts[-1])
    node[parts[-1]] = value
    twin = IN_SECONDS_TWIN.get(parts[-1])
    whole = key.split(".")
    # an agent's period / offset, a channel's or a link entry's every: nowhere else
    interval = (not rooted and len(parts) == 1) or (
        parts[-1] in ("every", "every_s") and (whole[0] == "network" and whole[1] in CHANNELS and len(whole) == 3
                                               or whole[:2] == ["network", "links"] and len(whole) == 4)
    )  # fmt: skip
    if twin is not None and interval:
        # The same interval in steps and in seconds: the one set replaces the file's other one.
        node.pop(twin, None)
    if not rooted:
        return
    if parts[0] == "graph" and len(parts) == 2 and parts[1] in ("kind", "edges"):
        # A graph is given one way: setting a generator from the command line replaces the
        # file's edge list (and the other way round), since --set cannot delete keys.
        other = ("edges",) if parts[1] == "kind" else ("kind", "n", "mean_degree", "seed")
        for k in other:
            node.pop(k, None)
    elif len(parts) == 4 and parts[0] == "network" and parts[1] in CHANNELS and parts[3] == "kind":
        # The old kind's parameters would be unknown keys of the new one, and --set cannot delete them.
        kinds, default = KINDED.get(parts[2], ({}, ""))
        if value in kinds and value != (default if old is None else old):
            for k in [k for k in node if k not in kinds[value]]:
                del node[k]


def _list_index(node: list[Any], part: str, item: str, where: str) -> int:
    """``part`` as an index of the list at ``where``: 0 .. len - 1, or len to append an entry."""
    try:
        n = int(part)
    except ValueError:
        raise ScenarioError(
            f"--set {item!r}: {where} is a list; address an entry by its index 0..{len(node)}, e.g. {where}.0"
        ) from None
    if not 0 <= n <= len(node):
        raise ScenarioError(
            f"--set {item!r}: {where} has {len(node)} entries; give an index 0..{len(node) - 1} "
            f"(or {len(node)} to add one)"
        )
    return n


def _step_into(node: Any, part: str, item: str, where: str) -> Any:
    """The table (or list) ``part`` of ``node``, created as a table when missing (``--set`` makes its path)."""
    if isinstance(node, list):
        n = _list_index(node, part, item, where)
        if n == len(node):
            node.append({})
        nxt = node[n]
        if not isinstance(nxt, dict):
            raise ScenarioError(f"--set {item!r}: {where}.{part} is not a table")
        return nxt
    nxt = node.get(part)
    if nxt is None:
        nxt = node[part] = {}
    if not isinstance(nxt, dict | list):
        raise ScenarioError(f"--set {item!r}: {part!r} is not a table")
    return nxt
