"""Zenoh session configuration for the three MPC parties and for clients (UAVs).

Every connection is explicit: multicast scouting and gossip are off, so a node
talks only to the endpoints it was given and never to whatever answers on the
LAN.  Links are TLS with mutual authentication (``enable_mtls``) and server
name verification by default; plain TCP is built only when ``insecure=True``
and is logged as a warning.  ``transport/link/protocols`` is restricted to the
one scheme in use, so a TLS deployment cannot fall back to cleartext.

Topology: party i listens on its own endpoint and connects to parties j < i
(`party_mesh`), so each pair of parties has exactly one connector.  A client
is a *peer* without listeners that connects to all three parties directly
(`client_config`).  It is deliberately not a zenoh "client": a zenoh client
opens a session to one node only, which would then forward the messages meant
for the other two parties, i.e. one party would see two parties' shares.

Config keys (zenoh 1.10; checked against the schema of the installed
eclipse-zenoh 1.10.2, which rejects unknown keys, and against
DEFAULT_CONFIG.json5 / https://zenoh.io/docs/manual/tls):

  mode                                   "peer"
  listen/endpoints, connect/endpoints    explicit "<tls|tcp>/<host>:<port>" lists
  listen/exit_on_failure                 true: a party that cannot bind fails at start
  connect/timeout_ms, exit_on_failure    -1 / false: keep retrying peers not up yet
  connect/retry/{period_init_ms, period_max_ms, period_increase_factor}
  scouting/multicast/enabled             false
  scouting/gossip/enabled                false
  adminspace/enabled                     false
  transport/link/protocols               ["tls"] (or ["tcp"] when insecure)
  transport/link/tls/{root_ca_certificate, listen_certificate, listen_private_key,
      connect_certificate, connect_private_key, enable_mtls, verify_name_on_connect,
      close_link_on_expiration}
  transport/link/tx/{batch_size, lease, keep_alive}
  transport/link/tx/queue/size/{data, data_high}
  transport/link/tx/queue/congestion_control/block/wait_before_close   (microseconds)
  transport/link/rx/{buffer_size, max_message_size}
  transport/shared_memory/enabled        false by default (see LinkTuning)
  access_control                         inserted verbatim when given (extension point)
  low_pass_filter                        [{id, flows: ["ingress"], messages: ["put"], key_exprs, size_limit}]:
                                         zenoh drops a put on those keys whose payload exceeds size_limit bytes
                                         (NodeSettings.ingress_size_limits; the parties bound UAV requests)

Message sizes.  `transport/link/rx/max_message_size` is one limit for every link of a
session, so a party's (whose one listener takes both the other parties and the UAVs)
stays at the engine's frame bound (`protocol.mpc.framing.MAX_PAYLOAD_BYTES` plus a
header): that is what party-to-party frames are allowed (the largest frame of a batch of
up to 256 requests of the served model was not measured, so the engine's bound is kept).
A UAV's requests are bounded far tighter, per key: the daemon sizes `ingress_size_limits`
on its request keys from its largest legitimate request (parties.daemon, protocol.net.messages.request_bytes_bound).

The tuning defaults are the measured best of protocol/net/zenoh_transport.py's
module docstring.
"""

from __future__ import annotations

import copy
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.mpc import framing
from protocol.mpc.transport import NUM_PARTIES

log = logging.getLogger(__name__)

