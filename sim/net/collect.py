"""The collector of a multi-host run: every agent's files over the run's own Zenoh session, then ``hetdat assemble``.

``hetdat assemble DIR --scenario FILE --run RUN --connect ENDPOINT --credentials FILE``
(the ``collect`` service of ``hetdat compose``) first runs :func:`collect`: it
subscribes to every agent's results key (:mod:`agents.wire.results`), declares
its token ``hetdat/<run>/collector/alive`` (the agents' start barrier waits for
it), acknowledges each chunk it takes, and once an agent's chunks are all in,
checks them (the bundle's size and SHA-256; file names that are the agent's own;
the files read back by the very reader of a local agent file,
:func:`agents.wire.agentfile.load_agent_file`, and naming that agent) and writes
them into ``DIR/agents/`` atomically (:mod:`agents.wire.atomic`). Whatever is
refused is dropped and counted by reason (:class:`Collector`), never fatal.

It says when every agent has finished (its files are in) or been lost: its
liveliness token went without its files, or it never came up within the run's
start window after the first agent did. Then the run is assembled from
``DIR/agents/`` as any run is, and the summary's ``faults.results_channel`` holds
the collector's counts (``collect.json`` beside it).
"""

from __future__ import annotations

import io
import json
import shutil
import threading
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.node.trajectory import read_end_record
from agents.wire import messages as wire
from agents.wire import results as rw
from agents.wire.agentfile import load_agent_file
from agents.wire.atomic import write_atomic

if TYPE_CHECKING:
    from agents.transport.session import Security

STATS_NAME = "collect.json"
LOST_GRACE_S = 3.0  # a token that went is a loss only if its files are not in this long after


@dataclass
class _Transfer:
    head: tuple[int, int, str]  # total, size, sha256 of the bundle
    step: int
    t: float
    pieces: dict[int, bytes] = field(default_factory=dict)


