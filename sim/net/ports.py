"""Free TCP ports for the processes a run starts, and the endpoints that name them.

An endpoint is zenoh's ``PROTO/HOST:PORT`` (``tcp/127.0.0.1:7447``); port 0 in
``--router-listen`` asks for a free one (:func:`resolve_endpoint`), and peer to
peer every agent listens on a free loopback port of its own (:func:`peer_endpoints`).
"""

from __future__ import annotations

import os
import re
import socket
from collections.abc import Sequence

from sim.scenario.fields import ScenarioError

ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/([^/:]+|\[[0-9a-fA-F:]+\]):(\d+)$")


def free_port(host: str = "127.0.0.1") -> int:
    """Return a TCP port that was free a moment ago (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """Return ``n`` distinct TCP ports that were free a moment ago: bound all at once (port 0), then released.

    Asking for one free port after another (bind to 0, release, again) can return the
    same port twice, and peer to peer the second agent given it then cannot listen
    ("Address already in use"). Holding every socket until all are chosen makes the
    ports distinct; another process may still take one before its agent binds it,
    which that agent reports.
    """
    socks: list[socket.socket] = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.bind((host, 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


def check_endpoint(ep: str, where: str) -> str:
    """Return ``ep`` if it looks like ``tcp/HOST:PORT``; ScenarioError otherwise."""
    if not ENDPOINT.match(ep):
        raise ScenarioError(f"{where} {ep!r}: expected an endpoint like tcp/127.0.0.1:7447")
    return ep


def resolve_endpoint(ep: str) -> str:
    """``ep`` with port 0 replaced by a free port (zenoh does not report the port it bound)."""
    m = ENDPOINT.match(ep)
    if not m:
        raise ScenarioError(f"--router-listen {ep!r}: expected an endpoint like tcp/127.0.0.1:7447 (port 0: any)")
    proto, host, port = m.groups()
    if int(port) == 0:
        port = str(free_port(host.strip("[]") if host != "localhost" else "127.0.0.1"))
    return f"{proto}/{host}:{port}"


def host_port(ep: str) -> tuple[str, int]:
    """The host (brackets of an IPv6 address removed) and port of a well-formed endpoint ``ep``."""
    m = ENDPOINT.match(ep)
    assert m is not None
    return m.group(2).strip("[]"), int(m.group(3))


def peer_endpoints(ids: Sequence[int], proto: str) -> tuple[dict[int, tuple[list[str], list[str]]], list[str]]:
    """Peer to peer on loopback: each agent's (connect, listen) endpoints, and every listen endpoint in order.

    Agent ``ids[n]`` listens on its own free port (all distinct) and connects to
    the agents before it, so each pair is linked once.
    """
    listen = {i: f"{proto}/127.0.0.1:{port}" for i, port in zip(ids, free_ports(len(ids)), strict=True)}
    order = list(ids)
    return {i: ([listen[j] for j in order[:n]], [listen[i]]) for n, i in enumerate(order)}, [listen[i] for i in order]


def port_holder(port: int) -> str | None:
    """Who listens on TCP ``port`` (any address): ``pid N (command line)``, from ``/proc``; None if unknown.

    Linux only, and only processes whose file descriptors this user may read (its
    own, or any as root): elsewhere, or for another user's process, None.
    """
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as fh:
                rows = fh.read().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            cols = row.split()
            # local address "HEX_IP:HEX_PORT", state 0A is LISTEN, the socket's inode in column 9
            if len(cols) > 9 and cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f"socket:[{cols[9]}]")
    if not inodes:
        return None
    for pid in sorted((p for p in os.listdir("/proc") if p.isdigit()), key=int):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if not any(os.readlink(f"/proc/{pid}/fd/{fd}") in inodes for fd in fds):
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                cmd = " ".join(fh.read().decode(errors="replace").replace("\0", " ").split())
        except OSError:  # gone meanwhile, or not ours to read
            continue
        return f"pid {pid} ({cmd[:80] or '?'})"
    return None
