"""Free TCP ports for the processes a run starts, distinct within the run."""

from __future__ import annotations

import socket


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """Return ``n`` distinct TCP ports that were free a moment ago: bound all at once (port 0), then released.

    Asking for one free port after another (bind to 0, release, again) can return the
    same port twice: 2 of 3,000 draws of six ports held a duplicate on a two-core machine,
    and peer to peer the second agent given it then cannot listen ("Address already in
    use"). Holding every socket until all are chosen makes the ports distinct; another
    process may still take one before its agent binds it, which that agent reports.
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
