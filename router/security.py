"""Credentials, access control and certificates for an authenticated Zenoh network.

Everything here is Zenoh's own machinery, written out as files:

- a **credential** is one ``user:password`` line (:func:`read_credential`): a
  process sends it on the links it opens (``transport/auth/usrpwd``); the
  **users file**, the credentials of everyone allowed in, one per line, is the
  dictionary the router checks them against (``dictionary_file``). A link whose
  user is unknown, whose password is wrong or that sends none is refused during
  the handshake.
- the **access control** of the router (its ``access_control`` block) is written
  by :func:`access_control` from one :class:`Grant` per user: what it may send to
  the router (``ingress``: publications, subscriptions, tokens, liveliness queries)
  and what the router may forward to it (``egress``), by message type and key
  expression; anything not granted is denied. Subjects are matched by user name
  (the ``usernames`` field: a subject without one would match every user), and
  with TLS also by certificate common name.
- **certificates** (:func:`make_certificates`, with the ``cryptography`` package):
  a CA made for the occasion signs one certificate per process and is then
  forgotten, its private key never written, so nothing can sign more.

Every secret is written with mode 0600 (:func:`write_secret`). Zenoh's rules, as
read in its sources (1.10): a rule allows a message when one of its key
expressions *includes* the message's (``hetdat/r/agent/3/**`` allows a
publication on ``hetdat/r/agent/3/pos`` but not a subscription to
``hetdat/r/**``); deny rules win over allow rules; with ``default_permission``
deny both flows are filtered, so a user must be granted what it receives too; a
client's declared publisher sends only once the router has told it of a matching
subscriber, which is an egress ``declare_subscriber`` (with the subscriber's own,
possibly wider, key expression).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from agents.transport.session import Security

MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
FLOWS = ("ingress", "egress")
_USER = re.compile(r"^[A-Za-z0-9_.\-]+$")
CERT_DAYS = 30


class SecurityError(ValueError):
    """A credentials, users, ACL or certificate file that cannot be used; the message is one line."""


# --------------------------------------------------------------------------- secrets on disk
def write_secret(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` with mode 0600, never readable by others even for a moment.

    The file is created anew (an old one is removed first, so an old mode is not
    kept) with ``O_EXCL`` and mode 0600, and the mode is set again explicitly in
    case the umask was stricter.
    """
    path = Path(path)
    raw = data.encode() if isinstance(data, str) else data
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, raw)
    finally:
        os.close(fd)
    return path


