"""How an agent's run ends early: the exceptions its loops raise, each a run status.

:class:`NodeError` and its kinds end the run as ``error`` (``timeout`` for a
:class:`NeighbourTimeout`); :class:`Stopped` as ``stopped``; :class:`Diverged` as
``diverged``. Each message is one line naming who.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Sequence
from typing import Any

SHOWN_IDS = 5  # ids an error names before it says how many more


def few_ids(ids: list[int]) -> str:
    """``[1, 2, 3]``, or ``[1, 2, 3, 4, 5] and 175 more`` beyond :data:`SHOWN_IDS`: an error stays one short line."""
    more = f" and {len(ids) - SHOWN_IDS} more" if len(ids) > SHOWN_IDS else ""
    return f"{list(ids[:SHOWN_IDS])}{more}"


class NodeError(RuntimeError):
    """A run that cannot go on (a silent or missing agent, another agent's failure); one line, naming who."""


class NeighbourTimeout(NodeError):
    """An agent stayed silent (or absent) for ``timeout_s``; announced as status ``timeout``.

    Other agents do not stop on a ``timeout`` status: a silent agent blocks its
    neighbours, which block theirs, so every blocked agent times out on its own
    and names its own silent neighbours; the agents next to the culprit name it.
    """


class Conflict(NodeError):
    """Two sessions publish as one agent (lockstep): the run stops at once, naming the agent impersonated."""


class AgentLost(NodeError):
    """Another agent's liveliness token went while the run stepped, and ``on_agent_loss`` is ``stop``."""


class RouterLost(NeighbourTimeout):
    """A client waited ``timeout_s`` while it had no router: the router is named, not the neighbours it cannot hear."""


class Stopped(Exception):
    """A stop was asked for (a signal, the caller's flag) or another agent said it stopped."""


class Diverged(Exception):
    """Agent ``who`` diverged at step ``step`` (this one, or another that said so).

    Parameters
    ----------
    who, step : int
    """

    def __init__(self, who: int, step: int) -> None:
        super().__init__(f"agent {who} diverged at step {step}")
        self.who, self.step = who, step


def stop_on_signals(stop: threading.Event, signals: Sequence[int], received: list[int] | None = None) -> dict[int, Any]:
    """Make each of ``signals`` set ``stop``, once; return the handlers they replaced (to put back).

    The first signal ignores the rest before it sets ``stop``: a second handler run while the
    first is inside ``Event.set`` (holding its lock, which is not reentrant) would deadlock the
    process, as a SIGTERM arriving twice did to an agent killed with its launcher. The signal
    that stopped it is appended to ``received`` when given (for an exit code that names it).
    """

    def handler(signum: int, _frame: Any) -> None:
        for s in signals:
            signal.signal(s, signal.SIG_IGN)
        if received is not None:
            received.append(signum)
        stop.set()

    return {s: signal.signal(s, handler) for s in signals}
