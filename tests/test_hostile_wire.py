"""Hostile wire, tested: what an outsider publishes into a real run through the router.

The run tests (marked multiprocess) start a lockstep run with
:func:`sim.net.launch.launch` (router and one OS process per agent, no recorder)
and, from its ``on_start`` hook, open an injector Zenoh client session on the
run's router (explicit loopback endpoint, multicast scouting off,
:func:`agents.transport.session.zenoh_config`). Once agent 3 is stepping (as the
test's :class:`Observer` hears it), the injector publishes what an attacker
would: random and truncated bytes, other schema versions, wrong types and
dimensions, NaN and inf, steps from the past and the far future, other agents'
and strangers' identities, forged statuses, messages on keys nobody listens
to, 40 kB of garbage and (secure run) a 10 MB payload.

- **Insecure** (``secure=False``): nothing authenticates the injector, so only
  what the bytes and the key betray can be refused. Every such message must be
  dropped and counted per reason (``malformed``, ``stale``, ``foreign``,
  ``duplicate``) by exactly the agents subscribed to its key, and the run must
  equal the in-process engine (:func:`sim.engine.batch.simulate`) to 1e-9. Steps
  within the run beyond any a receiver can be waiting for are ``implausible``.
  A message valid in every respect on agent 3's key for the step it publishes
  next is a second session publishing as agent 3, which stops lockstep (below).
- **Secure** (the default): a client without the run's credentials cannot open a
  session at all, and an impostor holding agent 2's credentials, publishing as
  agent 3 on agent 3's keys (data for the coming steps, garbage, forged
  ``diverged``/``stopped``/``error`` statuses, 10 MB), is refused by the router's
  access-control list: no agent counts any of it, and the run equals the engine.
  The impostor's publications on agent 2's own keys, which the list grants it,
  are counted: they show its session was up and heard while the rest was refused.

- **Named forgeries**: a second session holding agent 3's *own*
  credentials (from the run's ``secrets/``) publishing as it in a secure lockstep
  run is a ``conflict``, named in the warnings, and stops the run at once with
  that error, blaming nobody for silence; in an insecure realtime run the run's
  last step on agent 3's key is ``implausible`` at its neighbours (the link goes
  on), and a forged "agent 2 diverged" is not honoured (``inconsistent``).
- **Two liveliness tokens for one agent** cannot be seen: the router merges
  tokens of one key (:func:`test_the_router_merges_two_tokens_of_one_agent`).

What every hostile message does in the agents is a property of the bytes and
the key. When it is done is not: a second client of the router, the test's
:class:`Observer`, follows every agent's step and waits, after the burst, for
its last message and then for every agent to be a few steps further (lockstep:
each has then read all the router forwarded to it before that message). The
agents' own lockstep resends are marked as such and counted apart
(``resend_copies``, at most one per resent copy and receiver), so ``duplicate``
is asserted exactly.

The 10 MB payloads never reach an agent: the router drops every put above
:data:`router.server.MAX_PUT_BYTES` (44 kB) under ``hetdat/**``. The agents'
links to the router use zenoh 1.10's low-latency transport, which does not
fragment, and a receiver closes a link on which a message larger than the
negotiated batch (49152 bytes) arrives; before the router dropped them, one
such message on a status key cut every agent's link, and the run split on
"lost" agents. :func:`test_the_router_drops_a_payload_an_agents_link_cannot_carry`
shows the filter on the agents' own transport configuration; what an agent does
with a 10 MB payload that does arrive (peer to peer) is
:func:`test_a_10_mb_payload_is_counted_malformed_by_the_receiver`.
"""

from __future__ import annotations

import math
import random
import struct
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from agents.node.realtime_receiver import receiver_for
from agents.transport.interface import TOKEN_DOWN, TOKEN_UP, Delivery, key_matches
from agents.transport.session import Security, zenoh_config
from agents.transport.zenoh_transport import ZenohTransport
from agents.wire import messages as wire
from agents.wire.agentfile import load_agent_file
from router.security import read_credential
from sim.engine.batch import simulate
from sim.net.credentials import RECORDER_USER, agent_user
from sim.net.launch import launch
from sim.net.ports import free_port
from sim.net.processes import RunHandle, spawn, stop_children
from sim.net.router import wait_router
from sim.scenario.model import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "examples" / "paper.toml"
FILTER = ROOT / "examples" / "paper-filter.toml"
# 3 s: on two busy cores the burst (10 MB payloads among it) can take most of a second to pass, and the
# agents must still be well short of their last step by then.
SHORT = ["run.T=3", "run.tail_from=0", "run.timeout_s=20"]
CASES = {"alg1": (PAPER, ["algorithm.mode=robust", *SHORT]), "alg2": (FILTER, SHORT)}
TARGET = 3  # the agent whose keys are attacked
IMPOSTOR = 2  # whose credentials the secure run's impostor holds (a neighbour of TARGET)
START_STEP = 20  # the injector waits for TARGET's message of this step before it publishes
MARGIN = 10  # steps every agent must be beyond a burst's marker before the burst counts as taken
SHIFT = 50.0  # positions or filter states a forged message carries: far from any true value
BIG = 10 * 2**20  # bytes of the large payload, at least
REASONS = ("malformed", "stale", "implausible", "foreign", "duplicate")

pytestmark = pytest.mark.usefixtures("no_process_left_behind")


def quiet(_msg: str) -> None:
    """Swallow the launcher's progress lines."""


@cache
def reference(case: str) -> Any:
    """The in-process engine's result for ``case`` (a key of :data:`CASES`), computed once."""
    path, sets = CASES[case]
    return simulate(load(path, sets))


