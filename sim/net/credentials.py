"""Credentials and access control of one authenticated run: users, grants, the secrets folder.

:func:`write_secrets` writes, per run, one ``user:password`` credential per agent
(``agent-<i>``), one for the recorder, one for the collector of a multi-host run
(:mod:`sim.net.collect`) and one for the launcher's own sessions (progress line,
recorder wait), the router's users file and its access control
(:func:`run_grants`), and with ``tls`` a CA and a certificate per process.
Passwords travel as file paths on command lines, never as values.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from agents.wire import messages as wire
from agents.wire import results as rw
from sim.net.options import check_run_id
from sim.scenario.fields import ScenarioError
from sim.scenario.model import Scenario

if TYPE_CHECKING:
    from agents.transport.session import Security
    from router.security import Certificate, Grant

RECORDER_USER = "recorder"
LAUNCHER_USER = "launcher"
COLLECTOR_USER = "collector"
ROUTER_NAME = "router"  # a certificate, not a user: the router authenticates others, nobody logs in as it


def agent_user(agent_id: int) -> str:
    """User name of agent ``agent_id``: ``agent-<id>``."""
    return f"agent-{agent_id}"


def data_channel(algorithm: int) -> str:
    """The key chunk an agent's neighbour data goes on, as :class:`~agents.node.process.Node` picks it (``channel``)."""
    return "pos" if algorithm == 1 else "filter"


def run_grants(scn: Scenario, run_id: str) -> list[Grant]:
    """What each process of a run may do through the router (:class:`router.security.Grant`, least privilege).

    Agent ``i`` may publish only under ``hetdat/<run>/agent/<i>/**``, declare
    only the token ``hetdat/<run>/alive/<i>``, subscribe only to its neighbours'
    data keys (``pos`` or ``filter``, the one its algorithm uses) and to every
    agent's status, and ask which ``alive`` tokens exist and follow them; the router forwards
    it only those keys. The recorder may subscribe to ``hetdat/<run>/**``,
    watch the ``alive`` tokens and declare its own token; the launcher may
    subscribe to telemetry (the progress line) and look for the recorder's
    token. Neither may publish. The collector (:mod:`sim.net.collect`) may
    subscribe to every agent's results key and put only acknowledgements.

    Every agent is also told of every subscription within the run (an egress
    ``declare_subscriber`` on ``hetdat/<run>/**``): a declared publisher sends
    only to subscriptions the router has told it of, and the recorder's
    ``hetdat/<run>/**`` is one of them. It learns what is subscribed, never data.
    """
    from router.security import Grant
    from sim.record.live import recorder_token_key

    check_run_id(run_id)
    root = f"{wire.KEY_ROOT}/{run_id}"
    alive = wire.alive_key(run_id, "*")
    grants = [_agent_grant(scn, run_id, i) for i in scn.ids]
    token = recorder_token_key(run_id)
    grants.append(
        Grant(
            RECORDER_USER,
            ingress={
                "declare_subscriber": (f"{root}/**",),
                "declare_liveliness_subscriber": (alive,),
                "liveliness_token": (token,),
            },
            # The agents' keys only: not the results channel's chunks (megabytes the recorder has no use for).
            egress={"put": (f"{root}/agent/**",), "liveliness_token": (alive,)},
        )
    )
    grants.append(_collector_grant(run_id))
    telemetry = wire.key(run_id, "*", "telemetry")
    grants.append(
        Grant(
            LAUNCHER_USER,
            ingress={"declare_subscriber": (telemetry,), "liveliness_query": (token,)},
            egress={"put": (telemetry,), "liveliness_token": (token,)},
        )
    )
    return grants


def _agent_grant(scn: Scenario, run_id: str, i: int) -> Grant:
    """Agent ``i``'s grant: its own keys out; its neighbours' data, every status and the ``alive`` tokens in.

    And the results channel (:mod:`agents.wire.results`): a put on its own results key
    only, its own acknowledgements in, and a look for the recorder's and collector's tokens.
    """
    from router.security import Grant

    root = f"{wire.KEY_ROOT}/{run_id}"
    status = wire.key(run_id, "*", "status")
    alive = wire.alive_key(run_id, "*")
    data = tuple(wire.key(run_id, j, data_channel(scn.algorithm)) for j in scn.agent(i).neighbours)
    services = (rw.recorder_key(run_id), rw.collector_key(run_id))
    ack = rw.ack_key(run_id, i)
    return Grant(
        agent_user(i),
        ingress={
            "put": (wire.key(run_id, i, "**"), rw.results_key(run_id, i)),
            "declare_subscriber": (*data, status, ack),
            "liveliness_token": (wire.alive_key(run_id, i),),
            "liveliness_query": (alive, *services),
            "declare_liveliness_subscriber": (alive,),  # agent loss: a dead agent's token goes
        },
        egress={
            "put": (*data, status, ack),
            "declare_subscriber": (f"{root}/**",),
            "liveliness_token": (alive, *services),
        },
    )


