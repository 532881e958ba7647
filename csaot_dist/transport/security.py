"""Who may join a run's bus and what each member may do there: zenoh user/password authentication with
per-run passwords, zenoh access control (default deny) from a table of rules, and TLS with a per-run CA
where the bus leaves loopback.

The transport knows no message types: the rules (which member kind publishes, subscribes to, queries,
serves or announces which keys) come from the caller (``runtime/messages.py`` holds the system's).
The hub's password dictionary and certificates, which zenoh reads from files, go to a private
directory (mode 0700, files 0600) that the bus removes on close; members get their credentials as
values (through Ray, in memory), and write only the CA's public certificate there.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
import shutil
import socket
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from csaot_dist.config.runtime import endpoint_host
from csaot_dist.transport.errors import TransportError

# The zenoh ACL's message kinds our rules use, by what a member does.
_INGRESS = {
    "publishes": ["put"],
    "subscribes": ["declare_subscriber"],
    "queries": ["query"],
    "serves": ["declare_queryable", "reply"],
    "announces": ["liveliness_token"],
}
# A publisher hears of its subscribers, a querier of the queryables (zenoh sends a put or a query only where
# one is declared), so those declarations must flow back to it.
_EGRESS = {
    "publishes": ["declare_subscriber"],
    "subscribes": ["put"],
    "queries": ["declare_queryable", "reply"],
    "serves": ["query"],
}


@dataclass(frozen=True)
class AccessRule:
    """What members of one kind (a zenoh user name) may do, each a list of keys relative to the run's
    prefix (zenoh wildcards allowed): publish there, subscribe (and so receive), query, serve queries,
    announce liveliness tokens. Everything else is denied."""

    user: str
    publishes: Sequence[str] = ()
    subscribes: Sequence[str] = ()
    queries: Sequence[str] = ()
    serves: Sequence[str] = ()
    announces: Sequence[str] = ()


@dataclass(frozen=True)
class Credentials:
    """What one member needs to join: its user and password, and the CA certificate (PEM) that signed the
    hub's TLS certificate (None on loopback, where the link is not TLS)."""

    user: str
    password: str
    ca_pem: bytes | None = None

    def __repr__(self) -> str:  # never print the password
        return f"Credentials(user={self.user!r}, password=<hidden>, tls={self.ca_pem is not None})"


@dataclass
class RunSecrets:
    """A run's secrets, made by the driver: one password per member kind and, for TLS, the CA and the
    hub's certificate and key (PEM)."""

    passwords: dict[str, str]
    ca_pem: bytes | None = None
    hub_cert_pem: bytes | None = None
    hub_key_pem: bytes | None = field(default=None, repr=False)

    def __repr__(self) -> str:
        return f"RunSecrets(users={sorted(self.passwords)}, tls={self.ca_pem is not None})"

    def credentials(self, user: str) -> Credentials:
        if user not in self.passwords:
            raise KeyError(f"no member kind {user!r}; kinds: {', '.join(sorted(self.passwords))}")
        return Credentials(user, self.passwords[user], self.ca_pem)


def make_secrets(users: Iterable[str], tls_hosts: Sequence[str] | None = None, tls_files: Any = None) -> RunSecrets:
    """Fresh passwords for ``users``; with ``tls_hosts`` (the names and addresses members connect to) a
    per-run CA and a hub certificate for them, unless ``tls_files`` (``transport.tls``) gives the hub's
    own CA, certificate and key."""
    passwords = {u: secrets.token_urlsafe(24) for u in users}
    if tls_files is not None:
        try:
            ca, cert, key = (Path(p).read_bytes() for p in (tls_files.ca, tls_files.certificate, tls_files.key))
        except OSError as e:
            raise TransportError(f"transport.tls: {e}") from e
        return RunSecrets(passwords, ca, cert, key)
    if tls_hosts is None:
        return RunSecrets(passwords)
    ca, cert, key = make_certificates(tls_hosts)
    return RunSecrets(passwords, ca, cert, key)


def make_certificates(hosts: Sequence[str], client_auth: bool = False) -> tuple[bytes, bytes, bytes]:
    """(CA, certificate, key) PEMs: a CA valid for a week and a certificate it signs for ``hosts`` (IP
    addresses or DNS names), for servers and, with ``client_auth``, for clients too (mutual TLS)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=7)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(name("csaot_dist run CA"))
        .issuer_name(name("csaot_dist run CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    names: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name("csaot_dist hub"))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, *([ExtendedKeyUsageOID.CLIENT_AUTH] if client_auth else [])]
            ),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    return (
        ca.public_bytes(pem),
        cert.public_bytes(pem),
        key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
    )


def hub_hosts(endpoints: Iterable[str]) -> list[str]:
    """The names and addresses a hub certificate must cover: each endpoint's host (a wildcard address
    stands for this machine's name and loopback), then loopback and this machine's name."""
    hosts = []
    for e in endpoints:
        host = endpoint_host(e)
        if host and host not in ("0.0.0.0", "::"):
            hosts.append(host)
    return [*hosts, "127.0.0.1", "localhost", socket.gethostname()]


def acl(prefix: str, rules: Sequence[AccessRule]) -> dict[str, Any]:
    """zenoh's ``access_control`` section for ``rules`` under ``prefix`` (default deny)."""
    zrules, subjects, policies = [], [], []
    for r in rules:
        ids = []
        for what, keys in (
            ("publishes", r.publishes),
            ("subscribes", r.subscribes),
            ("queries", r.queries),
            ("serves", r.serves),
            ("announces", r.announces),
        ):
            if not keys:
                continue
            full = [f"{prefix}/{k}" for k in keys]
            for flow, table in (("ingress", _INGRESS), ("egress", _EGRESS)):
                if what in table:
                    ids.append(f"{r.user}-{what}-{flow}")
                    zrules.append(
                        {
                            "id": ids[-1],
                            "permission": "allow",
                            "flows": [flow],
                            "messages": table[what],
                            "key_exprs": full,
                        }
                    )
        subjects.append({"id": f"{r.user}s", "usernames": [r.user]})
        policies.append({"id": f"{r.user}-policy", "rules": ids, "subjects": [f"{r.user}s"]})
    return {"enabled": True, "default_permission": "deny", "rules": zrules, "subjects": subjects, "policies": policies}


