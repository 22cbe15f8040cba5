"""The ``hetdat`` commands of networked runs: ``agent``, ``secrets``, ``assemble`` and ``run``.

``hetdat agent SCENARIO --id I`` (:func:`agent_command`) is the agent's own
command line: it resolves the agent's spec here, in ``sim/``, and hands it to
:func:`agents.node.process.main`. ``hetdat secrets SCENARIO --run RUN --out DIR``
(:func:`secrets_command`) writes a run's secrets for processes started by hand
(docker-compose.yml): ``hetdat router --users DIR/users --acl DIR/acl.json5``,
``hetdat agent ... --credentials DIR/agent-<i>.cred``. ``hetdat assemble DIR``
(:func:`assemble_command`) rebuilds a run's outputs from its agents' files;
``hetdat run SCENARIO`` (:func:`run_command`) is :func:`sim.net.launch.launch`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agents.node.endings import stop_on_signals
from agents.wire.agentfile import agent_ids, load_agent_file
from agents.wire.messages import FINISHED
from sim.net.assemble import assemble, degradation
from sim.net.cmdline import node_settings
from sim.net.credentials import agent_user, write_secrets
from sim.net.folder import RUN_MANIFEST
from sim.net.launch import launch
from sim.net.options import check_run_id
from sim.net.ports import check_endpoint
from sim.results.paths import default_out
from sim.scenario.fields import ScenarioError
from sim.scenario.model import load
from sim.scenario.runconfig import require_step

if TYPE_CHECKING:
    from agents.transport.session import Security


def agent_command(args: argparse.Namespace) -> int:
    """``hetdat agent SCENARIO --id I``: run one agent of the scenario as this process.

    ``--credentials FILE`` (and, for a peer that others connect to, ``--users
    FILE``; for TLS, ``--tls-ca/--tls-cert/--tls-key``) are read here, so a
    password never appears on a command line.
    """
    from agents.node import process as node

    scn = load(args.scenario, args.overrides)
    require_step(scn.run, "hetdat agent")
    spec = scn.agent(args.id)
    connect = [check_endpoint(e, "--connect") for e in (args.connect or [])]
    listen = [check_endpoint(e, "--listen") for e in (args.listen or [])]
    if not connect and not listen:
        connect = ["tcp/127.0.0.1:7447"]
    security = security_of(args)
    settings = node_settings(scn, args.run_id, args.out, connect, listen, args.mode, security)
    if getattr(args, "rejoin", False):
        if scn.run.mode != "realtime":
            raise ScenarioError("--rejoin: only a realtime run can be rejoined (run.mode is lockstep)")
        if args.out is None or load_agent_file(args.out, args.id) is None:
            raise ScenarioError(
                f"--rejoin: no earlier file of agent {args.id} in --out {args.out!r}: give the folder it wrote to"
            )
        settings = dataclasses.replace(settings, rejoin=True)
    wants = {
        "await_recorder": getattr(args, "await_recorder", False),
        "send_results": getattr(args, "send_results", False),
    }
    if wants["send_results"] and args.out is None:
        raise ScenarioError("--send-results: give --out FOLDER, where the agent writes the files it sends")
    return node.main(spec, dataclasses.replace(settings, **wants))


def security_of(args: argparse.Namespace) -> Security | None:
    """The :class:`~agents.transport.session.Security` the security flags name.

    Bad files are a ScenarioError (exit 2).
    """
    from router.security import SecurityError, security_from_args

    try:
        return security_from_args(args)
    except SecurityError as exc:
        raise ScenarioError(str(exc)) from None


def secrets_command(args: argparse.Namespace) -> int:
    """``hetdat secrets SCENARIO --run RUN --out DIR``: write a run's secrets for processes started by hand."""
    scn = load(args.scenario, args.overrides)
    check_run_id(args.run_id, "--run")
    from router.security import SecurityError

    try:
        sec = write_secrets(scn, args.run_id, args.out, tls=args.tls, hosts=args.host or ["127.0.0.1"])
    except SecurityError as exc:
        raise ScenarioError(str(exc)) from None
    except OSError as exc:
        raise ScenarioError(f"--out {args.out!r}: {exc.strerror or exc}") from None
    print(f"wrote {sec.folder}: users, acl.json5, {len(sec.credentials)} credentials" + (", tls/" if args.tls else ""))
    print(f"  hetdat router {' '.join(sec.router_args())}")
    i = scn.ids[0]
    print(f"  hetdat agent {args.scenario} --id {i} --run {args.run_id} {' '.join(sec.args(agent_user(i)))}")
    return 0


