"""Authenticated runs: credentials, the router's access control, mutual TLS, and what they refuse.

The unit tests read the generated files and judge the ACL with
:func:`router.security.permitted` (zenoh's own rule: a rule's key expression must
include the message's). The conformance test runs real nodes on the in-memory
bus and checks that everything they do is granted. The multi-process tests run
real routers and sessions: what is denied must not arrive, and what is granted
must (each denial is checked next to a control message that gets through).
"""

from __future__ import annotations

import json
import os
import stat
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents.node.process import Node
from agents.transport.interface import key_matches
from agents.transport.memory import MemoryBus, MemoryTransport
from agents.transport.session import Security, zenoh_config
from agents.wire import messages as wire
from router.security import (
    SecurityError,
    make_certificates,
    parse_credentials,
    permitted,
    read_credential,
    read_users,
    write_secret,
)
from sim.cli import main as cli_main
from sim.net.cmdline import node_settings
from sim.net.credentials import COLLECTOR_USER, LAUNCHER_USER, RECORDER_USER, agent_user, write_secrets
from sim.net.launch import launch
from sim.net.ports import free_port
from sim.net.processes import Child, RunHandle, spawn, stop_children
from sim.net.router import wait_router
from sim.scenario.model import load

ROOT = Path(__file__).resolve().parent.parent
FILTER = ROOT / "examples" / "paper-filter.toml"
PAPER = ROOT / "examples" / "paper.toml"
SHORT = ["run.T=0.5", "run.tail_from=0", "run.timeout_s=20"]
RUN = "sec"

pytestmark = pytest.mark.usefixtures("no_process_left_behind")


def quiet(_msg: str) -> None:
    pass


# --------------------------------------------------------------------------- files
def test_credentials_and_secrets_are_private_and_distinct(tmp_path: Path) -> None:
    scn = load(FILTER)
    sec = write_secrets(scn, RUN, tmp_path / "secrets")
    assert stat.S_IMODE(sec.folder.stat().st_mode) == 0o700
    files = [sec.users, sec.acl, *sec.credentials.values()]
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    users = {agent_user(i) for i in scn.ids} | {RECORDER_USER, LAUNCHER_USER, COLLECTOR_USER}
    assert set(sec.credentials) == users
    creds = {u: read_credential(p) for u, p in sec.credentials.items()}
    assert {c.user for c in creds.values()} == users
    passwords = {c.password for c in creds.values()}
    assert len(passwords) == len(users) and min(map(len, passwords)) >= 32
    assert sorted(read_users(sec.users)) == sorted(users)
    # The router's dictionary is exactly the credentials, as zenoh parses it.
    assert {(c.user, c.password) for c in parse_credentials(sec.users.read_text(), "u")} == {
        (c.user, c.password) for c in creds.values()
    }
    assert "password" not in repr(sec.security(LAUNCHER_USER)) and creds[LAUNCHER_USER].password not in repr(
        sec.security(LAUNCHER_USER)
    )
    # A second run's secrets are new ones.
    again = write_secrets(scn, RUN, tmp_path / "secrets")
    assert read_credential(again.credentials["agent-1"]).password != creds["agent-1"].password


def test_credentials_that_others_can_read_or_that_are_malformed_are_refused(tmp_path: Path) -> None:
    good = write_secret(tmp_path / "a.cred", "agent-1:pw\n")
    assert read_credential(good).user == "agent-1"
    good.chmod(0o644)
    with pytest.raises(SecurityError, match="readable by others"):
        read_credential(good)
    for text in ("nocolon\n", "a:pw\nb:pw\n", ":pw\n", "bad user:pw\n", ""):
        f = write_secret(tmp_path / "x.cred", text)
        with pytest.raises(SecurityError):
            read_credential(f)
    with pytest.raises(SecurityError, match="No such file"):
        read_credential(tmp_path / "missing")


def test_the_agent_command_names_a_bad_credentials_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "open.cred"
    f.write_text("agent-1:pw\n")
    f.chmod(0o644)
    rc = cli_main(["agent", str(FILTER), "--id", "1", "--credentials", str(f)])
    assert rc == 2
    assert "readable by others" in capsys.readouterr().err


