"""Deployment PKI: one private CA per deployment, one key and certificate per party and per UAV.

`init_deployment` writes this tree (``privswarm keys init DIR`` calls it)::

    DIR/ca.pem                  CA certificate (public; every node needs it as its trust root)
    DIR/ca-key.pem              CA private key, mode 0600 (move it offline once the tree is issued)
    DIR/deployment.json         deployment id, roles, creation time, CA SHA-256 fingerprint, SANs
    DIR/<role>/cert.pem         role certificate, CN = role name
    DIR/<role>/key.pem          role private key, mode 0600, PKCS#8 PEM, unencrypted

Roles: ``operator-station-0``, ``operator-station-1``, ``compute-server`` (party indices 0, 1, 2)
and ``uav-0`` ... ``uav-<N-1>``.

Certificate profile, chosen for rustls/webpki (what zenoh's TLS link is built on):

* EC P-256 keys, ECDSA-SHA256 signatures, X.509 v3, serials from ``x509.random_serial_number()``.
* CA: self-signed, CN ``privswarm-ca-<deployment id>``, BasicConstraints CA=true path_length=0
  (critical), KeyUsage keyCertSign+cRLSign (critical), SubjectKeyIdentifier.
* Role certificates: CN = role name, SubjectAlternativeName DNS = role name, ``localhost`` and any
  host names given for the role, IP = 127.0.0.1 plus any given host that parses as an IP address;
  ExtendedKeyUsage serverAuth+clientAuth (a zenoh peer both listens and connects), BasicConstraints
  CA=false (critical), KeyUsage digitalSignature (critical), SubjectKeyIdentifier and
  AuthorityKeyIdentifier.

Guidance for whoever writes the zenoh configuration (this module writes no zenoh config).
What the public sources say, for zenoh 1.x:

* Config keys, section ``transport/link/tls`` (DEFAULT_CONFIG.json5 of eclipse-zenoh/zenoh,
  https://github.com/eclipse-zenoh/zenoh/blob/main/DEFAULT_CONFIG.json5, read at commit
  b6cb64a8f74886a2ff61619e8b7ca1fc7249223d):

  - ``root_ca_certificate``: path of the CA certificate that validates the other side
    (here ``DIR/ca.pem``);
  - ``listen_private_key`` / ``listen_certificate``: key and certificate of the listening side
    (here ``DIR/<role>/key.pem`` and ``DIR/<role>/cert.pem``);
  - ``enable_mtls`` (default false): mutual TLS, i.e. the listener demands a client certificate;
  - ``connect_private_key`` / ``connect_certificate``: key and certificate presented when
    connecting (the same role files: the certificates carry serverAuth and clientAuth);
  - ``verify_name_on_connect`` (default true): check the certificate against the host name of the
    connect endpoint; false disregards the names (the documented risk is that any cert from the CA
    passes);
  - ``close_link_on_expiration`` (default false, since zenoh 1.0.3 according to
    https://zenoh.io/docs/manual/tls): close the link when the remote certificate chain expires;
  - also ``so_rcvbuf`` / ``so_sndbuf``; ``transport/link/protocols`` (e.g. ``["tls"]``) restricts
    the protocols that are accepted and opened; endpoints are written ``tls/<host>:<port>``.
  - Each of the path keys has an inline ``*_base64`` variant (``root_ca_certificate_base64``,
    ``listen_private_key_base64``, ``listen_certificate_base64``, ``connect_private_key_base64``,
    ``connect_certificate_base64``); giving both forms of a key is a configuration error
    (io/zenoh-links/zenoh-link-tls/src/utils.rs in eclipse-zenoh/zenoh, read at commit
    06e7c3c41b9ef544f34e8afc8e7a9446e63395a4).
  - Older zenoh (0.x) used ``server_private_key``, ``server_certificate``, ``client_auth``,
    ``client_private_key``, ``client_certificate`` and ``server_name_verification`` instead; the
    1.x DEFAULT_CONFIG.json5 lists only the names above, and older copies of
    https://zenoh.io/docs/manual/tls still show the old ones. Use the 1.x names.

* Behaviour of zenoh-link-tls (src/utils.rs, same repository and commit):

  - with ``enable_mtls`` the listener needs ``root_ca_certificate`` ("Missing root certificates
    while mTLS is enabled"), checks client certificates with rustls ``WebPkiClientVerifier``, and
    both sides are restricted to TLS 1.3;
  - the connecting side trusts the bundled Mozilla/webpki roots *plus* ``root_ca_certificate``,
    so with ``verify_name_on_connect`` false any publicly trusted certificate would pass too;
    leave it true and connect to names or IPs that are in the peer's SAN (the role name, a host
    name given to ``init_deployment(hosts=...)``, ``localhost`` or 127.0.0.1);
  - the server name is the endpoint address up to its first ``:``, so a bracketed IPv6 endpoint
    does not give a usable name: use DNS names or IPv4 addresses;
  - private keys are read as PKCS#1 RSA, then PKCS#8, then SEC1 EC PEM: PKCS#8 (written here)
    works.

* webpki matches names against the SubjectAltName only, never the CN
  (https://github.com/briansmith/webpki/issues/11), hence the SANs; yet zenoh reads the peer's CN
  as its identity, and zenoh 1.7.2 panicked on a certificate without CN
  (https://github.com/eclipse-zenoh/zenoh/issues/2400). The CN is also what zenoh 1.x access
  control matches: ``access_control.subjects[].cert_common_names`` in the example config of
  https://zenoh.io/docs/manual/access-control (hence CN = role name, usable directly in ACLs).

Checked by hand once (script not kept; no zenoh test here, tests/protocol/test_pki.py does not import
zenoh): with eclipse-zenoh 1.10.2, two peers configured with exactly the keys above
(``enable_mtls`` and ``verify_name_on_connect`` true, ``transport/link/protocols`` ``["tls"]``)
exchanged a put over ``tls/127.0.0.1:<port>`` and ``tls/localhost:<port>``. A peer holding a
`make_foreign_ca_cert` certificate (and trusting only the foreign CA) got no session (in
that setup each side distrusts the other's CA; the ssl tests check each direction alone), and
neither did a connect to an address missing from the SAN (127.0.0.2). The tests run a
mutual-TLS 1.3 handshake with Python's ssl module (OpenSSL) and a webpki-style path validation
with ``cryptography.x509.verification``.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import ipaddress
import json
import os
import re
import secrets
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

OPERATOR_STATION_0 = "operator-station-0"
OPERATOR_STATION_1 = "operator-station-1"
COMPUTE_SERVER = "compute-server"
PARTY_ROLES: tuple[str, str, str] = (OPERATOR_STATION_0, OPERATOR_STATION_1, COMPUTE_SERVER)
"""The three MPC parties, in party index order."""

CA_CERT_FILE = "ca.pem"
CA_KEY_FILE = "ca-key.pem"
MANIFEST_FILE = "deployment.json"
CERT_FILE = "cert.pem"
KEY_FILE = "key.pem"

MANIFEST_FORMAT = 1
ORGANIZATION = "PrivLLMSwarm"
ALWAYS_DNS = ("localhost",)
ALWAYS_IP = ("127.0.0.1",)
CLOCK_SKEW = dt.timedelta(minutes=5)
"""Certificates are valid from this long before their issue time, for peers with slightly late clocks."""

_UAV_RE = re.compile(r"uav-(0|[1-9][0-9]*)")
_DNS_LABEL_RE = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


class PkiError(Exception):
    """The PKI could not be created or loaded, or a certificate failed verification."""


def uav_name(i: int) -> str:
    """Role name of UAV number `i` (``uav-<i>``)."""
    if isinstance(i, bool) or not isinstance(i, int) or i < 0:
        raise PkiError(f"UAV index must be a non-negative integer, got {i!r}")
    return f"uav-{i}"


def is_role_name(name: str) -> bool:
    """True for a party role or a ``uav-<i>`` name."""
    return name in PARTY_ROLES or _UAV_RE.fullmatch(name) is not None


def deployment_roles(uav_count: int) -> tuple[str, ...]:
    """All roles of a deployment with `uav_count` UAVs: the parties in index order, then the UAVs."""
    if isinstance(uav_count, bool) or not isinstance(uav_count, int) or uav_count < 0:
        raise PkiError(f"uav_count must be a non-negative integer, got {uav_count!r}")
    return PARTY_ROLES + tuple(uav_name(i) for i in range(uav_count))


@dataclass(frozen=True)
class RoleKeys:
    """Where one role's certificate and private key are."""

    role: str
    cert: Path
    key: Path