def secret_dir(path: str | Path) -> Path:
    """Create ``path`` (and parents) with mode 0700 for secrets and return it."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    os.chmod(path, 0o700)
    return path


# --------------------------------------------------------------------------- credentials
@dataclass(frozen=True)
class Credential:
    """One user and its password.

    Attributes
    ----------
    user : str
        Letters, digits, ``_ . -``: what the ACL's subjects name.
    password : str
    """

    user: str
    password: str = field(repr=False)

    def line(self) -> str:
        """The ``user:password`` line of a credentials or users file."""
        return f"{self.user}:{self.password}\n"


def new_credential(user: str) -> Credential:
    """A credential for ``user`` with a fresh random password (192 bits, URL-safe, so never a ``:``)."""
    check_user(user)
    return Credential(user, secrets.token_urlsafe(24))


def check_user(user: str) -> str:
    """Return ``user`` if it is a usable user name; SecurityError otherwise."""
    if not _USER.match(user):
        raise SecurityError(f"user name {user!r}: use letters, digits, '_', '.' or '-'")
    return user


def parse_credentials(text: str, where: str) -> list[Credential]:
    """Parse ``user:password`` lines (blank lines skipped) as zenoh reads its dictionary file."""
    out: list[Credential] = []
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        user, password = user.strip(), password.strip()
        if not sep or not user or not password:
            raise SecurityError(f"{where}: line {n} is not user:password")
        check_user(user)
        out.append(Credential(user, password))
    return out


def read_credential(path: str | Path) -> Credential:
    """Read a credentials file: exactly one ``user:password`` line.

    Raises
    ------
    SecurityError
        If the file is missing, unreadable, holds no or several credentials, or
        can be read by others than its owner (mode beyond 0600).
    """
    path = Path(path)
    text = _read_private(path, "credentials")
    creds = parse_credentials(text, f"credentials {str(path)!r}")
    if len(creds) != 1:
        raise SecurityError(f"credentials {str(path)!r}: expected one user:password line, found {len(creds)}")
    return creds[0]


def read_users(path: str | Path) -> list[str]:
    """Check a users file (one ``user:password`` per line) and return its user names, in order."""
    path = Path(path)
    creds = parse_credentials(_read_private(path, "users"), f"users {str(path)!r}")
    if not creds:
        raise SecurityError(f"users {str(path)!r}: no user:password line")
    return [c.user for c in creds]


def _read_private(path: Path, what: str) -> str:
    try:
        mode = path.stat().st_mode
        text = path.read_text()
    except OSError as exc:
        raise SecurityError(f"{what} {str(path)!r}: {exc.strerror or exc}") from None
    if mode & 0o077:
        # As ssh does with a private key: a secret others can read is no longer one.
        raise SecurityError(f"{what} {str(path)!r}: readable by others (mode {mode & 0o777:o}); chmod 600 it")
    return text


# --------------------------------------------------------------------------- access control
@dataclass(frozen=True)
class Grant:
    """What one user may do through the router; everything else is denied.

    Attributes
    ----------
    user : str
    ingress : mapping of str to tuple of str
        Message type (:data:`MESSAGES`) -> key expressions it may send to the router.
    egress : mapping of str to tuple of str
        Message type -> key expressions the router may forward to it.
    """

    user: str
    ingress: Mapping[str, tuple[str, ...]]
    egress: Mapping[str, tuple[str, ...]]

    def __post_init__(self) -> None:
        """Reject unknown message types and empty key lists (zenoh rejects them later, less clearly)."""
        check_user(self.user)
        for flow in (self.ingress, self.egress):
            for message, keys in flow.items():
                if message not in MESSAGES:
                    raise SecurityError(f"grant for {self.user}: unknown message {message!r}")
                if not keys:
                    raise SecurityError(f"grant for {self.user}: no key expression for {message!r}")


def access_control(grants: Sequence[Grant], cert_common_names: bool = False) -> dict[str, Any]:
    """Build the router's ``access_control`` block: default deny, one subject per user.

    Parameters
    ----------
    grants : sequence of Grant
        One per user; user names must be unique.
    cert_common_names : bool
        Also require, for each user, a TLS certificate whose common name is the
        user name (a subject then matches only both together).

    Returns
    -------
    dict
        JSON-serialisable; write it with :func:`write_acl`.
    """
    users = [g.user for g in grants]
    if len(set(users)) != len(users):
        raise SecurityError(f"duplicate users in the grants: {sorted(u for u in users if users.count(u) > 1)}")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for g in grants:
        ids = []
        for flow, table in (("ingress", g.ingress), ("egress", g.egress)):
            for message, keys in table.items():
                rule_id = f"{g.user}/{flow}/{message}"
                rules.append(
                    {
                        "id": rule_id,
                        "messages": [message],
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": list(keys),
                    }
                )
                ids.append(rule_id)
        subject: dict[str, Any] = {"id": g.user, "usernames": [g.user]}
        if cert_common_names:
            subject["cert_common_names"] = [g.user]
        subjects.append(subject)
        policies.append({"id": g.user, "rules": ids, "subjects": [g.user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def write_acl(path: str | Path, acl: Mapping[str, Any]) -> Path:
    """Write an ``access_control`` block as JSON (which is JSON5), mode 0600 (it maps who may do what)."""
    return write_secret(path, json.dumps(acl, indent=2) + "\n")


def read_acl(path: str | Path) -> str:
    """Read an ``access_control`` file as text for ``zenoh.Config.insert_json5``; SecurityError if missing."""
    try:
        return Path(path).read_text()
    except OSError as exc:
        raise SecurityError(f"--acl {str(path)!r}: {exc.strerror or exc}") from None


def permitted(acl: Mapping[str, Any], user: str, flow: str, message: str, key_expr: str) -> bool:
    """Whether ``acl`` lets ``user`` send (ingress) or receive (egress) ``message`` on ``key_expr``.

    Zenoh's decision for a user-name subject, as its policy enforcer makes it:
    a deny rule whose key expression includes ``key_expr`` denies; else an allow
    rule that includes it allows; else ``default_permission``. For checking
    generated configurations without a router.
    """
    import zenoh

    subjects = {s["id"] for s in acl.get("subjects", []) if user in s.get("usernames", [user])}
    rule_ids = {r for p in acl.get("policies", []) if subjects & set(p["subjects"]) for r in p["rules"]}
    ke = zenoh.KeyExpr(key_expr)
    verdicts = set()
    for rule in acl.get("rules", []):
        if rule["id"] not in rule_ids or message not in rule["messages"] or flow not in rule.get("flows", FLOWS):
            continue
        if any(zenoh.KeyExpr(k).includes(ke) for k in rule["key_exprs"]):
            verdicts.add(rule["permission"])
    if "deny" in verdicts:
        return False
    if "allow" in verdicts:
        return True
    return acl.get("default_permission", "deny") == "allow"


# --------------------------------------------------------------------------- certificates
@dataclass(frozen=True)
class Certificate:
    """One process's certificate files (PEM).

    Attributes
    ----------
    ca : Path
        The CA certificate that signed it and every other certificate of the set.
    cert, key : Path
        The certificate (common name: the process's user name) and its private key.
    """

    ca: Path
    cert: Path
    key: Path


def make_certificates(folder: str | Path, names: Iterable[str], hosts: Sequence[str] = ()) -> dict[str, Certificate]:
    """Make a CA and one certificate per name, signed by it, in ``folder``; the CA's key is not kept.

    Each certificate's common name is its name (what the ACL's
    ``cert_common_names`` match), valid for client and server authentication,
    with the subject alternative names ``hosts`` (what a client connecting to
    ``tls/HOST:PORT`` checks: give the router's and a listening peer's host,
    e.g. ``127.0.0.1`` or ``router``). Keys are ECDSA P-256, files mode 0600.

    Raises
    ------
    SecurityError
        If the ``cryptography`` package is not installed.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise SecurityError("TLS certificates need the 'cryptography' package: pip install 'hetdat[tls]'") from None

    folder = secret_dir(folder)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=CERT_DAYS)

    def pem_key(k: Any) -> bytes:
        pkcs8 = serialization.PrivateFormat.PKCS8  # what rustls reads
        return k.private_bytes(serialization.Encoding.PEM, pkcs8, serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"hetdat CA {secrets.token_hex(4)}")])
    # KeyUsage wants every flag named; only signing (and, for the CA, signing certificates) is used.
    usage = {
        k: False
        for k in ("content_commitment", "key_encipherment", "data_encipherment", "key_agreement")
        + ("encipher_only", "decipher_only")
    }
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, **usage), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_path = write_secret(folder / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    alt: list[x509.GeneralName] = []
    for h in hosts:
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    out: dict[str, Certificate] = {}
    for name in names:
        check_user(name)
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False, **usage), critical=True
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .add_extension(x509.SubjectAlternativeName(alt or [x509.DNSName(name)]), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        out[name] = Certificate(
            ca_path,
            write_secret(folder / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM)),
            write_secret(folder / f"{name}.key", pem_key(key)),
        )
    return out