# --------------------------------------------------------------------------- the ACL, as zenoh judges it
def ok(acl: dict[str, Any], user: str, flow: str, message: str, key: str) -> bool:
    return permitted(acl, user, flow, message, key)


def test_ring_acl_gives_each_agent_its_own_keys_and_its_neighbours_data(tmp_path: Path) -> None:
    scn = load(FILTER)  # Algorithm 2 on the ring 1-2-3-4-5-6-1: filter messages
    acl = json.loads(write_secrets(scn, RUN, tmp_path).acl.read_text())
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(s["usernames"] == [s["id"]] for s in acl["subjects"])  # matched by user name, never a wildcard
    k = lambda j, ch: wire.key(RUN, j, ch)  # noqa: E731
    a3 = agent_user(3)
    for ch in ("filter", "status", "telemetry"):
        assert ok(acl, a3, "ingress", "put", k(3, ch))
        assert not ok(acl, a3, "ingress", "put", k(4, ch))
    assert not ok(acl, a3, "ingress", "put", f"hetdat/{RUN}/alive/3")
    assert not ok(acl, a3, "ingress", "put", k(3, "filter").replace(RUN, "other-run"))
    for j, allowed in ((2, True), (4, True), (1, False), (5, False), (6, False)):
        assert ok(acl, a3, "ingress", "declare_subscriber", k(j, "filter")) is allowed, j
        assert ok(acl, a3, "egress", "put", k(j, "filter")) is allowed, j
    assert not ok(acl, a3, "ingress", "declare_subscriber", k(2, "pos"))  # the channel its algorithm does not use
    assert not ok(acl, a3, "ingress", "declare_subscriber", k(2, "telemetry"))
    assert not ok(acl, a3, "ingress", "declare_subscriber", f"hetdat/{RUN}/**")
    assert not ok(acl, a3, "ingress", "declare_subscriber", k("*", "filter"))
    assert ok(acl, a3, "ingress", "declare_subscriber", k("*", "status"))
    assert ok(acl, a3, "egress", "put", k(6, "status"))
    assert ok(acl, a3, "ingress", "liveliness_token", f"hetdat/{RUN}/alive/3")
    assert not ok(acl, a3, "ingress", "liveliness_token", f"hetdat/{RUN}/alive/4")
    assert ok(acl, a3, "ingress", "liveliness_query", f"hetdat/{RUN}/alive/*")
    assert not ok(acl, a3, "ingress", "declare_queryable", f"hetdat/{RUN}/**")
    # The recorder and the launcher only listen.
    for user in (RECORDER_USER, LAUNCHER_USER):
        for key in (k(1, "filter"), k(1, "status"), k(1, "telemetry")):
            assert not ok(acl, user, "ingress", "put", key)
        assert not ok(acl, user, "ingress", "liveliness_token", f"hetdat/{RUN}/alive/1")
    assert ok(acl, RECORDER_USER, "ingress", "declare_subscriber", f"hetdat/{RUN}/**")
    assert ok(acl, RECORDER_USER, "ingress", "liveliness_token", f"hetdat/{RUN}/recorder/alive")
    assert ok(acl, LAUNCHER_USER, "ingress", "declare_subscriber", k("*", "telemetry"))
    assert not ok(acl, LAUNCHER_USER, "ingress", "declare_subscriber", k("*", "filter"))
    assert not ok(acl, "stranger", "ingress", "declare_subscriber", k("*", "status"))