_ADDRESS = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")
_SCHEMES = ("tls", "tcp")
_CERT_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of one node for zenoh's TLS links (paths, read by zenoh at open time).

    The listen pair is the certificate presented to nodes that connect to this
    one; the connect pair is presented when this node connects out (mTLS).  A
    party usually uses one certificate for both: see `TlsFiles.single`.
    """

    root_ca_certificate: Path
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    connect_certificate: Path | None = None
    connect_private_key: Path | None = None
    enable_mtls: bool = True
    verify_name_on_connect: bool = True
    close_link_on_expiration: bool = True

    @classmethod
    def single(
        cls, root_ca_certificate: Path | str, certificate: Path | str, private_key: Path | str, **kw: Any
    ) -> TlsFiles:
        """One certificate and key used both to listen and to connect."""
        cert, key = Path(certificate), Path(private_key)
        return cls(Path(root_ca_certificate), cert, key, cert, key, **kw)

    def json(self, *, listens: bool) -> dict[str, Any]:
        if listens and (self.listen_certificate is None or self.listen_private_key is None):
            raise ValueError("a node that listens over TLS needs listen_certificate and listen_private_key")
        if self.enable_mtls and (self.connect_certificate is None or self.connect_private_key is None):
            raise ValueError("mutual TLS needs connect_certificate and connect_private_key")
        out: dict[str, Any] = {
            "root_ca_certificate": str(self.root_ca_certificate),
            "enable_mtls": self.enable_mtls,
            "verify_name_on_connect": self.verify_name_on_connect,
            "close_link_on_expiration": self.close_link_on_expiration,
        }
        for name in ("listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key"):
            value = getattr(self, name)
            if value is not None and (listens or name.startswith("connect")):
                out[name] = str(value)
        return out


@dataclass(frozen=True)
class LinkTuning:
    """Transport parameters (defaults: the measured best, see protocol/net/zenoh_transport.py).

    batch_size is zenoh's maximum (a u16); larger messages are fragmented.
    max_message_size (the receiver's defragmentation limit; larger messages
    are dropped) is exactly the largest frame protocol.mpc.framing accepts.
    queue_size_data = 16 (zenoh's maximum, default 2) batches per priority
    queue measured 1.3-1.5x faster for 1 MiB frames.  lease_ms: a silent peer
    (hung host, cut cable) is declared gone after this long, which is what
    turns into PeerLost; a killed process is seen at once (TCP close).
    block_wait_before_close_us: a BLOCK publisher whose queue cannot progress
    for this long closes the link (zenoh default 5 s; raised so a busy peer
    is not mistaken for a dead one).  shared_memory stays off: the parties
    are meant to run on different hosts, and same-host SHM segments would
    widen who can read a share.
    """

    batch_size: int = 65535
    queue_size_data: int = 16
    rx_buffer_size: int = 65535
    max_message_size: int = framing.HEADER_BYTES + framing.MAX_PAYLOAD_BYTES
    lease_ms: int = 5000
    keep_alive: int = 4
    block_wait_before_close_us: int = 30_000_000
    shared_memory: bool = False
    socket_buffer_bytes: int | None = None

    def json(self) -> dict[str, Any]:
        if not 1024 <= self.batch_size <= 65535:
            raise ValueError("batch_size must be within 1024..65535 (zenoh encodes it as a u16)")
        out: dict[str, Any] = {
            "tx": {
                "batch_size": self.batch_size,
                "lease": self.lease_ms,
                "keep_alive": self.keep_alive,
                "queue": {
                    "size": {"data": self.queue_size_data, "data_high": self.queue_size_data},
                    "congestion_control": {"block": {"wait_before_close": self.block_wait_before_close_us}},
                },
            },
            "rx": {"buffer_size": self.rx_buffer_size, "max_message_size": self.max_message_size},
        }
        if self.socket_buffer_bytes is not None:
            out["tcp"] = {"so_sndbuf": self.socket_buffer_bytes, "so_rcvbuf": self.socket_buffer_bytes}
        return out


@dataclass(frozen=True)
class NodeSettings:
    """Network settings of one node (a party or a client), before they become a zenoh.Config.

    Addresses are "host:port" (the scheme is added from `tls`/`insecure`) or
    full "tls/host:port" endpoints; "tcp/..." endpoints need insecure=True.
    `access_control` is inserted verbatim under "access_control" (zenoh ACL
    rules, subjects and policies; built elsewhere).  `extra` maps zenoh config
    paths ("a/b/c") to values inserted last, for anything not modelled here.
    """

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    tls: TlsFiles | None = None
    insecure: bool = False
    tuning: LinkTuning = field(default_factory=LinkTuning)
    connect_retry_ms: tuple[int, int] = (200, 1000)
    access_control: dict[str, Any] | None = None
    extra: dict[str, Any] | None = None
    name: str = "node"
    ingress_size_limits: tuple[tuple[str, int], ...] = ()
    """(key expression, bytes): incoming puts on those keys with a larger payload are dropped by zenoh."""

    @property
    def scheme(self) -> str:
        return "tcp" if self.tls is None else "tls"

    def endpoint(self, address: str) -> str:
        return _endpoint(address, self.scheme)


def _endpoint(address: str, scheme: str) -> str:
    head, sep, rest = address.partition("/")
    if sep:
        if head not in _SCHEMES:
            raise ValueError(f"unsupported endpoint scheme '{head}' in {address!r} (use tls/ or tcp/)")
        if head != scheme:
            raise ValueError(f"endpoint {address!r} does not match the configured transport ({scheme}/)")
        address = rest
    if not _ADDRESS.match(address) or not 0 < int(address.rsplit(":", 1)[1]) < 65536:
        raise ValueError(f"expected host:port, got {address!r}")
    return f"{scheme}/{address}"


def settings_json(settings: NodeSettings) -> dict[str, Any]:
    """The zenoh JSON5 document (as a dict) for `settings`."""
    if settings.tls is None and not settings.insecure:
        raise ValueError(f"{settings.name}: TLS files are required (pass insecure=True for plain TCP in tests)")
    if settings.tls is not None and settings.insecure:
        raise ValueError(f"{settings.name}: insecure=True contradicts the TLS files given")
    if settings.insecure:
        log.warning("%s: zenoh links are plain TCP (insecure=True): shares cross the network unencrypted",
                    settings.name)
    link: dict[str, Any] = {"protocols": [settings.scheme], **settings.tuning.json()}
    if settings.tls is not None:
        link["tls"] = settings.tls.json(listens=bool(settings.listen))
        link["tls"].update(link.pop("tcp", {}))  # socket buffer sizes of TLS links live under tls/
    init_ms, max_ms = settings.connect_retry_ms
    doc: dict[str, Any] = {
        "mode": "peer",
        "listen": {"endpoints": [settings.endpoint(a) for a in settings.listen], "exit_on_failure": True},
        "connect": {
            "endpoints": [settings.endpoint(a) for a in settings.connect],
            "timeout_ms": -1,
            "exit_on_failure": False,
            "retry": {"period_init_ms": init_ms, "period_max_ms": max_ms, "period_increase_factor": 2},
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        "transport": {"link": link, "shared_memory": {"enabled": settings.tuning.shared_memory}},
    }
    if settings.access_control is not None:
        doc["access_control"] = copy.deepcopy(settings.access_control)
    if settings.ingress_size_limits:
        doc["low_pass_filter"] = [
            {"id": f"size-limit-{k}", "flows": ["ingress"], "messages": ["put"], "key_exprs": [key_expr],
             "size_limit": int(limit)}
            for k, (key_expr, limit) in enumerate(settings.ingress_size_limits)]
    return doc


def build_config(settings: NodeSettings):
    """A zenoh.Config for `settings` (zenoh validates every key)."""
    import zenoh

    config = zenoh.Config.from_json5(json.dumps(settings_json(settings)))
    for path, value in (settings.extra or {}).items():
        config.insert_json5(path, json.dumps(value))
    return config


# -- the three parties and their clients -------------------------------------
def party_settings(
    party: int,
    addresses: list[str] | tuple[str, ...],
    *,
    tls: TlsFiles | None = None,
    insecure: bool = False,
    bind: str | None = None,
    **kw: Any,
) -> NodeSettings:
    """Settings of party `party` in the mesh where party k listens on addresses[k].

    Party i connects to the parties j < i only, so each pair has one link and
    no simultaneous-open race.  `bind` overrides the listen address (e.g.
    "0.0.0.0:7447" behind NAT while peers dial the public address).
    """
    if party not in range(NUM_PARTIES):
        raise ValueError(f"party index must be 0, 1 or 2, got {party}")
    if len(addresses) != NUM_PARTIES:
        raise ValueError(f"need {NUM_PARTIES} party addresses, got {len(addresses)}")
    return NodeSettings(
        listen=(bind or addresses[party],),
        connect=tuple(addresses[j] for j in range(party)),
        tls=tls,
        insecure=insecure,
        name=f"party{party}",
        **kw,
    )


def party_config(party: int, addresses: list[str] | tuple[str, ...], **kw: Any):
    """zenoh.Config of party `party` (see `party_settings`)."""
    return build_config(party_settings(party, addresses, **kw))


def client_settings(
    addresses: list[str] | tuple[str, ...],
    *,
    tls: TlsFiles | None = None,
    insecure: bool = False,
    name: str = "client",
    **kw: Any,
) -> NodeSettings:
    """Settings of a client (UAV): a listener-less peer with a direct link to each party."""
    if len(addresses) != NUM_PARTIES:
        raise ValueError(f"need {NUM_PARTIES} party addresses, got {len(addresses)}")
    return NodeSettings(listen=(), connect=tuple(addresses), tls=tls, insecure=insecure, name=name, **kw)


def client_config(addresses: list[str] | tuple[str, ...], **kw: Any):
    """zenoh.Config of a client connecting to the three parties (see `client_settings`)."""
    return build_config(client_settings(addresses, **kw))


# -- a throw-away PKI for tests and local benchmarks ---------------------------
def write_dev_pki(
    directory: Path | str,
    names: list[str] | tuple[str, ...],
    *,
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1"),
    days: int = 2,
) -> tuple[Path, dict[str, tuple[Path, Path]]]:
    """Write a fresh CA and one ECDSA P-256 certificate per name (CN = name) into `directory`.

    Only for tests and loopback benchmarks (the deployment PKI is separate);
    the CA key is discarded once the certificates are signed.  Every certificate carries `hosts` as subject alternative
    names (so verify_name_on_connect holds on loopback) and both serverAuth and
    clientAuth usages (a party listens and connects).  Returns the CA
    certificate path and {name: (certificate path, private key path)}.
    """
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    validity = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days))

    def pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
        return key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "privswarm dev CA")])
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(validity[0])
        .not_valid_after(validity[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .sign(ca_key, hashes.SHA256())
    )
    ca_path = out / "ca.pem"
    ca_path.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    sans: list[x509.GeneralName] = []
    for host in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    issued: dict[str, tuple[Path, Path]] = {}
    for name in names:
        if not _CERT_NAME.match(name):
            raise ValueError(f"certificate name must be [A-Za-z0-9_-]+, got {name!r}")
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(validity[0])
            .not_valid_after(validity[1])
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        cert_path, key_path = out / f"{name}.pem", out / f"{name}-key.pem"
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        key_path.write_bytes(pem_key(key))
        key_path.chmod(0o600)
        issued[name] = (cert_path, key_path)
    return ca_path, issued
