"""The start signal: the line an agent prints on stderr once every agent of the run is up, and its parser.

The agent process says it (:meth:`agents.node.process.Node.run`) once it has passed
the start barrier; the launcher (:mod:`sim.net.start`) and ``hetdat bench starts``
(:mod:`sim.bench.starts`) read the agents' logs for it. Written and read here only,
so the sentence and its parser cannot drift apart.
"""

from __future__ import annotations

import re

# What follows "stepping" (the time mode, in brackets) is not read: a line of any mode is a start.
UP_LINE = re.compile(r"agent (\d+): all (\d+) agents up; stepping")


def up_line(agent_id: int, n: int, time_mode: str) -> str:
    """The line agent ``agent_id`` prints once all ``n`` agents of the run are up, stepping in ``time_mode``."""
    return f"agent {agent_id}: all {n} agents up; stepping ({time_mode})"


def parse_up_line(line: str) -> tuple[int, int] | None:
    """``(agent_id, n)`` of the first start line in ``line`` (a line or a whole log), or None if it holds none."""
    m = UP_LINE.search(line)
    return (int(m.group(1)), int(m.group(2))) if m is not None else None