def test_star_acl_lets_the_hub_hear_every_leaf_and_each_leaf_only_the_hub(tmp_path: Path) -> None:
    scn = load(PAPER, ["graph.kind=star"])  # Algorithm 1: position messages; agent 1 is the hub
    acl = json.loads(write_secrets(scn, RUN, tmp_path).acl.read_text())
    pos = lambda j: wire.key(RUN, j, "pos")  # noqa: E731
    for j in range(2, 7):
        assert ok(acl, agent_user(1), "ingress", "declare_subscriber", pos(j))
        assert ok(acl, agent_user(j), "ingress", "declare_subscriber", pos(1))
        for other in set(range(2, 7)) - {j}:
            assert not ok(acl, agent_user(j), "ingress", "declare_subscriber", pos(other))
            assert not ok(acl, agent_user(j), "egress", "put", pos(other))
        assert not ok(acl, agent_user(j), "ingress", "declare_subscriber", wire.key(RUN, 1, "filter"))
    assert not ok(acl, agent_user(1), "ingress", "declare_subscriber", pos(1))  # not its own: it has no reason


class RecordingTransport(MemoryTransport):
    """A memory transport that notes every request its agent makes, as the router's ingress would see it."""

    def __init__(self, bus: MemoryBus) -> None:
        super().__init__(bus)
        self.requests: list[tuple[str, str]] = []

    def publish(self, key: str, payload: bytes, resend: bool = False) -> None:
        self.requests.append(("put", key))
        super().publish(key, payload, resend)

    def subscribe(self, key_expr: str) -> Any:
        self.requests.append(("declare_subscriber", key_expr))
        return super().subscribe(key_expr)

    def declare_token(self, key: str) -> None:
        self.requests.append(("liveliness_token", key))
        super().declare_token(key)

    def alive(self, key_expr: str) -> set[str]:
        self.requests.append(("liveliness_query", key_expr))
        return super().alive(key_expr)

    def watch_tokens(self, key_expr: str) -> Any:
        self.requests.append(("declare_liveliness_subscriber", key_expr))
        return super().watch_tokens(key_expr)


@pytest.mark.parametrize(("name", "sets"), [("paper-filter.toml", []), ("paper.toml", ["algorithm.mode=robust"])])
def test_the_acl_grants_everything_real_nodes_do(tmp_path: Path, name: str, sets: list[str]) -> None:
    scn = load(ROOT / "examples" / name, [*SHORT, "run.timeout_s=5", *sets])
    acl = json.loads(write_secrets(scn, RUN, tmp_path / "s").acl.read_text())
    bus = MemoryBus()
    settings = node_settings(scn, RUN, out_dir=str(tmp_path))
    transports = {i: RecordingTransport(bus) for i in scn.ids}
    status: dict[int, str] = {}

    def one(i: int) -> None:
        try:
            status[i] = Node(scn.agent(i), settings, transports[i]).run().status
        finally:
            transports[i].close()

    threads = [threading.Thread(target=one, args=(i,)) for i in scn.ids]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    assert status == {i: "done" for i in scn.ids}
    for i, tr in transports.items():
        user = agent_user(i)
        assert {m for m, _ in tr.requests} == {
            "put",
            "declare_subscriber",
            "liveliness_token",
            "liveliness_query",
            "declare_liveliness_subscriber",
        }
        for message, key in set(tr.requests):
            assert ok(acl, user, "ingress", message, key), (user, message, key)
        # What the router forwards to it: every publication matching one of its subscriptions.
        subs = [key for m, key in tr.requests if m == "declare_subscriber"]
        for key in {k for k, _ in bus.log}:
            if any(key_matches(s, key) for s in subs):
                assert ok(acl, user, "egress", "put", key), (user, key)
        for j in scn.ids:
            assert ok(acl, user, "egress", "liveliness_token", wire.alive_key(RUN, j))


# --------------------------------------------------------------------------- real routers and sessions
def open_session(zenoh: Any, ep: str, security: Security | None) -> Any:
    return zenoh.open(zenoh_config("client", [ep], security=security))


def refused(zenoh: Any, ep: str, security: Security | None) -> bool:
    try:
        with open_session(zenoh, ep, security):
            return False
    except zenoh.ZError:
        return True


def drain(sub: Any, wait: float) -> list[bytes]:
    got, deadline = [], time.monotonic() + wait
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.01)
        else:
            got.append(s.payload.to_bytes())
    return got


