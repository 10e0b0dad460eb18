"""Tests of the deployment PKI (protocol.pki.deployment) and of `privswarm keys init`.

The certificate checks here are done independently of protocol.pki.deployment's own verifier: signatures
are checked with the CA public key directly, extensions are read one by one, a path validation
is run with cryptography's webpki-style verifier, and a real mutual-TLS 1.3 handshake is done
with the standard library's ssl module (OpenSSL) over a socket pair.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import ipaddress
import json
import os
import socket
import ssl
import stat
import threading
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID, SignatureAlgorithmOID
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError
from typer.testing import CliRunner

from privswarm.cli import app
from protocol.pki import deployment as pki

UAVS = 3
ROLES = (
    "operator-station-0",
    "operator-station-1",
    "compute-server",
    *(f"uav-{i}" for i in range(UAVS)),
)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> pki.DeploymentKeys:
    directory = tmp_path_factory.mktemp("pki") / "deploy"
    hosts = {"compute-server": ["cs.swarm.example", "10.20.30.40"], "uav-1": ["UAV1.local."]}
    return pki.init_deployment(directory, UAVS, hosts=hosts, validity_days=30)


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _ext(cert: x509.Certificate, cls):
    return cert.extensions.get_extension_for_class(cls)


def _cn(cert: x509.Certificate) -> list[str]:
    return [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]


def _verify_signed_by(cert: x509.Certificate, issuer: x509.Certificate) -> None:
    """Raises InvalidSignature unless `issuer`'s key made `cert`'s ECDSA-SHA256 signature."""
    issuer.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(hashes.SHA256()))


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


# --------------------------------------------------------------------------------------------------
# Names


def test_role_constants() -> None:
    assert pki.OPERATOR_STATION_0 == "operator-station-0"
    assert pki.OPERATOR_STATION_1 == "operator-station-1"
    assert pki.COMPUTE_SERVER == "compute-server"
    assert pki.PARTY_ROLES == ("operator-station-0", "operator-station-1", "compute-server")
    assert pki.uav_name(0) == "uav-0"
    assert pki.uav_name(17) == "uav-17"
    with pytest.raises(pki.PkiError):
        pki.uav_name(-1)


# --------------------------------------------------------------------------------------------------
# The tree


def test_tree_and_manifest(deployment: pki.DeploymentKeys) -> None:
    d = deployment.directory
    assert deployment.ca_cert == d / "ca.pem" and deployment.ca_key == d / "ca-key.pem"
    assert tuple(deployment.roles) == ROLES
    assert deployment.party_roles == pki.PARTY_ROLES
    assert deployment.uav_roles == ROLES[3:]
    for role in ROLES:
        assert deployment.cert_path(role) == d / role / "cert.pem"
        assert deployment.key_path(role) == d / role / "key.pem"
    expected = {d / "ca.pem", d / "ca-key.pem", d / "deployment.json"}
    expected |= {d / r / f for r in ROLES for f in ("cert.pem", "key.pem")}
    assert set(deployment.files()) == expected
    assert all(p.is_file() for p in expected)
    assert {p.name for p in d.iterdir()} == {"ca.pem", "ca-key.pem", "deployment.json", *ROLES}

    manifest = json.loads((d / "deployment.json").read_text())
    assert manifest["deployment_id"] == deployment.deployment_id
    assert len(deployment.deployment_id) >= 16
    int(deployment.deployment_id, 16)  # hex
    assert manifest["roles"] == list(ROLES)
    assert manifest["party_roles"] == list(pki.PARTY_ROLES)
    created = dt.datetime.fromisoformat(manifest["created_at"])
    assert abs(dt.datetime.now(dt.timezone.utc) - created) < dt.timedelta(minutes=10)
    ca_der = _cert(d / "ca.pem").public_bytes(serialization.Encoding.DER)
    assert manifest["ca_fingerprint_sha256"] == hashlib.sha256(ca_der).hexdigest()
    assert manifest["subject_alt_names"]["compute-server"]["ip"] == ["127.0.0.1", "10.20.30.40"]


def test_deployment_ids_differ(tmp_path: Path) -> None:
    a = pki.init_deployment(tmp_path / "a", 0)
    b = pki.init_deployment(tmp_path / "b", 0)
    assert a.deployment_id != b.deployment_id
    assert _cert(a.ca_cert).public_key() != _cert(b.ca_cert).public_key()


# --------------------------------------------------------------------------------------------------
# Certificate profile


def test_ca_certificate(deployment: pki.DeploymentKeys) -> None:
    ca = _cert(deployment.ca_cert)
    assert ca.version == x509.Version.v3
    assert ca.subject == ca.issuer
    _verify_signed_by(ca, ca)  # self-signed
    assert ca.signature_algorithm_oid == SignatureAlgorithmOID.ECDSA_WITH_SHA256
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)
    assert ca.public_key().curve.name == "secp256r1"
    assert _cn(ca) == [f"privswarm-ca-{deployment.deployment_id}"]
    bc = _ext(ca, x509.BasicConstraints)
    assert bc.critical and bc.value.ca is True and bc.value.path_length == 0
    ku = _ext(ca, x509.KeyUsage).value
    assert ku.key_cert_sign and ku.crl_sign
    assert not ku.digital_signature and not ku.key_encipherment

    key = serialization.load_pem_private_key(deployment.ca_key.read_bytes(), password=None)
    assert key.public_key() == ca.public_key()


@pytest.mark.parametrize("role", ROLES)
def test_role_certificate_profile(deployment: pki.DeploymentKeys, role: str) -> None:
    ca = _cert(deployment.ca_cert)
    cert = _cert(deployment.cert_path(role))

    # Chains to the CA: issuer name and an ECDSA-SHA256 signature by the CA key.
    assert cert.issuer == ca.subject
    _verify_signed_by(cert, ca)
    with pytest.raises(InvalidSignature):
        _verify_signed_by(cert, cert)  # not self-signed
    assert cert.version == x509.Version.v3
    assert cert.signature_algorithm_oid == SignatureAlgorithmOID.ECDSA_WITH_SHA256
    assert cert.public_key().curve.name == "secp256r1"
    assert cert.serial_number > 0

    assert _cn(cert) == [role]
    san = _ext(cert, x509.SubjectAlternativeName).value
    dns = san.get_values_for_type(x509.DNSName)
    ips = san.get_values_for_type(x509.IPAddress)
    assert dns[:2] == [role, "localhost"]
    assert ipaddress.ip_address("127.0.0.1") in ips

    eku = _ext(cert, x509.ExtendedKeyUsage).value
    assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    bc = _ext(cert, x509.BasicConstraints)
    assert bc.critical and bc.value.ca is False
    assert _ext(cert, x509.KeyUsage).value.digital_signature

    assert ca.not_valid_before_utc <= cert.not_valid_before_utc <= dt.datetime.now(dt.timezone.utc)
    assert cert.not_valid_after_utc <= ca.not_valid_after_utc
    lifetime = cert.not_valid_after_utc - dt.datetime.now(dt.timezone.utc)
    assert dt.timedelta(days=29) < lifetime <= dt.timedelta(days=30)

    # Private key: unencrypted PKCS#8 PEM ("BEGIN PRIVATE KEY", not "BEGIN EC PRIVATE KEY"), matching the cert.
    key_pem = deployment.key_path(role).read_bytes()
    assert key_pem.startswith(b"-----BEGIN PRIVATE KEY-----\n")
    key = serialization.load_pem_private_key(key_pem, password=None)
    assert isinstance(key, ec.EllipticCurvePrivateKey)
    assert key.public_key() == cert.public_key()


def test_serials_and_keys_are_distinct(deployment: pki.DeploymentKeys) -> None:
    certs = [_cert(deployment.ca_cert)] + [_cert(deployment.cert_path(r)) for r in ROLES]
    assert len({c.serial_number for c in certs}) == len(certs)
    keys = {
        c.public_key().public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
        for c in certs
    }
    assert len(keys) == len(certs)


def test_extra_hosts_in_san(deployment: pki.DeploymentKeys) -> None:
    cs = _ext(_cert(deployment.cert_path("compute-server")), x509.SubjectAlternativeName).value
    assert cs.get_values_for_type(x509.DNSName) == ["compute-server", "localhost", "cs.swarm.example"]
    assert cs.get_values_for_type(x509.IPAddress) == [
        ipaddress.ip_address("127.0.0.1"),
        ipaddress.ip_address("10.20.30.40"),
    ]
    uav1 = _ext(_cert(deployment.cert_path("uav-1")), x509.SubjectAlternativeName).value
    assert uav1.get_values_for_type(x509.DNSName) == ["uav-1", "localhost", "uav1.local"]
    op0 = _ext(_cert(deployment.cert_path("operator-station-0")), x509.SubjectAlternativeName).value
    assert op0.get_values_for_type(x509.DNSName) == ["operator-station-0", "localhost"]
    assert op0.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1")]


@pytest.mark.parametrize(
    "hosts",
    [{"uav-7": ["x.example"]}, {"operator-station-2": ["x.example"]}, {"uav-0": ["bad host"]}, {"uav-0": ["*.ex"]}],
)
def test_bad_hosts_rejected(tmp_path: Path, hosts: dict[str, list[str]]) -> None:
    with pytest.raises(pki.PkiError):
        pki.init_deployment(tmp_path / "d", 2, hosts=hosts)
    assert not (tmp_path / "d" / "ca.pem").exists()


def test_bad_arguments_rejected(tmp_path: Path) -> None:
    with pytest.raises(pki.PkiError):
        pki.init_deployment(tmp_path / "d", -1)
    with pytest.raises(pki.PkiError):
        pki.init_deployment(tmp_path / "d", 1, validity_days=0)


# --------------------------------------------------------------------------------------------------
# Path validation as TLS peers do it


@pytest.mark.parametrize("role", ROLES)
def test_webpki_style_path_validation(deployment: pki.DeploymentKeys, role: str) -> None:
    store = Store([_cert(deployment.ca_cert)])
    cert = _cert(deployment.cert_path(role))
    for name in (x509.DNSName(role), x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))):
        chain = PolicyBuilder().store(store).build_server_verifier(name).verify(cert, [])
        assert chain[0] == cert
    client = PolicyBuilder().store(store).build_client_verifier().verify(cert, [])
    assert client.chain[0] == cert
    with pytest.raises(VerificationError):
        PolicyBuilder().store(store).build_server_verifier(x509.DNSName("not-" + role)).verify(cert, [])


def test_foreign_ca_fails_path_validation(deployment: pki.DeploymentKeys, tmp_path: Path) -> None:
    foreign = pki.make_foreign_ca_cert(tmp_path, "uav-0", impersonate_ca=deployment.ca_cert.read_bytes())
    store = Store([_cert(deployment.ca_cert)])
    with pytest.raises(VerificationError):
        PolicyBuilder().store(store).build_client_verifier().verify(_cert(foreign.cert), [])


def _tls_pair(
    server_files: tuple[Path, Path],
    client_files: tuple[Path, Path],
    server_ca: Path,
    client_ca: Path,
    server_name: str,
) -> tuple[BaseException | None, BaseException | None, str | None]:
    """A mutual-TLS 1.3 handshake plus one byte each way over a socket pair.

    Returns (server error, client error, peer CN the server saw).
    """

    def context(purpose: ssl.Purpose, files: tuple[Path, Path], ca: Path) -> ssl.SSLContext:
        ctx = ssl.create_default_context(purpose, cafile=str(ca))
        ctx.minimum_version = ssl.TLSVersion.TLSv1_3
        ctx.verify_flags |= ssl.VERIFY_X509_STRICT
        ctx.verify_mode = ssl.CERT_REQUIRED
        ctx.load_cert_chain(str(files[0]), str(files[1]))
        return ctx

    server_ctx = context(ssl.Purpose.CLIENT_AUTH, server_files, server_ca)
    client_ctx = context(ssl.Purpose.SERVER_AUTH, client_files, client_ca)
    assert client_ctx.check_hostname
    a, b = socket.socketpair()
    a.settimeout(10)
    b.settimeout(10)
    result: dict[str, object] = {"server_error": None, "peer_cn": None}

    def serve() -> None:
        try:
            with server_ctx.wrap_socket(a, server_side=True) as tls:
                subject = dict(x[0] for x in tls.getpeercert()["subject"])
                result["peer_cn"] = subject.get("commonName")
                tls.sendall(tls.recv(1))
        except BaseException as exc:  # reported to the test
            result["server_error"] = exc

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    client_error: BaseException | None = None
    try:
        with client_ctx.wrap_socket(b, server_hostname=server_name) as tls:
            tls.sendall(b"x")
            assert tls.recv(1) == b"x"
    except (OSError, ssl.SSLError, AssertionError) as exc:
        client_error = exc
    finally:
        b.close()
    thread.join(10)
    a.close()
    return result["server_error"], client_error, result["peer_cn"]  # type: ignore[return-value]


def test_mutual_tls_handshake_between_roles(deployment: pki.DeploymentKeys) -> None:
    ca = deployment.ca_cert
    cs = (deployment.cert_path("compute-server"), deployment.key_path("compute-server"))
    op0 = (deployment.cert_path("operator-station-0"), deployment.key_path("operator-station-0"))
    uav = (deployment.cert_path("uav-2"), deployment.key_path("uav-2"))
    for server_name in ("compute-server", "cs.swarm.example", "localhost", "127.0.0.1", "10.20.30.40"):
        server_error, client_error, peer_cn = _tls_pair(cs, op0, ca, ca, server_name)
        assert server_error is None and client_error is None, (server_name, server_error, client_error)
        assert peer_cn == "operator-station-0"
    # The same files serve as client and as server credentials (serverAuth + clientAuth).
    server_error, client_error, peer_cn = _tls_pair(uav, cs, ca, ca, "uav-2")
    assert server_error is None and client_error is None and peer_cn == "compute-server"
    # The client checks the name: the compute server's certificate does not name operator-station-1.
    _, client_error, _ = _tls_pair(cs, op0, ca, ca, "operator-station-1")
    assert isinstance(client_error, ssl.SSLCertVerificationError)


def test_mutual_tls_rejects_foreign_ca(deployment: pki.DeploymentKeys, tmp_path: Path) -> None:
    ca = deployment.ca_cert
    cs = (deployment.cert_path("compute-server"), deployment.key_path("compute-server"))
    foreign = pki.make_foreign_ca_cert(tmp_path, "operator-station-0", impersonate_ca=ca.read_bytes())
    rogue = (foreign.cert, foreign.key)
    # A rogue client (trusting its own CA) is refused by the server...
    server_error, _, peer_cn = _tls_pair(cs, rogue, ca, foreign.ca_cert, "compute-server")
    assert isinstance(server_error, ssl.SSLError) and peer_cn is None
    # ...and a rogue server is refused by a real client.
    _, client_error, _ = _tls_pair(rogue, cs, foreign.ca_cert, ca, "operator-station-0")
    assert isinstance(client_error, ssl.SSLCertVerificationError)


# --------------------------------------------------------------------------------------------------
# verify_role_certificate


def test_verify_role_certificate_accepts_every_role(deployment: pki.DeploymentKeys) -> None:
    ca_pem = deployment.ca_cert.read_bytes()
    for role in ROLES:
        pki.verify_role_certificate(ca_pem, deployment.cert_path(role).read_bytes(), role)


@pytest.mark.parametrize("impersonate", [False, True])
def test_verify_role_certificate_rejects_foreign_ca(
    deployment: pki.DeploymentKeys, tmp_path: Path, impersonate: bool
) -> None:
    ca_pem = deployment.ca_cert.read_bytes()
    foreign = pki.make_foreign_ca_cert(tmp_path, "uav-0", impersonate_ca=ca_pem if impersonate else None)
    assert foreign.key.is_file() and _mode(foreign.key) == 0o600
    foreign_cert = _cert(foreign.cert)
    assert _cn(foreign_cert) == ["uav-0"]
    if impersonate:
        assert foreign_cert.issuer == _cert(deployment.ca_cert).subject  # same names, other key
    with pytest.raises(pki.PkiError, match="not signed by"):
        pki.verify_role_certificate(ca_pem, foreign.cert.read_bytes(), "uav-0")
    # The foreign certificate is fine for its own CA: the rejection is about the CA only.
    pki.verify_role_certificate(foreign.ca_cert.read_bytes(), foreign.cert.read_bytes(), "uav-0")


def test_verify_role_certificate_rejects_wrong_role(deployment: pki.DeploymentKeys) -> None:
    ca_pem = deployment.ca_cert.read_bytes()
    with pytest.raises(pki.PkiError, match="uav-1"):
        pki.verify_role_certificate(ca_pem, deployment.cert_path("uav-0").read_bytes(), "uav-1")
    with pytest.raises(pki.PkiError, match="compute-server"):
        pki.verify_role_certificate(ca_pem, deployment.cert_path("operator-station-0").read_bytes(), "compute-server")
    with pytest.raises(pki.PkiError):  # the CA certificate is not a role certificate
        pki.verify_role_certificate(ca_pem, ca_pem, f"privswarm-ca-{deployment.deployment_id}")


def _issue(
    deployment: pki.DeploymentKeys,
    cn: str,
    dns: list[str] | None,
    eku: list[x509.ObjectIdentifier] | None = None,
) -> bytes:
    """A certificate signed by the deployment CA with a chosen CN, SAN and EKU (for negative tests)."""
    ca = _cert(deployment.ca_cert)
    ca_key = serialization.load_pem_private_key(deployment.ca_key.read_bytes(), password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=1))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(eku or [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.public_key()), critical=False)
    )
    if dns is not None:
        builder = builder.add_extension(x509.SubjectAlternativeName([x509.DNSName(n) for n in dns]), critical=False)
    return builder.sign(ca_key, hashes.SHA256()).public_bytes(serialization.Encoding.PEM)


def test_issue_helper_makes_acceptable_certificates(deployment: pki.DeploymentKeys) -> None:
    # Control for the negative tests below: the helper's certificates pass when nothing is wrong.
    ca_pem = deployment.ca_cert.read_bytes()
    pki.verify_role_certificate(ca_pem, _issue(deployment, "uav-1", ["uav-1"]), "uav-1")


def test_verify_role_certificate_checks_cn_not_only_san(deployment: pki.DeploymentKeys) -> None:
    # Signed by the right CA, SAN names uav-1, but CN says uav-0: not a uav-1 certificate.
    cert_pem = _issue(deployment, "uav-0", ["uav-1", "uav-0"])
    with pytest.raises(pki.PkiError, match="expected CN=uav-1"):
        pki.verify_role_certificate(deployment.ca_cert.read_bytes(), cert_pem, "uav-1")


@pytest.mark.parametrize(
    ("dns", "eku"),
    [
        (None, None),  # no SAN at all: webpki/rustls refuses it whatever the CN
        (["localhost"], None),  # SAN without the role name
        (["uav-1"], [ExtendedKeyUsageOID.SERVER_AUTH]),  # cannot act as a TLS client
        (["uav-1"], [ExtendedKeyUsageOID.CLIENT_AUTH]),  # cannot act as a TLS server
    ],
)
def test_verify_role_certificate_does_tls_path_validation(
    deployment: pki.DeploymentKeys, dns: list[str] | None, eku: list[x509.ObjectIdentifier] | None
) -> None:
    cert_pem = _issue(deployment, "uav-1", dns, eku)  # right CA, right CN
    with pytest.raises(pki.PkiError, match="path validation"):
        pki.verify_role_certificate(deployment.ca_cert.read_bytes(), cert_pem, "uav-1")


def test_verify_role_certificate_checks_validity_period(deployment: pki.DeploymentKeys) -> None:
    ca_pem = deployment.ca_cert.read_bytes()
    cert_pem = deployment.cert_path("uav-2").read_bytes()
    cert = x509.load_pem_x509_certificate(cert_pem)
    pki.verify_role_certificate(ca_pem, cert_pem, "uav-2", now=cert.not_valid_after_utc - dt.timedelta(hours=1))
    with pytest.raises(pki.PkiError, match="expired"):
        pki.verify_role_certificate(ca_pem, cert_pem, "uav-2", now=cert.not_valid_after_utc + dt.timedelta(hours=1))
    with pytest.raises(pki.PkiError, match="not valid yet"):
        pki.verify_role_certificate(ca_pem, cert_pem, "uav-2", now=cert.not_valid_before_utc - dt.timedelta(hours=1))


def test_verify_role_certificate_rejects_garbage(deployment: pki.DeploymentKeys) -> None:
    ca_pem = deployment.ca_cert.read_bytes()
    with pytest.raises(pki.PkiError):
        pki.verify_role_certificate(ca_pem, b"not a certificate", "uav-0")
    with pytest.raises(pki.PkiError):
        pki.verify_role_certificate(b"", deployment.cert_path("uav-0").read_bytes(), "uav-0")
    with pytest.raises(pki.PkiError, match="not a CA"):  # a role certificate as trust root
        pki.verify_role_certificate(
            deployment.cert_path("uav-0").read_bytes(), deployment.cert_path("uav-0").read_bytes(), "uav-0"
        )


# --------------------------------------------------------------------------------------------------
# File permissions


def test_private_key_files_are_0600(tmp_path: Path) -> None:
    old = os.umask(0)  # nothing masked: the modes are the ones the files were created with
    try:
        keys = pki.init_deployment(tmp_path / "d", 2)
    finally:
        os.umask(old)
    assert _mode(keys.ca_key) == 0o600
    for role in keys.roles:
        assert _mode(keys.key_path(role)) == 0o600, role
        assert _mode(keys.cert_path(role)) == 0o644, role
    assert _mode(keys.ca_cert) == 0o644


def test_key_files_are_created_0600_not_chmodded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    created: list[tuple[str, int, int]] = []
    real_open = os.open

    def recording_open(path, flags, mode=0o777, *args, **kwargs):
        created.append((os.fspath(path), flags, mode))
        return real_open(path, flags, mode, *args, **kwargs)

    def no_chmod(*args, **kwargs):
        raise AssertionError("permissions must be set at creation, not changed afterwards")

    monkeypatch.setattr(os, "open", recording_open)
    for name in ("chmod", "fchmod", "lchmod"):
        if hasattr(os, name):
            monkeypatch.setattr(os, name, no_chmod)
    monkeypatch.setattr(Path, "chmod", no_chmod)

    keys = pki.init_deployment(tmp_path / "d", 1)
    key_names = {"key.pem", "ca-key.pem"}
    key_creations = [(p, f, m) for p, f, m in created if any(Path(p).name.startswith(f".{k}.") for k in key_names)]
    assert len(key_creations) == 1 + len(keys.roles)
    for _path, flags, mode in key_creations:
        assert mode == 0o600
        assert flags & os.O_CREAT and flags & os.O_EXCL


def test_overwrite_replaces_wider_permissions(tmp_path: Path) -> None:
    first = pki.init_deployment(tmp_path / "d", 1)
    key = first.key_path("uav-0")
    key.chmod(0o666)
    second = pki.init_deployment(tmp_path / "d", 1, overwrite=True)
    assert _mode(key) == 0o600
    assert _mode(second.ca_key) == 0o600


# --------------------------------------------------------------------------------------------------
# Overwrite protection


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    d = tmp_path / "d"
    first = pki.init_deployment(d, 1)
    before = {p: p.read_bytes() for p in first.files()}
    with pytest.raises(pki.PkiError, match="already"):
        pki.init_deployment(d, 1)
    with pytest.raises(pki.PkiError, match="already"):
        pki.init_deployment(d, 5, hosts={"uav-4": ["x.example"]})
    assert {p: p.read_bytes() for p in first.files()} == before
    assert not (d / "uav-4").exists()

    second = pki.init_deployment(d, 1, overwrite=True)
    assert second.deployment_id != first.deployment_id
    assert second.ca_cert.read_bytes() != before[first.ca_cert]
    new_ca = second.ca_cert.read_bytes()
    pki.verify_role_certificate(new_ca, second.cert_path("uav-0").read_bytes(), "uav-0")
    with pytest.raises(pki.PkiError, match="not signed by"):  # old certificate, new CA
        pki.verify_role_certificate(new_ca, before[first.cert_path("uav-0")], "uav-0")


def test_refuses_a_file_as_directory(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(pki.PkiError, match="not a directory"):
        pki.init_deployment(tmp_path / "f", 1)


# --------------------------------------------------------------------------------------------------
# load_deployment


def test_load_deployment_round_trip(deployment: pki.DeploymentKeys) -> None:
    loaded = pki.load_deployment(deployment.directory, verify=True)
    assert loaded == deployment
    assert loaded.role("uav-2").key == deployment.directory / "uav-2" / "key.pem"
    with pytest.raises(pki.PkiError, match="uav-9"):
        loaded.role("uav-9")


def test_load_deployment_missing_files(tmp_path: Path) -> None:
    with pytest.raises(pki.PkiError, match="not a directory"):
        pki.load_deployment(tmp_path / "nothing")
    with pytest.raises(pki.PkiError, match="deployment.json"):
        pki.load_deployment(tmp_path)

    keys = pki.init_deployment(tmp_path / "d", 2)
    keys.key_path("uav-1").unlink()
    with pytest.raises(pki.PkiError, match=r"uav-1/key\.pem"):
        pki.load_deployment(keys.directory)

    keys = pki.init_deployment(tmp_path / "e", 0)
    keys.ca_cert.unlink()
    with pytest.raises(pki.PkiError, match=r"ca\.pem"):
        pki.load_deployment(keys.directory)

    keys = pki.init_deployment(tmp_path / "g", 0)
    keys.ca_key.unlink()  # the CA key may be kept offline
    assert pki.load_deployment(keys.directory).ca_key is None


def test_load_deployment_detects_other_ca(tmp_path: Path) -> None:
    a = pki.init_deployment(tmp_path / "a", 0)
    b = pki.init_deployment(tmp_path / "b", 0)
    a.ca_cert.write_bytes(b.ca_cert.read_bytes())
    with pytest.raises(pki.PkiError, match="fingerprint"):
        pki.load_deployment(a.directory)


def test_load_deployment_verify_catches_swapped_certificates(tmp_path: Path) -> None:
    keys = pki.init_deployment(tmp_path / "d", 2)
    keys.cert_path("uav-0").write_bytes(keys.cert_path("uav-1").read_bytes())
    pki.load_deployment(keys.directory)  # only paths and the CA are checked by default
    with pytest.raises(pki.PkiError, match="uav-0"):
        pki.load_deployment(keys.directory, verify=True)


# --------------------------------------------------------------------------------------------------
# CLI


def test_cli_keys_init(tmp_path: Path) -> None:
    runner = CliRunner()
    d = tmp_path / "pki"
    result = runner.invoke(
        app, ["keys", "init", str(d), "--uavs", "2", "--host", "compute-server=cs.lan", "--host", "uav-1=10.0.0.9"]
    )
    assert result.exit_code == 0, result.output
    keys = pki.load_deployment(d, verify=True)
    assert tuple(keys.roles) == pki.PARTY_ROLES + ("uav-0", "uav-1")
    output = result.output
    assert "PRIVATE KEY" not in output
    for path in keys.files():
        assert str(path) in output
        if path.name.endswith("key.pem"):
            body = "".join(path.read_text().splitlines()[1:-1])
            assert body[:40] not in output
            assert _mode(path) == 0o600
    cs = _ext(_cert(keys.cert_path("compute-server")), x509.SubjectAlternativeName).value
    assert "cs.lan" in cs.get_values_for_type(x509.DNSName)
    uav1 = _ext(_cert(keys.cert_path("uav-1")), x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("10.0.0.9") in uav1.get_values_for_type(x509.IPAddress)

    ca_before = keys.ca_cert.read_bytes()
    again = runner.invoke(app, ["keys", "init", str(d)])
    assert again.exit_code == 1
    assert "already exists" in again.output and "--overwrite" in again.output
    assert keys.ca_cert.read_bytes() == ca_before

    forced = runner.invoke(app, ["keys", "init", str(d), "--overwrite"])
    assert forced.exit_code == 0, forced.output
    assert "PRIVATE KEY" not in forced.output
    assert keys.ca_cert.read_bytes() != ca_before
    assert tuple(pki.load_deployment(d).roles) == pki.PARTY_ROLES + tuple(f"uav-{i}" for i in range(4))


def test_cli_keys_init_bad_input(tmp_path: Path) -> None:
    runner = CliRunner()
    bad_format = runner.invoke(app, ["keys", "init", str(tmp_path / "a"), "--host", "compute-server"])
    assert bad_format.exit_code == 2
    unknown_role = runner.invoke(app, ["keys", "init", str(tmp_path / "b"), "--uavs", "1", "--host", "uav-5=x.lan"])
    assert unknown_role.exit_code == 1 and "uav-5" in unknown_role.output
    assert not (tmp_path / "b" / "ca.pem").exists()


def test_cli_keys_init_options_have_help() -> None:
    import typer.main

    command = typer.main.get_command(app).commands["keys"].commands["init"]
    names = {p.name for p in command.params}
    assert {"directory", "uavs", "host", "overwrite"} <= names
    for param in command.params:
        assert getattr(param, "help", None), f"{param.name} has no help text"
    result = CliRunner().invoke(app, ["keys", "init", "--help"])
    assert result.exit_code == 0
    for option in ("--uavs", "--host", "--overwrite"):
        assert option in result.output


def test_a_node_given_only_its_own_entry_loads_it_and_nothing_else(deployment: pki.DeploymentKeys,
                                                                    tmp_path: Path) -> None:
    """A party's (or UAV's) host holds ca.pem, deployment.json and its own <role>/ only (docs/deployment.md)."""
    own = tmp_path / "keys"
    (own / "operator-station-1").mkdir(parents=True)
    for name in ("ca.pem", "deployment.json"):
        (own / name).write_bytes((deployment.directory / name).read_bytes())
    for f in ("cert.pem", "key.pem"):
        (own / "operator-station-1" / f).write_bytes((deployment.directory / "operator-station-1" / f).read_bytes())
    keys = pki.load_deployment(own, verify=True, role="operator-station-1")
    assert keys.key_path("operator-station-1").is_file() and keys.ca_key is None
    assert keys.uav_roles == deployment.uav_roles  # the roles come from the public manifest
    with pytest.raises(pki.PkiError, match="incomplete"):  # without a role, every role's files are required
        pki.load_deployment(own)
    with pytest.raises(pki.PkiError, match="incomplete: missing operator-station-0/cert.pem"):
        pki.load_deployment(own, role="operator-station-0")
    with pytest.raises(pki.PkiError, match="not part of deployment"):
        pki.load_deployment(own, role="uav-99")
