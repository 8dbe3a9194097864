"""``sonarmap secure-config``: zenoh configs under which only known robots and services get in.

The router authenticates every client by user and password (``transport.auth.usrpwd``) and/or by a
client certificate from a private CA (TLS with ``enable_mtls``), then applies an access-control list
with ``default_permission: deny``: a robot may publish only under its own keys and read only its own
acks and rejects; each service identity may do what its role needs and nothing else. The zenoh
facts this relies on, and its pitfalls, are in docs/zenoh.md (Security).

Under ``--out``, one directory per identity to copy to the host that runs it: ``router/`` (config,
``users.txt``), ``robots/<id>/`` and ``services/<name>/`` (``zenoh.json5``; with ``--tls`` also
``cert.pem``, ``key.pem``, ``ca.pem``), and ``ca/`` (--tls), which stays with the administrator
(deploy/secure/README.md). Secrets are written with mode 0600. Running again over the same directory
keeps the CA and the passwords of identities still listed, so adding a robot breaks no other.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from schemas.keys import DEFAULT_PREFIX, KeySpace, is_valid_id
from schemas.zenoh_conf import DEFAULT_SERVER_LISTEN, zenoh_config_dict

if TYPE_CHECKING:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

Role = Literal["robot", "ingest", "mapper", "api"]
SERVICE_ROLES: tuple[Role, ...] = ("ingest", "mapper", "api")
Rule = tuple[Literal["ingress", "egress"], tuple[str, ...], tuple[str, ...]]  # flow, messages, keys under root

# What each service role does over zenoh (deploy/README.md, "What goes over zenoh"), as ACL grants.
# A message crosses the router twice: ingress on the sender's link, egress on the receiver's; both
# ends must be allowed. Declarations flow the other way: a publisher sends nothing until the router
# has told it (egress declare_subscriber) that a subscriber exists, and the rule must include the
# declared key expression itself (e.g. ``robots/*/scan``), not just the keys it matches.
_ROBOT_DATA = ("robots/*/config", "robots/*/scan")
# The ingest takes configs and scans through one subscriber on every robot key, so that they keep the order they
# were sent in (services/ingest/service.py); the declarations of older ingests are kept allowed.
_INGEST_SUBSCRIPTIONS = ("robots/*/*", *_ROBOT_DATA)
_MAPPER_QUERYABLES = ("maps/*/q/*", "robots/*/q/*", "mappers/*/q/*")
ROLE_RULES: dict[Role, tuple[Rule, ...]] = {
    "ingest": (
        ("ingress", ("declare_subscriber",), _INGEST_SUBSCRIPTIONS),
        ("egress", ("put",), _ROBOT_DATA),
        ("ingress", ("declare_liveliness_subscriber", "liveliness_query"), ("robots/*/alive",)),
        ("egress", ("liveliness_token", "reply"), ("robots/*/alive",)),
        ("ingress", ("put",), ("robots/*/ack", "robots/*/reject", "maps/*/observations")),
        ("egress", ("declare_subscriber",), ("robots/*/ack", "robots/*/reject", "maps/*/observations")),
        ("ingress", ("declare_queryable", "reply"), ("ingest/**",)),
        ("egress", ("query",), ("ingest/**",)),
        # The mappers' snapshot floors, which journal compaction waits for (services/ingest/node.py).
        ("ingress", ("query",), ("mappers/*/q/health",)),
        ("egress", ("declare_queryable",), ("mappers/*/q/*",)),
        ("egress", ("reply",), ("mappers/*/q/health",)),
    ),
    "mapper": (
        ("ingress", ("declare_subscriber",), ("maps/*/observations",)),
        ("egress", ("put",), ("maps/*/observations",)),
        ("ingress", ("query",), ("ingest/released/*", "ingest/q/health")),
        ("egress", ("declare_queryable",), ("ingest/**",)),
        ("egress", ("reply",), ("ingest/released/*", "ingest/q/health")),
        ("ingress", ("put",), ("maps/*/changes",)),
        ("egress", ("declare_subscriber",), ("maps/*/changes",)),
        ("ingress", ("declare_queryable", "reply"), _MAPPER_QUERYABLES),
        ("egress", ("query",), _MAPPER_QUERYABLES),
    ),
    "api": (
        ("ingress", ("declare_subscriber",), ("maps/*/changes",)),
        ("egress", ("put",), ("maps/*/changes",)),
        ("ingress", ("query",), (*_MAPPER_QUERYABLES, "ingest/q/*")),
        ("egress", ("declare_queryable", "reply"), (*_MAPPER_QUERYABLES, "ingest/q/*")),
    ),
}


def robot_rules(robot_id: str) -> tuple[Rule, ...]:
    """One robot's grants: its own data out, its own token, its own acks and rejects in."""
    own = f"robots/{robot_id}"
    return (
        ("ingress", ("put",), (f"{own}/config", f"{own}/scan", f"{own}/odom")),
        ("ingress", ("liveliness_token",), (f"{own}/alive",)),
        ("ingress", ("declare_subscriber",), (f"{own}/ack", f"{own}/reject")),
        ("egress", ("put",), (f"{own}/ack", f"{own}/reject")),
        # The ingest's subscriptions are declared as robots/*/...: without this, nothing flows (docs/zenoh.md).
        ("egress", ("declare_subscriber",), (*_INGEST_SUBSCRIPTIONS, "robots/*/odom")),
    )