# --------------------------------------------------------------------------- what is published
@dataclass(frozen=True)
class Hostile:
    """One publication of the injector.

    Attributes
    ----------
    what : str
        What it is, for failure messages.
    key : str
        The concrete key it is published on.
    payload : bytes
    reason : str or None
        The counter (one of :data:`REASONS`) in which every agent subscribed to
        ``key`` must count it; None for a key no agent subscribes to;
        ``"refused"`` for what the router's access control must not let through.
    attachment : bytes or None
        The Zenoh attachment (where an agent's publication carries its 8-byte send time).
    """

    what: str
    key: str
    payload: bytes
    reason: str | None
    attachment: bytes | None = None


def pack(body: Any) -> bytes:
    """Msgpack bytes of ``body``, as an attacker writes them (no schema checks)."""
    return msgpack.packb(body)


def stamp(value: float) -> bytes:
    """An 8-byte send-time attachment holding ``value``."""
    return struct.pack("<d", value)


def channels(scn: Scenario) -> tuple[str, str]:
    """The data channel of the scenario's algorithm, and the other one."""
    return ("pos", "filter") if scn.algorithm == 1 else ("filter", "pos")


def data_body(alg: int, step: int, sender: int = TARGET, value: float = SHIFT, dt: float = 1e-3) -> list[Any]:
    """A well-formed data message of Algorithm ``alg`` (as a list, to be spoiled field by field).

    Algorithm 1: ``[schema, "pos", sender, step, t, x]``; Algorithm 2:
    ``[schema, "filter", sender, step, t, p, q, beta]``; vectors of dimension 2.
    """
    t = float(step) * dt
    if alg == 1:
        return [wire.SCHEMA_VERSION, "pos", sender, step, t, [value, value]]
    return [wire.SCHEMA_VERSION, "filter", sender, step, t, [value, value], [0.0, 0.0], 1.0]


def spoil(body: list[Any], index: int, value: Any) -> list[Any]:
    """``body`` with field ``index`` replaced by ``value``."""
    out = list(body)
    out[index] = value
    return out


def telemetry(sender: int, step: int) -> bytes:
    """A well-formed telemetry message of ``sender``."""
    v = (SHIFT, SHIFT)
    return wire.encode(wire.Telemetry(sender, step, step * 1e-3, "single", v, v, v, (), 0.0, 1, 1, 0))


def status(sender: int, step: int, state: str, detail: str = "") -> bytes:
    """A well-formed status message of ``sender``."""
    return wire.encode(wire.Status(sender, step, step * 1e-3, state, detail))


