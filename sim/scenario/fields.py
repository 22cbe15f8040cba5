"""The scenario file's field readers: one error type and the checks every table uses.

Each reader takes the value, where it sits in the file (``"agents[3].x0"``) and
what is allowed, and raises :class:`ScenarioError` with one line that names all three.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


class ScenarioError(ValueError):
    """A scenario that cannot run; the message is one line naming the field and the fix."""


def sub_table(raw: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    """The table ``raw[key]`` (empty when absent); an error when it is not a table."""
    val = raw.get(key, {})
    if not isinstance(val, dict):
        raise ScenarioError(f"{key}: expected a table [{key}], got {type(val).__name__}")
    return val


def check_keys(tab: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    """Refuse any key of ``tab`` not in ``allowed``: nothing is accepted silently."""
    for k in tab:
        if k not in allowed:
            raise ScenarioError(f"{where}: unknown key {k!r}; allowed: {', '.join(allowed)}")


def need_key(tab: Mapping[str, Any], key: str, where: str) -> Any:
    """``tab[key]``, or an error naming ``where.key`` as missing."""
    if key not in tab:
        raise ScenarioError(f"{where}.{key}: missing")
    return tab[key]


def as_number(val: Any, where: str, what: str = "a number") -> float:
    """A finite int or float (not a bool) as float."""
    if isinstance(val, bool) or not isinstance(val, int | float):
        raise ScenarioError(f"{where}: expected {what}, got {val!r}")
    if not math.isfinite(val):
        raise ScenarioError(f"{where}: expected a finite number, got {val!r}")
    return float(val)


def as_int(val: Any, where: str) -> int:
    """An int (not a bool)."""
    if isinstance(val, bool) or not isinstance(val, int):
        raise ScenarioError(f"{where}: expected an integer, got {val!r}")
    return int(val)


def as_prob(val: Any, where: str) -> float:
    """A number in [0, 1]."""
    v = as_number(val, where, "a probability in [0, 1]")
    if not 0 <= v <= 1:
        raise ScenarioError(f"{where}: must lie in [0, 1], got {v!r}")
    return v


def as_choice(val: Any, where: str, allowed: tuple[str, ...]) -> str:
    """One of ``allowed``."""
    if val not in allowed:
        shown = "missing" if val is None else repr(val)
        raise ScenarioError(f"{where}: got {shown}; allowed: {', '.join(allowed)}")
    return val


def as_vector(val: Any, where: str) -> tuple[float, ...]:
    """A non-empty list of finite numbers, as a tuple of floats."""
    if not isinstance(val, list) or not val:
        raise ScenarioError(f"{where}: expected a non-empty list of numbers, got {val!r}")
    return tuple(as_number(v, f"{where}[{k}]") for k, v in enumerate(val))


IN_SECONDS_TWIN = {
    **{k: f"{k}_s" for k in ("every", "period", "offset")},
    **{f"{k}_s": k for k in ("every", "period", "offset")},
}
"""An interval's two forms, in steps and in seconds: ``every`` <-> ``every_s``, ``period`` <-> ``period_s``, ..."""

STEP_TOL = 1e-9
"""A duration within this many steps (relative) of a whole number of steps is that many steps (as agents.channel)."""


def whole_steps(sec: Any, dt: float, where: str, least: int = 1) -> int:
    """A duration in seconds as a whole number of steps of ``dt``, at least ``least``.

    Raises
    ------
    ScenarioError
        Naming ``where`` when ``sec`` is not a number, not a whole number of steps of
        ``run.dt``, or shorter than ``least`` steps.
    """
    val = as_number(sec, where, "seconds")
    steps = round(val / dt) if math.isfinite(val) else 0
    if not math.isfinite(val) or abs(val / dt - steps) > STEP_TOL * max(1.0, abs(val / dt)):
        raise ScenarioError(
            f"{where}: {val!r} s is not a whole number of steps of run.dt = {dt!r} s; "
            f"give a multiple of run.dt (e.g. {max(least, steps) * dt:g}) or change run.dt"
        )
    if steps < least:
        what = "at least one step" if least == 1 else f"at least {least} steps"
        raise ScenarioError(f"{where}: must be {what} (run.dt = {dt!r} s), got {val!r} s")
    return steps
