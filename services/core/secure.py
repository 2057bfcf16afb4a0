"""The secure bus profile: TLS to the router, one user per service, the router's access control.

`write_cert_set(DIR)` (`slr certs DIR`) makes a CA and the router's certificate, one password per
user, the router's `user:password` dictionary, per-user password files, the analysis API's
token, and env files that name them and the router's endpoint (secrets mode 0600, the
certificates 0644). `access_control(namespace)` is the router's Zenoh
`access_control` config, built from the typed fields of the topic registry: each user may put
only the streams it is a publisher of, declare only its own liveliness token and the queryables
it serves, and query only the queryables that name it a querier (`analysis`, the operator's
user, the services' own; everyone what every service answers, a queryable on each service's own
`{service}` key); everyone may subscribe, and `viewer`, the user for outside tools, may do
nothing else but ask who is alive and query what every service answers.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.core.topics import SERVICES, TOPICS, USERS, VIEWER, Topic

SERVICE_USERS: tuple[str, ...] = SERVICES
API_SERVICE = "analysis"  # serves the REST API: its env file (the operator's too) names the token
ROUTER_HOSTS = ("localhost", "127.0.0.1", "router")  # `router`: its name in docker-compose.yml
DEFAULT_ENDPOINT_HOST = "localhost"
DEFAULT_PORT = 7447
CERT_DAYS = 825
PASSWORD_BYTES = 24
API_TOKEN_BYTES = 32
SECRET_MODE = 0o600  # keys, passwords and what holds them
PUBLIC_MODE = 0o644  # certificates: the CA's is what every client and outside tool reads

# messages the router passes on to a client once its sender was admitted (ingress decides)
DELIVERED = (
    "put",
    "reply",
    "query",
    "declare_subscriber",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


class CertSetError(ValueError):
    """A certificate set that cannot be written or is incomplete."""


# --- who publishes what, from the registry ------------------------------------------------------


def publishers(topic: Topic) -> tuple[str, ...]:
    """The users that put `topic`'s samples, hold its tokens or serve its queryable."""
    return topic.servers or topic.publishers


def is_queryable(topic: Topic) -> bool:
    return topic.is_queryable


def is_liveliness(topic: Topic) -> bool:
    return topic.schema is None


def is_every_service(topic: Topic) -> bool:
    return set(publishers(topic)) == set(SERVICE_USERS)


def is_everyones(topic: Topic) -> bool:
    """A queryable that every user may query, `viewer` too."""
    return set(topic.queriers) == set(USERS)


def own_key(topic: Topic, namespace: str, user: str) -> str:
    """The keys of `topic` that `user` serves: a `{service}` chunk is the user's own name."""
    parts = {"service": user} if "service" in topic.parts else {}
    return topic.wildcard(namespace, **parts)


def scope(topic: Topic, namespace: str) -> str:
    """Everything under the topic's fixed head (`slr/status/**`), so that a tool's `**` query
    is inside what the rule allows: the ACL admits a query only when the rule includes it."""
    head = topic.pattern.split("{", 1)[0].rstrip("/")
    return f"{namespace}/{head}/**" if head else topic.wildcard(namespace)


def access_control(namespace: str, topics: Iterable[Topic] | None = None) -> dict[str, Any]:
    """The router's `access_control` config (default deny) for `namespace`, from the typed
    fields of `topics` (the registry by default)."""
    topics = list(TOPICS.values() if topics is None else topics)
    rules: list[dict[str, Any]] = []

    def rule(rule_id: str, flow: str, messages: list[str], keys: list[str]) -> list[str]:
        if not keys:
            return []
        rules.append(
            {
                "id": rule_id,
                "permission": "allow",
                "flows": [flow],
                "messages": messages,
                "key_exprs": sorted(set(keys)),
            }
        )
        return [rule_id]

    everything = f"{namespace}/**"
    liveliness = [t for t in topics if is_liveliness(t)]
    queryables = [t for t in topics if is_queryable(t)]
    streams = [t for t in topics if not is_liveliness(t) and not is_queryable(t)]
    shared = [
        *rule("everyone:subscribe", "ingress", ["declare_subscriber"], [everything]),
        *rule(
            "everyone:liveliness",
            "ingress",
            ["declare_liveliness_subscriber", "liveliness_query"],
            [scope(t, namespace) for t in liveliness],
        ),
        *rule(
            "everyone:query-every-service",
            "ingress",
            ["query"],
            [scope(t, namespace) for t in queryables if is_everyones(t)],
        ),
        *rule("everyone:delivered", "egress", list(DELIVERED), [everything]),
    ]
    policies = [{"id": "everyone", "subjects": list(USERS), "rules": shared}]
    for user in SERVICE_USERS:

        def mine(kind: list[Topic], user: str = user) -> list[str]:
            return [own_key(t, namespace, user) for t in kind if user in publishers(t)]

        own = [
            *rule(f"{user}:put", "ingress", ["put"], mine(streams)),
            *rule(f"{user}:liveliness", "ingress", ["liveliness_token"], mine(liveliness)),
            *rule(
                f"{user}:queryables", "ingress", ["declare_queryable", "reply"], mine(queryables)
            ),
        ]
        asks = [t for t in queryables if user in t.queriers]
        if any(not is_everyones(t) for t in asks):  # more than everyone may
            own += rule(f"{user}:query", "ingress", ["query"], [scope(t, namespace) for t in asks])
        if own:
            policies.append({"id": user, "subjects": [user], "rules": own})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": user, "usernames": [user]} for user in USERS],
        "policies": policies,
    }


