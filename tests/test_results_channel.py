"""The results channel: an agent's files to the collector in acknowledged chunks, and what the collector refuses.

The agent's side (:func:`agents.node.results_out.send_results`) runs on the in-memory bus against a
collector (:class:`sim.net.collect.Collector`) driven by a thread; hostile chunks are fed to the
collector directly. Nothing it refuses is ever written, and every refusal is counted by reason.
"""

from __future__ import annotations

import dataclasses
import io
import threading
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents.node.results_out import RESENDS, send_results
from agents.transport.memory import MemoryBus
from agents.wire import results as rw
from agents.wire.agentfile import write_whole
from sim.net.collect import LOST_GRACE_S, Collector
from sim.net.credentials import run_grants
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parents[1]
RUN = "r1"
IDS = (1, 2, 3)


def agent_file(folder: Path, i: int, n: int = 4000, who: int | None = None) -> Path:
    """A whole agent file of a few chunks (``n`` samples), saying it is agent ``who`` (default ``i``)."""
    t = np.linspace(0.0, 1.0, n)
    arrays = {"id": np.int64(i if who is None else who), "status": np.str_("done"), "t": t, "x": np.c_[t, -t]}
    return write_whole(folder, i, arrays)


class Served:
    """A collector on the bus: it takes every chunk, acknowledges it (unless ``ack`` is off) and holds its token."""

    def __init__(
        self, bus: MemoryBus, agent_dir: Path, ack: bool = True, ids: tuple[int, ...] = IDS, run: str = RUN
    ) -> None:
        self.t, self.run = bus.transport(), run
        self.c = Collector(ids, run, agent_dir, 10.0, say=lambda line: None)
        self.inbox = self.t.subscribe(rw.results_key(run, "*"))
        self.t.declare_token(rw.collector_key(run))
        self.ack, self.stop = ack, threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stop.is_set():
            d = self.inbox.recv(0.02)
            if d is None:
                continue
            out = self.c.on_chunk(d.key, d.payload)
            if out is not None and self.ack:
                self.t.publish(rw.ack_key(self.run, out[0]), out[1])

    def close(self) -> None:
        self.stop.set()
        self.thread.join()


@pytest.fixture()
def bus() -> Iterator[MemoryBus]:
    yield MemoryBus()


def test_an_agents_file_reaches_the_collector_whole_in_acknowledged_chunks(bus: MemoryBus, tmp_path: Path) -> None:
    mine, theirs = tmp_path / "agent-host", tmp_path / "collector-host" / "agents"
    path = agent_file(mine, 2)
    served = Served(bus, theirs)
    try:
        said: list[str] = []
        sent = send_results(bus.transport(), RUN, 2, mine, 4000, 1.0, 5.0, said.append)
    finally:
        served.close()
    assert sent.delivered and sent.chunks > 2 and sent.resent == 0 and not said
    assert (theirs / "agent-2.npz").read_bytes() == path.read_bytes()
    assert set(served.c.collected) == {2} and served.c.stats("all-done")["rejected_total"] == 0
    # Every chunk stayed far under the router's limit (router/server.py MAX_PUT_BYTES).
    from router.server import MAX_PUT_BYTES

    sizes = [len(payload) for key, payload in bus.log if key == rw.results_key(RUN, 2)]
    assert len(sizes) == sent.chunks and max(sizes) < MAX_PUT_BYTES // 2


def test_unacknowledged_chunks_are_resent_a_few_times_then_the_agent_gives_up_saying_so(
    bus: MemoryBus, tmp_path: Path
) -> None:
    path = agent_file(tmp_path, 1, n=100)
    before = path.read_bytes()
    served = Served(bus, tmp_path / "elsewhere", ack=False)
    try:
        said: list[str] = []
        sent = send_results(bus.transport(), RUN, 1, tmp_path, 100, 1.0, 5.0, said.append, ack_wait_s=0.05)
    finally:
        served.close()
    assert not sent.delivered and sent.acked == 0 and sent.resent == RESENDS * sent.chunks
    assert said == [f"agent 1: results: {sent.detail} (its file stays in {tmp_path})"]
    assert "unacknowledged after 3 resends; giving up" in sent.detail
    assert path.read_bytes() == before  # its local file stays as it was


def test_without_a_collector_the_agent_says_so_and_keeps_its_file(bus: MemoryBus, tmp_path: Path) -> None:
    agent_file(tmp_path, 1, n=10)
    said: list[str] = []
    sent = send_results(bus.transport(), RUN, 1, tmp_path, 10, 1.0, 0.2, said.append)
    assert not sent.delivered and sent.detail == "no collector"
    assert said and "no collector (hetdat/r1/collector/alive) within 0.2 s" in said[0]


