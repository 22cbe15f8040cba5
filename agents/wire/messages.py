"""The wire format: one frozen dataclass per message, msgpack encoded, versioned.

A message is a msgpack array ``[schema, type, sender, step, t, *fields]``: the
schema version, the type tag (``pos``, ``filter``, ``telemetry``, ``status``),
the sender's id, the sender's step and its simulation time, then the type's
own fields in their declared order (see each dataclass). Vectors travel as
arrays of floats with their length implied by the type (positions have the
scenario's dimension p). An array, not a map with named fields: an agent sends
and reads one of these per neighbour and step, and a map of eight named fields
costs three times as much to pack and to unpack, for 50 % more bytes.
:func:`decode` never raises on bad input: it returns a :class:`Rejected` naming
why (malformed, wrong version, non-finite), so a receiver drops and counts it
and carries on. Version 1 (maps) is recognised and rejected as ``version``, and so
is version 2 (the arrays without batches): an agent of another version is refused and
counted as a whole, never half understood.

A lockstep sender whose links all have a positive smallest delay may put several
consecutive states in one message (:class:`FilterStates`, :class:`Positions`, the
lookahead of :mod:`agents.node.lockstep`): ``[schema, "filters", sender, step, t,
[[p, q, beta], ...]]`` or ``[schema, "positions", sender, step, t, [x, ...]]``, the
first step and its time, then the states of the sender's next publications in order
(steps ``step + n period``), at most :data:`BATCH_MAX_STEPS` of them and at most
:data:`BATCH_MAX_BYTES` in all (well under the router's limit).

Keys (see :func:`key`): ``hetdat/<run>/agent/<i>/pos``, ``.../filter``,
``.../telemetry``, ``.../status``; liveliness tokens ``hetdat/<run>/alive/<i>``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import MISSING, dataclass, fields
from operator import itemgetter
from typing import Any, ClassVar, NamedTuple

import msgpack

SCHEMA_VERSION = 3  # 3: the batches (FilterStates, Positions); 2 had none, 1 was maps
KEY_ROOT = "hetdat"
BATCH_MAX_STEPS = 64
"""States one batch carries at most: a longer batch is malformed (no sender of a run writes one)."""
BATCH_MAX_BYTES = 8192
"""Bytes of one batch at most, a fifth of the router's limit (:data:`router.server.MAX_PUT_BYTES`)."""


@dataclass(frozen=True)
class Position:
    """What a neighbour's sensor sees of agent ``sender``: its position (Algorithm 1)."""

    TYPE: ClassVar[str] = "pos"
    sender: int
    step: int
    t: float
    x: tuple[float, ...]


@dataclass(frozen=True)
class FilterState:
    """Agent ``sender``'s filter state p, q and its state-based gain beta (Algorithm 2)."""

    TYPE: ClassVar[str] = "filter"
    sender: int
    step: int
    t: float
    p: tuple[float, ...]
    q: tuple[float, ...]
    beta: float


@dataclass(frozen=True)
class FilterStates:
    """Several consecutive filter states of agent ``sender`` in one message (Algorithm 2, lockstep lookahead).

    ``states[n]`` is ``(p, q, beta)`` of the sender's n-th publication from ``step``
    (step ``step + n period``); ``t`` is the time of ``step``.
    """

    TYPE: ClassVar[str] = "filters"
    sender: int
    step: int
    t: float
    states: tuple[tuple[tuple[float, ...], tuple[float, ...], float], ...]


@dataclass(frozen=True)
class Positions:
    """Several consecutive positions of agent ``sender`` in one message (Algorithm 1, lockstep lookahead)."""

    TYPE: ClassVar[str] = "positions"
    sender: int
    step: int
    t: float
    xs: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class Telemetry:
    """What the recorder shows of one agent, sent every few steps."""

    TYPE: ClassVar[str] = "telemetry"
    sender: int
    step: int
    t: float
    kind: str
    x: tuple[float, ...]
    v: tuple[float, ...]
    r: tuple[float, ...]
    theta_hat: tuple[float, ...]
    tracking_error: float
    sent: int
    received: int
    dropped: int


