"""The ``[network]`` table: one channel model per channel and the per-link overrides.

``[network.sensing]`` is what Algorithm 1 measures of its neighbours' positions:
``delay``, ``loss``, ``noise``, ``every`` (or ``every_s``, the same interval in
seconds), ``stale_after``. ``[network.comm]`` is
Algorithm 2's filter messages: ``delay``, ``loss``, ``duplicate``, ``reorder``,
``every`` (or ``every_s``: a sender's filter state is carried at that interval and the
receiver holds the last one), ``stale_after``. A key of the other channel is an error naming the channel and its
keys. Each ``[[network.links]]`` entry (``from``, ``to``, ``channel``) replaces the
keys it gives, whole, on that one directed link.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from agents.channel.models import CHANNELS, DELAY_KINDS, IDEAL, LOSS_KINDS, NOISE_KINDS, ChannelModel, Delay, Loss
from sim.scenario.fields import ScenarioError, as_choice, as_int, as_number, as_prob, check_keys, whole_steps

_NETWORK_KEYS = (*CHANNELS, "links")
_LINK_KEYS = ("from", "to", "channel")
# A channel table's keys are ChannelModel's fields; noise_std is written as a noise table.
_FILE_KEY = {"noise_std": "noise"}
# noise_tau is the noise table's tau_s, not a key of its own.
MODEL_FIELD = {_FILE_KEY.get(f.name, f.name): f.name for f in fields(ChannelModel) if f.name != "noise_tau"}
MODEL_FIELD["every_s"] = "every"  # the sampling (or publishing) interval in seconds, a whole number of steps
# Only a measurement is noisy; only a message in flight is duplicated or reordered. Both channels
# carry their messages at an interval (every / every_s): a sensor's sampling, a sender's publishing.
_ONLY = {"sensing": ("noise",), "comm": ("duplicate", "reorder")}
_WHY = {"sensing": "only measurements are noisy", "comm": "only messages are duplicated or reordered"}
CHANNEL_KEYS = {
    ch: tuple(k for k in MODEL_FIELD if k not in _ONLY[other])
    for ch, other in zip(CHANNELS, reversed(CHANNELS), strict=True)
}
# A kind's parameters, each one of Delay's fields except ``file`` (read into ``samples``).
DELAY_PARAMS = {
    "constant": ("value",),
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "pareto": ("scale", "shape", "cap"),
    "empirical": ("samples", "file"),
}
DELAY_KIND_KEYS = {k: ("kind", *DELAY_PARAMS[k]) for k in DELAY_KINDS}
LOSS_KIND_KEYS = {"bernoulli": ("kind", "p"), "gilbert-elliott": tuple(f.name for f in fields(Loss))}
_NOISE_KEYS = {"gaussian": ("kind", "std"), "ou": ("kind", "std", "tau_s")}
# The tables chosen by a kind: keys per kind and the kind a table without one has.
KINDED: dict[str, tuple[dict[str, tuple[str, ...]], str]] = {
    "delay": (DELAY_KIND_KEYS, Delay().kind),
    "loss": (LOSS_KIND_KEYS, Loss().kind),
    "noise": (_NOISE_KEYS, NOISE_KINDS[0]),
}
_EXAMPLE = {
    "delay": '{ kind = "normal", mean = 0.02, std = 0.005 }',
    "loss": '{ kind = "bernoulli", p = 0.01 }',
    "noise": '{ kind = "gaussian", std = 0.05 } or { kind = "ou", std = 0.002, tau_s = 0.01 }',
}


@dataclass(frozen=True)
class LinkOverride:
    """One ``[[network.links]]`` entry, resolved: the whole model of one directed link.

    Parameters
    ----------
    channel : {"sensing", "comm"}
    src, dst : int
        The entry's ``from`` (sender) and ``to`` (receiver).
    model : ChannelModel
        The channel's model with the entry's keys replaced.
    keys : tuple of str
        The keys the entry gave (as written in the file: ``noise``, not ``noise_std``).
    every_in_s : bool or None
        Whether the entry gave its sampling interval as a duration (``every_s`` > 0) or in
        steps (``every``, or ``every_s = 0``); None when it gave none (the channel's holds).
    """

    channel: str
    src: int
    dst: int
    model: ChannelModel
    keys: tuple[str, ...] = ()
    every_in_s: bool | None = None


@dataclass(frozen=True)
class NetworkConfig:
    """The ``[network]`` table, resolved (all ideal when the file has none).

    Parameters
    ----------
    sensing : ChannelModel
        ``[network.sensing]``: what Algorithm 1 measures of each neighbour.
    comm : ChannelModel
        ``[network.comm]``: Algorithm 2's filter messages.
    overrides : tuple of LinkOverride
        ``[[network.links]]`` in file order, at most one per (channel, from, to).
    every_in_s : frozenset of str
        The channels whose ``every`` was given as a duration (``every_s`` > 0).
    """

    sensing: ChannelModel = IDEAL
    comm: ChannelModel = IDEAL
    overrides: tuple[LinkOverride, ...] = ()
    every_in_s: frozenset[str] = frozenset()

    def every_is_duration(self, channel: str, src: int, dst: int) -> bool:
        """Whether link ``src -> dst``'s sampling interval is a duration (kept when the step is refined)."""
        for o in self.overrides:
            if (o.channel, o.src, o.dst) == (channel, src, dst) and o.every_in_s is not None:
                return o.every_in_s
        return channel in self.every_in_s

    def channel(self, name: str) -> ChannelModel:
        """The table of channel ``name`` (``"sensing"`` or ``"comm"``)."""
        if name not in CHANNELS:
            raise ValueError(f"channel: got {name!r}; allowed: {', '.join(CHANNELS)}")
        return getattr(self, name)

    def model(self, channel: str, src: int, dst: int) -> ChannelModel:
        """The model of link ``src -> dst`` on ``channel``: its override if it has one, else the channel's."""
        for o in self.overrides:
            if (o.channel, o.src, o.dst) == (channel, src, dst):
                return o.model
        return self.channel(channel)


def parse_network(tab: Mapping[str, Any], nbrs: dict[int, list[int]], base_dir: Path, dt: float) -> NetworkConfig:
    """``[network]``: both channel tables and the per-link overrides, checked against the graph.

    ``dt`` is the run's step, which a sampling interval given in seconds (``every_s``) must be a
    whole number of.
    """
    check_keys(tab, _NETWORK_KEYS, "network")
    models: dict[str, ChannelModel] = {}
    for ch in CHANNELS:
        sub = tab.get(ch, {})
        if not isinstance(sub, dict):
            raise ScenarioError(f"network.{ch}: expected a table [network.{ch}], got {type(sub).__name__}")
        _channel_keys(sub, ch, f"network.{ch}")
        models[ch] = ChannelModel(**_channel_fields(sub, f"network.{ch}", base_dir, dt))
    entries = tab.get("links", [])
    if not isinstance(entries, list):
        raise ScenarioError(
            f"network.links: expected [[network.links]] entries (a list of tables), got {type(entries).__name__}"
        )
    overrides: list[LinkOverride] = []
    first: dict[tuple[str, int, int], int] = {}
    for n, e in enumerate(entries):
        where = f"network.links[{n}]"
        if not isinstance(e, dict):
            raise ScenarioError(
                f'{where}: expected a table like {{ from = 3, to = 4, channel = "comm", ... }}, got {e!r}'
            )
        ch = as_choice(e.get("channel"), f"{where}.channel", CHANNELS)
        _channel_keys(e, ch, where, extra=_LINK_KEYS)
        ends = []
        for end in ("from", "to"):
            if end not in e:
                raise ScenarioError(
                    f"{where}.{end}: missing; give the {'sending' if end == 'from' else 'receiving'} agent's id"
                )
            v = as_int(e[end], f"{where}.{end}")
            if v not in nbrs:
                raise ScenarioError(f"{where}.{end}: agent {v} does not exist; agent ids are {sorted(nbrs)}")
            ends.append(v)
        src, dst = ends
        if dst not in nbrs[src]:
            have = ", ".join(f"[{src}, {j}]" for j in nbrs[src]) or "none"
            raise ScenarioError(
                f"{where}: [{src}, {dst}] is not an edge of the graph; the edges of agent {src}: {have}"
            )
        if (ch, src, dst) in first:
            raise ScenarioError(
                f"{where}: the {ch} link {src} -> {dst} is already overridden by network.links[{first[ch, src, dst]}]; "
                "give each directed link once"
            )
        first[ch, src, dst] = n
        given = {k: v for k, v in e.items() if k not in _LINK_KEYS}
        model = replace(models[ch], **_channel_fields(given, where, base_dir, dt))
        overrides.append(LinkOverride(ch, src, dst, model, tuple(given), _every_in_s(given)))
    in_s = frozenset(ch for ch in CHANNELS if _every_in_s(tab.get(ch, {})))
    return NetworkConfig(models["sensing"], models["comm"], tuple(overrides), in_s)


def _every_in_s(tab: Mapping[str, Any]) -> bool | None:
    """Whether ``tab`` gives its sampling interval as a duration (``every_s`` > 0; 0 is every step); None: not given."""
    if "every_s" not in tab:
        return False if "every" in tab else None
    v = tab["every_s"]
    return isinstance(v, int | float) and not isinstance(v, bool) and v > 0


def _channel_keys(tab: Mapping[str, Any], channel: str, where: str, extra: tuple[str, ...] = ()) -> None:
    allowed = (*extra, *CHANNEL_KEYS[channel])
    other = "comm" if channel == "sensing" else "sensing"
    for k in tab:
        if k not in allowed:
            hint = f" ({k} is a network.{other} key: {_WHY[other]})" if k in _ONLY[other] else ""
            raise ScenarioError(
                f"{where}: unknown key {k!r} on the {channel} channel; allowed: {', '.join(allowed)}{hint}"
            )


def _channel_fields(tab: Mapping[str, Any], where: str, base_dir: Path, dt: float) -> dict[str, Any]:
    """The :class:`ChannelModel` fields ``tab`` gives (keys already checked for its channel)."""
    out: dict[str, Any] = {}
    if "every" in tab and "every_s" in tab:
        raise ScenarioError(
            f"{where}.every_s: {where}.every is given too; give the sampling interval in steps or in seconds"
        )
    for k, v in tab.items():
        w = f"{where}.{k}"
        if k == "every_s":
            # 0: a measurement at every step, no hold (the continuous-time sensor)
            out["every"] = 1 if v == 0 and not isinstance(v, bool) else whole_steps(v, dt, w)
            continue
        if k == "delay":
            val: Any = _delay(v, w, base_dir)
        elif k == "loss":
            val = _loss(v, w)
        elif k == "noise":
            val, out["noise_tau"] = _noise(v, w)
        elif k == "every":
            val = as_int(v, w)
            if val < 1:
                raise ScenarioError(f"{w}: must be >= 1 step (a fresh measurement every k steps), got {val}")
        elif k == "duplicate":
            val = as_prob(v, w)
        elif k == "reorder":
            if not isinstance(v, bool):
                raise ScenarioError(f"{w}: expected true or false, got {v!r}")
            val = v
        else:  # stale_after
            val = math.inf if isinstance(v, float) and v == math.inf else as_number(v, w, "seconds > 0 or inf")
            if not val > 0:
                raise ScenarioError(f"{w}: must be > 0 seconds (inf: never stale), got {val!r}")
        out[MODEL_FIELD[k]] = val
    return out


def _kinded(t: Any, where: str, what: str, kinds: tuple[str, ...]) -> str:
    """Check ``t`` is a table with a valid kind and only that kind's keys; return the kind."""
    if not isinstance(t, dict):
        raise ScenarioError(f"{where}: expected a table like {_EXAMPLE[what]}, got {t!r}")
    keys_of, default = KINDED[what]
    kind = as_choice(t.get("kind", default), f"{where}.kind", kinds)
    check_keys(t, keys_of[kind], where)
    return kind


def _delay(d: Any, where: str, base_dir: Path) -> Delay:
    kind = _kinded(d, where, "delay", DELAY_KINDS)
    if kind == "empirical":
        if ("samples" in d) == ("file" in d):
            raise ScenarioError(
                f'{where}: an empirical delay needs samples = [...] or file = "delays.csv" (one of them, not both)'
            )
        if "samples" in d:
            s = d["samples"]
            if not isinstance(s, list) or not s:
                raise ScenarioError(f"{where}.samples: expected a non-empty list of delays in seconds, got {s!r}")
            samples = tuple(as_number(v, f"{where}.samples[{k}]") for k, v in enumerate(s))
            for k, v in enumerate(samples):
                if v < 0:
                    raise ScenarioError(f"{where}.samples[{k}]: a delay must be >= 0 seconds, got {v!r}")
        else:
            samples = _delay_file(d["file"], f"{where}.file", base_dir)
        return Delay(kind=kind, samples=samples)
    vals = {k: as_number(d[k], f"{where}.{k}") for k in DELAY_PARAMS[kind] if k in d}
    for k, v in vals.items():
        if k in ("shape", "cap"):
            if not v > 0:
                raise ScenarioError(f"{where}.{k}: must be > 0, got {v!r}")
        elif v < 0:
            raise ScenarioError(f"{where}.{k}: must be >= 0 seconds, got {v!r}")
    model = Delay(kind=kind, **vals)
    if model.high < model.low:
        raise ScenarioError(f"{where}.high: must be >= low = {model.low!r}, got {model.high!r}")
    return model


def _delay_file(name: Any, where: str, base_dir: Path) -> tuple[float, ...]:
    """Delays in seconds from a text file: one number per line or comma-separated."""
    if not isinstance(name, str) or not name:
        raise ScenarioError(f"{where}: expected a path (a string, relative to the scenario's folder), got {name!r}")
    path = base_dir / name
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{where}: cannot read {str(path)!r} ({exc.strerror or type(exc).__name__})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{where}: {str(path)!r} is not a text file of delays") from None
    out: list[float] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        for tok in line.split(","):
            tok = tok.strip()
            if not tok:
                continue
            try:
                v = float(tok)
            except ValueError:
                raise ScenarioError(f"{where}: {str(path)!r} line {line_no}: {tok!r} is not a number") from None
            if not (math.isfinite(v) and v >= 0):
                raise ScenarioError(
                    f"{where}: {str(path)!r} line {line_no}: {tok!r}; a delay must be finite and >= 0 seconds"
                )
            out.append(v)
    if not out:
        raise ScenarioError(
            f"{where}: {str(path)!r} holds no delays; expected one number (seconds) per line or comma-separated"
        )
    return tuple(out)


def _loss(t: Any, where: str) -> Loss:
    kind = _kinded(t, where, "loss", LOSS_KINDS)
    return Loss(kind=kind, **{k: as_prob(t[k], f"{where}.{k}") for k in LOSS_KIND_KEYS[kind][1:] if k in t})


def _noise(t: Any, where: str) -> tuple[float, float]:
    """``(std, tau)``: a gaussian table's tau is 0 (drawn afresh per sample), an ``ou`` table's its ``tau_s``."""
    kind = _kinded(t, where, "noise", NOISE_KINDS)
    std = as_number(t.get("std", 0.0), f"{where}.std")
    if std < 0:
        raise ScenarioError(f"{where}.std: must be >= 0, got {std!r}")
    if kind == "gaussian":
        return std, 0.0
    if "tau_s" not in t:
        raise ScenarioError(
            f"{where}.tau_s: missing; an ou noise needs its correlation time in seconds, e.g. tau_s = 0.01"
        )
    tau = as_number(t["tau_s"], f"{where}.tau_s", "seconds > 0")
    if not (tau > 0 and math.isfinite(tau)):
        raise ScenarioError(f"{where}.tau_s: must be a finite number of seconds > 0, got {tau!r}")
    return std, tau
