"""Networked runs: a Zenoh router, one OS process per agent and the recorder; stopping them all.

:func:`launch` (``hetdat run SCENARIO``, :func:`sim.net.commands.run_command`) runs in parts:

1. the options, one :class:`~sim.net.options.RunOptions`;
2. the run folder and secrets (:func:`~sim.net.folder.prepare_run_folder`,
   :func:`~sim.net.credentials.prepare_secrets`); a secure run's folder is 0700
   unless ``share``, and a run refused for a taken port removes what it made;
3. the processes, a :class:`~sim.net.lifecycle.RunProcesses` whose exit is the
   teardown (router, recorder, agents; each in its own process group);
4. peer to peer, the start with its retry (:func:`~sim.net.start.retry_peer_start`);
5. the summary (:func:`summarise`): a :class:`sim.engine.batch.Result` assembled from
   the files the agents wrote themselves (:func:`~sim.net.assemble.assemble`) and
   the same outputs as ``hetdat sim`` (``summary.json``, ``trajectory.npz``,
   ``trajectories.png``) with ``network``, ``faults``, ``processes`` (and, in
   realtime mode, ``realtime``; with a recording, ``recording``) blocks.

SIGINT or SIGTERM stops every child within 2 s (SIGTERM to each group, SIGKILL
after a grace period) and still writes what was run, marked incomplete.

**Router loss.** Every client reconnects to its router by itself; if the router
the launcher started dies during the run, :class:`~sim.net.router.RouterSupervisor`
restarts it once (``router_restarts``) on the same endpoint with the same
credentials and ACL, and says so on stderr.

**Authenticated runs** (``--secure``, the default; ``--insecure`` turns it off):
:mod:`sim.net.credentials` writes, per run, in ``OUT/secrets`` (0700, files
0600), one credential per agent, the recorder and the launcher, the router's
users file and its access control. The router admits only those users and
forwards only what each is granted; ``--tls`` adds mutual TLS on every link.
**Peer to peer** there is no router to enforce an ACL: ``--secure`` then means
user/password (and with ``--tls`` mutual TLS) on every link, each agent
admitting the run's users, so an outsider cannot join, but an agent's
credentials can publish anything; use the router where that matters.
"""

from __future__ import annotations

import secrets
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from sim.net.admission import Admission, admit
from sim.net.assemble import assemble, degradation, run_start_wall
from sim.net.autostep import choose_networked
from sim.net.credentials import prepare_secrets
from sim.net.folder import RunFolder, prepare_run_folder
from sim.net.lifecycle import RunProcesses
from sim.net.options import RunOptions, check_run_id
from sim.net.recording import recording_block, recording_warnings
from sim.net.router import PortTaken
from sim.net.start import retry_peer_start, start_retry_notes
from sim.results.paths import default_out
from sim.scenario.budget import check as check_budget
from sim.scenario.budget import prescan_check
from sim.scenario.diskspace import check as check_disk
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario, load
from sim.scenario.runconfig import require_step


def launch(scenario: str | Path, overrides: Sequence[str] = (), **options: Any) -> dict[str, Any]:
    """Run ``scenario`` as one process per agent over Zenoh; write the outputs; return the summary.

    Parameters
    ----------
    scenario : str or Path
    overrides : sequence of str
        ``--set`` items, passed on to every agent.
    **options
        The other fields of :class:`~sim.net.options.RunOptions` (``out``,
        ``topology``, ``run_id``, ``router_listen``, ``record``, ``stop``,
        ``figure``, ``on_start``, ``log``, ``progress``, ``secure``, ``tls``,
        ``router_restarts``, ``record_max_mb``, ``force``, ``share``).

    Returns
    -------
    dict
        The summary (also written to ``out/summary.json``), with ``network``
        (and ``realtime``) blocks, ``processes`` (each agent's status),
        ``faults`` (``router_outages``: :func:`sim.net.assemble.merge_router_outages`;
        ``router_restarts``; ``start_retries``), ``degraded`` and, with a
        recording, ``recording`` (:func:`sim.net.recording.recording_block`).
    """
    return run(RunOptions(scenario, overrides, **options))


