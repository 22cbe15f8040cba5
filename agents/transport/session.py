"""The Zenoh configuration of every process of a run, and how each one authenticates.

:func:`zenoh_config` builds the ``zenoh.Config`` of an agent, the recorder, the
launcher's in-process sessions and the router (explicit endpoints, no multicast
scouting, the client's retry and the peer's start), and :func:`apply_security`
writes a :class:`Security` (credentials, certificates) into one, so every
process states them in the same keys. The one module the router, the recorder
and the launcher import of the transport.

Router loss: a client session reconnects to its router by itself, retrying every
:data:`CLIENT_RETRY` period for as long as the session is open, and zenoh
re-declares its subscriptions and liveliness tokens on the new link. What was
published while it had no router is lost (the publication is dropped at once, it
does not block); :class:`agents.transport.zenoh_transport.LinkWatch` tells a
process whether it has its router and since when it has not.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Security:
    """How one process authenticates on a Zenoh network; the default authenticates nothing.

    Paths are strings (they go into the Zenoh configuration as they are). What is
    set is what is used: ``user`` and ``password`` are sent on every link this
    process opens (zenoh's ``transport/auth/usrpwd``: the accepting side checks them,
    the opening side checks nothing); ``users_file`` is the ``user:password``
    dictionary that links this process accepts are checked against (the router,
    and peers, which accept their peers' links); the TLS files make every ``tls/``
    link mutually authenticated: the certificate is shown on links this process
    opens and on those it accepts, and the other side's must be signed by ``tls_ca``.

    Attributes
    ----------
    user, password : str or None
    users_file : str or None
    tls_ca, tls_cert, tls_key : str or None
        The CA's certificate, and this process's certificate and private key (PEM).
    """

    user: str | None = None
    # Settings end up in logs and tracebacks: their repr never shows the password.
    password: str | None = field(default=None, repr=False)
    users_file: str | None = None
    tls_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None

    @property
    def tls(self) -> bool:
        """Whether TLS files are given."""
        return self.tls_ca is not None


def apply_security(conf: Any, security: Security | None) -> Any:
    """Write ``security`` into the ``zenoh.Config`` ``conf`` (in place) and return it.

    Used for the agents', recorder's and launcher's sessions (:func:`zenoh_config`)
    and the router's (``router.server.router_config``), so every process states its
    credentials in the same keys.
    """
    import json

    if security is None:
        return conf

    def put(key: str, value: object) -> None:
        conf.insert_json5(key, json.dumps(value))

    if security.user is not None:
        put("transport/auth/usrpwd/user", security.user)
        put("transport/auth/usrpwd/password", security.password or "")
    if security.users_file is not None:
        put("transport/auth/usrpwd/dictionary_file", security.users_file)
    if security.tls_ca is not None:
        put("transport/link/tls/root_ca_certificate", security.tls_ca)
        # One certificate for both ends: a peer both opens and accepts links. With
        # enable_mtls a listener asks for the other side's certificate and an opener
        # sends its own (without it, zenoh 1.10's opener sends none and is refused).
        for side in ("connect", "listen"):
            if security.tls_cert is not None:
                put(f"transport/link/tls/{side}_certificate", security.tls_cert)
            if security.tls_key is not None:
                put(f"transport/link/tls/{side}_private_key", security.tls_key)
        put("transport/link/tls/enable_mtls", True)
    return conf


# A client's reconnection to its router (zenoh's connect/retry): after the link drops, zenoh tries at once,
# then after 100, 200, 400, 500, 500, ... ms, until the session is closed; zenoh's default (1 s doubling to
# 4 s) brought clients back seconds after their router (docs/decisions.md). A try costs one refused TCP
# connection on loopback, nothing worth saving.
CLIENT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0}

# A peer gossips nothing and connects inside zenoh.open, retried this often: zenoh 1.10 wedges peers otherwise.
PEER_RETRY = {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 2.0}
PEER_CONNECT_TIMEOUT_MS = 60_000


def zenoh_config(
    mode: str = "client",
    connect: Iterable[str] = (),
    listen: Iterable[str] = (),
    base: Any = None,
    lowlatency: bool = True,
    security: Security | None = None,
) -> Any:
    """Build a ``zenoh.Config`` for an agent, recorder or router: explicit endpoints, no multicast scouting.

    Parameters
    ----------
    mode : {"client", "peer", "router"}
    connect, listen : iterable of str
        Endpoints such as ``tcp/127.0.0.1:7447`` or ``tls/127.0.0.1:7447``.
    base : zenoh.Config, optional
        Configuration to start from (e.g. read from a file); modified in place.
    lowlatency : bool
        Ask for zenoh's low-latency links (clients and peers only; see below).
    security : Security, optional
        Credentials and certificates (:func:`apply_security`); default none.

    Notes
    -----
    A client opens with one attempt to reach its router (``connect/timeout_ms``
    0, ``connect/exit_on_failure`` true: ``zenoh.open`` fails at once for a
    wrong endpoint or refused credentials, rather than retrying them), and once
    open it never gives its router up: when the link drops, zenoh retries it
    every :data:`CLIENT_RETRY` period until the session closes, and re-declares
    the session's subscriptions and liveliness tokens on the new link.

    A peer connects to every ``connect`` endpoint inside ``zenoh.open``, one
    after the other, retrying each every :data:`PEER_RETRY` period until it
    listens; ``zenoh.open`` returns with every link up, or fails once
    :data:`PEER_CONNECT_TIMEOUT_MS` has passed. Peers gossip nothing: the mesh
    is the one their endpoints name. Both keep zenoh 1.10's peers out of a
    start-up deadlock (docs/decisions.md).
    """
    import json

    import zenoh

    conf = base if base is not None else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/delay", "0")  # no multicast, nothing to scout: open at once, not after 500 ms
    connect, listen = list(connect), list(listen)
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif mode != "router":
        # A client or peer given no endpoint to listen on listens nowhere,
        # rather than on zenoh's default of every interface.
        conf.insert_json5("listen/endpoints", "[]")
    if mode == "client":
        # Stated rather than left to zenoh's defaults, which are mode-dependent and were these in 1.10.
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "true")
        conf.insert_json5("connect/retry", json.dumps(CLIENT_RETRY))
    elif mode == "peer":
        # Connect inside zenoh.open, every endpoint in turn, and gossip nothing (see PEER_RETRY).
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("connect/timeout_ms", json.dumps(PEER_CONNECT_TIMEOUT_MS))
        conf.insert_json5("connect/exit_on_failure", "true")
        conf.insert_json5("connect/retry", json.dumps(PEER_RETRY))
    if mode != "router" and lowlatency:
        # The low-latency transport (without QoS priorities, which it cannot have) sends
        # from the publishing thread instead of waking zenoh's transmission task: fewer
        # context switches per message, more lockstep steps per second (docs/decisions.md).
        # Our router asks for it too (router/server.py);
        # a node that does not (the recorder, a realtime agent: agents.node.process.agent_zenoh_config) negotiates
        # the ordinary transport with us.
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return apply_security(conf, security)