class Collector:
    """What the collector does with each chunk and token; Zenoh-free, so tests drive it directly.

    Parameters
    ----------
    ids : tuple of int
        The run's agents.
    run : str
    agent_dir : Path
        Where the agents' files are written (``DIR/agents``).
    start_window_s : float
        ``run.timeout_s``: every agent must come up within it of the first.
    clock : callable
    say : callable
    """

    def __init__(
        self,
        ids: tuple[int, ...],
        run: str,
        agent_dir: Path,
        start_window_s: float,
        clock: Callable[[], float] = time.monotonic,
        say: Callable[[str], None] = print,
    ) -> None:
        self.ids, self.run, self.agent_dir = ids, run, Path(agent_dir)
        self.window, self.clock, self.say = start_window_s, clock, say
        self.transfers: dict[int, _Transfer] = {}
        self.collected: dict[int, int] = {}  # id -> bytes written
        self.seen: set[int] = set()
        self.gone_at: dict[int, float] = {}
        self.first_seen: float | None = None
        self.rejected: dict[str, int] = {}
        self.chunks = self.acks = self.duplicates = 0

    def _reject(self, why: str) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1

    def on_chunk(self, key: str, payload: bytes) -> tuple[int, bytes] | None:
        """Take one delivery of a results key; the (agent, acknowledgement) to send, or None when refused."""
        c = rw.decode_chunk(payload)
        if isinstance(c, str):
            self._reject(c)
            return None
        who = key.rsplit("/", 1)[-1]
        if key != rw.results_key(self.run, who) or who != str(c.sender) or c.sender not in self.ids:
            self._reject("foreign")  # not the sender's own key (the router's ACL lets nobody else put there)
            return None
        self.chunks += 1
        ack = (c.sender, rw.encode_ack(c.sender, c.seq, c.total))
        if c.sender in self.collected:
            self.duplicates += 1  # a resend whose ack was lost: acknowledge it again
            return ack
        tr = self.transfers.get(c.sender)
        head = (c.total, c.size, c.sha256)
        if tr is None:
            tr = self.transfers[c.sender] = _Transfer(head, c.step, c.t)
        elif tr.head != head:
            self._reject("conflict")  # another bundle while one is under way: the first one stands
            return None
        if c.seq in tr.pieces:
            self.duplicates += 1
        elif sum(map(len, tr.pieces.values())) + len(c.data) > c.size:
            self._reject("size")
            return None
        else:
            tr.pieces[c.seq] = c.data
        if len(tr.pieces) == c.total:
            self._complete(c.sender, tr)
        self.acks += 1
        return ack

    def _complete(self, agent: int, tr: _Transfer) -> None:
        del self.transfers[agent]
        data = b"".join(tr.pieces[n] for n in range(tr.head[0]))
        if len(data) != tr.head[1] or rw.digest(data) != tr.head[2]:
            self._reject("digest")
            self.say(f"hetdat collect: agent {agent}: its chunks do not make the bundle they name; refused")
            return
        try:
            files = rw.unbundle(agent, data)
            self._write(agent, files)
        except ValueError as exc:
            self._reject("unreadable")
            self.say(f"hetdat collect: agent {agent}: refused: {exc}")
            return
        self.collected[agent] = len(data)
        self.say(f"hetdat collect: agent {agent}: its files are in ({len(data)} bytes, {len(files)} file(s))")

    def _write(self, agent: int, files: dict[str, bytes]) -> None:
        """Check the files as a local agent file is read, in a private folder; then move each into place atomically."""
        staging = self.agent_dir / f".incoming-{agent}"
        shutil.rmtree(staging, ignore_errors=True)
        bad = [n for n, raw in files.items() if n.endswith(".npz") and not zipfile.is_zipfile(io.BytesIO(raw))]
        if bad:
            raise ValueError(f"{bad[0]} is not an .npz file")
        try:
            for name, raw in files.items():
                write_atomic(staging / name, raw, parents=True)
            f = load_agent_file(staging, agent)
            if f is None or int(f.get("id", -1)) != agent or "status" not in f:
                raise ValueError(f"not a readable file of agent {agent}")
            if f"agent-{agent}.end" in files and read_end_record(staging, agent) is None:
                raise ValueError("its end record is not one")
            for name, raw in files.items():
                write_atomic(self.agent_dir / name, raw, parents=True)
        except (OSError, TypeError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            # BadZipFile: the local reader lets a corrupt .npz through (agents/wire/agentfile.py catches no zip error).
            raise ValueError(f"not a readable file of agent {agent} ({exc})") from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def on_token(self, key: str, alive: bool) -> None:
        """Note that ``hetdat/<run>/alive/<id>`` appeared or went."""
        try:
            agent = int(key.rsplit("/", 1)[-1])
        except ValueError:
            return
        if agent not in self.ids:
            return
        now = self.clock()
        if alive:
            self.seen.add(agent)
            self.gone_at.pop(agent, None)
            self.first_seen = now if self.first_seen is None else self.first_seen
        else:
            self.gone_at.setdefault(agent, now)

    def lost(self) -> dict[int, str]:
        """The agents given up on now, with why."""
        now, out = self.clock(), {}
        for i in self.ids:
            if i in self.collected:
                continue
            if i in self.gone_at and now - self.gone_at[i] > LOST_GRACE_S:
                out[i] = "its token went without its files"
            elif i not in self.seen and self.first_seen is not None and now - self.first_seen > self.window + 5.0:
                out[i] = f"it did not come up within the start window ({self.window:g} s) of the first agent"
        return out

    def finished(self) -> bool:
        """Every agent collected or lost."""
        return len(self.collected) + len(self.lost()) == len(self.ids)

    def stats(self, stopped_by: str) -> dict[str, Any]:
        """What ``collect.json`` and the summary's ``faults.results_channel`` hold."""
        lost = self.lost()
        return {
            "run": self.run,
            "stopped_by": stopped_by,
            "collected": sorted(self.collected),
            "lost": {str(i): why for i, why in sorted(lost.items())},
            "missing": [i for i in self.ids if i not in self.collected and i not in lost],
            "chunks": self.chunks,
            "duplicates": self.duplicates,
            "rejected_total": sum(self.rejected.values()),
            "rejected": dict(sorted(self.rejected.items())),
        }


@dataclass(frozen=True)
class CollectSettings:
    """Where and what to collect (``hetdat assemble --connect``)."""

    run: str
    connect: tuple[str, ...]
    agent_dir: Path
    ids: tuple[int, ...]
    start_window_s: float
    security: Security | None = None


def collect(cfg: CollectSettings, stop: threading.Event, say: Callable[[str], None]) -> dict[str, Any]:
    """Collect every agent's files of run ``cfg.run`` into ``cfg.agent_dir`` (module docstring); the stats.

    Raises
    ------
    OSError
        The Zenoh session could not be opened (``zenoh.ZError`` is re-raised as one).
    """
    import zenoh

    from agents.transport.session import zenoh_config

    conf = zenoh_config("client", cfg.connect, lowlatency=False, security=cfg.security)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise OSError(f"cannot open a Zenoh session to {', '.join(cfg.connect)}: {exc}") from None
    c = Collector(cfg.ids, cfg.run, cfg.agent_dir, cfg.start_window_s, say=say)
    fifo = zenoh.handlers.FifoChannel
    with (
        session,
        session.declare_subscriber(rw.results_key(cfg.run, "*"), fifo(1 << 14)) as sub,
        session.liveliness().declare_subscriber(wire.alive_key(cfg.run, "*"), fifo(1024), history=True) as lsub,
    ):
        acks = {i: session.declare_publisher(rw.ack_key(cfg.run, i)) for i in cfg.ids}
        with session.liveliness().declare_token(rw.collector_key(cfg.run)):
            say(f"hetdat collect: waiting for the files of {len(cfg.ids)} agents of run {cfg.run!r}")
            stopped_by = _drain_until_done(c, sub, lsub, acks, stop)
        for pub in acks.values():
            pub.undeclare()
    stats = c.stats(stopped_by)
    lost = ", ".join(f"{i} ({why})" for i, why in stats["lost"].items())
    if stopped_by == "all-done":
        tail = f"; lost: {lost}" if lost else ""
        say(f"hetdat collect: every agent has finished or been lost: {len(c.collected)} collected{tail}")
    else:
        say(f"hetdat collect: stopped with {len(c.collected)} of {len(cfg.ids)} agents collected")
    write_atomic(cfg.agent_dir.parent / STATS_NAME, json.dumps(stats, indent=2) + "\n", share=True)
    return stats


def _drain_until_done(c: Collector, sub: Any, lsub: Any, acks: dict[int, Any], stop: threading.Event) -> str:
    import zenoh

    while not stop.is_set():
        busy = False
        while (tok := lsub.try_recv()) is not None:
            c.on_token(str(tok.key_expr), tok.kind == zenoh.SampleKind.PUT)
            busy = True
        for _ in range(256):
            s = sub.try_recv()
            if s is None:
                break
            busy = True
            out = c.on_chunk(str(s.key_expr), bytes(s.payload.to_bytes()))
            if out is not None:
                acks[out[0]].put(out[1])
        if c.finished():
            return "all-done"
        if not busy:
            stop.wait(0.02)
    return "signal"