# The states a Status carries. READY says an agent is up (its detail: its wall-clock ready time);
# the others are ends: what the agent says once, as its run finishes or fails.
READY = "ready"
DONE = "done"
DIVERGED = "diverged"
STOPPED = "stopped"
ERROR = "error"
TIMEOUT = "timeout"
TERMINAL = (DONE, DIVERGED, STOPPED, ERROR, TIMEOUT)
"""The states that end an agent's run: after one, the agent says nothing more (see :class:`Status`)."""
FINISHED = (DONE, DIVERGED)
"""The ends of a run that went its course (exit code 0): the agent took its steps, or its run diverged."""
STATES = (READY, *TERMINAL)
"""Every state a :class:`Status` carries."""


@dataclass(frozen=True)
class Status:
    """Lifecycle events of an agent: :data:`READY`, then one of :data:`TERMINAL` (with a reason in ``detail``).

    ``timeout`` names a silent or absent agent; the others stop on ``diverged``,
    ``stopped`` and ``error`` but not on ``timeout`` (see :mod:`agents.node.process`).
    """

    TYPE: ClassVar[str] = "status"
    sender: int
    step: int
    t: float
    state: str
    detail: str = ""


Message = Position | FilterState | FilterStates | Positions | Telemetry | Status
_TYPES: dict[str, type] = {cls.TYPE: cls for cls in (Position, FilterState, Telemetry, Status)}
_BATCHES: dict[str, type] = {cls.TYPE: cls for cls in (FilterStates, Positions)}
_FIELD_NAMES: dict[type, tuple[str, ...]] = {cls: tuple(f.name for f in fields(cls)) for cls in _TYPES.values()}
BATCH_OF: dict[type, type] = {FilterState: FilterStates, Position: Positions}
"""The batch type of each data message type."""
_CHANNEL_OF = {FilterStates.TYPE: FilterState.TYPE, Positions.TYPE: Position.TYPE}


def channel_of(msg: Message) -> str:
    """The key channel a message travels on (:func:`key`): its type, or its states' type for a batch."""
    return _CHANNEL_OF.get(msg.TYPE, msg.TYPE)


_packb = msgpack.packb
_unpackb = msgpack.unpackb


class PositionRecord(NamedTuple):
    """A validated :class:`Position` as a plain tuple: what :func:`decode_record` returns for one."""

    sender: int
    step: int
    t: float
    x: tuple[float, ...]


class FilterRecord(NamedTuple):
    """A validated :class:`FilterState` as a plain tuple (it has the p, q, beta Algorithm 2 reads)."""

    sender: int
    step: int
    t: float
    p: tuple[float, ...]
    q: tuple[float, ...]
    beta: float


_FLOAT_FIELDS = {"t", "beta", "tracking_error"}
_VECTOR_FIELDS = {"x", "v", "r", "p", "q", "theta_hat"}


@dataclass(frozen=True)
class Rejected:
    """A payload that was dropped, and why: ``malformed``, ``version`` or ``non-finite``."""

    reason: str
    detail: str = ""


def key(run: str, agent: int | str, channel: str) -> str:
    """Key expression ``hetdat/<run>/agent/<agent>/<channel>``."""
    return f"{KEY_ROOT}/{run}/agent/{agent}/{channel}"


def alive_key(run: str, agent: int | str) -> str:
    """Liveliness token key ``hetdat/<run>/alive/<agent>``."""
    return f"{KEY_ROOT}/{run}/alive/{agent}"


