"""Certificates and Zenoh configs for a secure supervisor deployment (docs/deployment.md):
`cep-supervisor deploy`.

What it makes, and why:

* one certificate authority (CA) that is the only trust anchor of the deployment: Zenoh's TLS
  with mutual authentication (mTLS) refuses any link whose peer certificate it did not sign;
* one identity (certificate + private key) for the supervisor and one per agent: the
  certificate's common name (CN) is what Zenoh's access control matches its subjects on;
* a Zenoh JSON5 config per identity. The supervisor's session runs in *router* mode and
  listens on a TLS endpoint only; agents run in *client* mode and connect to it. In this
  topology every message between two agents passes through the supervisor's router, which is
  where the access control is enforced: it only sees what passes through it, so agents must not
  be able to talk to each other directly (client mode, scouting off). A router of its own
  may run that config instead, with the supervisor's daemons its clients: a standby
  (`serve --standby`) needs that, since a router that dies takes every link with it.

The access control follows the supervisor's protocol (docs/protocol.md): only the
supervisor identity answers (feedback, events, errors, replies, its liveliness token) and
takes in states; only agent identities send states and queries and receive answers. An agent
may be confined to some environments (`AgentSpec`), which also keeps it from reading or
feeding another agent's environments. Access control sees keys, not payloads, and a batch
names its rows' environments in its payload: so only an agent allowed every environment may
be given batch groups (`acl_config` refuses the others).

Everything is generated with the `cryptography` package (the `[secure]` extra; no openssl
command) and written as PEM files with absolute paths in the configs, so a config works from
any working directory.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from .keys import ANSWER_KINDS, Keys
from .transport import ANSWER_DEFAULTS, set_paths

DEFAULT_PORT = 7447
SUPERVISOR_CN = "cep-supervisor"


# ----------------------------------------------------------------------------- certificates
@dataclass(frozen=True)
class Identity:
    """A certificate and its private key, as PEM files."""

    name: str  # the certificate's common name: what access control rules match on
    cert: Path
    key: Path


def _new_key() -> ec.EllipticCurvePrivateKey:
    # ECDSA P-256: small, fast to make, and accepted by rustls (Zenoh's TLS library)
    return ec.generate_private_key(ec.SECP256R1())


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),  # Zenoh reads unencrypted keys only: protect the file
    )
    _write_new(path, pem, 0o600)


def _write_cert(path: Path, cert: x509.Certificate) -> None:
    _write_new(path, cert.public_bytes(serialization.Encoding.PEM), 0o644)


def _write_new(path: Path, data: bytes, mode: int) -> None:
    """Write `data` to a new file of this process's own, with `mode`: what was at `path` (a
    file of an earlier deployment, or a symbolic link, which is not followed) is removed
    first, and the file is created exclusively, so that a key never lands in a file someone
    else made (keeping its owner and mode) nor through a link to another place."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags, mode)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), mode)  # (whatever the umask)
        f.write(data)


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _validity(days: int) -> tuple[_dt.datetime, _dt.datetime]:
    now = _dt.datetime.now(_dt.UTC)
    return now - _dt.timedelta(minutes=5), now + _dt.timedelta(days=days)


def _san_entries(hosts: Iterable[str]) -> list[x509.GeneralName]:
    """DNS names and IP addresses a server certificate is valid for. `localhost` also
    covers 127.0.0.1 and ::1, so both `tls/localhost:P` and `tls/127.0.0.1:P` verify."""
    out: list[x509.GeneralName] = []
    seen: set[str] = set()

    def add(h: str) -> None:
        if h in seen:
            return
        seen.add(h)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))

    for h in hosts:
        add(h)
        if h == "localhost":
            add("127.0.0.1")
            add("::1")
    return out


def _key_usage(signs_certificates: bool) -> x509.KeyUsage:
    """What a key may do: sign (every identity's TLS handshake) and, for the authority only,
    sign certificates and revocation lists."""
    return x509.KeyUsage(
        digital_signature=True,
        key_cert_sign=signs_certificates,
        crl_sign=signs_certificates,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        encipher_only=False,
        decipher_only=False,
    )