# --------------------------------------------------------------------------- command-line flags
def add_security_args(parser: argparse.ArgumentParser, *, credentials: bool = True, users: bool = False) -> None:
    """Add the flags every Zenoh process of the project takes for its credentials and certificates.

    Parameters
    ----------
    parser : argparse.ArgumentParser
    credentials : bool
        ``--credentials FILE``: what this process presents (agents, recorder).
    users : bool
        ``--users FILE``: whom this process admits (the router; a peer).
    """
    if credentials:
        parser.add_argument(
            "--credentials", default=None, metavar="FILE", help="user:password file (mode 0600) to authenticate with"
        )
    if users:
        parser.add_argument(
            "--users", default=None, metavar="FILE", help="user:password lines (mode 0600): who may connect"
        )
    for what, text in (("ca", "CA certificate"), ("cert", "own certificate"), ("key", "own private key")):
        parser.add_argument(f"--tls-{what}", default=None, metavar="FILE", help=f"mutual TLS: {text} (PEM)")


def security_from_args(args: argparse.Namespace) -> Security | None:
    """Read the files the flags of :func:`add_security_args` name into a :class:`~agents.transport.session.Security`.

    Returns None when no flag is given (a plain session).

    Raises
    ------
    SecurityError
        For a missing, malformed or world-readable file, or an incomplete TLS set.
    """
    from agents.transport.session import Security

    cred_file = getattr(args, "credentials", None)
    users = getattr(args, "users", None)
    tls = [getattr(args, f"tls_{k}", None) for k in ("ca", "cert", "key")]
    if any(tls) and not all(tls):
        raise SecurityError("--tls-ca, --tls-cert and --tls-key go together")
    for flag, path in zip(("--tls-ca", "--tls-cert", "--tls-key"), tls, strict=True):
        if path is not None and not Path(path).is_file():
            raise SecurityError(f"{flag} {path!r}: no such file")
    cred = read_credential(cred_file) if cred_file is not None else None
    if users is not None:
        read_users(users)
    if cred is None and users is None and not any(tls):
        return None
    return Security(
        user=cred.user if cred else None,
        password=cred.password if cred else None,
        users_file=str(users) if users is not None else None,
        tls_ca=tls[0],
        tls_cert=tls[1],
        tls_key=tls[2],
    )