def encode(msg: Message) -> bytes:
    """Serialise a message: ``[schema, type, sender, step, t, *fields]`` as a msgpack array."""
    if isinstance(msg, FilterStates):
        return encode_filters(msg.sender, msg.step, msg.t, [[list(p), list(q), b] for p, q, b in msg.states])
    if isinstance(msg, Positions):
        return encode_positions(msg.sender, msg.step, msg.t, [list(x) for x in msg.xs])
    body: list[Any] = [SCHEMA_VERSION, msg.TYPE]
    for name in _FIELD_NAMES[type(msg)]:  # cached: dataclasses.fields() per message costs more than packing
        val = getattr(msg, name)
        body.append(list(val) if isinstance(val, tuple) else val)
    return _packb(body)


def encode_position(sender: int, step: int, t: float, x: Any) -> bytes:
    """The bytes of ``encode(Position(sender, step, t, tuple(x)))``, without building the message.

    An agent publishes one message per step; this is its hot path.

    Parameters
    ----------
    sender, step : int
    t : float
    x : list or tuple of float
    """
    return _packb([SCHEMA_VERSION, "pos", sender, step, t, x])


def encode_filter(sender: int, step: int, t: float, p: Any, q: Any, beta: float) -> bytes:
    """The bytes of ``encode(FilterState(sender, step, t, tuple(p), tuple(q), beta))``, without building it.

    Parameters
    ----------
    sender, step : int
    t : float
    p, q : list or tuple of float
    beta : float
    """
    return _packb([SCHEMA_VERSION, "filter", sender, step, t, p, q, beta])


def encode_filters(sender: int, step: int, t: float, states: Any) -> bytes:
    """The bytes of a :class:`FilterStates`: ``states`` a list of ``[p, q, beta]``, the first of step ``step``."""
    return _packb([SCHEMA_VERSION, "filters", sender, step, t, states])


def encode_positions(sender: int, step: int, t: float, xs: Any) -> bytes:
    """The bytes of a :class:`Positions`: ``xs`` a list of positions, the first of step ``step``."""
    return _packb([SCHEMA_VERSION, "positions", sender, step, t, xs])


def decode(payload: bytes | bytearray | memoryview) -> Message | Rejected:
    """Parse a payload; a :class:`Rejected` instead of an exception for anything bad."""
    try:
        body = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except Exception as exc:
        return Rejected("malformed", f"not msgpack: {type(exc).__name__}")
    if isinstance(body, dict) and "schema" in body:  # schema 1 was a map with the version under "schema"
        return Rejected(
            "version",
            f"a map with a 'schema' field of {body.get('schema')!r} (the map form ended with schema 1), "
            f"expected a schema {SCHEMA_VERSION} array",
        )
    if not isinstance(body, list) or len(body) < 2:
        return Rejected("malformed", "not an array [schema, type, ...]")
    version, tag = body[0], body[1]
    if type(version) is not int or version != SCHEMA_VERSION:
        return Rejected("version", f"schema version {version!r}, expected {SCHEMA_VERSION}")
    if isinstance(tag, str) and tag in _BATCHES:
        return _decode_batch(_BATCHES[tag], body[2:], len(payload))
    cls = _TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None:
        return Rejected("malformed", f"unknown type {tag!r}")
    values = body[2:]
    kwargs: dict[str, Any] = {}
    for n, f in enumerate(fields(cls)):
        if n >= len(values):
            if f.default is not MISSING:
                continue
            return Rejected("malformed", f"{cls.TYPE}: missing {f.name!r} (field {n + 3} of the array)")
        try:
            kwargs[f.name] = _coerce(f.name, values[n])
        except (TypeError, ValueError) as exc:
            return Rejected("malformed", f"{cls.TYPE}.{f.name}: {exc}")
    if len(values) > len(kwargs):
        return Rejected("malformed", f"{cls.TYPE}: {len(values) - len(kwargs)} value(s) past its last field")
    for name, val in kwargs.items():
        if name in _FLOAT_FIELDS and not math.isfinite(val):
            return Rejected("non-finite", f"{cls.TYPE}.{name} = {val!r}")
        if name in _VECTOR_FIELDS and not all(math.isfinite(c) for c in val):
            return Rejected("non-finite", f"{cls.TYPE}.{name} has a non-finite component")
    return cls(**kwargs)


