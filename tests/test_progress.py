"""The launcher's progress line: the slowest agent's step, from telemetry; bad payloads ignored."""

from __future__ import annotations

import io

from agents.wire import messages as wire
from sim.net.progress import RunProgress


def telemetry(sender: int, step: int) -> bytes:
    return wire.encode(
        wire.Telemetry(sender, step, step * 1e-3, "single", (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (), 0.0, 0, 0, 0)
    )


def test_progress_is_the_slowest_agent_and_ignores_bad_payloads() -> None:
    out = io.StringIO()
    prog = RunProgress("r", [], [1, 2, 3], 1000, "run", stream=out)
    prog.handle(telemetry(1, 500))
    prog.handle(telemetry(2, 300))
    assert prog.fraction() == 0.0  # agent 3 has not reported yet
    prog.handle(telemetry(3, 800))
    assert prog.fraction() == 0.3
    prog.handle(telemetry(2, 100))  # a late, older message does not move it back
    assert prog.fraction() == 0.3
    prog.handle(b"\xc1 not msgpack")
    prog.handle(wire.encode(wire.Status(1, 0, 0.0, "ready")))
    prog.handle(telemetry(9, 999))  # not an agent of this run
    assert prog.rejected == 2 and set(prog.steps) == {1, 2, 3}
    prog.close()
    assert out.getvalue().splitlines() == ["  run: 0 %", "  run: 30 %"]


def test_log_output_every_ten_percent() -> None:
    out = io.StringIO()
    prog = RunProgress("r", [], [1], 100, "run", stream=out)
    for step in range(0, 101, 5):
        prog.handle(telemetry(1, step))
    prog.close()  # already at 100 %: no second last line
    assert out.getvalue().splitlines() == [f"  run: {p} %" for p in range(0, 101, 10)]