def assemble_command(args: argparse.Namespace) -> int:
    """``hetdat assemble DIR``: summary.json, trajectory.npz and the figure from whatever agent files exist.

    The scenario and its overrides come from ``DIR/run.json`` (written by ``hetdat
    run`` when it starts), or from ``--scenario`` and ``--set`` for agents started by
    hand. What no agent file covers is NaN, the run is marked incomplete, and the
    metrics are those of what was run. Exit 0 for a complete run, 1 otherwise.

    With ``--connect`` (and ``--run``, ``--credentials``) it first collects the agents'
    files over the run's Zenoh session (:mod:`sim.net.collect`), until every agent has
    finished or been lost; what it counted is the summary's ``faults.results_channel``.
    """
    from sim.results.outputs import write_outputs
    from sim.results.summary import show_summary, summary

    out_dir = Path(args.dir)
    manifest = out_dir / RUN_MANIFEST
    if args.scenario is not None:
        scenario, overrides = args.scenario, list(args.overrides)
    elif manifest.is_file():
        try:
            body = json.loads(manifest.read_text())
            scenario, overrides = body["scenario"], [*body.get("overrides", []), *args.overrides]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ScenarioError(f"{manifest}: not a run manifest ({exc}); give --scenario FILE") from None
    else:
        raise ScenarioError(f"{args.dir}: no {RUN_MANIFEST} here; give --scenario FILE (and --set) for this run")
    collected = None
    if args.connect:
        scn = load(scenario, overrides)
        collected = _collect(args, scn, out_dir / "agents")
    agent_dir = out_dir / "agents" if (out_dir / "agents").is_dir() else out_dir
    if not agent_ids(agent_dir):
        raise ScenarioError(f"{agent_dir}: no agent-<id>.npz files (or parts) to assemble")
    scn = load(scenario, overrides)
    walls = [float(f["wall_time_s"]) for i in scn.ids if (f := load_agent_file(agent_dir, i)) is not None]
    res, extra = assemble(scn, agent_dir, max(walls, default=math.nan))
    degraded, notes = degradation(scn, res.complete, extra.setdefault("faults", {}), extra.get("realtime"))
    extra["degraded"] = bool(extra.get("degraded")) or degraded
    extra["assembled"] = {"by": "hetdat assemble", "agent_files": len(walls), "agents": len(scn.agents)}
    summ = summary(scn, res, extra)
    summ["warnings"] = [*summ.get("warnings", []), *notes]
    if len(walls) < len(scn.agents):
        summ["warnings"].append(f"assembled from {len(walls)} of {len(scn.agents)} agent files")
    if collected is not None:
        summ.setdefault("faults", {})["results_channel"] = collected
        summ["warnings"] += collect_warnings(collected)
    write_outputs(out_dir, scn, res, summ, figure=not args.no_figure)
    show_summary(summ, out_dir, figure=not args.no_figure, as_json=args.json)
    return 1 if not summ["complete"] or summ["metrics"]["diverged"] else 0  # a diverged run is no result