def chunk_payloads(i: int, data: bytes, sender: int | None = None) -> list[bytes]:
    return [rw.encode_chunk(c) for c in rw.chunks(i if sender is None else sender, 10, 0.1, data)]


def feed(c: Collector, i: int, payloads: list[bytes]) -> list[tuple[int, bytes] | None]:
    return [c.on_chunk(rw.results_key(RUN, i), p) for p in payloads]


def npz_bytes(**arrays: object) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def bundle_of(files: dict[str, bytes]) -> bytes:
    return msgpack.packb(files, use_bin_type=True)


def good_npz(i: int) -> bytes:
    return npz_bytes(id=np.int64(i), status=np.str_("done"), t=np.zeros(3))


@pytest.mark.parametrize(
    ("payloads", "reason"),
    [
        ([b"\xff\x00 not msgpack"], "malformed"),
        ([msgpack.packb([99, "chunk", 1, 0, 0.0, 0, 1, 3, "0" * 64, b"abc"])], "version"),
        ([msgpack.packb([rw.SCHEMA_VERSION, "chunk", 1, 0, float("nan"), 0, 1, 3, "0" * 64, b"abc"])], "malformed"),
        ([msgpack.packb([rw.SCHEMA_VERSION, "chunk", 1, 0, 0.0, 0, 5, 3, "0" * 64, b"abc"])], "size"),
        ([msgpack.packb([rw.SCHEMA_VERSION, "chunk", 1, 0, 0.0, 0, 1, 1 << 40, "0" * 64, b"abc"])], "size"),
        (chunk_payloads(1, bundle_of({"agent-1.npz": good_npz(1)}), sender=2), "foreign"),  # on 1's key, says 2
        ([rw.encode_chunk(rw.Chunk(1, 0, 0.0, 0, 1, 3, "0" * 64, b"abc"))], "digest"),
        (chunk_payloads(1, b"not a bundle"), "unreadable"),
        (chunk_payloads(1, bundle_of({"../agent-1.npz": good_npz(1)})), "unreadable"),  # out of the folder
        (chunk_payloads(1, bundle_of({"agent-2.npz": good_npz(2)})), "unreadable"),  # another agent's file
        (chunk_payloads(1, bundle_of({"agent-1.npz": good_npz(2)})), "unreadable"),  # its own name, 2's contents
        (chunk_payloads(1, bundle_of({"agent-1.npz": b"PK\x03\x04 not a zip"})), "unreadable"),
        (chunk_payloads(1, bundle_of({"agent-1.npz": npz_bytes(id=np.array([{"a": 1}], dtype=object))})), "unreadable"),
        (chunk_payloads(1, bundle_of({"agent-1.end": b"{}", "agent-1.part-000000.msgpack": b"\x01"})), "unreadable"),
    ],
    ids=[
        "bytes",
        "version",
        "nan-time",
        "chunk-count",
        "too-large",
        "foreign",
        "digest",
        "not-a-bundle",
        "path",
        "other-agent",
        "other-contents",
        "not-npz",
        "pickle",
        "bad-parts",
    ],  # fmt: skip
)
def test_hostile_chunks_are_refused_counted_and_write_nothing(
    tmp_path: Path, payloads: list[bytes], reason: str
) -> None:
    c = Collector(IDS, RUN, tmp_path / "agents", 10.0, say=lambda line: None)
    feed(c, 1, payloads)
    assert c.rejected == {reason: 1} and not c.collected
    assert not (tmp_path / "agents").exists() or not any((tmp_path / "agents").iterdir())  # nor a staging folder
    assert not (tmp_path / "agent-1.npz").exists()  # nothing beside the folder either


def test_a_second_bundle_mid_transfer_is_a_conflict_and_the_first_one_stands(tmp_path: Path) -> None:
    c = Collector(IDS, RUN, tmp_path, 10.0, say=lambda line: None)
    big = bundle_of({"agent-3.npz": npz_bytes(id=np.int64(3), status=np.str_("done"), t=np.arange(9000.0))})
    first, other = chunk_payloads(3, big), chunk_payloads(3, bundle_of({"agent-3.npz": good_npz(3)}))
    assert len(first) > 1
    feed(c, 3, first[:1] + other + first[1:] + first[:1])  # and a resend of one already in: acknowledged again
    assert c.rejected == {"conflict": 1} and c.duplicates == 1 and set(c.collected) == {3}
    assert rw.unbundle(3, big)["agent-3.npz"] == (tmp_path / "agent-3.npz").read_bytes()