# --- certificates, passwords and the files of a set ----------------------------------------------


def read_password(path: Path) -> str:
    """A password file's one line; an empty file is an error."""
    password = path.read_text().strip()
    if not password:
        raise ValueError(f"the password file {path} is empty")
    return password


@dataclass(frozen=True)
class CertSet:
    """The files `slr certs DIR` writes, and the settings each process needs from them."""

    root: Path

    @property
    def ca(self) -> Path:
        return self.root / "ca.pem"

    @property
    def router_cert(self) -> Path:
        return self.root / "router.pem"

    @property
    def router_key(self) -> Path:
        return self.root / "router-key.pem"

    @property
    def users_file(self) -> Path:
        return self.root / "users"

    @property
    def api_token_file(self) -> Path:
        """The analysis API's bearer token: every state-changing request needs it."""
        return self.root / "api-token"

    def password_file(self, user: str) -> Path:
        if user not in USERS:
            raise ValueError(f"unknown user {user!r}; known: {', '.join(USERS)}")
        return self.root / "passwords" / user

    def env_file(self, name: str) -> Path:
        return self.root / "env" / f"{name}.env"

    @property
    def viewer_config(self) -> Path:
        """A Zenoh config for outside tools (zenoh-cli `--config`, `zenoh.Config.from_file`)."""
        return self.root / "viewer.json5"

    def files(self) -> list[Path]:
        return [
            self.ca,
            self.router_cert,
            self.router_key,
            self.users_file,
            self.api_token_file,
            *(self.password_file(u) for u in USERS),
            *(self.env_file(n) for n in ("router", *USERS)),
            self.viewer_config,
        ]

    def check(self) -> CertSet:
        """This set, when every file of it is there; else a CertSetError that says what lacks."""
        missing = [str(p.relative_to(self.root)) for p in self.files() if not p.is_file()]
        if missing:
            raise CertSetError(
                f"{self.root} is not a complete slr certificate set (missing: "
                f"{', '.join(missing)}); make one with `slr certs {self.root}`"
            )
        return self

    @property
    def router_listen(self) -> str:
        """The endpoint the set was made for (`slr certs --port`), as its router's env file
        names it."""
        for line in self.env_file("router").read_text().splitlines():
            name, sep, value = line.partition("=")
            if sep and name.strip() == "SLR_ZENOH_LISTEN":
                return value.strip()
        raise CertSetError(f"{self.env_file('router')} names no SLR_ZENOH_LISTEN")

    def router_env(self, endpoint: str) -> dict[str, str]:
        """The router's SLR_* settings: listen on `endpoint` (tls/), users, access control."""
        return {
            "SLR_ZENOH_LISTEN": endpoint,
            "SLR_ZENOH_TLS_CERT": str(self.router_cert),
            "SLR_ZENOH_TLS_KEY": str(self.router_key),
            "SLR_ZENOH_USERS_FILE": str(self.users_file),
            "SLR_ZENOH_ACCESS_CONTROL": "true",
        }

    def client_env(self, user: str, endpoint: str) -> dict[str, str]:
        """A client's SLR_* settings: connect to `endpoint` (tls/) as `user`; the API's user
        also gets the API token."""
        env = {
            "SLR_ZENOH_CONNECT": endpoint,
            "SLR_ZENOH_TLS_ROOT_CA": str(self.ca),
            "SLR_ZENOH_USER": user,
            "SLR_ZENOH_PASSWORD_FILE": str(self.password_file(user)),
        }
        if user == API_SERVICE:
            env["SLR_API_TOKEN_FILE"] = str(self.api_token_file)
        return env

    def client_settings(self, user: str, endpoint: str) -> dict[str, Any]:
        """`client_env` as Settings fields, for a Settings made in this process."""
        return {
            "zenoh_connect": [endpoint],
            "zenoh_tls_root_ca": self.ca,
            "zenoh_user": user,
            "zenoh_password": None,
            "zenoh_password_file": self.password_file(user),
            "api_token": None,
            "api_token_file": self.api_token_file if user == API_SERVICE else None,
        }