@dataclass
class CertificateAuthority:
    """A self-signed CA that signs the deployment's identities."""

    name: str
    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate

    @classmethod
    def create(cls, name: str = "cep-supervisor deployment CA", days: int = 3650):
        key = _new_key()
        not_before, not_after = _validity(days)
        ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(name))
            .issuer_name(_name(name))
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(_key_usage(signs_certificates=True), critical=True)
            .add_extension(ski, critical=False)
            .sign(key, hashes.SHA256())
        )
        return cls(name, key, cert)

    @classmethod
    def load(cls, cert: str | os.PathLike, key: str | os.PathLike) -> CertificateAuthority:
        """The CA of an existing deployment, to issue it further identities."""
        c = x509.load_pem_x509_certificate(Path(cert).read_bytes())
        k = serialization.load_pem_private_key(Path(key).read_bytes(), password=None)
        if not isinstance(k, ec.EllipticCurvePrivateKey) or k.public_key() != c.public_key():
            raise ValueError(f"{key} is not the private key of the CA certificate {cert}")
        cn = c.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        return cls(cn[0].value if cn else "", k, c)

    def save(self, folder: Path) -> tuple[Path, Path]:
        """Write `ca.pem` (to share with every identity) and `ca-key.pem` (to keep offline:
        whoever holds it can mint identities)."""
        cert_path, key_path = folder / "ca.pem", folder / "ca-key.pem"
        _write_cert(cert_path, self.cert)
        _write_key(key_path, self.key)
        return cert_path, key_path

    def issue(
        self,
        folder: Path,
        name: str,
        *,
        server_hosts: Sequence[str] = (),
        days: int = 365,
    ) -> Identity:
        """Sign a new identity `name` (its CN) and write `<name>.pem` and `<name>-key.pem`.

        Every identity may authenticate as a TLS client (an agent connecting, or a second
        supervisor); with `server_hosts` it may also serve TLS under those names (the
        listening supervisor): a client verifies the endpoint's host against them.
        """
        key = _new_key()
        not_before, not_after = _validity(days)
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if server_hosts:
            usages.append(ExtendedKeyUsageOID.SERVER_AUTH)
        builder = (
            x509.CertificateBuilder()
            .subject_name(_name(name))
            .issuer_name(self.cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(not_before)
            .not_valid_after(not_after)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(_key_usage(signs_certificates=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(
                x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False
            )
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()),
                critical=False,
            )
        )
        # a client certificate needs no SAN (the listener checks the chain, and access control
        # the CN); a server certificate must name the host that clients connect to
        sans = _san_entries(server_hosts) if server_hosts else [x509.DNSName(name)]
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = builder.sign(self.key, hashes.SHA256())
        cert_path, key_path = folder / f"{name}.pem", folder / f"{name}-key.pem"
        _write_cert(cert_path, cert)
        _write_key(key_path, key)
        return Identity(name, cert_path.resolve(), key_path.resolve())


# ----------------------------------------------------------------------------- access control
@dataclass(frozen=True)
class AgentSpec:
    """An agent identity and the share of the key space it may use.

    `envs` and `groups` are key-expression chunks (`"*"`, `"3"`, `"arm$*"`) of the
    environments (`<prefix>/<env>/...`) and batch groups (`<prefix>/batch/<group>/...`) the
    agent may send states for and read answers of. Exact names are cheaper for Zenoh to match
    than wildcards. An agent confined to some environments gets no batch groups: a batch's
    rows name their environments in its payload, where access control cannot look."""

    name: str
    envs: tuple[str, ...] = ("*",)
    groups: tuple[str, ...] = ("*",)


def _as_spec(agent: str | AgentSpec) -> AgentSpec:
    if isinstance(agent, AgentSpec):
        return agent
    if isinstance(agent, str):
        return AgentSpec(agent)
    raise TypeError(f"an agent is a name or an AgentSpec, got {agent!r}")


def _check_chunk(what: str, chunk: str) -> None:
    if not chunk or "/" in chunk or chunk.startswith("@") or "**" in chunk:
        raise ValueError(
            f"{what} {chunk!r} must be one key-expression chunk (no '/', '**' or leading '@')"
        )


def _rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": key_exprs,
    }