def test_an_agent_is_lost_when_its_token_goes_without_its_files_or_it_never_comes_up(tmp_path: Path) -> None:
    now = [0.0]
    c = Collector(IDS, RUN, tmp_path, 10.0, clock=lambda: now[0], say=lambda line: None)
    assert not c.finished()
    for i in (1, 2):
        c.on_token(f"hetdat/{RUN}/alive/{i}", True)
    feed(c, 1, chunk_payloads(1, bundle_of({"agent-1.npz": good_npz(1)})))
    c.on_token(f"hetdat/{RUN}/alive/1", False)
    c.on_token(f"hetdat/{RUN}/alive/2", False)
    now[0] = LOST_GRACE_S + 0.1
    assert c.lost() == {2: "its token went without its files"} and not c.finished()  # 3 may still come up
    now[0] = 10.0 + 5.1
    assert set(c.lost()) == {2, 3} and "start window (10 s)" in c.lost()[3] and c.finished()
    stats = c.stats("all-done")
    assert stats["collected"] == [1] and set(stats["lost"]) == {"2", "3"} and stats["missing"] == []


def test_the_access_control_gives_each_agent_only_its_own_results_key(tmp_path: Path) -> None:
    from router.security import access_control, permitted

    scn = load(ROOT / "examples" / "paper-filter.toml")
    acl = access_control(run_grants(scn, RUN))
    res, ack = rw.results_key, rw.ack_key
    assert permitted(acl, "agent-1", "ingress", "put", res(RUN, 1))
    assert not permitted(acl, "agent-1", "ingress", "put", res(RUN, 2))
    assert not permitted(acl, "agent-1", "ingress", "put", ack(RUN, 1))  # nobody acknowledges for the collector
    assert permitted(acl, "agent-1", "egress", "put", ack(RUN, 1)) and not permitted(
        acl, "agent-1", "egress", "put", ack(RUN, 2)
    )
    assert permitted(acl, "collector", "ingress", "declare_subscriber", res(RUN, "*"))
    assert permitted(acl, "collector", "egress", "put", res(RUN, 4)) and permitted(
        acl, "collector", "ingress", "put", ack(RUN, 4)
    )
    assert not permitted(acl, "collector", "ingress", "put", res(RUN, 4))
    assert not permitted(acl, "recorder", "egress", "put", res(RUN, 4))  # the recorder is not sent the files
    assert permitted(acl, "recorder", "egress", "put", f"hetdat/{RUN}/agent/4/telemetry")
    for who in ("recorder", "collector"):
        key = rw.recorder_key(RUN) if who == "recorder" else rw.collector_key(RUN)
        assert permitted(acl, "agent-3", "ingress", "liveliness_query", key) and permitted(
            acl, who, "ingress", "liveliness_token", key
        )


SHORT = ["run.T=0.02", "run.tail_from=0.01"]


def test_agents_wait_for_the_recorder_and_collector_and_a_missing_one_is_named(tmp_path: Path) -> None:
    from sim.net.cmdline import node_settings
    from tests.equivalence import run_memory_nodes

    scn = load(ROOT / "examples" / "paper-filter.toml", SHORT)
    base = node_settings(scn, "eq", out_dir=str(tmp_path / "a"))
    settings = dataclasses.replace(base, await_recorder=True, send_results=True, timeout_s=0.5)
    bus = MemoryBus()
    bus.transport().declare_token(rw.recorder_key("eq"))  # a recorder, but no collector
    outcomes = run_memory_nodes(scn, tmp_path, settings, bus)
    assert {o.status for o in outcomes.values()} == {"error"} and {o.steps_done for o in outcomes.values()} == {0}
    detail = outcomes[1].detail
    assert "start barrier: the collector (hetdat/eq/collector/alive) did not come up within 0.5 s" in detail
    assert "recorder" not in detail and "agent(s)" not in detail


def test_a_run_on_the_memory_bus_is_collected_whole_and_equals_the_engine(tmp_path: Path) -> None:
    from sim.engine.batch import simulate
    from sim.net.assemble import assemble
    from sim.net.cmdline import node_settings
    from tests.equivalence import max_state_diff, run_memory_nodes

    scn = load(ROOT / "examples" / "paper-filter.toml", SHORT)
    own, collected = tmp_path / "own", tmp_path / "collected"
    settings = dataclasses.replace(node_settings(scn, "eq", out_dir=str(own)), await_recorder=True, send_results=True)
    bus = MemoryBus()
    bus.transport().declare_token(rw.recorder_key("eq"))
    served = Served(bus, collected, ids=scn.ids, run="eq")
    try:
        outcomes = run_memory_nodes(scn, tmp_path, settings, bus)
    finally:
        served.close()
    assert {o.status for o in outcomes.values()} == {"done"} and served.c.finished()
    assert sorted(p.name for p in collected.iterdir()) == sorted(p.name for p in own.iterdir())
    res, _ = assemble(scn, collected, 0.0)
    assert max_state_diff(res, simulate(scn)) == 0.0