class SecureConfigError(ValueError):
    """Arguments that cannot make a consistent set of identities and configs."""


@dataclass(frozen=True)
class Identity:
    name: str  # the zenoh user name and the certificate common name
    role: Role

    @property
    def bundle(self) -> str:
        return f"{'robots' if self.role == 'robot' else 'services'}/{self.name}"


def service_role(name: str) -> Role:
    """The role of a service identity from its name: ``ingest``, ``mapper-m1``, ``api2``, ..."""
    for role in SERVICE_ROLES:
        if name.startswith(role):
            return role
    msg = f"service {name!r}: the name must start with one of {', '.join(SERVICE_ROLES)}"
    raise SecureConfigError(msg)


def identities(robots: list[str], services: list[str]) -> list[Identity]:
    out = [Identity(r, "robot") for r in robots] + [Identity(s, service_role(s)) for s in services]
    for ident in out:
        if not is_valid_id(ident.name):
            msg = f"{ident.name!r} is not a valid id (letters, digits, '_', '.', '-'; 64 at most)"
            raise SecureConfigError(msg)
    names = [i.name for i in out]
    if "router" in names:
        msg = "'router' is the router's own certificate name: pick another identity"
        raise SecureConfigError(msg)
    if len(set(names)) != len(names):
        msg = f"identities must be unique across robots and services, got {', '.join(names)}"
        raise SecureConfigError(msg)
    return out


