"""The start signal: the launcher's and the benchmark's parser reads the line the agent process prints."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

from agents.node.process import Node
from agents.node.startline import UP_LINE, parse_up_line, up_line
from agents.transport.memory import MemoryBus, MemoryTransport
from sim.net.cmdline import node_settings
from sim.scenario.model import load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_the_sentence_is_the_one_the_logs_have_always_had() -> None:
    assert up_line(3, 6, "lockstep") == "agent 3: all 6 agents up; stepping (lockstep)"
    assert parse_up_line(up_line(3, 6, "realtime")) == (3, 6)
    log = "hetdat agent: opening\n" + up_line(12, 32, "realtime") + "\nagent 12: done\n"
    assert parse_up_line(log) == (12, 32)
    assert UP_LINE.search(log) is not None
    assert parse_up_line("agent 3: waiting for agents [1, 2]\n") is None


def test_the_parser_reads_what_the_nodes_print(tmp_path: Path) -> None:
    scn = load(EXAMPLES / "paper.toml", ["run.T=0.05", "run.tail_from=0.0", "run.timeout_s=5"])
    settings = replace(node_settings(scn, "t", out_dir=str(tmp_path)), resend_s=3600.0)
    bus = MemoryBus()
    said: dict[int, list[str]] = {i: [] for i in scn.ids}

    def one(i: int) -> None:
        tr = MemoryTransport(bus)
        try:
            Node(scn.agent(i), settings, tr, say=said[i].append).run()
        finally:
            tr.close()

    threads = [threading.Thread(target=one, args=(i,)) for i in scn.ids]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    for i, lines in said.items():
        parsed = [p for p in map(parse_up_line, lines) if p is not None]
        assert parsed == [(i, len(scn.ids))], lines
        assert up_line(i, len(scn.ids), settings.time_mode) in lines