@dataclass(frozen=True)
class DeploymentKeys:
    """Paths of a deployment's PKI files (never the key contents)."""

    directory: Path
    deployment_id: str
    ca_cert: Path
    ca_key: Path | None
    """None when ``ca-key.pem`` is not present (e.g. moved offline after issuing)."""
    manifest: Path
    roles: Mapping[str, RoleKeys]
    """Role name to its files, parties first in index order, then UAVs in index order."""

    def role(self, name: str) -> RoleKeys:
        try:
            return self.roles[name]
        except KeyError:
            raise PkiError(f"role {name!r} is not part of deployment {self.deployment_id}") from None

    def cert_path(self, name: str) -> Path:
        return self.role(name).cert

    def key_path(self, name: str) -> Path:
        return self.role(name).key

    @property
    def party_roles(self) -> tuple[str, ...]:
        return tuple(r for r in self.roles if r in PARTY_ROLES)

    @property
    def uav_roles(self) -> tuple[str, ...]:
        return tuple(r for r in self.roles if r not in PARTY_ROLES)

    def files(self) -> list[Path]:
        """Every file of the deployment: CA certificate, CA key (if present), manifest, role files."""
        out = [self.ca_cert]
        if self.ca_key is not None:
            out.append(self.ca_key)
        out.append(self.manifest)
        for keys in self.roles.values():
            out.extend((keys.cert, keys.key))
        return out