def acl_config(
    agents: Sequence[str | AgentSpec],
    *,
    supervisor: str = SUPERVISOR_CN,
    prefix: str = "cep",
) -> dict:
    """The `access_control` section for the router that the agents connect to.

    Default deny; then allow rules, each for one flow, as seen from the router:
    `ingress` is what a remote identity sends in, `egress` what the router passes out to it.
    The supervisor's own session, when it is the router, is local and not filtered; the
    supervisor rules let further supervisor sessions (or the supervisor behind a separate
    router) connect under the supervisor identity.

    Keys starting with `@` are verbatim chunks: `*` and `**` never match them, so the
    supervisor's `@supervisor` keys are named as such.
    """
    _check_chunk("prefix", prefix)
    specs = [_as_spec(a) for a in agents]
    names = [s.name for s in specs]
    if supervisor in names:
        raise ValueError(f"agent name {supervisor!r} is the supervisor's identity")
    if len(set(names)) != len(names):
        raise ValueError(f"agent names must be unique, got {names}")
    k = Keys(prefix)
    sup = k.supervisor()  # the liveliness token of each supervisor
    status = k.status()

    def answers(envs: Sequence[str], groups: Sequence[str]) -> list[str]:
        return [k.env(e, kind) for e in envs for kind in ANSWER_KINDS] + [
            k.batch(g, kind) for g in groups for kind in ANSWER_KINDS
        ]

    def states(envs: Sequence[str], groups: Sequence[str]) -> list[str]:
        return [k.env(e, "state") for e in envs] + [k.batch(g, "state") for g in groups]

    def evaluate(envs: Sequence[str]) -> list[str]:
        return [k.env(e, "evaluate") for e in envs]

    all_envs, all_groups = ("*",), ("*",)
    rules = [
        # --- what the router may pass out to any agent: the supervisor's subscriptions and
        # queryables. A client sends a put only where it knows of a matching subscriber, so
        # without these an agent's states never leave it. A rule matches a key only if the
        # key is included in it: the supervisor's `<prefix>/*/state` needs a rule as wide.
        _rule("any-out-states-sub", ["declare_subscriber"], "egress", states(all_envs, all_groups)),
        _rule("any-out-queryables", ["declare_queryable"], "egress", [*evaluate(all_envs), status]),
        # --- what a supervisor identity may send in
        _rule("sup-in-answers", ["put"], "ingress", answers(all_envs, all_groups)),
        _rule("sup-in-states-sub", ["declare_subscriber"], "ingress", states(all_envs, all_groups)),
        _rule(
            "sup-in-queryables",
            ["declare_queryable", "reply"],
            "ingress",
            [*evaluate(all_envs), status],
        ),
        _rule("sup-in-token", ["liveliness_token"], "ingress", [sup]),
        # a standby (`serve --standby`) watches the token of the daemon it stands by for: its
        # liveliness subscriber (history included: an interest, not a liveliness query) in,
        # the tokens out
        _rule("sup-in-liveliness", ["declare_liveliness_subscriber"], "ingress", [sup]),
        # --- what the router may pass out to a supervisor identity
        _rule("sup-out-states", ["put"], "egress", states(all_envs, all_groups)),
        _rule("sup-out-queries", ["query"], "egress", [*evaluate(all_envs), status]),
        _rule("sup-out-token", ["liveliness_token"], "egress", [sup]),  # (to a standby)
        # subscriptions of agents to answers: a remote supervisor's publishers learn whether
        # anyone listens (the supervisor makes batch events only when someone does)
        _rule(
            "sup-out-answers-sub", ["declare_subscriber"], "egress", answers(all_envs, all_groups)
        ),
    ]
    subjects = [{"id": "supervisor", "cert_common_names": [supervisor]}]
    policies = [
        {
            "id": "supervisor",
            "rules": [r["id"] for r in rules if not r["id"].startswith("any-")],
            "subjects": ["supervisor"],
        }
    ]
    # agents sharing the same share of the key space share their rules
    shares: dict[tuple, list[str]] = {}
    for s in specs:
        if not s.name:
            raise ValueError("an agent name must not be empty")
        for e in s.envs:
            _check_chunk(f"env of agent {s.name!r}", e)
        for g in s.groups:
            _check_chunk(f"batch group of agent {s.name!r}", g)
        if s.groups and tuple(s.envs) != ("*",):
            raise ValueError(
                f"agent {s.name!r} is confined to environments {', '.join(s.envs)} and cannot "
                "have batch groups: a batch names its rows' environments in its payload, which "
                "access control does not see (give it NAME:ENVS: with no groups, or every "
                "environment)"
            )
        shares.setdefault((s.envs, s.groups), []).append(s.name)
    for i, ((envs, groups), cns) in enumerate(shares.items()):
        ids = [
            _rule(f"agents{i}-in-states", ["put"], "ingress", states(envs, groups)),
            _rule(f"agents{i}-in-queries", ["query"], "ingress", [*evaluate(envs), status]),
            _rule(
                f"agents{i}-in-answers-sub",
                ["declare_subscriber"],
                "ingress",
                answers(envs, groups),
            ),
            _rule(
                f"agents{i}-in-liveliness",
                ["liveliness_query", "declare_liveliness_subscriber"],
                "ingress",
                [sup],
            ),
            _rule(f"agents{i}-out-answers", ["put"], "egress", answers(envs, groups)),
            _rule(f"agents{i}-out-replies", ["reply"], "egress", [*evaluate(envs), status]),
            # a liveliness query is answered with liveliness_token messages
            _rule(f"agents{i}-out-token", ["liveliness_token"], "egress", [sup]),
        ]
        rules += ids
        subjects.append({"id": f"agents{i}", "cert_common_names": cns})
        policies.append(
            {
                "id": f"agents{i}",
                "rules": ["any-out-states-sub", "any-out-queryables", *(r["id"] for r in ids)],
                "subjects": [f"agents{i}"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ----------------------------------------------------------------------------- Zenoh configs
def endpoint(host: str, port: int) -> str:
    """`tls/<host>:<port>`, with an IPv6 address in brackets."""
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"tls/[{host}]:{port}"
    except ValueError:
        pass
    return f"tls/{host}:{port}"


def _common(mode: str) -> dict:
    return {
        "mode": mode,
        # no discovery: links are only the ones configured, so no traffic can bypass the router
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def listen_config(
    identity: Identity,
    ca: Path,
    endpoints: Sequence[str],
    *,
    acl: dict | None,
) -> dict:
    """The config of the session that listens: a router that accepts TLS links from clients
    with a certificate signed by `ca` and only those, and enforces `acl`."""
    conf = _common("router")
    conf["listen"] = {"endpoints": list(endpoints)}
    conf["connect"] = {"endpoints": []}
    conf["transport"] = {
        "link": {
            "protocols": ["tls"],  # refuse to listen on, or accept, anything else
            "tls": {
                "root_ca_certificate": str(ca),
                "listen_private_key": str(identity.key),
                "listen_certificate": str(identity.cert),
                "enable_mtls": True,  # clients must present a certificate signed by `ca`
                "close_link_on_expiration": True,
            },
        }
    }
    # a subscriber whose link is full misses the supervisor's answers after a short wait, as
    # with the daemon in a peer deployment (docs/protocol.md, "Slow subscribers"), instead of
    # holding the router's other links up
    set_paths(conf, ANSWER_DEFAULTS)
    if acl is not None:
        conf["access_control"] = acl
    return conf


def connect_config(identity: Identity, ca: Path, endpoints: Sequence[str]) -> dict:
    """The config of a session that connects: a client that verifies the router's
    certificate against `ca` and its host name, and presents its own certificate."""
    conf = _common("client")
    conf["connect"] = {"endpoints": list(endpoints)}
    conf["listen"] = {"endpoints": []}
    conf["transport"] = {
        "link": {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": str(ca),
                "connect_private_key": str(identity.key),
                "connect_certificate": str(identity.cert),
                "enable_mtls": True,
                "verify_name_on_connect": True,
                "close_link_on_expiration": True,
            },
        }
    }
    return conf


def write_config(path: Path, conf: dict, comment: str) -> Path:
    """Write a config as JSON5 (JSON with a comment header), which Zenoh reads by extension."""
    text = "".join(f"// {line}\n" for line in comment.splitlines()) + json.dumps(conf, indent=2)
    _write_new(path, (text + "\n").encode(), 0o644)
    return path


# ----------------------------------------------------------------------------- deployment
@dataclass
class Deployment:
    """Paths of what `make_deployment` wrote."""

    folder: Path
    ca_cert: Path
    ca_key: Path | None  # (None: the authority's key was not named)
    endpoint: str
    supervisor: Identity
    supervisor_config: Path  # the listening router (the supervisor's own session)
    supervisor_connect_config: Path  # another supervisor session connecting to it
    agents: dict[str, Identity] = field(default_factory=dict)
    agent_configs: dict[str, Path] = field(default_factory=dict)
    issued: list[str] = field(default_factory=list)  # identities made now (the others kept)

    def describe(self, agents: Sequence[AgentSpec], from_existing_ca: bool) -> list[str]:
        """What was made and how each side uses it (what `cep-supervisor deploy` prints)."""
        lines = [
            f"the supervisor listens on {self.endpoint}:",
            f"  cep-supervisor serve --model MODEL --zenoh-config {self.supervisor_config}",
        ]
        for name, path in self.agent_configs.items():
            spec = next(a for a in agents if a.name == name)
            groups = (
                f", batch groups {','.join(spec.groups)}" if spec.groups else ", no batch groups"
            )
            lines.append(
                f"agent {name} (environments {','.join(spec.envs)}{groups}): --zenoh-config {path}"
            )
        lines.append(
            f"a further supervisor session: --zenoh-config {self.supervisor_connect_config}"
        )
        if from_existing_ca:
            kept = [n for n in [self.supervisor.name, *self.agents] if n not in self.issued]
            lines.append(
                f"issued: {', '.join(self.issued) or 'none'}; kept as they were: "
                f"{', '.join(kept) or 'none'} (restart the supervisor: it reads the "
                "access control when it starts)"
            )
        lines.append(f"keep {self.ca_key} off the deployment: whoever holds it can make identities")
        return lines


CONFIG_FILES = ("supervisor.json5", "supervisor-connect.json5")


def _check_files(supervisor: str, agents: Sequence[str]) -> None:
    """Refuse identity names whose files would overwrite another's: every identity writes
    NAME.pem and NAME-key.pem, every agent NAME.json5, into one folder, with the
    authority's ca.pem and ca-key.pem and the supervisor's configs (so agents `a` and
    `a-key`, or an agent `supervisor`, are refused). Compared without case, as on a
    case-insensitive file system."""
    owners: dict[str, str] = {"ca.pem": "the certificate authority's",
                              "ca-key.pem": "the certificate authority's"}  # fmt: skip
    for conf in CONFIG_FILES:
        owners[conf] = f"supervisor {supervisor!r}'s"
    files = [(f"supervisor {supervisor!r}", [f"{supervisor}.pem", f"{supervisor}-key.pem"])]
    files += [(f"agent {a!r}", [f"{a}.pem", f"{a}-key.pem", f"{a}.json5"]) for a in agents]
    taken = {k.casefold(): v for k, v in owners.items()}
    for who, names in files:
        for name in names:
            other = taken.get(name.casefold())
            if other is not None:
                raise ValueError(
                    f"{who} cannot be deployed: its file {name} is also {other} file in the "
                    "same folder (choose another name)"
                )
        for name in names:
            taken[name.casefold()] = f"{who}'s"


def _kept_identity(
    folder: Path, name: str, ca: CertificateAuthority, server_hosts: Sequence[str]
) -> Identity | None:
    """An identity already in `folder` to keep: its certificate signed by `ca`, of common
    name `name`, valid now, its key the certificate's, and (a server's) valid for
    `server_hosts`. None where any of it is not so (it is issued anew)."""
    cert_path, key_path = folder / f"{name}.pem", folder / f"{name}-key.pem"
    if cert_path.is_symlink() or key_path.is_symlink():  # (issued anew, in files of its own)
        return None
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        cert.verify_directly_issued_by(ca.cert)
    except (OSError, ValueError, TypeError, InvalidSignature):
        return None
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    now = _dt.datetime.now(_dt.UTC)
    if not cn or cn[0].value != name or key.public_key() != cert.public_key():
        return None
    if not cert.not_valid_before_utc <= now < cert.not_valid_after_utc:
        return None
    if server_hosts:
        try:
            sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        except x509.ExtensionNotFound:
            return None
        if not set(_san_entries(server_hosts)) <= set(sans):
            return None
    return Identity(name, cert_path.resolve(), key_path.resolve())


def make_deployment(
    folder: str | os.PathLike,
    agents: Sequence[str | AgentSpec] = ("agent1",),
    host: str = "localhost",
    *,
    port: int = DEFAULT_PORT,
    prefix: str = "cep",
    supervisor: str = SUPERVISOR_CN,
    days: int = 365,
    acl: bool = True,
    ca: CertificateAuthority | None = None,
    ca_key_path: str | os.PathLike | None = None,
    force: bool = False,
) -> Deployment:
    """Write a CA, the supervisor's and each agent's certificate and key, and a Zenoh config
    per identity into `folder`:

    - `supervisor.json5`: the supervisor listens on `tls/<host>:<port>` as a router with mTLS
      and access control (`acl=False` leaves access control out: for comparison only);
    - `supervisor-connect.json5`: a further supervisor session connecting to it;
    - `<agent>.json5`: an agent connecting to it as a client.

    `host` is the name (or address) the agents connect to; it goes into the supervisor's
    certificate, with 127.0.0.1 and ::1 for `localhost`.

    Without `ca` a new certificate authority is made (and every identity with it: files of
    an earlier deployment in `folder` stop working). With the `ca` of an existing deployment
    (`CertificateAuthority.load`, whose key file `ca_key_path` is only named, not copied),
    the identities whose files in `folder` that authority signed are kept as they are and
    the others issued: that adds agents, and one left out of `agents` is revoked by the
    access control (its certificate still verifies, but no rule names it).

    A folder that holds an authority already (`ca.pem` or `ca-key.pem`) is refused without
    `ca` unless `force` (which replaces it: every identity it made stops working). Every
    file is written anew (`_write_new`): never into an existing file, never through a link.
    """
    keep = ca is not None
    out = Path(folder).resolve()
    specs = [_as_spec(a) for a in agents]
    if not specs:
        raise ValueError("a deployment needs at least one agent")
    for name in [supervisor, *(s.name for s in specs)]:
        if not name or "/" in name or "\\" in name or name.startswith(".") or "\0" in name:
            raise ValueError(f"identity name {name!r} cannot name its files")
    acl_section = acl_config(specs, supervisor=supervisor, prefix=prefix)  # validates names
    _check_files(supervisor, [s.name for s in specs])
    out.mkdir(parents=True, exist_ok=True)
    held = [n for n in ("ca.pem", "ca-key.pem") if os.path.lexists(out / n)]
    if ca is None and held and not force:
        raise ValueError(
            f"{out} holds a certificate authority already ({', '.join(held)}): name it with "
            "--ca and --ca-key to add to that deployment, or pass --force to replace it "
            "(every identity it made then stops working)"
        )

    if ca is None:
        ca = CertificateAuthority.create()
        ca_cert, ca_key = ca.save(out)
    else:  # more identities of an existing deployment: its key is not copied
        ca_cert, ca_key = out / "ca.pem", Path(ca_key_path) if ca_key_path else None
        _write_cert(ca_cert, ca.cert)
    ca_cert = ca_cert.resolve()
    ep = endpoint(host, port)
    issued: list[str] = []

    def identity(name: str, server_hosts: Sequence[str] = ()) -> Identity:
        kept = _kept_identity(out, name, ca, server_hosts) if keep else None
        if kept is not None:
            return kept
        issued.append(name)
        return ca.issue(out, name, server_hosts=server_hosts, days=days)

    sup = identity(supervisor, [host])
    dep = Deployment(
        folder=out,
        ca_cert=ca_cert,
        ca_key=None if ca_key is None else ca_key.resolve(),
        endpoint=ep,
        supervisor=sup,
        supervisor_config=write_config(
            out / "supervisor.json5",
            listen_config(sup, ca_cert, [ep], acl=acl_section if acl else None),
            f"cep-supervisor: the supervisor ({supervisor}) listening on {ep}",
        ),
        supervisor_connect_config=write_config(
            out / "supervisor-connect.json5",
            connect_config(sup, ca_cert, [ep]),
            f"cep-supervisor: a further supervisor session ({supervisor}) connecting to {ep}",
        ),
    )
    for s in specs:
        ident = identity(s.name)
        dep.agents[s.name] = ident
        dep.agent_configs[s.name] = write_config(
            out / f"{s.name}.json5",
            connect_config(ident, ca_cert, [ep]),
            f"cep-supervisor: agent {s.name} connecting to {ep}",
        )
    dep.issued = issued
    return dep


# ----------------------------------------------------------------------------- command line
def parse_agent(text: str) -> AgentSpec:
    """`NAME` (every environment and batch group), `NAME:ENV,ENV` or `NAME:ENV,ENV:` (those
    environments, no batch groups), or `NAME:*:GROUP,GROUP` (every environment, those
    groups)."""
    name, sep, rest = text.partition(":")
    if not sep:
        return AgentSpec(name)
    envs, sep, groups = rest.partition(":")
    split = lambda t: tuple(x for x in t.split(",") if x)  # noqa: E731
    envs_t = split(envs) or ("*",)
    if not sep:  # NAME:ENVS: batch groups only for an agent of every environment
        return AgentSpec(name, envs_t, ("*",) if envs_t == ("*",) else ())
    return AgentSpec(name, envs_t, split(groups))