def run(opts: RunOptions) -> dict[str, Any]:
    """:func:`launch` with its options as one :class:`~sim.net.options.RunOptions`."""
    if not opts.force:  # before the file is parsed in full: a million agents take minutes to parse
        prescan_check(opts.scenario, opts.overrides, mode="run")
    scn = load(opts.scenario, list(opts.overrides))
    dt_choice = None
    if scn.run.dt_auto:  # chosen in process, then given to every agent as a number
        sets, dt_choice = choose_networked(opts.scenario, opts.overrides, opts.say)
        opts = replace(opts, overrides=tuple(sets))
        scn = load(opts.scenario, sets)
    require_step(scn.run, "hetdat run")
    run_id = check_run_id(opts.run_id or f"run-{secrets.token_hex(4)}")
    check_budget(scn, mode="run", figure=opts.figure, force=opts.force)
    out = opts.out if opts.out is not None else default_out(scn.name, "-run")
    check_disk(scn, out, "run", opts.figure, opts.record, opts.record_max_mb, force=opts.force)
    admission = admit(scn, runner=launch, say=opts.say, force=opts.force)  # before anything is made
    if not admission.admitted:
        raise ScenarioError(admission.message())
    folder = prepare_run_folder(opts, scn, run_id)
    stop = opts.stop or threading.Event()
    start = time.perf_counter()
    try:
        sec = prepare_secrets(scn, run_id, folder.secrets, opts.tls) if opts.authenticated else None
        with RunProcesses(scn, opts, folder, run_id, sec, stop) as procs:
            procs.start()
            if opts.on_start is not None:
                opts.on_start(procs.handle)  # a start made again replaces handle.children
            if opts.peer:
                retry_peer_start(procs)
            procs.wait()
    except PortTaken:
        folder.discard()  # nothing ran: leave --out as it was
        raise
    wall = time.perf_counter() - start
    rec = procs.recorder
    if rec is not None and rec.proc.returncode not in (0, None, -signal.SIGTERM):
        opts.say(f"hetdat run: warning: the recorder exited with {rec.proc.returncode}: {rec.tail(3)}")
    return summarise(scn, opts, folder, procs, wall, dt_choice, admission)


def summarise(
    scn: Scenario,
    opts: RunOptions,
    folder: RunFolder,
    procs: RunProcesses,
    wall: float,
    dt_choice: dict[str, Any] | None = None,
    admission: Admission | None = None,
) -> dict[str, Any]:
    """Assemble the agents' files, add what the launcher knows (security, exit codes, faults), write the outputs.

    ``dt_choice`` is the in-process search's record when the file gave ``run.dt = "auto"``; a realtime
    run's ``admission`` becomes its ``realtime.admission`` block.
    """
    from sim.results.outputs import write_outputs
    from sim.results.summary import summary

    agents = procs.agents
    exited = {i: c.exited_at for i, c in agents.items()}
    res, extra = assemble(scn, folder.agents, wall, procs.interrupted, exited)
    network = {"topology": opts.topology, "run_id": procs.run_id, "security": opts.security_label}
    extra["network"].update(network)
    extra["processes"] = {
        str(i): {**extra["processes"].get(str(i), {}), "exit_code": agents[i].proc.returncode} for i in agents
    }
    origin = run_start_wall(folder.agents, scn.ids)
    faults = extra.setdefault("faults", {})
    faults["router_restarts"] = procs.supervisor.report(origin) if procs.supervisor is not None else []
    faults["start_retries"] = procs.start_retries
    notes = start_retry_notes(procs.start_retries)
    if opts.record and procs.recorder is not None:
        extra["recording"] = recording_block(scn, folder.out, procs.run_id, extra["processes"], origin)
        notes += recording_warnings(extra["recording"])
    degraded, fault_notes = degradation(scn, res.complete, faults, extra.get("realtime"))
    extra["degraded"] = bool(extra.get("degraded")) or degraded
    if dt_choice is not None:
        extra["dt_choice"] = dt_choice
    if admission is not None and admission.realtime and extra.get("realtime") is not None:
        extra["realtime"]["admission"] = admission.block()
    summ = summary(scn, res, extra)
    summ["warnings"] = [*summ.get("warnings", []), *fault_notes, *notes]
    write_outputs(folder.out, scn, res, summ, figure=opts.figure)
    return summ


def demo_runs(out: Path, example: Callable[[str], str]) -> list[tuple[str, str, dict[str, Any]]]:
    """Run the networked rows of ``hetdat demo``: the corrected Algorithm 2 over a router, lockstep.

    At the step ``run.dt = "auto"`` chooses in process (:mod:`sim.net.autostep`): the networked run is
    that step's twin, so the in-process check of the same step holds for it.
    """
    label = "alg2-robust"
    print(f"[net] {label}: 6 agent processes, router, recorder ...", file=sys.stderr, flush=True)
    path = example("examples/paper-filter.toml")
    summ = launch(path, ["run.dt=auto"], out=out / f"{label}-zenoh", topology="router", progress=True)
    return [(label, "zenoh router, lockstep", summ)]