def _collect(args: argparse.Namespace, scn: Any, agent_dir: Path) -> dict[str, Any]:
    """``hetdat assemble --connect``: the agents' files over Zenoh first (:func:`sim.net.collect.collect`)."""
    import sys

    from sim.net.collect import CollectSettings, collect

    if args.run_id is None:
        raise ScenarioError("--connect: give --run RUN, the run id the agents were started with")
    check_run_id(args.run_id, "--run")
    connect = tuple(check_endpoint(e, "--connect") for e in args.connect)
    cfg = CollectSettings(args.run_id, connect, agent_dir, scn.ids, scn.run.timeout_s, security_of(args))
    stop = threading.Event()
    previous = stop_on_signals(stop, (signal.SIGINT, signal.SIGTERM))
    try:
        agent_dir.mkdir(parents=True, exist_ok=True)
        return collect(cfg, stop, lambda line: print(line, file=sys.stderr, flush=True))
    except OSError as exc:
        raise ScenarioError(f"--connect: {exc}") from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def collect_warnings(stats: dict[str, Any]) -> list[str]:
    """The summary's warnings of a collected run: agents lost or missing, chunks refused."""
    out = [f"collect: agent {i} lost ({why}); its file is only on its own host" for i, why in stats["lost"].items()]
    if stats["missing"]:
        out.append(f"collect: stopped before the files of agent(s) {stats['missing']} came")
    if stats["rejected_total"]:
        why = ", ".join(f"{n} {k}" for k, n in stats["rejected"].items())
        out.append(f"collect: {stats['rejected_total']} result chunk(s) refused ({why})")
    return out


def run_command(args: argparse.Namespace) -> int:
    """``hetdat run SCENARIO``: the networked run; prints the summary (or its JSON)."""
    summ, stopped = launch_stoppable(
        args.scenario,
        args.overrides,
        out=args.out,
        topology=args.topology,
        run_id=args.run_id,
        router_listen=args.router_listen,
        record=not args.no_record,
        progress=not args.json,
        secure=args.secure,
        tls=args.tls,
        record_max_mb=args.record_max_mb,
        force=getattr(args, "force", False),
        share=getattr(args, "share", False),
    )
    out = Path(args.out) if args.out else default_out(summ["scenario"], "-run")
    if args.json:
        print(json.dumps(summ, indent=2))
    else:
        _print_run(summ, out)
    if stopped:
        return 130
    if summ.get("degraded"):
        # Complete, but not to be trusted as is: the warnings say why (a router outage, missed deadlines).
        if not args.json:
            why = [w for w in summ["warnings"] if "degraded" in w or "outage" in w] or summ["warnings"]
            print("  degraded: " + ("; ".join(why) or "the faults block says why (no warning was given)"))
        return 1
    return 0 if summ["complete"] else 1


def launch_stoppable(scenario: str | Path, overrides: Sequence[str], **options: Any) -> tuple[dict[str, Any], bool]:
    """:func:`sim.net.launch.launch` that SIGINT or SIGTERM ends (what ran is written); its summary, whether stopped.

    What ``hetdat run`` and ``sim.run`` call; ``options`` are :func:`~sim.net.launch.launch`'s keywords but ``stop``.
    """
    stop = threading.Event()
    previous = stop_on_signals(stop, (signal.SIGINT, signal.SIGTERM))
    try:
        summ = launch(scenario, overrides, stop=stop, **options)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    return summ, stop.is_set()


SHOWN_AGENTS = 5  # agents that did not end well printed one by one


def _print_run(summ: dict[str, Any], out: Path) -> None:
    """The summary of ``hetdat run`` as text: the in-process lines, the network line, agents that did not end well."""
    from sim.results.summary import print_summary

    print_summary(summ)
    net = summ["network"]
    lat = net["latency_s"]
    p50 = "n/a" if lat["p50"] is None else f"{1e6 * lat['p50']:.0f} us"
    ahead = net.get("states_per_message") or {}
    # Lookahead: the messages on the wire carried more states than there were messages (received counts states).
    sent = f"{net['messages_sent']} sent" + (
        f" carrying {net['states_sent']} states (up to {max(ahead.values())} per message)" if ahead else ""
    )
    print(
        f"  network: {net['topology']}, {net['mode']}; {sent}, {net['messages_received']} "
        f"received, {net['messages_dropped']} dropped ({net['malformed']} malformed); latency p50 {p50}"
    )
    unwell = [(i, p) for i, p in summ["processes"].items() if p["status"] not in FINISHED]
    for i, p in unwell[:SHOWN_AGENTS]:  # a handful: 200 lines of the same failure say no more than five
        print(f"  agent {i}: {p['status']} {p['detail']}".rstrip())
    if len(unwell) > SHOWN_AGENTS:
        print(f"  ... and {len(unwell) - SHOWN_AGENTS} more agents that did not end well (summary.json: processes)")
    print(f"  wrote {out}/summary.json, trajectory.npz, trajectories.png")