@dataclass(frozen=True)
class ForeignIdentity:
    """Files written by `make_foreign_ca_cert`: a CA outside the deployment and a role cert it signed."""

    role: str
    ca_cert: Path
    cert: Path
    key: Path


# --------------------------------------------------------------------------------------------------
# Generation


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        encoding=serialization.Encoding.PEM,
        format=serialization.PrivateFormat.PKCS8,
        encryption_algorithm=serialization.NoEncryption(),
    )


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _fingerprint(cert: x509.Certificate) -> str:
    return cert.fingerprint(hashes.SHA256()).hex()


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0)


def _make_ca(
    common_name: str, not_before: dt.datetime, not_after: dt.datetime, subject: x509.Name | None = None
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    if subject is None:
        subject = x509.Name(
            [
                x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                x509.NameAttribute(NameOID.COMMON_NAME, common_name),
            ]
        )
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _split_hosts(role: str, hosts: Iterable[str]) -> tuple[list[str], list[str]]:
    """DNS names and IP addresses (as text) for `role`'s SAN, in order, without duplicates."""
    dns: list[str] = []
    ips: list[str] = []
    for entry in (role, *ALWAYS_DNS, *ALWAYS_IP, *hosts):
        if not isinstance(entry, str) or not entry.strip():
            raise PkiError(f"host name for {role} must be a non-empty string, got {entry!r}")
        name = entry.strip()
        try:
            ip = ipaddress.ip_address(name)
        except ValueError:
            pass
        else:
            if str(ip) not in ips:
                ips.append(str(ip))
            continue
        name = name.lower().rstrip(".")
        labels = name.split(".")
        if len(name) > 253 or not all(_DNS_LABEL_RE.fullmatch(label) for label in labels):
            raise PkiError(
                f"host name {entry!r} for {role} is neither an IP address nor a valid DNS name "
                "(letters, digits and '-' in dot-separated labels; no wildcards)"
            )
        if name not in dns:
            dns.append(name)
    return dns, ips


def _make_role_cert(
    role: str,
    dns_names: list[str],
    ip_addresses: list[str],
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    not_before: dt.datetime,
    not_after: dt.datetime,
    deployment_id: str,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"deployment {deployment_id}"),
            x509.NameAttribute(NameOID.COMMON_NAME, role),
        ]
    )
    san = [x509.DNSName(n) for n in dns_names] + [x509.IPAddress(ipaddress.ip_address(a)) for a in ip_addresses]
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def read_private_text(path: Path, error: type[Exception], missing: str) -> str:
    """The stripped ASCII text of a key file only its owner may access; `error` with a fix-it message otherwise
    (`missing` when it does not exist)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        raise error(missing) from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{path} is not a regular file")
    if st.st_mode & 0o077:
        raise error(f"{path} is accessible by group or others (mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
    return path.read_bytes().decode("ascii", errors="replace").strip()


def write_private_file(path: Path, data: bytes, mode: int) -> None:
    """Write `data` to `path` atomically; the file has `mode` (less the umask) from its creation on.

    The content goes to a fresh temporary file in the same directory, created by ``os.open`` with
    O_CREAT|O_EXCL and `mode`, then renamed over `path`: a private key is never readable by others,
    not even for an instant, and an existing file with wider permissions is replaced, not reused.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            fd = os.open(tmp, flags, mode)
        except FileExistsError:
            continue
        break
    else:  # pragma: no cover - 100 collisions of 64 random bits
        raise PkiError(f"could not create a temporary file next to {path}")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def init_deployment(
    directory: Path,
    uav_count: int,
    hosts: dict[str, list[str]] | None = None,
    validity_days: int = 365,
    overwrite: bool = False,
) -> DeploymentKeys:
    """Create a deployment CA and one key + certificate per party and per UAV under `directory`.

    `hosts` maps a role name to extra host names or IP addresses to put in its certificate's SAN
    (the names peers will use in their ``tls/<host>:<port>`` endpoints). Refuses to touch a
    directory that already has a ``ca.pem`` unless `overwrite`. Returns the paths written.
    """
    directory = Path(directory)
    roles = deployment_roles(uav_count)
    if isinstance(validity_days, bool) or not isinstance(validity_days, int) or validity_days < 1:
        raise PkiError(f"validity_days must be a positive integer, got {validity_days!r}")
    hosts = dict(hosts or {})
    unknown = sorted(set(hosts) - set(roles))
    if unknown:
        raise PkiError(
            f"hosts given for unknown role(s) {', '.join(unknown)}; roles of this deployment: "
            f"{', '.join(PARTY_ROLES)} and uav-0..uav-{uav_count - 1}"
            if uav_count
            else f"hosts given for unknown role(s) {', '.join(unknown)}; roles: {', '.join(roles)}"
        )
    for role, names in hosts.items():
        if isinstance(names, str):
            raise PkiError(f"hosts[{role!r}] must be a list of host names, not a string")
    if directory.exists() and not directory.is_dir():
        raise PkiError(f"{directory} exists and is not a directory")
    if (directory / CA_CERT_FILE).exists() and not overwrite:
        raise PkiError(
            f"{directory / CA_CERT_FILE} already exists: {directory} already holds a deployment PKI. "
            "Refusing to replace it (every node would have to be re-provisioned); pass overwrite=True "
            "(CLI: --overwrite) to issue a new CA and new keys anyway."
        )

    deployment_id = secrets.token_hex(8)
    now = _now()
    not_before = now - CLOCK_SKEW
    not_after = now + dt.timedelta(days=validity_days)
    ca_key, ca_cert = _make_ca(f"privswarm-ca-{deployment_id}", not_before, not_after)

    # Generate everything in memory first, then write; ca.pem goes last, so an interrupted run
    # leaves no ca.pem and can simply be run again.
    role_material: dict[str, tuple[bytes, bytes]] = {}
    sans: dict[str, dict[str, list[str]]] = {}
    for role in roles:
        dns_names, ip_addresses = _split_hosts(role, hosts.get(role, []))
        key, cert = _make_role_cert(
            role, dns_names, ip_addresses, ca_key, ca_cert, not_before, not_after, deployment_id
        )
        role_material[role] = (_cert_pem(cert), _key_pem(key))
        sans[role] = {"dns": dns_names, "ip": ip_addresses}

    manifest = {
        "format": MANIFEST_FORMAT,
        "deployment_id": deployment_id,
        "created_at": now.isoformat(),
        "not_valid_after": not_after.isoformat(),
        "ca_common_name": f"privswarm-ca-{deployment_id}",
        "ca_fingerprint_sha256": _fingerprint(ca_cert),
        "party_roles": list(PARTY_ROLES),
        "uav_roles": list(roles[len(PARTY_ROLES) :]),
        "roles": list(roles),
        "subject_alt_names": sans,
        "files": {
            "ca_cert": CA_CERT_FILE,
            "ca_key": CA_KEY_FILE,
            "roles": {r: {"cert": f"{r}/{CERT_FILE}", "key": f"{r}/{KEY_FILE}"} for r in roles},
        },
    }

    directory.mkdir(parents=True, exist_ok=True)
    for role, (cert_pem, key_pem) in role_material.items():
        (directory / role).mkdir(exist_ok=True)
        write_private_file(directory / role / KEY_FILE, key_pem, 0o600)
        write_private_file(directory / role / CERT_FILE, cert_pem, 0o644)
    write_private_file(directory / CA_KEY_FILE, _key_pem(ca_key), 0o600)
    write_private_file(directory / MANIFEST_FILE, (json.dumps(manifest, indent=2) + "\n").encode(), 0o644)
    write_private_file(directory / CA_CERT_FILE, _cert_pem(ca_cert), 0o644)
    return _deployment_keys(directory, deployment_id, roles)


