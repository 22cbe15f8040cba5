"""What every agent process of a run is told besides its own spec: :class:`NodeSettings`.

The launcher builds one for the whole run; each agent's :class:`agents.node.process.Node`,
its loops (:mod:`agents.node.lockstep`, :mod:`agents.node.realtime`), its liveliness
bookkeeping (:mod:`agents.node.liveliness`) and its file (:mod:`agents.node.trajectory`)
read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from agents.model.spec import TIME_MODES
from agents.transport.session import Security

SESSION_MODES = ("client", "peer")
ON_AGENT_LOSS = ("continue", "stop")


@dataclass(frozen=True)
class NodeSettings:
    """Everything an agent process needs besides its own :class:`~agents.model.spec.AgentSpec`.

    Parameters
    ----------
    run_id : str
        Key prefix ``hetdat/<run_id>/...``.
    dt : float
        Step size, > 0.
    n_steps : int
        Steps to take.
    sample_every : int
        Steps between recorded samples (the final state is recorded too).
    all_ids : tuple of int
        Every agent of the run (the start barrier waits for them all).
    time_mode : {"lockstep", "realtime"}
    timeout_s : float
        Longest wait for the barrier, a neighbour's message or the end handshake.
    telemetry_every : int
        Steps between telemetry messages.
    out_dir : str or None
        Folder for ``agent-<id>.npz``; None writes no file.
    connect, listen : tuple of str
        Zenoh endpoints (``tcp/127.0.0.1:7447``).
    session_mode : {"client", "peer"}
    security : Security or None
        Credentials and certificates for the Zenoh session (None: a plain session).
    resend_s : float
        Lockstep: republish the last two messages after waiting this long.
    start_margin_s : float
        Realtime: the common epoch is the latest ready time plus this margin.
    seed : int
        The run's seed (``run.seed``): realtime clock jitter is drawn from it.
    flush_s : float
        Wall-clock seconds between flushes of the agent's recording to a part
        file (:mod:`agents.wire.agentfile`): what a SIGKILL can lose.
    on_agent_loss : {"continue", "stop"}
        When another agent's liveliness token goes while the run steps and it
        had not said it ended: go on without it, or stop with an error naming it.
    rejoin : bool
        Realtime: come back into a run under way (see
        :meth:`agents.node.trajectory.Trajectory.resume`) instead of passing the start barrier.
    max_clock_skew, max_jitter_s : float
        Realtime: the largest ``|clock_skew|`` and ``jitter`` of any agent of the run;
        a neighbour's step further ahead of this agent's clock than they allow is
        implausible (:meth:`agents.node.receiver.Receiver.set_clock`).
    await_recorder : bool
        The start barrier also waits for the live recorder's token (it is subscribed, so it
        misses no step): a deployment whose recorder is not started before the agents.
    send_results : bool
        At its end the agent sends its files to the run's collector
        (:mod:`agents.node.results_out`); the start barrier then waits for the collector's token too.
    batch : tuple of (int, int)
        Lockstep lookahead: ``(id, B)``, agent ``id`` sends ``B`` consecutive states per
        message (:func:`agents.node.lockstep.batch_sizes`); an agent not listed sends one.
    """

    run_id: str
    dt: float
    n_steps: int
    sample_every: int
    all_ids: tuple[int, ...]
    time_mode: str = "lockstep"
    timeout_s: float = 10.0
    telemetry_every: int = 100
    out_dir: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    session_mode: str = "client"
    security: Security | None = None
    resend_s: float = 0.25
    start_margin_s: float = 0.25
    seed: int = 0
    flush_s: float = 1.0
    on_agent_loss: str = "continue"
    rejoin: bool = False
    max_clock_skew: float = 0.0
    max_jitter_s: float = 0.0
    await_recorder: bool = False
    send_results: bool = False
    batch: tuple[tuple[int, int], ...] = ()

    def __post_init__(self) -> None:
        """Reject settings no run can use."""
        if self.time_mode not in TIME_MODES:
            raise ValueError(f"time_mode must be one of {TIME_MODES}, got {self.time_mode!r}")
        if self.session_mode not in SESSION_MODES:
            raise ValueError(f"session_mode must be one of {SESSION_MODES}, got {self.session_mode!r}")
        if not self.dt > 0 or self.n_steps < 0 or self.sample_every < 1 or self.telemetry_every < 1:
            raise ValueError("dt must be > 0, n_steps >= 0, sample_every >= 1 and telemetry_every >= 1")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s!r}")
        if not self.flush_s > 0:
            raise ValueError(f"flush_s must be > 0, got {self.flush_s!r}")
        if self.rejoin and (self.time_mode != "realtime" or self.out_dir is None):
            raise ValueError("rejoin needs a realtime run and the folder of the agent's earlier file (out_dir)")
        if self.on_agent_loss not in ON_AGENT_LOSS:
            raise ValueError(f"on_agent_loss must be one of {ON_AGENT_LOSS}, got {self.on_agent_loss!r}")
        if any(b < 1 for _, b in self.batch) or (self.time_mode != "lockstep" and any(b > 1 for _, b in self.batch)):
            raise ValueError(f"batch: states per message must be >= 1, and 1 outside lockstep; got {self.batch!r}")
        if not self.run_id or any(c in self.run_id for c in "/*$?#"):
            raise ValueError(f"run_id must be a non-empty key chunk without / * $ ? #, got {self.run_id!r}")

    def batch_of(self, agent_id: int) -> int:
        """The states agent ``agent_id`` sends per message (1 unless :attr:`batch` says more)."""
        for i, b in self.batch:
            if i == agent_id:
                return b
        return 1

    def agent_file(self, agent_id: int) -> Path | None:
        """Path of agent ``agent_id``'s trajectory file, or None."""
        return None if self.out_dir is None else Path(self.out_dir) / f"agent-{agent_id}.npz"
