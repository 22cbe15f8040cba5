"""The grid of a sweep: ``--grid`` items, the scenario file's ``[sweep]`` table, values written back as TOML.

Grid keys are the keys ``--set`` accepts; a value may be any TOML value (an array
too, whose commas :func:`split_values` leaves alone). :func:`toml_value` writes a
value back so that the overrides of a cell parse to the value the grid holds.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sim.scenario.fields import IN_SECONDS_TWIN, ScenarioError
from sim.scenario.model import sweep_table


class SweepError(ScenarioError):
    """A sweep that cannot run; one line, exit 2 (the CLI treats it as bad input)."""


def split_values(text: str) -> list[str]:
    """Split ``v1,v2,...`` on the commas outside brackets, braces and quotes (a value may be a TOML array)."""
    out, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return [v.strip() for v in out]


def parse_value(text: str) -> Any:
    """A ``--set`` value: TOML, and a bare word as a string (as :func:`sim.scenario.overrides.apply_override` does)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def toml_value(v: Any) -> str:
    """``v`` as a TOML value, so that ``parse_value(toml_value(v)) == v``."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise SweepError(f"grid: cannot write {v!r} ({type(v).__name__}) as a scenario value")


def parse_grid_args(items: Sequence[str]) -> dict[str, list[Any]]:
    """``--grid KEY=V1,V2,...`` items to ``{key: [values]}``, in the order given."""
    grid: dict[str, list[Any]] = {}
    for item in items:
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise SweepError(f"--grid {item!r}: expected KEY=V1,V2,..., e.g. --grid network.comm.loss.p=0,0.1,0.3")
        if key in grid:
            raise SweepError(f"--grid {key}: given twice; give all its values in one --grid")
        parts = split_values(text)
        if any(p == "" for p in parts):
            raise SweepError(f"--grid {item!r}: an empty value; give values separated by commas")
        grid[key] = [parse_value(p) for p in parts]
    return grid


def read_scenario(path: str | Path) -> tuple[dict[str, Any], dict[str, list[Any]], int | None, bool]:
    """The scenario file without its ``[sweep]`` table; the table's grid, repeat (None if not given), presence."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise SweepError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"{path}: not valid TOML: {exc}") from None
    had = "sweep" in raw
    grid, repeat = sweep_table(raw.pop("sweep", {}))
    return raw, grid, repeat, had


MISSING = object()  # what value_at returns for a key the scenario does not set


def value_at(raw: Mapping[str, Any], key: str) -> Any:
    """The value ``key`` (a ``--set`` key) has in the raw scenario, or :data:`MISSING` if it is not set there.

    ``agents.<id>.field`` finds the agent by id, a number after a list (``network.links.0``)
    is an index, as :func:`sim.scenario.overrides.apply_override` reads them. ``network.links``
    not set is ``[]``: no override is the same run as an empty list of them.
    """
    parts = key.split(".")
    node: Any = raw
    if parts[0] == "agents" and len(parts) >= 3:
        match = [a for a in raw.get("agents", []) if isinstance(a, dict) and str(a.get("id")) == parts[1]]
        if not match:
            return MISSING
        node, parts = match[0], parts[2:]
    for part in parts:
        if isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        elif isinstance(node, Mapping) and part in node:
            node = node[part]
        else:
            return [] if key == "network.links" else MISSING
    return node


def value_or_default(raw: Mapping[str, Any], key: str) -> Any:
    """:func:`value_at`, or where the scenario does not set ``key``, the value a run then has, if known.

    Known defaults: every ``network.<channel>...`` key (an unset channel is ideal:
    :data:`agents.channel.models.IDEAL`), ``algorithm.id``, ``algorithm.eps`` and ``algorithm.layer_s``
    (the automatic width and its time constant) and the ``run`` table's keys.
    """
    v = value_at(raw, key)
    if v is not MISSING:
        return v
    from dataclasses import fields

    from agents.channel.models import CHANNELS, IDEAL
    from sim.scenario.network import MODEL_FIELD
    from sim.scenario.runconfig import RunConfig

    parts = key.split(".")
    if key == "algorithm.id":
        return 1
    if key == "algorithm.eps":
        return "auto"
    if key == "algorithm.layer_s":
        from agents.model.controllers import LAYER_TIME_S

        return LAYER_TIME_S
    if len(parts) == 2 and parts[0] == "run" and parts[1] in {f.name for f in fields(RunConfig)}:
        return getattr(RunConfig(), parts[1])
    if parts[0] == "network" and parts[-1] in ("every", "every_s"):
        # one interval in two forms: "every step" is every = 1 or every_s = 0; any other is known in one form only
        twin = value_at(raw, ".".join([*parts[:-1], IN_SECONDS_TWIN[parts[-1]]]))
        if twin is MISSING:
            return 1 if parts[-1] == "every" else 0
        if parts[-1] == "every_s":
            return 0 if twin == 1 else MISSING
        return 1 if twin == 0 else MISSING
    if len(parts) >= 3 and parts[0] == "network" and parts[1] in CHANNELS and parts[2] in MODEL_FIELD:
        node: Any = getattr(IDEAL, MODEL_FIELD[parts[2]])
        if parts[2] == "noise":
            return node if parts[3:] == ["std"] else MISSING
        for part in parts[3:]:
            if not hasattr(node, part):
                return MISSING
            node = getattr(node, part)
        return node if isinstance(node, bool | int | float | str) else MISSING
    return MISSING


def canon(v: Any) -> Any:
    """``v`` in a form that compares equal for equal scenario values (an int and the same float alike)."""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, int | float):
        return float(v)
    if isinstance(v, list | tuple):
        return tuple(canon(x) for x in v)
    if isinstance(v, Mapping):
        return tuple(sorted((str(k), canon(x)) for k, x in v.items()))
    return repr(v)


def union_values(first: Sequence[Any], second: Sequence[Any]) -> list[Any]:
    """The values of ``first`` then those of ``second`` it lacks; sorted when all are numbers (a grid axis)."""
    out = list(first)
    seen = {canon(v) for v in out}
    for v in second:
        if canon(v) not in seen:
            seen.add(canon(v))
            out.append(v)
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in out):
        out.sort()
    return out