def until_received(sub: Any, put: Any, marker: bytes, timeout: float = 10.0) -> list[bytes]:
    """Publish ``marker`` until it arrives (declarations take a moment to reach the router); return all received."""
    got: list[bytes] = []
    deadline = time.monotonic() + timeout
    while marker not in got:
        assert time.monotonic() < deadline, f"{marker!r} never arrived"
        put(marker)
        got += drain(sub, 0.1)
    return got


def start_router_by_hand(tmp_path: Path, listen: list[str], sec_dir: Path, tls: bool) -> Child:
    """``hetdat router --listen ... --users ... --acl ...`` from files ``hetdat secrets`` wrote, as by hand."""
    cmd = [sys.executable, "-m", "sim.cli", "router"]
    for ep in listen:
        cmd += ["--listen", ep]
    cmd += ["--users", str(sec_dir / "users"), "--acl", str(sec_dir / "acl.json5")]
    if tls:
        t = sec_dir / "tls"
        cmd += ["--tls-ca", str(t / "ca.pem"), "--tls-cert", str(t / "router.pem"), "--tls-key", str(t / "router.key")]
    router = spawn("router", cmd, tmp_path)
    try:
        wait_router(listen[0], router, 20.0)
    except BaseException:
        stop_children([router], 1.0)
        raise
    return router


def creds(sec_dir: Path, user: str, tls: bool = False, cert_of: str | None = None) -> Security:
    c = read_credential(sec_dir / f"{user}.cred")
    if not tls:
        return Security(user=c.user, password=c.password)
    t, who = sec_dir / "tls", cert_of or user
    return Security(
        user=c.user,
        password=c.password,
        tls_ca=str(t / "ca.pem"),
        tls_cert=str(t / f"{who}.pem"),
        tls_key=str(t / f"{who}.key"),
    )


@pytest.mark.multiprocess
def test_the_router_refuses_strangers_and_enforces_each_agents_keys(tmp_path: Path) -> None:
    import zenoh

    sec_dir = tmp_path / "secrets"
    assert cli_main(["secrets", str(FILTER), "--run", RUN, "--out", str(sec_dir)]) == 0
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start_router_by_hand(tmp_path, [ep], sec_dir, tls=False)
    try:
        good = creds(sec_dir, agent_user(3))
        assert refused(zenoh, ep, None)
        assert refused(zenoh, ep, Security(user=good.user, password=good.password + "x"))
        assert refused(zenoh, ep, Security(user="agent-9", password=good.password))
        k = lambda j, ch: wire.key(RUN, j, ch)  # noqa: E731
        with (
            open_session(zenoh, ep, good) as a3,
            open_session(zenoh, ep, good) as impostor,  # agent 3's stolen credentials, in another process
            open_session(zenoh, ep, creds(sec_dir, agent_user(4))) as a4,
            open_session(zenoh, ep, creds(sec_dir, agent_user(5))) as a5,
            open_session(zenoh, ep, creds(sec_dir, agent_user(6))) as a6,
            open_session(zenoh, ep, creds(sec_dir, agent_user(1))) as a1,
            open_session(zenoh, ep, creds(sec_dir, RECORDER_USER)) as rec,
        ):
            fifo = lambda: zenoh.handlers.FifoChannel(256)  # noqa: E731
            # Agent 4's neighbours (3 and 5) listen to its filter key; an impostor has agent 3's credentials.
            at5 = a5.declare_subscriber(k(4, "filter"), fifo())
            at3 = a3.declare_subscriber(k(4, "filter"), fifo())
            until_received(at5, lambda m: a4.put(k(4, "filter"), m), b"genuine-1")
            until_received(at3, lambda m: a4.put(k(4, "filter"), m), b"genuine-1")
            impostor.put(k(4, "filter"), b"impostor")
            impostor.declare_publisher(k(4, "filter")).put(b"impostor")
            impostor.put(k(4, "status"), b"impostor")
            rec.put(k(4, "filter"), b"recorder")  # the recorder may not publish at all
            time.sleep(0.3)
            a4.put(k(4, "filter"), b"genuine-2")
            for sub in (at5, at3):
                got = drain(sub, 0.5)
                assert b"genuine-2" in got and b"impostor" not in got and b"recorder" not in got
            # Agent 3 may not listen to a non-neighbour's data; agent 5, its neighbour, hears it.
            spy = impostor.declare_subscriber(k(6, "filter"), fifo())
            at5_6 = a5.declare_subscriber(k(6, "filter"), fifo())
            until_received(at5_6, lambda m: a6.put(k(6, "filter"), m), b"six")
            assert drain(spy, 0.3) == []
            # Nor may it declare another agent's token; its own shows.
            t4 = impostor.liveliness().declare_token(wire.alive_key(RUN, 4))
            t3 = a3.liveliness().declare_token(wire.alive_key(RUN, 3))
            deadline = time.monotonic() + 50
            while True:
                alive = {str(r.ok.key_expr) for r in a1.liveliness().get(wire.alive_key(RUN, "*")) if r.ok}
                if wire.alive_key(RUN, 3) in alive or time.monotonic() > deadline:
                    break
            assert alive == {wire.alive_key(RUN, 3)}
            t3.undeclare()
            t4.undeclare()
            # Statuses still flow to everyone, neighbour or not, but only each agent's own.
            status = a1.declare_subscriber(k("*", "status"), fifo())
            until_received(status, lambda m: a4.put(k(4, "status"), m), b"done")
            impostor.put(k(4, "status"), b"impostor")
            a4.put(k(4, "status"), b"done-2")
            got = drain(status, 0.5)
            assert b"done-2" in got and b"impostor" not in got
    finally:
        stop_children([router], 1.0)