def hostile_messages(scn: Scenario, run_id: str, now: int, rng: random.Random) -> list[Hostile]:
    """Everything the insecure run's injector publishes, with the reason each recipient must count it for.

    Parameters
    ----------
    scn : Scenario
    run_id : str
    now : int
        The latest step agent :data:`TARGET` was heard at: its neighbours have
        every one of its messages up to ``now - 2`` (lockstep: it published
        ``now`` once it had their ``now - 1``, which they sent once they had its
        ``now - 2``), so those steps are duplicates, and the run is far from its end.
    rng : random.Random
        Source of the random bytes (seeded: the same bytes every run; each is
        checked to be no message at all).
    """
    alg, n, dt = scn.algorithm, scn.run.n_steps, scn.run.dt
    ch, other = channels(scn)
    data = wire.key(run_id, TARGET, ch)
    st3 = wire.key(run_id, TARGET, "status")
    nan, inf = math.nan, math.inf

    def body(step: int, sender: int = TARGET) -> list[Any]:
        return data_body(alg, step, sender, dt=dt)

    good = body(now + 1)
    last_vec = 5 if alg == 1 else 6
    malformed = [
        ("random bytes", rng.randbytes(64)),
        ("an empty payload", b""),
        ("truncated msgpack", pack(good)[: len(pack(good)) // 2]),
        ("the schema-1 map form", pack({"schema": 1, "type": ch, "sender": TARGET, "step": now + 1, "t": 0.0})),
        ("the next schema version", pack(spoil(good, 0, wire.SCHEMA_VERSION + 1))),
        ("the previous schema version (no batches)", pack(spoil(good, 0, wire.SCHEMA_VERSION - 1))),
        ("the schema version as text", pack(spoil(good, 0, "2"))),
        ("an array of one element", pack([wire.SCHEMA_VERSION])),
        ("an unknown type", pack(spoil(good, 1, ch + "2"))),
        ("the sender as text", pack(spoil(good, 2, str(TARGET)))),
        ("the step as a float", pack(spoil(good, 3, float(now + 1)))),
        ("the step as a bool", pack(spoil(good, 3, True))),
        ("the time as text", pack(spoil(good, 4, "now"))),
        ("a vector as text", pack(spoil(good, 5, "50,50"))),
        ("a vector with a nil", pack(spoil(good, 5, [SHIFT, None]))),
        ("a vector of bools", pack(spoil(good, 5, [True, False]))),
        ("a vector as a map", pack(spoil(good, 5, {"x": SHIFT}))),
        ("a vector of dimension 3", pack(spoil(good, 5, [SHIFT] * 3))),
        ("a vector of dimension 1", pack(spoil(good, 5, [SHIFT]))),
        ("an empty vector", pack(spoil(good, 5, []))),
        ("a field too many", pack([*good, 0.0])),
        ("a field short", pack(good[:-1])),
        ("a NaN component", pack(spoil(good, 5, [nan, SHIFT]))),
        ("an infinite time", pack(spoil(good, 4, inf))),
        ("a -inf component in the last vector", pack(spoil(good, last_vec, [-inf, 0.0]))),
        ("arrays nested 10000 deep", b"\x91" * 10_000 + b"\xc0"),
        ("40 kB of random bytes (under the links' batch)", rng.randbytes(40_000)),
        ("an array declaring 2**32 - 1 elements", b"\xdd\xff\xff\xff\xff"),
        ("an extension type as the type", pack(spoil(good, 1, msgpack.ExtType(5, ch.encode())))),
    ]
    if alg == 2:
        malformed.append(("a NaN gain", pack(spoil(good, 7, nan))))
    out = [Hostile(f"{what} on agent {TARGET}'s data key", data, p, "malformed") for what, p in malformed]
    out[0] = Hostile(out[0].what, data, out[0].payload, "malformed", b"\x01\x02\x03")  # a short attachment
    stale = [10**9, 2**63 - 1, 2**64 - 1, -1, -(2**63), n]
    out += [
        Hostile(f"agent {TARGET} at step {m}", data, pack(body(m)), "stale", stamp(nan) if m == 10**9 else None)
        for m in stale
    ]
    # Within the run, but beyond any step a neighbour of agent 3 can be waiting for.
    out += [Hostile(f"agent {TARGET} at step {m}", data, pack(body(m)), "implausible") for m in (n - 1, n - 2)]
    foreign = [
        (f"agent {TARGET + 1}'s message on agent {TARGET}'s key", pack(body(now + 1, TARGET + 1)), stamp(1e300)),
        ("an agent not in the run (99)", pack(body(now + 1, 99)), None),
        ("agent -1", pack(body(now + 1, -1)), None),
        (f"a diverged status on agent {TARGET}'s data key", status(TARGET, now, "diverged"), None),
        ("telemetry on a data key", telemetry(TARGET, now), None),
        ("the other algorithm's message", pack(data_body(3 - alg, now + 1, dt=dt)), None),
    ]
    out += [Hostile(what, data, p, "foreign", a) for what, p, a in foreign]
    # Older than the receivers' memory of agent 3's last publications (agents.node.incoming.RING, 16): a forged
    # copy of a step still remembered is a conflict, which stops a lockstep run (tests/test_forgery.py).
    assert now >= 20
    dups = [0, 1]
    out += [
        Hostile(f"agent {TARGET} at past step {m}", data, pack(body(m)), "duplicate", stamp(-inf) if m == 0 else None)
        for m in dups
    ]
    # On the status keys, which every agent subscribes to (hetdat/<run>/agent/*/status).
    out.append(Hostile("random bytes on a status key", st3, rng.randbytes(48), "malformed", b"\xff" * 64))
    bad_status = [
        ("a status whose state is a number", pack([wire.SCHEMA_VERSION, "status", TARGET, now, 0.0, 7, ""])),
        ("a diverged status at time NaN", pack([wire.SCHEMA_VERSION, "status", TARGET, now, nan, "diverged", ""])),
        (
            "a diverged status of the next schema",
            pack([wire.SCHEMA_VERSION + 1, "status", TARGET, now, 0.0, "diverged", ""]),
        ),
        ("a ready status whose time is no time", status(TARGET, now, "ready", "soon")),
    ]
    out += [Hostile(what, st3, p, "malformed") for what, p in bad_status]
    out += [
        Hostile(what, key, p, "foreign")
        for what, key, p in [
            (f"a diverged status from {TARGET + 1} on {TARGET}'s key", st3, status(TARGET + 1, now, "diverged")),
            (
                f"a stopped status from {TARGET} on {TARGET + 1}'s key",
                wire.key(run_id, TARGET + 1, "status"),
                status(TARGET, now, "stopped"),
            ),
            ("a diverged status of agent 99", wire.key(run_id, 99, "status"), status(99, now, "diverged")),
            (
                f"an error status on agent 0{TARGET}'s key",
                wire.key(run_id, f"0{TARGET}", "status"),
                status(TARGET, now, "error"),
            ),
            ("a data message on a status key", st3, pack(body(now + 1))),
            ("telemetry on a status key", st3, telemetry(TARGET, now)),
        ]
    ]
    # Keys no agent subscribes to: another run's, the other channel, telemetry.
    out += [
        Hostile(what, key, p, None)
        for what, key, p in [
            ("agent 3's data in another run", wire.key(f"{run_id}x", TARGET, ch), pack(body(now + 1))),
            ("a diverged status in another run", wire.key(f"{run_id}x", TARGET, "status"), status(3, now, "diverged")),
            (
                "agent 3's message on the other channel",
                wire.key(run_id, TARGET, other),
                pack(data_body(3 - alg, now + 1)),
            ),
            ("random bytes on agent 3's telemetry key", wire.key(run_id, TARGET, "telemetry"), rng.randbytes(32)),
        ]
    ]
    # Last, the observer's marker (see Observer): on the data key, so the observer hears it.
    out.append(Hostile("random bytes, the last", data, rng.randbytes(40), "malformed"))
    for h in out:
        if "random bytes" in h.what:
            assert isinstance(wire.decode(h.payload), wire.Rejected), h.what
    return out


def big_payload(scn: Scenario, now: int) -> bytes:
    """A data message of agent :data:`TARGET` whose first vector has over :data:`BIG` bytes of floats."""
    body = data_body(scn.algorithm, now + 1, dt=scn.run.dt)
    body[5] = [SHIFT] * (BIG // 9 + 1)  # 9 bytes a msgpack float64
    payload = pack(body)
    assert len(payload) > BIG
    return payload


# --------------------------------------------------------------------------- who hears what
def subscriptions(scn: Scenario, run_id: str, i: int) -> list[str]:
    """The key expressions agent ``i`` subscribes to: its neighbours' data on its channel, and every status."""
    ch, _ = channels(scn)
    return [wire.key(run_id, j, ch) for j in scn.agent(i).neighbours] + [wire.key(run_id, "*", "status")]


def recipients(scn: Scenario, run_id: str, key: str) -> list[int]:
    """The agents a publication on ``key`` reaches."""
    return [i for i in scn.ids if any(key_matches(s, key) for s in subscriptions(scn, run_id, i))]


def expected_counts(scn: Scenario, run_id: str, sent: list[Hostile]) -> dict[int, Counter[str]]:
    """Per agent, how many of ``sent`` it must count under each reason."""
    out: dict[int, Counter[str]] = {i: Counter() for i in scn.ids}
    for h in sent:
        got = recipients(scn, run_id, h.key)
        assert (h.reason is None) == (not got), f"{h.what}: reason {h.reason!r} but recipients {got}"
        if h.reason == "refused":
            continue  # the router lets it reach nobody
        for i in got:
            out[i][h.reason] += 1  # type: ignore[index]
    return out


# --------------------------------------------------------------------------- the injector
def router_endpoint(h: RunHandle) -> str:
    """The run's router endpoint, as its agents were told it."""
    args = next(c for c in h.children if c.name == "agent-1").proc.args
    return str(args[args.index("--connect") + 1])


def open_client(ep: str, security: Security | None = None) -> Any:
    """An injector session on ``ep``: client, loopback endpoint, no scouting.

    Not a low-latency link (what an agent asks for): zenoh's ordinary transport
    fragments a large payload, so the injector's own link carries it to the router.
    """
    import zenoh

    return zenoh.open(zenoh_config("client", [ep], lowlatency=False, security=security))


def refused(ep: str, security: Security | None) -> bool:
    """Whether the router refuses a session with ``security``."""
    import zenoh

    try:
        with open_client(ep, security):
            return False
    except zenoh.ZError:
        return True


class Observer:
    """Every agent's latest step, from its data messages as another client of the router hears them.

    The test's own eyes on the run (not part of the attack): a session of its
    own subscribed to every agent's data key. It also notes when a given
    payload (a *marker*, the last of a burst) passes, and the latest step any
    agent had published before it. The router forwards what it receives in
    order on each link, so an agent that has gone :data:`MARGIN` steps beyond
    that step has taken its neighbours' data sent after the marker, and with it
    everything the router forwarded to it before the marker (its statuses are
    read at every step): the burst is counted.

    Parameters
    ----------
    session : zenoh.Session
    scn : Scenario
    run_id : str
    """

    def __init__(self, session: Any, scn: Scenario, run_id: str) -> None:
        ch, _ = channels(scn)
        self._n, self._dim = scn.run.n_steps, scn.agent(TARGET).dim
        self._cls = wire.Position if scn.algorithm == 1 else wire.FilterState
        self._owner = {wire.key(run_id, i, ch): i for i in scn.ids}
        self._lock = threading.Lock()
        self.steps = {i: -1 for i in scn.ids}
        self._markers: dict[bytes, int | None] = {}
        self._sub = session.declare_subscriber(wire.key(run_id, "*", ch), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            for m, seen in self._markers.items():
                if seen is None and len(m) == len(payload) and m == payload:
                    self._markers[m] = max(self.steps.values())
                    return
            j = self._owner.get(str(sample.key_expr))
            rec = wire.decode_record(payload, self._cls)
            if j is None or not isinstance(rec, tuple) or rec.sender != j or len(rec[3]) != self._dim:
                return
            # An agent publishes its steps in order; anything else on its key (a resend, a forgery) is not news.
            cur = self.steps[j]
            if rec.step == cur + 1 or (cur < 0 and 0 <= rec.step < self._n):
                self.steps[j] = rec.step

    def expect(self, payload: bytes) -> None:
        """Watch for ``payload`` (before it is published)."""
        with self._lock:
            self._markers[payload] = None

    def wait(self, done: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait until ``done()``; fail naming ``what`` after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                if done():
                    return
            assert time.monotonic() < deadline, f"{what} within {timeout:g} s (steps {self.steps})"
            time.sleep(0.005)

    def settle(self, payload: bytes, timeout: float = 30.0) -> int:
        """Wait for the marker ``payload`` and then for every agent to be :data:`MARGIN` steps beyond it.

        Returns the latest step any agent had published when the marker passed.
        """
        self.wait(lambda: self._markers[payload] is not None, timeout, "the marker did not pass")
        mark = self._markers[payload]
        assert mark is not None
        self.wait(lambda: min(self.steps.values()) >= mark + MARGIN, timeout, f"not every agent passed {mark + MARGIN}")
        return mark


@dataclass
class Injector:
    """The ``on_start`` hook: publish into the run while it steps, and note what was published.

    Parameters
    ----------
    scn : Scenario
    build : callable
        ``build(scn, run_id, now)``: what to publish once agent :data:`TARGET`
        is at step ``now`` (as :class:`Hostile`, in order; the last one on a data
        key: the observer's marker).
    security : callable, optional
        ``security(handle)``: the injector's credentials (default none).
    observer : callable, optional
        ``observer(handle)``: the observer's credentials (default none).

    Attributes
    ----------
    sent : list of Hostile
        What ``build`` made, in the order published.
    start : int
        Agent :data:`TARGET`'s step when the burst was made.
    mark : int
        The latest step any agent had published when the burst's marker passed.
    """

    scn: Scenario
    build: Callable[[Scenario, str, int], list[Hostile]]
    security: Callable[[RunHandle], Security | None] = lambda h: None
    observer: Callable[[RunHandle], Security | None] = lambda h: None
    sent: list[Hostile] = field(default_factory=list)
    run_id: str = ""
    start: int = -1
    mark: int = -1

    def __call__(self, h: RunHandle) -> None:
        self.run_id = h.run_id
        ep = router_endpoint(h)
        with open_client(ep, self.observer(h)) as eyes, open_client(ep, self.security(h)) as session:
            obs = Observer(eyes, self.scn, h.run_id)
            obs.wait(lambda: obs.steps[TARGET] >= START_STEP, 60.0, f"agent {TARGET} did not reach {START_STEP}")
            self.start = obs.steps[TARGET]
            self.sent = self.build(self.scn, h.run_id, self.start)
            obs.expect(self.sent[-1].payload)
            for m in self.sent:
                put(session, m)
            self.mark = obs.settle(self.sent[-1].payload)
            # Heard far from the run's end: a step near the end was beyond the horizon.
            assert self.mark < self.scn.run.n_steps // 2, f"the run was nearly over: step {self.mark}"


def put(session: Any, h: Hostile) -> None:
    """Publish one hostile message, reliably (blocking rather than dropping under congestion)."""
    import zenoh

    session.put(h.key, h.payload, attachment=h.attachment, congestion_control=zenoh.CongestionControl.BLOCK)


# --------------------------------------------------------------------------- checks of a finished run
def agent_files(out: Path, scn: Scenario) -> dict[int, dict[str, Any]]:
    """Every agent's own file (``agents/agent-<id>.npz``)."""
    files = {}
    for i in scn.ids:
        with np.load(out / "agents" / f"agent-{i}.npz", allow_pickle=False) as z:
            files[i] = {k: z[k] for k in z.files}
    return files


def assert_equals_the_engine(summ: dict[str, Any], out: Path, case: str) -> None:
    """The run is complete, every agent done, and its trajectories equal the in-process engine's to 1e-9."""
    path, sets = CASES[case]
    scn = load(path, sets)
    assert summ["complete"] and summ["steps_done"] == scn.run.n_steps, summ.get("processes")
    assert {p["status"] for p in summ["processes"].values()} == {"done"}, summ["processes"]
    ref = reference(case)
    fields = ("x", "v", "theta_hat") + (("p", "q") if scn.algorithm == 2 else ())
    with np.load(out / "trajectory.npz") as z:
        for f in fields:
            got, want = z[f], getattr(ref, f)
            # NaN where the engine has NaN too (theta_hat of the agents without one), nowhere else.
            assert got.shape == want.shape and np.array_equal(np.isnan(got), np.isnan(want)), f
            assert np.isfinite(got).any() and float(np.nanmax(np.abs(got - want))) <= 1e-9, f


def assert_counts(scn: Scenario, files: dict[int, dict[str, Any]], want: dict[int, Counter[str]]) -> None:
    """Each agent counted exactly ``want``; resent copies (timing) at most one per neighbour's resend.

    Every accepted message is a genuine one: an agent received exactly one
    message per neighbour and step.
    """
    resent = {i: int(f["resent"]) for i, f in files.items()}
    for i, f in files.items():
        got = {r: int(f[r]) for r in REASONS}
        assert got["malformed"] == want[i]["malformed"], (i, got, want[i])
        assert got["stale"] == want[i]["stale"], (i, got, want[i])
        assert got["foreign"] == want[i]["foreign"], (i, got, want[i])
        assert got["duplicate"] == want[i]["duplicate"], (i, got, want[i])
        # A resend (after 0.25 s of waiting) makes at most one resent copy per copy at each receiver.
        copies = int(f["resend_copies"])
        assert 0 <= copies <= sum(resent[j] for j in scn.agent(i).neighbours), (i, copies, resent)
        assert int(f["dropped"]) == sum(got.values()) + copies
        assert int(f["received"]) == len(scn.agent(i).neighbours) * scn.run.n_steps, i


def assert_network_block(summ: dict[str, Any], scn: Scenario, files: dict[int, dict[str, Any]]) -> None:
    """The summary's ``network`` block adds up the agents' files."""
    net = summ["network"]
    total = {r: sum(int(f[r]) for f in files.values()) for r in REASONS}
    assert set(REASONS) | {"resend_copies"} <= net.keys()
    assert {r: net[r] for r in REASONS} == total
    assert net["resend_copies"] == sum(int(f["resend_copies"]) for f in files.values())
    assert net["messages_dropped"] == sum(total.values()) + net["resend_copies"]
    assert net["messages_received"] == sum(len(a.neighbours) for a in scn.agents) * scn.run.n_steps
    assert net["mode"] == "lockstep" and net["topology"] == "router"


# --------------------------------------------------------------------------- the tests
def insecure_build(scn: Scenario, run_id: str, now: int) -> list[Hostile]:
    """:func:`hostile_messages`, with fixed random bytes, and 10 MB on agent 3's status key.

    The router drops it (its ``low_pass_filter``, :data:`router.server.MAX_PUT_BYTES`):
    every agent subscribes to the status keys, and such a message reaching
    them would cut their low-latency links.
    """
    big = Hostile("10 MB on agent 3's status key", wire.key(run_id, TARGET, "status"), big_payload(scn, now), "refused")
    out = hostile_messages(scn, run_id, now, random.Random("hostile-wire"))
    return [big, *out]  # not last: the last message is the observer's marker, and this one reaches nobody


@pytest.mark.multiprocess
@pytest.mark.parametrize("case", list(CASES))
def test_hostile_messages_in_an_insecure_run_are_dropped_counted_and_change_nothing(tmp_path: Path, case: str) -> None:
    path, sets = CASES[case]
    scn = load(path, sets)
    injector = Injector(scn, insecure_build)
    summ = launch(path, sets, out=tmp_path, record=False, figure=False, log=quiet, secure=False, on_start=injector)
    assert summ["network"]["security"] == "none"
    assert_equals_the_engine(summ, tmp_path, case)
    sent = injector.sent
    assert len(sent) > 50 and injector.start >= START_STEP
    assert {h.reason for h in sent} == {*REASONS, None, "refused"}
    want = expected_counts(scn, injector.run_id, sent)
    files = agent_files(tmp_path, scn)
    assert_counts(scn, files, want)
    assert_network_block(summ, scn, files)
    assert all(len(f["router_outages"]) == 0 for f in files.values())  # no link was lost on the way
    assert not summ["faults"]["router_outages"] and summ["degraded"] is False


def credentials(h: RunHandle, user: str) -> Security:
    """``user``'s credentials from the run's ``secrets`` folder."""
    c = read_credential(h.out / "secrets" / f"{user}.cred")
    return Security(user=c.user, password=c.password)


def impostor_build(scn: Scenario, run_id: str, now: int) -> list[Hostile]:
    """As agent 2 (its credentials): publish as agent 3 on agent 3's keys, between controls on agent 2's own."""
    ch, _ = channels(scn)
    rng = random.Random("impostor")

    def mine(when: str) -> list[Hostile]:
        return [
            Hostile(
                f"garbage on its own status key, {when}", wire.key(run_id, IMPOSTOR, "status"), b"\xc1", "malformed"
            ),
            Hostile(
                f"garbage on its own data key, {when}", wire.key(run_id, IMPOSTOR, ch), rng.randbytes(40), "malformed"
            ),
        ]

    data, st3 = wire.key(run_id, TARGET, ch), wire.key(run_id, TARGET, "status")
    forged = [
        Hostile(f"agent {TARGET} at step {m}", data, pack(data_body(scn.algorithm, m, dt=scn.run.dt)), "refused")
        for m in range(now - 2, min(now + 300, scn.run.n_steps))
    ]
    forged += [
        Hostile("random bytes", data, rng.randbytes(64), "refused"),
        Hostile(f"agent {TARGET} at step 10**9", data, pack(data_body(scn.algorithm, 10**9)), "refused"),
        Hostile(
            f"agent {IMPOSTOR}'s message on {TARGET}'s key",
            data,
            pack(data_body(scn.algorithm, now, IMPOSTOR)),
            "refused",
        ),
        Hostile("10 MB", data, big_payload(scn, now), "refused"),
        *(
            Hostile(f"a forged {s} status", st3, status(TARGET, now, s, "forged"), "refused")
            for s in ("diverged", "stopped", "error")
        ),
        Hostile(
            f"a diverged status from {IMPOSTOR} on {TARGET}'s key", st3, status(IMPOSTOR, now, "diverged"), "refused"
        ),
        Hostile("random bytes on a status key", st3, rng.randbytes(48), "refused"),
    ]
    return [*mine("before"), *forged, *mine("after")]  # the last, on agent 2's data key: the marker


@pytest.mark.multiprocess
def test_a_secure_run_refuses_strangers_and_an_impostor_with_another_agents_credentials(tmp_path: Path) -> None:
    case = "alg2"
    path, sets = CASES[case]
    scn = load(path, sets)
    refusals: dict[str, bool] = {}

    def security(h: RunHandle) -> Security:
        ep = router_endpoint(h)
        own = credentials(h, agent_user(IMPOSTOR))
        refusals["no credentials"] = refused(ep, None)
        refusals["a wrong password"] = refused(ep, Security(user=own.user, password=f"{own.password}x"))
        refusals["a user not in the run"] = refused(ep, Security(user="intruder", password=own.password))
        return own

    # The test's observer listens with the recorder's credentials (which may hear the whole run, and publish nothing).
    injector = Injector(scn, impostor_build, security, observer=lambda h: credentials(h, RECORDER_USER))
    summ = launch(path, sets, out=tmp_path, record=False, figure=False, log=quiet, on_start=injector)
    assert summ["network"]["security"] == "usrpwd+acl"
    assert refusals == {"no credentials": True, "a wrong password": True, "a user not in the run": True}
    assert_equals_the_engine(summ, tmp_path, case)
    sent = injector.sent
    assert len([h for h in sent if h.reason == "refused"]) > 300
    # Only the impostor's own keys, which the ACL grants agent 2, reached anyone.
    granted = [h for h in sent if h.reason != "refused"]
    assert all(h.key.split("/")[3] == str(IMPOSTOR) for h in granted)
    want = expected_counts(scn, injector.run_id, granted)
    assert {i: w["malformed"] for i, w in want.items() if w["malformed"] > 2} == {1: 4, 3: 4}
    files = agent_files(tmp_path, scn)
    assert_counts(scn, files, want)
    assert_network_block(summ, scn, files)
    assert all(len(f["router_outages"]) == 0 for f in files.values())  # the 10 MB never left the router
    assert not summ["faults"]["router_outages"] and summ["degraded"] is False


# --------------------------------------------------------------------------- a payload above the links' batch
def test_a_10_mb_payload_is_counted_malformed_by_the_receiver() -> None:
    """What an agent does with the 10 MB payload when it arrives: one malformed drop, and the run goes on as before."""
    for path, sets in CASES.values():
        scn = load(path, sets)
        spec = scn.agent(TARGET + 1)  # a neighbour of TARGET
        assert TARGET in spec.neighbours
        rx = receiver_for(spec, scn.run.dt, scn.run.n_steps, "lockstep")
        rx.begin(0)
        key = wire.key("run", TARGET, channels(scn)[0])
        rx.take(TARGET, Delivery(key, big_payload(scn, 0), math.nan, 0.0), 0)
        c = rx.counters
        assert (c.malformed, c.stale, c.foreign, c.duplicate, c.received) == (1, 0, 0, 0, 0)
        assert TARGET in rx.missing(0)
        genuine = pack(data_body(scn.algorithm, 0, value=1.0, dt=scn.run.dt))
        rx.take(TARGET, Delivery(key, genuine, math.nan, 0.0), 0)
        assert c.received == 1 and c.dropped == 1 and TARGET not in rx.missing(0)


@pytest.mark.multiprocess
def test_the_router_drops_a_payload_an_agents_link_cannot_carry(tmp_path: Path) -> None:
    """A 10 MB publication is dropped by the router; the agent-like session's link stays up and hears what follows.

    Zenoh 1.10's low-latency transport, which the agents ask for, does not fragment:
    a session closes its link when a message above the negotiated batch (49152
    bytes) arrives. The router's ``low_pass_filter`` (:data:`router.server.MAX_PUT_BYTES`)
    keeps such a message from ever reaching an agent.
    """
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = spawn("router", [sys.executable, "-m", "sim.cli", "router", "--listen", ep], tmp_path)
    try:
        wait_router(ep, router, 20.0)
        key = wire.key("big", TARGET, "pos")
        big = b"\xc1" * BIG
        # An agent's session, as agents/node/process.py opens it (a low-latency client), and an ordinary one.
        with zenoh.open(zenoh_config("client", [ep])) as agent_session, open_client(ep) as injector:
            tr = ZenohTransport(agent_session)
            try:
                box = tr.subscribe(key)
                deadline = time.monotonic() + 10.0
                while True:  # until the router knows the subscription
                    injector.put(key, b"hello")
                    d = box.recv(0.1)
                    if d is not None:
                        break
                    assert time.monotonic() < deadline, "the subscription never reached the router"
                injector.put(key, big, congestion_control=zenoh.CongestionControl.BLOCK)
                injector.put(key, b"after")
                got: list[bytes] = []
                deadline = time.monotonic() + 30.0
                while b"after" not in got and time.monotonic() < deadline:
                    d = box.recv(0.1)
                    if d is not None and d.payload != b"hello":
                        got.append(d.payload)
                outages = tr.link_outages()
            finally:
                tr.close()
        assert got == [b"after"], f"expected only the message after the 10 MB one, got {[len(g) for g in got]} bytes"
        assert outages == [], f"the subscriber's link to the router broke: {outages}"
    finally:
        stop_children([router], 1.0)


# --------------------------------------------------------------------------- forgeries a real run must name
def forged_data(scn: Scenario, step: int, sender: int = TARGET) -> bytes:
    """A well-formed data message of ``sender`` at ``step``, far from any true value."""
    return pack(data_body(scn.algorithm, step, sender, dt=scn.run.dt))


@pytest.mark.multiprocess
def test_a_second_session_with_an_agents_own_credentials_stops_lockstep_at_once_naming_it(tmp_path: Path) -> None:
    """Agent 3's credentials from the run's ``secrets/``: a second session publishes as it, and is named.

    The router admits the session (the credentials are agent 3's) and its ACL lets
    it publish on agent 3's keys, so it is the receivers that must see two
    sessions publish as agent 3: ``conflict`` in their files, ``faults.conflicts``
    and the warning; lockstep stops on that error (not at
    ``run.timeout_s``), and no agent's error blames another for silence.
    """
    path, sets = CASES["alg2"]
    scn = load(path, sets)
    ch, _ = channels(scn)

    def steal(h: RunHandle) -> None:
        ep = router_endpoint(h)
        stolen = credentials(h, agent_user(TARGET))
        with open_client(ep, credentials(h, RECORDER_USER)) as eyes, open_client(ep, stolen) as session:
            obs = Observer(eyes, scn, h.run_id)
            obs.wait(lambda: obs.steps[TARGET] >= START_STEP, 60.0, f"agent {TARGET} did not reach {START_STEP}")
            now = obs.steps[TARGET]
            forger = ZenohTransport(session)  # publishes as an agent process does, with its own session identity
            try:
                for m in range(now + 1, now + 40):
                    forger.publish(wire.key(h.run_id, TARGET, ch), forged_data(scn, m))
            finally:
                forger.close()

    summ = launch(path, sets, out=tmp_path, record=False, figure=False, log=quiet, on_start=steal)
    # It stopped on the impostor, not on run.timeout_s: every agent's error names it and none a timeout (below).
    assert summ["network"]["security"] == "usrpwd+acl"
    assert not summ["complete"] and summ["degraded"] is True
    details = {i: p["detail"] for i, p in summ["processes"].items()}
    assert {p["status"] for p in summ["processes"].values()} == {"error"}, details
    for i, d in details.items():  # every agent stopped on the impostor, none blamed for silence
        assert f"two sessions publish as agent {TARGET}" in d, (i, d)
        assert "timeout" not in d and "no message from" not in d and "did not come up" not in d, (i, d)
    found = summ["faults"]["conflicts"]
    assert {c["agent"] for c in found} == {TARGET}, found
    seen = {i for c in found for i in c["seen_by"]}
    assert seen and seen <= set(scn.agent(TARGET).neighbours), found
    assert any(w.startswith(f"two sessions publish as agent {TARGET} (") for w in summ["warnings"]), summ["warnings"]
    files = {i: load_agent_file(tmp_path / "agents", i) for i in scn.ids}
    counts = {i: int(f["conflict"]) for i, f in files.items() if f is not None}
    assert all(counts[i] >= 1 for i in seen) and all(counts[i] == 0 for i in counts if i not in seen), counts
    assert summ["network"]["conflict"] == sum(counts.values())


REALTIME = (FILTER, ["run.mode=realtime", "run.dt=5e-3", "run.T=3", "run.tail_from=0", "run.timeout_s=20"])
FORGED_DIVERGED = IMPOSTOR  # whose diverged status the realtime run's forger publishes


@pytest.mark.multiprocess
def test_a_step_ahead_forgery_and_a_forged_diverged_status_in_a_realtime_run(tmp_path: Path) -> None:
    """Insecure realtime: the run's last step on agent 3's key, and 'agent 2 diverged' on agent 2's status key.

    The step is possible for the run but far ahead of every receiver's clock: its
    neighbours drop it as ``implausible`` (one each) and go on holding agent 3's
    real steps. The status is contradicted by agent 2's data, which keep coming:
    nobody stops, its neighbours count it ``inconsistent`` and the summary names it.
    """
    path, sets = REALTIME
    scn = load(path, sets)
    ch, _ = channels(scn)
    n = scn.run.n_steps
    sent: dict[str, int] = {}

    def forge(h: RunHandle) -> None:
        ep = router_endpoint(h)
        with open_client(ep) as eyes, open_client(ep) as session:
            obs = Observer(eyes, scn, h.run_id)
            obs.wait(lambda: min(obs.steps.values()) >= START_STEP, 60.0, f"not every agent reached {START_STEP}")
            sent["at"] = obs.steps[TARGET]
            put(session, Hostile("the run's last step", wire.key(h.run_id, TARGET, ch), forged_data(scn, n - 1), None))
            # A step agent 2 has published already: its neighbours hold data of that step, so it went on.
            sent["diverged"] = step = obs.steps[FORGED_DIVERGED] - 2
            body = status(FORGED_DIVERGED, step, wire.DIVERGED, "forged")
            put(session, Hostile("a forged diverged", wire.key(h.run_id, FORGED_DIVERGED, "status"), body, None))

    summ = launch(path, sets, out=tmp_path, record=False, figure=False, log=quiet, secure=False, on_start=forge)
    assert sent["at"] < n // 2, f"the run was nearly over when the forgeries were sent: step {sent['at']}"
    details = {i: p["detail"] for i, p in summ["processes"].items()}
    assert {p["status"] for p in summ["processes"].values()} == {"done"}, details  # nobody honoured the status
    assert summ["steps_done"] == n
    files = {i: load_agent_file(tmp_path / "agents", i) for i in scn.ids}
    assert all(f is not None for f in files.values())
    implausible = {i: int(f["implausible"]) for i, f in files.items()}  # type: ignore[index]
    assert implausible == {i: int(i in scn.agent(TARGET).neighbours) for i in scn.ids}, implausible
    # The link went on: every receiver of agent 3 took about one message per step of it, not one forged one.
    for j in scn.agent(TARGET).neighbours:
        f = files[j]
        assert f is not None
        delivered = int(f["link_delivered"][list(f["link_src"]).index(TARGET)])
        assert delivered > 0.9 * n, (j, delivered)
    inconsistent = {i: int(f["inconsistent"]) for i, f in files.items()}  # type: ignore[index]
    for i in scn.ids:
        want = {1} if i in scn.agent(FORGED_DIVERGED).neighbours else ({0} if i == FORGED_DIVERGED else {0, 1})
        assert inconsistent[i] in want, (i, inconsistent)
    found = summ["faults"]["conflicts"]
    assert [(c["agent"], c["kind"]) for c in found] == [(FORGED_DIVERGED, "inconsistent status")], found
    assert found[0]["steps"] == [sent["diverged"]]
    assert set(scn.agent(FORGED_DIVERGED).neighbours) <= set(found[0]["seen_by"])
    assert any(w.startswith(f"agent {FORGED_DIVERGED} was said to have diverged") for w in summ["warnings"])
    assert summ["network"]["implausible"] == len(scn.agent(TARGET).neighbours)
    assert summ["degraded"] is True


# --------------------------------------------------------------------------- two tokens of one agent
@pytest.mark.multiprocess
@pytest.mark.usefixtures("no_process_left_behind")
def test_the_router_merges_two_tokens_of_one_agent(tmp_path: Path) -> None:
    """Why two liveliness tokens for one agent are not counted as a conflict: zenoh 1.10 cannot show them.

    A second session declaring agent 3's token (``hetdat/<run>/alive/3``, which
    agent 3's credentials allow) is merged with the first by the router: a
    liveliness subscriber (history or not, as :meth:`agents.transport.zenoh_transport.ZenohTransport.watch_tokens`
    declares it) sees one token appear and, only once the last of them goes, one
    go; a liveliness query has one reply. So the second session is found by its
    publications (its session identity), never by its token; if zenoh ever shows
    both, this fails, and ``watch_tokens`` can count them.
    """
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = spawn("router", [sys.executable, "-m", "sim.cli", "router", "--listen", ep], tmp_path)
    key = wire.alive_key("two", TARGET)
    try:
        wait_router(ep, router, 20.0)
        with open_client(ep) as a, open_client(ep) as b, open_client(ep) as watcher_session:
            first = a.liveliness().declare_token(key)
            second = b.liveliness().declare_token(key)
            watcher = ZenohTransport(watcher_session)
            try:
                box = watcher.watch_tokens(wire.alive_key("two", "*"))

                def changes(wait: float) -> list[bytes]:
                    out, deadline = [], time.monotonic() + wait
                    while time.monotonic() < deadline:
                        d = box.poll()
                        if d is None:
                            time.sleep(0.02)
                        else:
                            out.append(d.payload)
                    return out

                assert changes(1.0) == [TOKEN_UP]  # two tokens declared, one seen
                assert watcher.alive(wire.alive_key("two", "*")) == {key}
                second.undeclare()
                assert changes(1.0) == []  # one of two gone: nothing to see
                first.undeclare()
                assert changes(1.0) == [TOKEN_DOWN]
            finally:
                watcher.close()
    finally:
        stop_children([router], 1.0)
