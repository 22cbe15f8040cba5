"""What a run's processes are started with: ``hetdat`` command lines and the agents' shared settings."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from sim.net.credentials import RunSecrets, agent_user
from sim.net.options import check_run_id
from sim.scenario.model import Scenario

if TYPE_CHECKING:
    from agents.transport.session import Security


def hetdat_argv(*args: str) -> list[str]:
    """The command line of ``hetdat ARGS...`` run by this interpreter (``python -m sim.cli``)."""
    return [sys.executable, "-m", "sim.cli", *args]


def node_settings(
    scn: Scenario,
    run_id: str,
    out_dir: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    session_mode: str = "client",
    security: Security | None = None,
) -> Any:
    """Build the :class:`agents.node.process.NodeSettings` shared by every agent of ``scn``.

    Raises
    ------
    ScenarioError
        For a run id that is not a single key chunk.
    """
    from agents.node.settings import NodeSettings

    check_run_id(run_id, "--run")
    r = scn.run
    batch: tuple[tuple[int, int], ...] = ()
    if r.mode == "lockstep" and r.lookahead:
        from agents.node.lockstep import batch_cap, batch_sizes

        cap = batch_cap(scn.algorithm, scn.dim) if scn.agents else 1
        sizes = batch_sizes(scn.links(), r.dt, {a.id: a.period for a in scn.agents}, cap)
        batch = tuple((i, b) for i, b in sizes.items() if b > 1)
    return NodeSettings(
        run_id=run_id,
        dt=r.dt,
        n_steps=r.n_steps,
        sample_every=r.sample_every,
        all_ids=scn.ids,
        time_mode=r.mode,
        timeout_s=r.timeout_s,
        telemetry_every=r.telemetry_every,
        out_dir=out_dir,
        connect=tuple(connect),
        listen=tuple(listen),
        session_mode=session_mode,
        security=security,
        seed=r.seed,
        on_agent_loss=r.on_agent_loss,
        max_clock_skew=max((abs(a.clock_skew) for a in scn.agents), default=0.0),
        max_jitter_s=max((a.jitter for a in scn.agents), default=0.0),
        batch=batch,
    )


def agent_argv(
    scenario_path: str,
    sets: Sequence[str],
    agent_id: int,
    run_id: str,
    agent_dir: str,
    mode: str,
    connect: Sequence[str],
    listen: Sequence[str],
    secrets: RunSecrets | None,
) -> list[str]:
    """``hetdat agent SCENARIO --set ... --id I --run RUN --out DIR --mode MODE``, its credentials and endpoints.

    ``sets`` are the ``--set`` flags and their items, ready to splice in.
    """
    cmd = hetdat_argv(
        "agent", scenario_path, *sets, "--id", str(agent_id), "--run", run_id, "--out", agent_dir, "--mode", mode
    )
    if secrets is not None:
        # A peer admits the run's users on the links the others open to it.
        cmd += secrets.args(agent_user(agent_id), admits=mode == "peer")
    for ep in connect:
        cmd += ["--connect", ep]
    for ep in listen:
        cmd += ["--listen", ep]
    return cmd