@pytest.mark.multiprocess
def test_mutual_tls_refuses_a_client_without_the_runs_certificate(tmp_path: Path) -> None:
    import zenoh

    sec_dir = tmp_path / "secrets"
    assert cli_main(["secrets", str(FILTER), "--run", RUN, "--out", str(sec_dir), "--tls"]) == 0
    assert stat.S_IMODE((sec_dir / "tls" / "agent-1.key").stat().st_mode) == 0o600
    assert not list((sec_dir / "tls").glob("ca.key"))  # the CA's key is never written: nothing more can be signed
    ep = f"tls/127.0.0.1:{free_port()}"
    router = start_router_by_hand(tmp_path, [ep], sec_dir, tls=True)
    try:
        a1 = creds(sec_dir, agent_user(1), tls=True)
        no_cert = Security(user=a1.user, password=a1.password, tls_ca=a1.tls_ca)
        assert refused(zenoh, ep, no_cert)
        other = make_certificates(tmp_path / "other-ca", [agent_user(1)], ["127.0.0.1"])[agent_user(1)]
        foreign = Security(
            user=a1.user, password=a1.password, tls_ca=a1.tls_ca, tls_cert=str(other.cert), tls_key=str(other.key)
        )
        assert refused(zenoh, ep, foreign)
        k = wire.key(RUN, 2, "status")
        with (
            open_session(zenoh, ep, a1) as s1,
            open_session(zenoh, ep, creds(sec_dir, agent_user(2), tls=True)) as s2,
            # agent 3's password with agent 2's certificate: admitted, but no subject is both, so nothing is allowed
            open_session(zenoh, ep, creds(sec_dir, agent_user(3), tls=True, cert_of=agent_user(2))) as mixed,
        ):
            sub = s1.declare_subscriber(wire.key(RUN, "*", "status"), zenoh.handlers.FifoChannel(64))
            spy = mixed.declare_subscriber(wire.key(RUN, "*", "status"), zenoh.handlers.FifoChannel(64))
            until_received(sub, lambda m: s2.put(k, m), b"done")
            assert drain(spy, 0.3) == []
    finally:
        stop_children([router], 1.0)


def max_abs_dx(a: Path, b: Path) -> float:
    with np.load(a / "trajectory.npz") as za, np.load(b / "trajectory.npz") as zb:
        assert za["x"].shape == zb["x"].shape
        return float(np.max(np.abs(za["x"] - zb["x"])))