def write_file(path: Path, data: bytes, mode: int = SECRET_MODE) -> None:
    """Write `data` to `path` with `mode` from the first byte on (a secret is never readable
    by others, not even while it is written)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(descriptor, "wb") as out:
        os.fchmod(out.fileno(), mode)  # an existing file keeps its old mode through O_CREAT
        out.write(data)


def san_entries(hosts: Iterable[str]) -> list:
    from cryptography import x509

    entries: list = []
    for host in dict.fromkeys(hosts):  # keeps order, drops repeats
        try:
            entries.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9*]([A-Za-z0-9.-]*[A-Za-z0-9])?", host):
                raise CertSetError(f"{host!r} is neither an IP address nor a host name") from None
            entries.append(x509.DNSName(host))
    return entries


def make_certificates(hosts: Iterable[str]) -> tuple[bytes, bytes, bytes]:
    """A fresh CA and a router certificate it signs, valid for `hosts`: PEM bytes of the CA
    certificate, the router's certificate and the router's private key. The CA's key is not
    kept: a new set is made with `slr certs DIR --force`."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)
    valid_from, valid_to = (
        now - datetime.timedelta(minutes=5),
        now + datetime.timedelta(days=CERT_DAYS),
    )
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "slr bus CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid_from)
        .not_valid_after(valid_to)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), False)
        .sign(ca_key, hashes.SHA256())
    )
    router_key = ec.generate_private_key(ec.SECP256R1())
    router = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "router")]))
        .issuer_name(ca_name)
        .public_key(router_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid_from)
        .not_valid_after(valid_to)
        .add_extension(x509.SubjectAlternativeName(san_entries(hosts)), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), False
        )
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    return (
        ca.public_bytes(pem),
        router.public_bytes(pem),
        router_key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        ),
    )


def env_text(title: str, values: dict[str, str]) -> bytes:
    lines = [f"# {title} (written by `slr certs`)", *(f"{k}={v}" for k, v in values.items())]
    return ("\n".join(lines) + "\n").encode()


def write_cert_set(
    root: Path,
    hosts: Iterable[str] = (),
    force: bool = False,
    port: int = DEFAULT_PORT,
) -> list[Path]:
    """Make a CA, the router's certificate (for localhost, 127.0.0.1, router and `hosts`), one
    password per user, the router's dictionary, the API token, password, env and viewer files
    (the router's on `port`, the clients' connecting to it); the paths written. An existing set
    is replaced only with `force`."""
    certs = CertSet(root.expanduser().resolve())
    present = [p for p in certs.files() if p.exists()]
    if present and not force:
        raise CertSetError(
            f"{certs.root} already holds a certificate set ({present[0].name}, ...); "
            "use --force to replace it (every service then needs the new files)"
        )
    ca, router_cert, router_key = make_certificates([*ROUTER_HOSTS, *hosts])
    passwords = {user: secrets.token_urlsafe(PASSWORD_BYTES) for user in USERS}
    client_endpoint = f"tls/{DEFAULT_ENDPOINT_HOST}:{port}"
    secrets_: dict[Path, bytes] = {
        certs.router_key: router_key,
        certs.users_file: "".join(f"{u}:{p}\n" for u, p in passwords.items()).encode(),
        certs.api_token_file: f"{secrets.token_urlsafe(API_TOKEN_BYTES)}\n".encode(),
        **{certs.password_file(u): f"{p}\n".encode() for u, p in passwords.items()},
        certs.env_file("router"): env_text(
            "the router's settings", certs.router_env(f"tls/127.0.0.1:{port}")
        ),
        **{
            certs.env_file(u): env_text(f"{u}'s settings", certs.client_env(u, client_endpoint))
            for u in USERS
        },
        certs.viewer_config: viewer_config(certs, passwords[VIEWER], client_endpoint),
    }
    for path, data in {certs.ca: ca, certs.router_cert: router_cert}.items():
        write_file(path, data, PUBLIC_MODE)
    for path, data in secrets_.items():
        write_file(path, data, SECRET_MODE)
    return [certs.ca, certs.router_cert, *secrets_]


def viewer_config(certs: CertSet, password: str, endpoint: str) -> bytes:
    config = {
        "mode": "client",
        "connect": {"endpoints": [endpoint]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(certs.ca)}},
            "auth": {"usrpwd": {"user": VIEWER, "password": password}},
        },
    }
    return (json.dumps(config, indent=2) + "\n").encode()