PRIVATE_PREFIX = "csaot-bus-"
_OWNER = "owner"  # "pid start-time pid-namespace" of the process that made the directory


def _start_time(pid: int) -> str | None:
    """``pid``'s start time (``/proc/PID/stat`` field 22: what tells a live owner from a dead one whose pid was
    reused), or None where there is no such process or no /proc."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _pid_namespace() -> str | None:
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


def sweep_stale(root: str | Path | None = None) -> list[Path]:
    """Remove the private directories under ``root`` (the temp dir) that this user's processes made and that
    outlived them (a SIGKILLed driver or worker cannot remove its own), returning them. A directory is left
    where its owner lives, where it was made in another pid namespace (its pid means nothing here), where
    it names no owner, or where it is not this user's."""
    removed, here = [], _pid_namespace()
    for d in Path(root or tempfile.gettempdir()).glob(f"{PRIVATE_PREFIX}*"):
        try:
            if d.stat().st_uid != os.getuid():
                continue
            pid, start, ns = (d / _OWNER).read_text().split()
        except (OSError, ValueError):
            continue  # no (readable) owner record yet or at all
        if ns == here and _start_time(int(pid)) != start:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


class PrivateDir:
    """A directory only this user can read (0700, files 0600), removed by ``remove``; one left by a process
    that died without removing it is removed when the next one is made (``sweep_stale``)."""

    def __init__(self, root: str | Path | None = None) -> None:
        sweep_stale(root)
        self.path = Path(tempfile.mkdtemp(prefix=PRIVATE_PREFIX, dir=root))  # mkdtemp makes it 0700
        start, ns = _start_time(os.getpid()), _pid_namespace()
        if start is not None and ns is not None:
            self.write(_OWNER, f"{os.getpid()} {start} {ns}".encode())

    def write(self, name: str, data: bytes) -> str:
        p = self.path / name
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return str(p)

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def hub_settings(secrets_: RunSecrets, rules: Sequence[AccessRule], prefix: str, private: PrivateDir) -> dict:
    """The zenoh config entries of a hub that admits only ``secrets_``' members, each to its rules."""
    lines = "".join(f"{user}:{pw}\n" for user, pw in secrets_.passwords.items())
    settings: dict[str, Any] = {
        "transport/auth/usrpwd/dictionary_file": private.write("users", lines.encode()),
        "access_control": acl(prefix, rules),
    }
    if secrets_.hub_cert_pem is not None:
        assert secrets_.hub_key_pem is not None  # made together (make_secrets)
        settings["transport/link/tls/listen_certificate"] = private.write("hub.pem", secrets_.hub_cert_pem)
        settings["transport/link/tls/listen_private_key"] = private.write("hub.key", secrets_.hub_key_pem)
    return settings


def member_settings(creds: Credentials, private: PrivateDir) -> dict:
    """The zenoh config entries of a member joining with ``creds``."""
    settings: dict[str, Any] = {
        "transport/auth/usrpwd/user": creds.user,
        "transport/auth/usrpwd/password": creds.password,
    }
    if creds.ca_pem is not None:
        settings["transport/link/tls/root_ca_certificate"] = private.write("ca.pem", creds.ca_pem)
    return settings


def session_security(
    role: str, prefix: str, secrets_: RunSecrets | None, rules: Sequence[AccessRule], credentials: Credentials | None
) -> tuple[dict[str, Any], PrivateDir | None]:
    """A bus session's security entries and the private directory they use (None: an open session): a hub
    given ``secrets_`` admits their members to ``rules``; a member joins with its ``credentials``."""
    if secrets_ is None and credentials is None:
        return {}, None
    if (role == "hub") != (secrets_ is not None) or (role == "member") != (credentials is not None):
        raise ValueError("a hub takes secrets (and rules), a member its credentials")
    private = PrivateDir()
    try:
        if secrets_ is not None:
            return hub_settings(secrets_, rules, prefix, private), private
        assert credentials is not None
        return member_settings(credentials, private), private
    except BaseException:
        private.remove()
        raise