def _deployment_keys(directory: Path, deployment_id: str, roles: Iterable[str]) -> DeploymentKeys:
    ca_key = directory / CA_KEY_FILE
    return DeploymentKeys(
        directory=directory,
        deployment_id=deployment_id,
        ca_cert=directory / CA_CERT_FILE,
        ca_key=ca_key if ca_key.exists() else None,
        manifest=directory / MANIFEST_FILE,
        roles={r: RoleKeys(r, directory / r / CERT_FILE, directory / r / KEY_FILE) for r in roles},
    )


def load_deployment(directory: Path, *, verify: bool = False, role: str | None = None) -> DeploymentKeys:
    """The paths of the deployment under `directory`, checking that its files are all there.

    Checks that ``ca.pem`` is the CA recorded in ``deployment.json`` (SHA-256 fingerprint). With
    `verify`, also checks every role certificate with `verify_role_certificate`. ``ca-key.pem`` is
    optional (``DeploymentKeys.ca_key`` is None without it).  With `role`, only that role's files are
    required (and verified): a node given only its own entry (``ca.pem``, ``deployment.json`` and
    ``<role>/``, as each container of the compose deployment is) loads it; the other roles' paths are
    still listed, from the manifest, but need not exist.
    """
    directory = Path(directory)
    manifest_path = directory / MANIFEST_FILE
    ca_path = directory / CA_CERT_FILE
    if not directory.is_dir():
        raise PkiError(f"no deployment PKI at {directory}: not a directory (run `privswarm keys init {directory}`)")
    if not manifest_path.is_file():
        raise PkiError(f"no deployment PKI at {directory}: {manifest_path} is missing")
    try:
        manifest = json.loads(manifest_path.read_text())
        deployment_id = manifest["deployment_id"]
        roles = manifest["roles"]
        fingerprint = manifest["ca_fingerprint_sha256"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PkiError(f"{manifest_path} is not a valid deployment manifest: {exc}") from exc
    if not isinstance(roles, list) or not all(isinstance(r, str) and is_role_name(r) for r in roles):
        raise PkiError(f"{manifest_path}: 'roles' must be a list of role names")
    missing_parties = [r for r in PARTY_ROLES if r not in roles]
    if missing_parties:
        raise PkiError(f"{manifest_path}: party role(s) {', '.join(missing_parties)} missing from 'roles'")

    keys = _deployment_keys(directory, deployment_id, roles)
    if role is not None and role not in keys.roles:
        raise PkiError(f"role {role!r} is not part of deployment {deployment_id} (roles: {', '.join(roles)})")
    needed = [keys.roles[role]] if role is not None else list(keys.roles.values())
    missing = [p for p in [keys.ca_cert] + [f for r in needed for f in (r.cert, r.key)] if not p.is_file()]
    if missing:
        shown = ", ".join(str(p.relative_to(directory)) for p in missing[:8])
        more = f" and {len(missing) - 8} more" if len(missing) > 8 else ""
        raise PkiError(f"deployment {deployment_id} at {directory} is incomplete: missing {shown}{more}")

    ca_pem = ca_path.read_bytes()
    ca_cert = _load_cert(ca_pem, "CA certificate")
    if _fingerprint(ca_cert) != fingerprint:
        raise PkiError(
            f"{ca_path} is not the CA of deployment {deployment_id} (SHA-256 fingerprint "
            f"{_fingerprint(ca_cert)}, manifest says {fingerprint})"
        )
    if verify:
        for files in needed:
            verify_role_certificate(ca_pem, files.cert.read_bytes(), files.role)
    return keys


# --------------------------------------------------------------------------------------------------
# Verification


def _load_cert(pem: bytes, what: str) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(pem)
    except (ValueError, TypeError) as exc:
        raise PkiError(f"{what} is not a PEM X.509 certificate: {exc}") from exc


def _common_names(cert: x509.Certificate) -> list[str]:
    return [str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]


def verify_role_certificate(
    ca_pem: bytes, cert_pem: bytes, expected_role: str, *, now: dt.datetime | None = None
) -> None:
    """Check that `cert_pem` is a valid certificate of `expected_role` issued by the CA `ca_pem`.

    Raises `PkiError` if the certificate is not signed by that CA, if it or the CA is expired or
    not yet valid (at `now`, default the current time), if its CN is not `expected_role`, if it
    is itself a CA, or if it fails a webpki-style path validation (SAN holding the role name,
    serverAuth and clientAuth extended key usages) done with ``cryptography.x509.verification``.
    """
    ca = _load_cert(ca_pem, "CA certificate")
    cert = _load_cert(cert_pem, f"certificate for {expected_role}")
    when = (now or dt.datetime.now(dt.timezone.utc)).astimezone(dt.timezone.utc)

    try:
        ca_bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    except x509.ExtensionNotFound:
        ca_bc = None
    if ca_bc is None or not ca_bc.ca:
        raise PkiError(f"CA certificate {ca.subject.rfc4514_string()} is not a CA (BasicConstraints CA=false)")

    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as exc:
        raise PkiError(
            f"certificate {cert.subject.rfc4514_string()} is not signed by CA {ca.subject.rfc4514_string()} "
            f"(fingerprint {_fingerprint(ca)}): {str(exc) or 'signature does not verify'}"
        ) from exc

    for what, c in (("CA certificate", ca), (f"certificate for {expected_role}", cert)):
        if when < c.not_valid_before_utc:
            raise PkiError(f"{what} is not valid yet: valid from {c.not_valid_before_utc.isoformat()}")
        if when > c.not_valid_after_utc:
            raise PkiError(f"{what} has expired: valid until {c.not_valid_after_utc.isoformat()}")

    cns = _common_names(cert)
    if cns != [expected_role]:
        got = ", ".join(cns) if cns else "no CN"
        raise PkiError(f"certificate is for {got}, expected CN={expected_role}")

    try:
        bc = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
    except x509.ExtensionNotFound:
        bc = None
    if bc is not None and bc.ca:
        raise PkiError(f"certificate for {expected_role} is a CA certificate; a role certificate must have CA=false")

    # A full path validation as a TLS peer does it (SAN, EKU, key usage, chain), as server then client.
    store = Store([ca])
    try:
        server = PolicyBuilder().store(store).time(when).build_server_verifier(x509.DNSName(expected_role))
        server.verify(cert, [])
        PolicyBuilder().store(store).time(when).build_client_verifier().verify(cert, [])
    except (VerificationError, ValueError) as exc:
        raise PkiError(f"certificate for {expected_role} fails TLS path validation: {exc}") from exc


# --------------------------------------------------------------------------------------------------
# Test helper


def make_foreign_ca_cert(directory: Path, role: str, *, impersonate_ca: bytes | None = None) -> ForeignIdentity:
    """Create a CA outside any deployment and a certificate for `role` signed by it, in `directory`.

    For tests that prove a peer holding a certificate from another CA is rejected. Writes
    ``foreign-ca.pem``, ``foreign-<role>-cert.pem`` and ``foreign-<role>-key.pem`` (mode 0600), so
    it can share a directory with a real deployment without touching it. With `impersonate_ca`
    (a CA certificate PEM), the foreign CA copies that CA's subject name, so that a check which
    compared only names (and not signatures) would be fooled.
    """
    directory = Path(directory)
    if not is_role_name(role):
        raise PkiError(f"{role!r} is not a role name")
    subject = _load_cert(impersonate_ca, "CA certificate to impersonate").subject if impersonate_ca else None
    foreign_id = secrets.token_hex(8)
    now = _now()
    not_before, not_after = now - CLOCK_SKEW, now + dt.timedelta(days=30)
    ca_key, ca_cert = _make_ca(f"privswarm-ca-{foreign_id}", not_before, not_after, subject=subject)
    dns_names, ip_addresses = _split_hosts(role, [])
    key, cert = _make_role_cert(role, dns_names, ip_addresses, ca_key, ca_cert, not_before, not_after, foreign_id)
    out = ForeignIdentity(
        role=role,
        ca_cert=directory / "foreign-ca.pem",
        cert=directory / f"foreign-{role}-cert.pem",
        key=directory / f"foreign-{role}-key.pem",
    )
    directory.mkdir(parents=True, exist_ok=True)
    write_private_file(out.key, _key_pem(key), 0o600)
    write_private_file(out.cert, _cert_pem(cert), 0o644)
    write_private_file(out.ca_cert, _cert_pem(ca_cert), 0o644)
    return out
