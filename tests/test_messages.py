"""The wire format of agents/wire/messages.py: every message type round-trips, and every bad payload is a Rejected."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.wire import messages as wire

finite = st.floats(allow_nan=False, allow_infinity=False)
vec = st.lists(finite, min_size=1, max_size=3).map(tuple)
ints = st.integers(0, 2**40)
text = st.text(max_size=40)

MESSAGES = st.one_of(
    st.builds(wire.Position, ints, ints, finite, vec),
    st.builds(wire.FilterState, ints, ints, finite, vec, vec, finite),
    st.builds(
        wire.Telemetry,
        ints,
        ints,
        finite,
        st.sampled_from(["single", "double", "euler-lagrange"]),
        vec,
        vec,
        vec,
        st.lists(finite, max_size=5).map(tuple),
        finite,
        ints,
        ints,
        ints,
    ),
    st.builds(wire.Status, ints, ints, finite, st.sampled_from(["ready", "done", "error"]), text),
)


@settings(max_examples=300, deadline=None)
@given(msg=MESSAGES)
def test_every_message_type_round_trips(msg: wire.Message) -> None:
    payload = wire.encode(msg)
    assert wire.decode(payload) == msg
    body = msgpack.unpackb(payload)
    assert body[:2] == [wire.SCHEMA_VERSION, msg.TYPE] and body[2] == msg.sender and body[3] == msg.step


@settings(max_examples=200, deadline=None)
@given(sender=ints, step=ints, t=finite, p=vec, data=st.data())
def test_fast_encoders_and_records_agree_with_encode_and_decode(sender, step, t, p, data) -> None:
    q = data.draw(st.lists(finite, min_size=len(p), max_size=len(p)).map(tuple))
    beta = data.draw(finite)
    filt = wire.FilterState(sender, step, t, p, q, beta)
    assert wire.encode_filter(sender, step, t, list(p), list(q), beta) == wire.encode(filt)
    assert tuple(wire.decode_record(wire.encode(filt), wire.FilterState)) == (sender, step, t, p, q, beta)
    pos = wire.Position(sender, step, t, p)
    assert wire.encode_position(sender, step, t, list(p)) == wire.encode(pos)
    assert tuple(wire.decode_record(wire.encode(pos), wire.Position)) == (sender, step, t, p)


def test_a_status_without_detail_takes_the_default() -> None:
    assert wire.decode(msgpack.packb([wire.SCHEMA_VERSION, "status", 3, 0, 0.0, "done"])) == wire.Status(
        3, 0, 0.0, "done"
    )


V = wire.SCHEMA_VERSION
GOOD = [V, "filter", 2, 5, 0.005, [1.0, 2.0], [0.5, 0.25], 3.0]


@pytest.mark.parametrize(
    ("body", "reason", "says"),
    [
        ({"schema": 1, "type": "pos", "sender": 1, "step": 0, "t": 0.0, "x": [0.0]}, "version", "schema 1"),
        ([V + 1, *GOOD[1:]], "version", f"schema version {V + 1}"),
        ([True, *GOOD[1:]], "version", "schema version True"),
        ([float(V), *GOOD[1:]], "version", "schema version"),
        ([V, "bogus", 1, 0, 0.0], "malformed", "unknown type 'bogus'"),
        ([V], "malformed", "not an array"),
        ("filter", "malformed", "not an array"),
        (GOOD[:-1], "malformed", "missing 'beta'"),
        ([*GOOD, 1.0], "malformed", "past its last field"),
        ([*GOOD[:2], "2", *GOOD[3:]], "malformed", "filter.sender"),
        ([*GOOD[:2], True, *GOOD[3:]], "malformed", "filter.sender"),
        ([*GOOD[:5], [1.0, "x"], *GOOD[6:]], "malformed", "filter.p"),
        ([*GOOD[:5], 1.0, *GOOD[6:]], "malformed", "filter.p"),
        ([*GOOD[:4], math.nan, *GOOD[5:]], "non-finite", "filter.t"),
        ([*GOOD[:6], [0.0, -math.inf], GOOD[7]], "non-finite", "filter.q"),
        ([*GOOD[:7], math.inf], "non-finite", "filter.beta"),
    ],
)
def test_bad_payloads_are_rejected_naming_why(body, reason: str, says: str) -> None:
    payload = msgpack.packb(body)
    got = wire.decode(payload)
    assert isinstance(got, wire.Rejected) and got.reason == reason and says in got.detail, got
    assert wire.decode_record(payload, wire.FilterState) == got


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", b"\xdc\xff\xff", bytes(range(256))])
def test_bytes_that_are_not_a_message_are_malformed(payload: bytes) -> None:
    got = wire.decode(payload)
    assert isinstance(got, wire.Rejected) and got.reason in ("malformed", "version")
    assert wire.decode_record(payload, wire.Position) == got


def test_keys() -> None:
    assert wire.key("r1", 3, "pos") == "hetdat/r1/agent/3/pos"
    assert wire.alive_key("r1", 3) == "hetdat/r1/alive/3"


@pytest.mark.parametrize("step", [0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32])
@pytest.mark.parametrize("sender", [1, 127, 128])
def test_the_plane_filter_layout_decodes_as_decode(sender: int, step: int) -> None:
    """The fixed-layout path (a plane filter) returns decode's message, as floats."""
    payload = wire.encode_filter(sender, step, 0.001 * step, [1.5, -2.0], [0.25, 3.0], 1.25)
    msg = wire.decode(payload)
    rec = wire.decode_record(payload, wire.FilterState)
    assert type(rec) is wire.FilterRecord and tuple(rec) == (msg.sender, msg.step, msg.t, msg.p, msg.q, msg.beta)
    assert all(type(c) is float for c in (rec.t, *rec.p, *rec.q, rec.beta))


@pytest.mark.parametrize("step", [5, 200, 1000, 70000])
def test_every_byte_of_a_plane_filter_changed_decides_as_decode(step: int) -> None:
    """Any one byte of a fixed-layout payload replaced (markers, values, header) decides as decode does."""
    good = wire.encode_filter(3, step, 1.0, [1.5, -2.0], [0.25, 3.0], 1.25)
    for i in range(len(good)):
        for b in (0x00, 0x7F, 0x92, 0xC0, 0xCA, 0xCB, 0xCC, 0xFF):
            payload = good[:i] + bytes([b]) + good[i + 1 :]
            got, want = wire.decode_record(payload, wire.FilterState), wire.decode(payload)
            if isinstance(want, wire.FilterState):
                assert type(got) is wire.FilterRecord
                assert tuple(got) == (want.sender, want.step, want.t, want.p, want.q, want.beta), (i, b)
            else:
                assert got == want, (i, b)
    for payload in (good[:-1], good + b"\x00", memoryview(good), bytearray(good)):
        got, want = wire.decode_record(payload, wire.FilterState), wire.decode(payload)
        assert (tuple(got) == tuple(wire.decode_record(good, wire.FilterState))) if isinstance(want, wire.FilterState) \
            else got == want  # fmt: skip