def access_control(keys: KeySpace, idents: list[Identity], *, usernames: bool, cert_names: bool) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, one subject and policy per identity."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident in idents:
        grants = robot_rules(ident.name) if ident.role == "robot" else ROLE_RULES[ident.role]
        ids = []
        for flow, messages, key_exprs in grants:
            ids.append(f"{ident.name}.{flow}.{'+'.join(messages)}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": [flow], "messages": list(messages),
                          "key_exprs": [f"{keys.root}/{ke}" for ke in key_exprs]})
        subject: dict[str, Any] = {"id": ident.name}
        # Both properties in one subject: a link must match both (the password and the certificate).
        if usernames:
            subject["usernames"] = [ident.name]
        if cert_names:
            subject["cert_common_names"] = [ident.name]
        subjects.append(subject)
        policies.append({"id": ident.name, "rules": ids, "subjects": [ident.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


# ------------------------------------------------------------------------------------- files


def _write(path: Path, text: str | bytes, *, secret: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = text.encode() if isinstance(text, str) else text
    mode = 0o600 if secret else 0o644
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    os.fchmod(fd, mode)  # before any byte is written, also when the file was already there
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _json5(comment: str, conf: dict[str, Any]) -> str:
    return "".join(f"// {line}\n" for line in comment.splitlines()) + _dumps(conf) + "\n"


def _dumps(value: Any, level: int = 0) -> str:
    """JSON with whatever fits on a line kept on one line: an ACL an operator can read."""
    flat = json.dumps(value)
    if len(flat) + 2 * level <= 116 or not isinstance(value, dict | list):
        return flat
    pad, end = "  " * (level + 1), "\n" + "  " * level
    if isinstance(value, dict):
        return "{\n" + ",\n".join(f"{pad}{json.dumps(k)}: {_dumps(v, level + 1)}" for k, v in value.items()) + end + "}"
    return "[\n" + ",\n".join(pad + _dumps(v, level + 1) for v in value) + end + "]"


def read_users(path: Path) -> dict[str, str]:
    """user -> password of a zenoh usrpwd dictionary file (``user:password`` lines)."""
    if not path.exists():
        return {}
    pairs = (line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
    return {user: password for user, password in pairs}


def tls_endpoint(endpoint: str, tls: bool) -> str:
    proto, sep, addr = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        msg = f"endpoint {endpoint!r}: expected tcp/HOST:PORT or tls/HOST:PORT"
        raise SecureConfigError(msg)
    return f"{'tls' if tls else 'tcp'}/{addr}"


def endpoint_host(endpoint: str) -> str:
    addr = endpoint.partition("/")[2]
    host = addr.rsplit(":", 1)[0]
    return host.strip("[]")


@dataclass(frozen=True)
class SecureConfigSpec:
    out: Path
    robots: list[str]
    services: list[str]
    listen: str = DEFAULT_SERVER_LISTEN
    connect: str | None = None  # what clients dial (default: the listen endpoint)
    tls: bool = False
    passwords: bool = True
    key_prefix: str = DEFAULT_PREFIX
    install_dir: Path | None = None  # where each bundle will live on its host (default: where it is written)
    days: int = 825


def generate(spec: SecureConfigSpec) -> dict[str, Path]:
    """Write every config, dictionary and certificate; return identity name -> its zenoh config file."""
    if not (spec.tls or spec.passwords):
        msg = "no authentication left: keep passwords or add --tls"
        raise SecureConfigError(msg)
    idents = identities(spec.robots, spec.services)
    out = spec.out.resolve()
    listen = tls_endpoint(spec.listen, spec.tls)
    connect = tls_endpoint(spec.connect or spec.listen, spec.tls)
    if endpoint_host(connect) in ("0.0.0.0", "::"):
        msg = f"clients cannot dial {connect}: give --connect with the router's address"
        raise SecureConfigError(msg)

    def installed(bundle: str, name: str) -> str:
        return str((spec.install_dir or out) / bundle / name)

    keys = KeySpace(spec.key_prefix)
    old = read_users(out / "router" / "users.txt")
    passwords = {i.name: old.get(i.name) or secrets.token_urlsafe(24) for i in idents}
    router = zenoh_config_dict("router", [listen], [])
    router["access_control"] = access_control(keys, idents, usernames=spec.passwords, cert_names=spec.tls)
    if spec.passwords:
        _write(out / "router" / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()), secret=True)
        router["transport"] = {"auth": {"usrpwd": {"dictionary_file": installed("router", "users.txt")}}}
    if spec.tls:
        ca = load_or_create_ca(out / "ca", spec.days)
        hosts = sorted({endpoint_host(e) for e in (listen, connect)} - {"0.0.0.0", "::"})
        issue(ca, out / "router", "router", hosts, spec.days)
        for ident in idents:
            issue(ca, out / ident.bundle, ident.name, None, spec.days)
        router.setdefault("transport", {})["link"] = {"tls": {
            "root_ca_certificate": installed("router", "ca.pem"), "listen_certificate": installed("router", "cert.pem"),
            "listen_private_key": installed("router", "key.pem"), "enable_mtls": True,
        }}
    _write(out / "router" / "router.json5", _json5(
        f"sonarmap router --zenoh-config router.json5  (generated by sonarmap secure-config)\n"
        f"Identities: {', '.join(i.name for i in idents)}. The ACL is read only at start: restart after changes.",
        router))
    written: dict[str, Path] = {}
    for ident in idents:
        conf = zenoh_config_dict("client", [], [connect])
        transport: dict[str, Any] = {}
        if spec.passwords:
            transport["auth"] = {"usrpwd": {"user": ident.name, "password": passwords[ident.name]}}
        if spec.tls:
            # enable_mtls on the client too, or it silently sends no certificate (docs/zenoh.md).
            transport["link"] = {"tls": {
                "root_ca_certificate": installed(ident.bundle, "ca.pem"),
                "connect_certificate": installed(ident.bundle, "cert.pem"),
                "connect_private_key": installed(ident.bundle, "key.pem"), "enable_mtls": True,
            }}
        conf["transport"] = transport
        usage = ("zenoh.open(zenoh.Config.from_file(this file)), the session handed to RobotClient"
                 if ident.role == "robot" else f"sonarmap {ident.role} --zenoh-config zenoh.json5")
        path = out / ident.bundle / "zenoh.json5"
        _write(path, _json5(f"{ident.role} {ident.name}: {usage}\nHolds a secret: keep it mode 0600.", conf),
               secret=True)
        written[ident.name] = path
    written["router"] = out / "router" / "router.json5"
    return written


# ------------------------------------------------------------------------------------- certificates
# ECDSA P-256 keys (PKCS#8) and X.509 v3 certificates, as rustls (zenoh's TLS) wants them: a CA with
# keyCertSign, leaves that are not CAs, the router's with the SANs clients dial, the clients' with
# the identity as common name (what the ACL's cert_common_names match) and clientAuth.


@dataclass(frozen=True)
class CertAuthority:
    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _pem_cert(cert: x509.Certificate) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def load_or_create_ca(ca_dir: Path, days: int) -> CertAuthority:
    """The private CA of ``ca_dir`` (ca.pem, ca-key.pem), created on first use (valid 10 years)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key_path, cert_path = ca_dir / "ca-key.pem", ca_dir / "ca.pem"
    if key_path.exists() and cert_path.exists():
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            msg = f"{key_path}: not an EC private key"
            raise SecureConfigError(msg)
        return CertAuthority(key, x509.load_pem_x509_certificate(cert_path.read_bytes()))
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "sonarmap zenoh CA")])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=max(days, 3650)))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(ca=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write(key_path, _pem_key(key), secret=True)
    _write(cert_path, _pem_cert(cert))
    return CertAuthority(key, cert)


def issue(ca: CertAuthority, bundle_dir: Path, common_name: str, server_hosts: list[str] | None, days: int) -> None:
    """Write cert.pem, key.pem (0600) and ca.pem into ``bundle_dir``: a server certificate for
    ``server_hosts`` (IP or DNS SANs), or a client certificate when it is None."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    usage = ExtendedKeyUsageOID.CLIENT_AUTH if server_hosts is None else ExtendedKeyUsageOID.SERVER_AUTH
    builder = (
        x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
        .issuer_name(ca.cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(ca=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
    )
    if server_hosts is not None:
        if not server_hosts:
            msg = "the router certificate needs a host name or address clients dial (--connect)"
            raise SecureConfigError(msg)
        builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in server_hosts]), critical=False)
    cert = builder.sign(ca.key, hashes.SHA256())
    _write(bundle_dir / "key.pem", _pem_key(key), secret=True)
    _write(bundle_dir / "cert.pem", _pem_cert(cert))
    _write(bundle_dir / "ca.pem", _pem_cert(ca.cert))


def _key_usage(*, ca: bool) -> x509.KeyUsage:
    from cryptography import x509

    return x509.KeyUsage(digital_signature=True, key_cert_sign=ca, crl_sign=ca, content_commitment=False,
                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                         encipher_only=False, decipher_only=False)


def _san(host: str) -> x509.GeneralName:
    from cryptography import x509

    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


# ------------------------------------------------------------------------------------- command


def add_secure_config(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("secure-config", help="generate zenoh configs with authentication and access control",
                       description="Write a router config (user/password dictionary and/or TLS with client "
                       "certificates, an ACL denying by default) and one client config per robot and per "
                       "service. See deploy/secure/README.md.")
    p.add_argument("--out", type=Path, required=True, help="output directory (re-running keeps its CA and passwords)")
    p.add_argument("--robots", required=True, help="comma-separated robot ids, e.g. r1,r2")
    p.add_argument("--services", default="ingest,mapper,api",
                   help="comma-separated service identities; each starts with its role: ingest, mapper*, api* "
                   "(default ingest,mapper,api)")
    p.add_argument("--tls", action="store_true",
                   help="TLS with client certificates from a private CA (CN = identity), on top of passwords")
    p.add_argument("--no-passwords", action="store_true", help="with --tls: certificates only, no user/password")
    p.add_argument("--listen", default=DEFAULT_SERVER_LISTEN,
                   help=f"the router's endpoint (default {DEFAULT_SERVER_LISTEN}: loopback only; tls/ with --tls)")
    p.add_argument("--connect", default=None, help="the endpoint clients dial (default: --listen)")
    p.add_argument("--key-prefix", default=DEFAULT_PREFIX, help="zenoh key prefix (default sonarmap)")
    p.add_argument("--install-dir", type=Path, default=None,
                   help="directory the bundles will be copied to on their hosts, for the paths inside the "
                   "configs (default: where they are written)")
    p.add_argument("--days", type=int, default=825, help="validity of issued certificates (default 825)")
    p.set_defaults(func=cmd_secure_config)


def cmd_secure_config(args: argparse.Namespace) -> int:
    spec = SecureConfigSpec(
        out=args.out, robots=_names(args.robots), services=_names(args.services), listen=args.listen,
        connect=args.connect, tls=args.tls, passwords=not args.no_passwords,
        key_prefix=args.key_prefix, install_dir=args.install_dir, days=args.days,
    )
    try:
        written = generate(spec)
    except SecureConfigError as err:
        raise SystemExit(f"sonarmap secure-config: {err}") from err
    for name, path in written.items():
        print(f"{name}: {path}")
    return 0


def _names(csv: str) -> list[str]:
    return [n.strip() for n in csv.split(",") if n.strip()]
