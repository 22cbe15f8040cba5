"""How the report writes things: the grid keys and metrics it compares, numbers, grid values and key names.

Also :class:`Section`, one part of the report as Markdown with the figures it names.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from sim.study.grid import toml_value

TRACK, MEAN = "tracking_error_max_tail", "mean_error_max_tail"  # what the crossovers and maps compare
METRIC_NAMES = {TRACK: "tail tracking error (max)", MEAN: "tail mean error (max)"}
DELAY_KEYS = ("network.comm.delay.value", "network.comm.delay.mean")
LOSS_KEY = "network.comm.loss.p"
NOISE_KEY = "network.sensing.noise.std"
EVERY_KEY = "network.sensing.every"
EVERY_S_KEY = "network.sensing.every_s"
LINKS_KEY = "network.links"


def fmt(x: float | None, digits: int = 3) -> str:
    """A result as the report writes it: ``digits`` significant digits."""
    if x is None:
        return "n/a"
    if abs(x) >= 10**digits:
        return f"{x:,.0f}"  # 139,400 rather than 1.394e+05
    return f"{x:.{digits}g}"


def is_delay(key: str) -> bool:
    """Whether ``key`` is a duration in seconds (written in ms): a delay's parameter or a sampling interval."""
    if key.startswith("network.") and key.endswith(".every_s"):
        return True
    return key in DELAY_KEYS or (key.startswith("network.") and ".delay." in key and not key.endswith((".kind", ".file",
                                 ".samples", ".shape")))  # fmt: skip


def fmt_x(key: str, x: float | None) -> str:
    """An interpolated value of ``key`` (three significant digits; delays in ms)."""
    if x is None:
        return "n/a"
    return f"{fmt(x * 1e3)} ms" if is_delay(key) else fmt(x)


def fmt_value(key: str, v: Any) -> str:
    """A grid value as the report writes it (delays in ms, link overrides by their loss)."""
    if key.endswith(".every_s") and v == 0 and not isinstance(v, bool):
        # a measurement (sensing: no hold) or a filter message (comm) at every step
        return "every step" if key.startswith("network.comm.") else "none"
    if is_delay(key) and isinstance(v, int | float) and not isinstance(v, bool):
        return f"{v * 1e3:g} ms"
    if key == LINKS_KEY:
        return _links_label(v)
    return v if isinstance(v, str) else toml_value(v)


def short_key(key: str) -> str:
    """A grid key as the text names it (``comm delay``, ``sensing noise std``); any other key as it is."""
    return {
        "network.comm.delay.value": "comm delay",
        "network.comm.delay.mean": "comm delay (mean)",
        LOSS_KEY: "comm loss p",
        NOISE_KEY: "sensing noise std",
        EVERY_KEY: "sensing every (steps)",
        EVERY_S_KEY: "sensing hold",
        "network.comm.every_s": "comm interval",
        LINKS_KEY: "link overrides",
        "network.sensing.delay.value": "sensing delay",
        "network.sensing.loss.p": "sensing loss p",
        "algorithm.adaptation": "adaptation",
        "run.control_period_s": "control period",
    }.get(key, key)


def held_text(held: dict[str, Any]) -> str:
    """The held values in a phrase (``comm delay 5 ms, comm loss p 0.1``), or ``nothing else varied``."""
    return ", ".join(f"{short_key(k)} {fmt_value(k, v)}" for k, v in held.items()) or "nothing else varied"


def one_way_loss(v: Any) -> tuple[float, str] | None:
    """The loss probability of a ``network.links`` value whose entries all give one comm loss, and their links."""
    if not isinstance(v, list) or not v:
        return None
    ps, ends = set(), []
    for e in v:
        if not isinstance(e, dict) or e.get("channel") != "comm" or not isinstance(e.get("loss"), dict):
            return None
        loss = e["loss"]
        if loss.get("kind", "bernoulli") != "bernoulli" or "p" not in loss:
            return None
        ps.add(float(loss["p"]))
        ends.append(f"{e.get('from')}->{e.get('to')}")
    return (ps.pop(), ", ".join(ends)) if len(ps) == 1 else None


def _links_label(v: Any) -> str:
    if v == []:
        return "none"
    one = one_way_loss(v)
    return f"{one[1]} loss {one[0]:g}" if one else json.dumps(v)


def axis_label(key: str) -> str:
    """A grid key as a figure's axis names it, with its unit: delays in ms, losses as a probability."""
    if is_delay(key):
        return f"{short_key(key)} [ms]"
    if key.endswith(".loss.p"):
        return short_key(key).removesuffix(" p") + " probability"
    return short_key(key)


def combo_label(keys: Sequence[str], combo: Sequence[Any]) -> str:
    """A combination of values of ``keys`` as a map's row or column names it: ``std 0.1, every 5``."""
    return ", ".join(f"{short_key(k).split()[-1] if k != EVERY_KEY else 'every'} {fmt_value(k, v)}"
                     for k, v in zip(keys, combo, strict=True))  # fmt: skip


@dataclass
class Section:
    """One part of the report: its Markdown and the figures it names."""

    title: str
    text: str
    figures: list[str]
    marks: list[dict[str, Any]] = field(default_factory=list)  # what a figure marks (a crossover's line and value)