def _collector_grant(run_id: str) -> Grant:
    """The collector's grant: every agent's results in, acknowledgements out, the ``alive`` tokens watched."""
    from router.security import Grant

    results, acks, alive = rw.results_key(run_id, "*"), rw.ack_key(run_id, "*"), wire.alive_key(run_id, "*")
    return Grant(
        COLLECTOR_USER,
        ingress={
            "declare_subscriber": (results,),
            "put": (acks,),
            "declare_liveliness_subscriber": (alive,),
            "liveliness_token": (rw.collector_key(run_id),),
        },
        egress={"put": (results,), "declare_subscriber": (acks,), "liveliness_token": (alive,)},
    )


@dataclass(frozen=True)
class RunSecrets:
    """The files of one authenticated run, all mode 0600 in a 0700 folder (:func:`write_secrets`).

    Attributes
    ----------
    folder : Path
    users : Path
        ``user:password`` of every process: the router's dictionary (and a peer's).
    acl : Path
        The router's ``access_control`` block (JSON5).
    credentials : dict of str to Path
        User name -> its ``user:password`` file (``<user>.cred``).
    certificates : dict of str to Certificate, or None
        Name (user names and ``router``) -> certificate files, with ``--tls``.
    """

    folder: Path
    users: Path
    acl: Path
    credentials: dict[str, Path]
    certificates: dict[str, Certificate] | None = None

    def _tls_args(self, name: str) -> list[str]:
        if self.certificates is None:
            return []
        c = self.certificates[name]
        return ["--tls-ca", str(c.ca), "--tls-cert", str(c.cert), "--tls-key", str(c.key)]

    def args(self, user: str, admits: bool = False) -> list[str]:
        """Command-line flags of the process ``user``: its credentials file, and the users file if it ``admits``."""
        extra = ["--users", str(self.users)] if admits else []
        return ["--credentials", str(self.credentials[user]), *extra, *self._tls_args(user)]

    def router_args(self) -> list[str]:
        """The router's flags: ``--users``, ``--acl`` and its certificate."""
        return ["--users", str(self.users), "--acl", str(self.acl), *self._tls_args(ROUTER_NAME)]

    def security(self, user: str) -> Security:
        """The :class:`~agents.transport.session.Security` of an in-process session of ``user`` (the launcher's)."""
        from agents.transport.session import Security
        from router.security import read_credential

        cred = read_credential(self.credentials[user])
        c = self.certificates[user] if self.certificates is not None else None
        return Security(
            user=cred.user,
            password=cred.password,
            tls_ca=str(c.ca) if c else None,
            tls_cert=str(c.cert) if c else None,
            tls_key=str(c.key) if c else None,
        )


def write_secrets(
    scn: Scenario, run_id: str, folder: str | Path, tls: bool = False, hosts: Sequence[str] = ("127.0.0.1",)
) -> RunSecrets:
    """Write a run's credentials (one per agent, the recorder and the launcher), users file and ACL to ``folder``.

    Passwords are fresh and random; an old folder's files are replaced. With
    ``tls`` a CA and a certificate per process (and the router) are made too,
    valid for ``hosts`` (what clients connect to: ``127.0.0.1``, or the router's
    and agents' host names across machines); the subjects of the ACL then
    require both the user name and the certificate of the same name.
    """
    from router.security import access_control, make_certificates, new_credential, secret_dir, write_acl, write_secret

    folder = secret_dir(folder)
    grants = run_grants(scn, run_id)
    creds = [new_credential(g.user) for g in grants]
    paths = {c.user: write_secret(folder / f"{c.user}.cred", c.line()) for c in creds}
    users = write_secret(folder / "users", "".join(c.line() for c in creds))
    acl = write_acl(folder / "acl.json5", access_control(grants, cert_common_names=tls))
    certs = make_certificates(folder / "tls", [*paths, ROUTER_NAME], hosts) if tls else None
    return RunSecrets(folder, users, acl, paths, certs)


def prepare_secrets(scn: Scenario, run_id: str, folder: Path, tls: bool) -> RunSecrets:
    """:func:`write_secrets` for ``hetdat run``: a missing ``cryptography`` (for ``tls``) is a ScenarioError."""
    from router.security import SecurityError

    try:
        return write_secrets(scn, run_id, folder, tls=tls)
    except SecurityError as exc:  # cryptography missing for --tls
        raise ScenarioError(str(exc)) from None
