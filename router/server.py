"""The Zenoh router, from Python: ``hetdat router [--listen ENDPOINT] [--config FILE] [--users FILE --acl FILE]``.

A Zenoh session opened in router mode is a complete router (eclipse-zenoh
ships it inside the Python wheel), so no separate ``zenohd`` binary is needed.
The router listens on explicit endpoints (default ``tcp/127.0.0.1:7447``), with
multicast scouting off, logs every session that connects or disconnects (from a
queued transport-events listener read by the main loop), and stops cleanly on
SIGINT or SIGTERM, closing its session.

With ``--users FILE`` it admits only sessions that present one of the file's
``user:password`` credentials; with ``--acl FILE`` (an ``access_control``
block, as ``hetdat secrets`` writes it) it forwards only what each user is
granted; with ``--tls-ca/--tls-cert/--tls-key`` its ``tls/`` endpoints require
a client certificate signed by the CA (:mod:`router.security`). Once it
listens it prints ``listening on``: the launcher waits for that line from its
own router, which is how it knows that the router it started, and not another
process on the same port, is the one listening.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from router.security import SecurityError, read_acl, security_from_args

if TYPE_CHECKING:
    from agents.transport.session import Security

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
LISTENING = "listening on"  # the launcher waits for this word from its router's log
MAX_PUT_BYTES = 45056  # the largest payload forwarded under hetdat/**: 4 kB under a link's batch (router_config)


def router_config(
    listen: Sequence[str] = (DEFAULT_LISTEN,),
    config_file: str | Path | None = None,
    security: Security | None = None,
    acl: str | None = None,
) -> Any:
    """Build the router's ``zenoh.Config``: router mode, ``listen`` endpoints, no multicast scouting.

    Parameters
    ----------
    listen : sequence of str
        Endpoints to listen on; they replace those of ``config_file``.
    config_file : str or Path, optional
        A Zenoh JSON5 configuration to start from (ACL, TLS, ...). Its transport
        settings are kept; without one the router asks for low-latency links.
    security : agents.transport.session.Security, optional
        ``users_file`` (who may connect) and the TLS files.
    acl : str, optional
        The JSON5 text of an ``access_control`` block (it replaces the file's).
    """
    import zenoh

    from agents.transport.session import apply_security

    conf = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    # zenoh.open waits scouting/delay (500 ms) for scouted peers; with multicast off there are
    # none, and while it waits a session could connect before the events listener exists.
    conf.insert_json5("scouting/delay", "0")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if config_file is None:
        # Low-latency links (the agents ask for them too): one wake-up less per message
        # (docs/decisions.md). A node that does not ask for it (the recorder) still connects.
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    # Every message of a run is well under a kilobyte. A low-latency link cannot carry one above its
    # batch (49152 bytes; zenoh 1.10 does not fragment there): the receiving session closes its link
    # and loses the message, so one large put on a status key every agent subscribes to would cut
    # every agent off. The router drops any put whose payload is above MAX_PUT_BYTES under hetdat/** instead.
    conf.insert_json5(
        "low_pass_filter",
        json.dumps(
            [
                {
                    "id": "hetdat-max-put",
                    "flows": ["ingress"],
                    "messages": ["put"],
                    "key_exprs": ["hetdat/**"],
                    "size_limit": MAX_PUT_BYTES,
                }
            ]
        ),
    )
    if acl is not None:
        conf.insert_json5("access_control", acl)
    return apply_security(conf, security)


def serve(conf: Any, stop: threading.Event, log: Any = None) -> None:
    """Run a router session until ``stop`` is set, logging transports that open and close.

    Parameters
    ----------
    conf : zenoh.Config
    stop : threading.Event
    log : file-like, optional
        Where the connection log goes (default stderr).
    """
    import zenoh

    out = log or sys.stderr

    def say(msg: str) -> None:
        print(f"[router {time.strftime('%H:%M:%S')}] {msg}", file=out, flush=True)

    with zenoh.open(conf) as session:
        # history=False: zenoh 1.10 panics listing existing low-latency transports from a thread
        # outside its runtime, which history=True does. A session that connects within the
        # millisecond or two between opening and this line is not logged: wait for the
        # "listening" line below before connecting if the log must show it.
        events = session.info.declare_transport_events_listener(zenoh.handlers.FifoChannel(256), history=False)
        listen = json.loads(conf.get_json("listen/endpoints") or "[]")
        say(f"zid {session.info.zid()} {LISTENING} {', '.join(map(str, listen)) or '(config default)'}")
        try:
            while not stop.is_set():
                ev = events.try_recv()
                if ev is None:
                    stop.wait(0.05)
                    continue
                tr = ev.transport
                what = "connected" if ev.kind == zenoh.SampleKind.PUT else "disconnected"
                say(f"{what}: {tr.whatami} {tr.zid}")
        finally:
            events.undeclare()
        say("stopping")


def router_command(args: argparse.Namespace) -> int:
    """``hetdat router``: serve until SIGINT/SIGTERM; exit 0, or 2 (one line on stderr) on bad input.

    ``router/`` imports nothing of ``sim/`` (imports run one way), so it reports
    bad input itself rather than raising the scenario error the CLI catches.
    """
    listen = list(args.listen) if args.listen else ([] if args.config else [DEFAULT_LISTEN])
    if args.config is not None and not Path(args.config).is_file():
        return _bad(f"--config {args.config!r}: no such file")
    try:
        security, acl = router_security(args)
    except SecurityError as exc:
        return _bad(str(exc))
    try:
        conf = router_config(listen, args.config, security, acl)
    except Exception as exc:
        return _bad(f"not a valid Zenoh configuration ({exc})")
    from agents.transport.closing import guard_close

    stop, closed = threading.Event(), threading.Event()

    def on_signal(*_: object) -> None:
        if not stop.is_set():  # the close comes once the serving loop has seen the stop
            guard_close(closed, [0], "router")
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        serve(conf, stop)
    except Exception as exc:
        return _bad(f"cannot serve on {', '.join(listen) or 'the configured endpoints'}: {exc}")
    finally:
        closed.set()
        for s, h in previous.items():
            signal.signal(s, h)
    return 0


def router_security(args: argparse.Namespace) -> tuple[Security | None, str | None]:
    """The router's :class:`~agents.transport.session.Security` and ACL text, from ``--users``, ``--acl``, ``--tls-*``.

    Raises
    ------
    SecurityError
        For a missing or unreadable file, a users file others can read, an ACL
        without users or certificates to name its subjects, or an incomplete TLS set.
    """
    security = security_from_args(args)
    acl = read_acl(args.acl) if getattr(args, "acl", None) is not None else None
    if acl is not None and (security is None or (security.users_file is None and not security.tls)):
        # Subjects are user names (or certificate names): without either nobody matches and all is denied.
        raise SecurityError("--acl needs --users (or --tls-*): its subjects are user names")
    return security, acl


def _bad(msg: str) -> int:
    print(f"hetdat router: {msg}", file=sys.stderr)
    return 2