@pytest.mark.multiprocess
def test_a_secure_run_equals_the_plain_run_and_is_recorded(tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    def peek(h: RunHandle) -> None:
        seen["modes"] = {p.name: stat.S_IMODE(p.stat().st_mode) for p in (h.out / "secrets").iterdir()}

    secure = launch(FILTER, SHORT, out=tmp_path / "secure", figure=False, log=quiet, secure=True, on_start=peek)
    plain = launch(FILTER, SHORT, out=tmp_path / "plain", figure=False, log=quiet, secure=False, record=False)
    assert secure["complete"] and plain["complete"]
    assert secure["network"]["security"] == "usrpwd+acl" and plain["network"]["security"] == "none"
    assert max_abs_dx(tmp_path / "secure", tmp_path / "plain") == 0.0
    assert secure["network"]["messages_dropped"] == 0 and secure["network"]["resent"] == 0
    assert seen["modes"] and set(seen["modes"].values()) == {0o600}
    stats = json.loads((tmp_path / "secure" / "recorder-stats.json").read_text())
    n = len(load(FILTER).ids)
    assert stats["stopped_by"] == "all-done" and stats["rejected_total"] == 0
    assert stats["by_type"]["status"] >= n and stats["by_type"]["filter"] == n * 500
    assert set(stats["final"].values()) == {"done"}
    assert not (tmp_path / "plain" / "secrets").exists()
    # Who may read them: the secure run's folder is private, what is in it follows the umask, and
    # secrets, run.json and the agents' own files are 0600; the plain run's folder follows the umask.
    from agents.wire.atomic import shared_mode

    def mode(p: Path) -> int:
        return stat.S_IMODE(p.stat().st_mode)

    for name, private in (("secure", True), ("plain", False)):
        out = tmp_path / name
        umask = os.umask(0)
        os.umask(umask)
        assert mode(out) == (0o700 if private else 0o777 & ~umask), name
        shared = ["summary.json", "trajectory.npz", *(f"logs/{p.name}" for p in (out / "logs").iterdir())]
        shared += ["recording.rrd", "recorder-stats.json"] * private
        assert {f: mode(out / f) for f in shared} == dict.fromkeys(shared, shared_mode()), name
        own = ["run.json", *(f"agents/{p.name}" for p in (out / "agents").iterdir())]
        assert {f: mode(out / f) for f in own} == dict.fromkeys(own, 0o600), name


@pytest.mark.multiprocess
def test_a_tls_run_completes(tmp_path: Path) -> None:
    summ = launch(FILTER, SHORT, out=tmp_path / "tls", figure=False, log=quiet, tls=True, record=False)
    assert summ["complete"] and summ["network"]["security"] == "usrpwd+mtls+acl"
    log = (tmp_path / "tls" / "logs" / "router.log").read_text()
    assert "listening on tls/127.0.0.1:" in log


@pytest.mark.multiprocess
@pytest.mark.parametrize("tls", [False, True])
def test_peer_to_peer_secure_authenticates_every_link(tmp_path: Path, tls: bool) -> None:
    import zenoh

    probes: dict[str, bool] = {}

    def probe(h: RunHandle) -> None:
        # Agent 1's own endpoint (the launcher has waited for it to listen): the run's users only.
        args = next(c for c in h.children if c.name == "agent-1").proc.args
        ep = args[args.index("--listen") + 1]
        launcher = creds(h.out / "secrets", LAUNCHER_USER, tls=tls)
        probes["stranger"] = refused(zenoh, ep, Security(tls_ca=launcher.tls_ca) if tls else None)
        probes["launcher"] = refused(zenoh, ep, launcher)

    out = tmp_path / "peer"
    summ = launch(FILTER, SHORT, out=out, topology="peer", figure=False, log=quiet, on_start=probe, tls=tls)
    # No router, so no access control: what --secure means peer to peer is authentication on every link.
    assert summ["complete"] and summ["network"]["security"] == ("usrpwd+mtls" if tls else "usrpwd")
    assert probes == {"stranger": True, "launcher": False}