def _decode_batch(cls: type, values: list[Any], size: int) -> Message | Rejected:
    """A :class:`FilterStates` or :class:`Positions` from the array's values after its type; Rejected if bad."""
    name = cls.TYPE
    if size > BATCH_MAX_BYTES:
        return Rejected("malformed", f"{name}: {size} bytes, above the {BATCH_MAX_BYTES} a batch may have")
    if len(values) != 4:
        return Rejected("malformed", f"{name}: {len(values)} values after the type, expected 4")
    try:
        sender, step, t = _coerce("sender", values[0]), _coerce("step", values[1]), _coerce("t", values[2])
    except (TypeError, ValueError) as exc:
        return Rejected("malformed", f"{name}: {exc}")
    states = values[3]
    if not isinstance(states, list) or not 1 <= len(states) <= BATCH_MAX_STEPS:
        n = len(states) if isinstance(states, list) else type(states).__name__
        return Rejected("malformed", f"{name}: states must be a list of 1 to {BATCH_MAX_STEPS}, got {n}")
    if not math.isfinite(t):
        return Rejected("non-finite", f"{name}.t = {t!r}")
    out: list[Any] = []
    for n, st in enumerate(states):
        try:
            if cls is FilterStates:
                if not isinstance(st, list) or len(st) != 3:
                    raise TypeError("expected [p, q, beta]")
                val: Any = (_coerce("p", st[0]), _coerce("q", st[1]), _coerce("beta", st[2]))
                nums = (*val[0], *val[1], val[2])
            else:
                val = _coerce("x", st)
                nums = val
        except (TypeError, ValueError) as exc:
            return Rejected("malformed", f"{name}: state {n}: {exc}")
        if not all(math.isfinite(c) for c in nums):
            return Rejected("non-finite", f"{name}: state {n} has a non-finite component")
        out.append(val)
    return cls(sender, step, t, tuple(out))


def _coerce(name: str, val: Any) -> Any:
    if name in _VECTOR_FIELDS:
        if not isinstance(val, list) or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in val):
            raise TypeError("expected a list of numbers")
        return tuple(float(c) for c in val)
    if name in _FLOAT_FIELDS:
        if isinstance(val, bool) or not isinstance(val, int | float):
            raise TypeError("expected a number")
        return float(val)
    if name in ("sender", "step", "sent", "received", "dropped"):
        if isinstance(val, bool) or not isinstance(val, int):
            raise TypeError("expected an integer")
        return val
    if not isinstance(val, str):
        raise TypeError("expected a string")
    return val


_RECORDS: dict[type, type] = {Position: PositionRecord, FilterState: FilterRecord}


def decode_record(payload: bytes | bytearray | memoryview, cls: type) -> Any:
    """Decode a payload expected to hold a ``cls`` (:class:`Position` or :class:`FilterState`) as a record.

    The agent's hot path: a well-formed ``cls``
    message becomes a :class:`PositionRecord` or :class:`FilterRecord` (a named
    tuple, cheaper to build than a frozen dataclass); anything else is what
    :func:`decode` returns for it, a :class:`Rejected` or a message of another
    type, so a receiver drops and counts it exactly as before.

    The fast path accepts only the exact form :func:`encode` writes (every field
    with its exact type, vectors of floats, finite numbers); every other payload,
    including every one to reject, goes through :func:`decode`, the one place
    that decides, and a valid message it returns (say, integers where floats
    were expected) is turned into the record.
    """
    if cls is FilterState:
        lay = _FILTER2.get(len(payload))
        if lay is not None and payload[:9] == _FILTER2_HEAD:
            marks, want, layout = lay
            if marks(payload) == want:
                sender, step, t, p0, p1, q0, q1, beta = layout.unpack_from(payload)
                # Positive fixints: the sender's, and a step below 128 (written in its marker's place, unchecked there).
                if sender < 0x80 and step < _STEP_FLOOR[len(payload)] and math.isfinite(t + beta + p0 + p1 + q0 + q1):
                    return _new_tuple(FilterRecord, (sender, step, t, (p0, p1), (q0, q1), beta))
    try:
        # use_list=False: the arrays arrive as tuples, the vectors as the tuples the record holds.
        body = _unpackb(payload, use_list=False)
    except Exception:
        body = None
    if type(body) is tuple and len(body) > 1 and type(body[0]) is int:
        if cls is FilterState:
            if len(body) == 8 and body[1] == "filter" and body[0] == SCHEMA_VERSION:
                _, _, sender, step, t, p, q, beta = body
                if (
                    type(sender) is int
                    and type(step) is int
                    and type(t) is float
                    and type(beta) is float
                    and type(p) is tuple
                    and type(q) is tuple
                    and _floats(p)
                    and _floats(q)
                    # A sum of floats is finite only if every term is (an inf or a NaN stays), so one
                    # isfinite covers them all; a finite total of huge terms that overflows just takes
                    # the slow path, which decides the same.
                    and math.isfinite(t + beta + sum(p) + sum(q))
                ):
                    return FilterRecord(sender, step, t, p, q, beta)
        elif len(body) == 6 and body[1] == "pos" and body[0] == SCHEMA_VERSION:
            _, _, sender, step, t, x = body
            if (
                type(sender) is int
                and type(step) is int
                and type(t) is float
                and type(x) is tuple
                and _floats(x)
                and math.isfinite(t + sum(x))
            ):
                return PositionRecord(sender, step, t, x)
    msg = decode(payload)
    if type(msg) is cls:
        return _RECORDS[cls](*(getattr(msg, n) for n in _FIELD_NAMES[cls]))
    return msg


def _filter2_layout(mark: int, fmt: str, n: int) -> tuple[Any, tuple[int, ...], struct.Struct]:
    """The bytes :func:`encode_filter` writes in the plane for a step in ``n`` bytes after ``mark`` (0: a fixint).

    ``[2, "filter", sender, step, t, [p0, p1], [q0, q1], beta]`` with a positive
    fixint sender, every float a float64 (``0xcb``): the marker bytes at their
    offsets (what ``marks`` reads, to compare with ``want``) and the layout of the
    values (sender, step, t, p0, p1, q0, q1, beta).
    """
    if n == 0:  # a step below 128 is its own marker: a positive fixint, the caller checks its value
        i, head, lead = 11, ">9xB", ()
    else:
        i, head, lead = 11 + n, ">9xBx", (10,)  # header (9), sender (1), the step's marker (1) and its n bytes
    offsets = (*lead, i, i + 9, i + 10, i + 19, i + 28, i + 29, i + 38, i + 47)
    want = (*((mark,) if n else ()), 0xCB, 0x92, 0xCB, 0xCB, 0x92, 0xCB, 0xCB, 0xCB)
    return itemgetter(*offsets), want, struct.Struct(f"{head}{fmt}xd2xdxd2xdxdxd")


# Algorithm 2's message in the plane, decoded by its layout (one struct, no msgpack objects) when it has
# exactly the bytes encode_filter writes; any other payload takes the general path.
_FILTER2_HEAD = b"\x98" + msgpack.packb(SCHEMA_VERSION) + msgpack.packb("filter")
_new_tuple = tuple.__new__  # a record without the named tuple's __new__, a Python call of its own
_STEP_LAYOUTS = ((0, "B", 0), (0xCC, "B", 1), (0xCD, "H", 2), (0xCE, "I", 4))
_FILTER2 = {67 + n: _filter2_layout(mark, fmt, n) for mark, fmt, n in _STEP_LAYOUTS}
_STEP_FLOOR = {67: 0x80, 68: 1 << 8, 69: 1 << 16, 71: 1 << 32}  # every step its layout can hold; below 128 a fixint


def _floats(vec: tuple) -> bool:
    """Whether every component is exactly a float (no int, bool or anything else)."""
    for c in vec:
        if type(c) is not float:
            return False
    return True
