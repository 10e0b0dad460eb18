"""The checks behind `privswarm check party|node`: a role's certificate and its mutual-TLS links to its peers.

What breaks multi-host deployments is rarely the code: a peer's address that does not resolve or
does not answer, a certificate issued without the host name the others dial, a CA that is not the
deployment's, a clock far enough off that certificates are not yet valid or run orders look stale.
Each check here names the file, host or role at fault and what to do about it:

- the config file against the daemon's or node's own validation (the same pydantic models);
- the key directory: this role's certificate, issued by the deployment CA, valid now (a certificate
  "not valid yet" means this host's clock is behind the CA's), CN = the role;
- this party's own address: its host must be in its certificate's SubjectAltName, or peers
  verifying names on connect refuse it;
- every peer: TCP reachable within the timeout, then a real mutual-TLS handshake as this role,
  verifying the peer's certificate against the CA and the host name in the config, and its CN;
- the clock: the peer's certificate validity against this host's clock (TLS carries no time, so a
  skew shows only as certificates out of their window; the parties need clocks within op_timeout_s).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import socket
import ssl
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.x509.oid import NameOID

from protocol.pki.deployment import PkiError, load_deployment, verify_role_certificate

CONNECT_TIMEOUT_S = 3.0  # a LAN or WAN peer answers a TCP SYN well within this


@dataclass
class CheckReport:
    entries: list[tuple[bool, str]] = field(default_factory=list)  # (passed, what), in the order checked

    def good(self, text: str) -> None:
        self.entries.append((True, text))

    def bad(self, text: str) -> None:
        self.entries.append((False, text))

    @property
    def failed(self) -> list[str]:
        return [t for ok, t in self.entries if not ok]

    @property
    def passed(self) -> bool:
        return not self.failed

    def lines(self) -> list[str]:
        return [f"{'ok  ' if ok else 'FAIL'}  {t}" for ok, t in self.entries]


def split_address(address: str) -> tuple[str, int]:
    address = address.split("/", 1)[-1]  # "tls/host:port" or "host:port"
    host, _, port = address.rpartition(":")
    return host.strip("[]"), int(port)


def san_names(cert: x509.Certificate) -> set[str]:
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set()
    return set(san.get_values_for_type(x509.DNSName)) | {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}


def names_host(cert: x509.Certificate, host: str) -> bool:
    try:
        return str(ipaddress.ip_address(host)) in san_names(cert)
    except ValueError:
        return host.lower() in {n.lower() for n in san_names(cert)}


def check_own_identity(report: CheckReport, key_dir: Path, role: str, own_host: str | None) -> bool:
    try:
        keys = load_deployment(key_dir, role=role)  # its own entry only: a node holds no other role's files
    except PkiError as exc:
        report.bad(f"key directory: {exc}")
        return False
    try:
        verify_role_certificate(keys.ca_cert.read_bytes(), keys.cert_path(role).read_bytes(), role)
    except PkiError as exc:
        hint = " (if it is 'not valid yet', this host's clock is behind the CA's)" if "not valid yet" in str(exc) \
            else ""
        report.bad(f"{role}'s certificate: {exc}{hint}")
        return False
    report.good(f"{role}'s certificate is issued by the deployment CA and valid now")
    if own_host is not None and own_host not in ("0.0.0.0", "::"):
        cert = x509.load_pem_x509_certificate(keys.cert_path(role).read_bytes())
        if names_host(cert, own_host):
            report.good(f"{role}'s certificate names its address host {own_host}")
        else:
            report.bad(f"{role}'s certificate does not name {own_host}, the host the others dial: reissue it with "
                       f"`privswarm keys init ... --host {role}={own_host}` (it names "
                       f"{', '.join(sorted(san_names(cert)))})")
    return True


def try_peer(report: CheckReport, key_dir: Path, role: str, peer_role: str, address: str,
              timeout_s: float) -> None:
    host, port = split_address(address)
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except socket.gaierror as exc:
        report.bad(f"{peer_role} at {address}: host {host!r} does not resolve ({exc.strerror})")
        return
    except OSError as exc:
        report.bad(f"{peer_role} at {address}: unreachable ({exc.strerror or exc}); is it running, listening on "
                   f"that address, and not firewalled?")
        return
    ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(key_dir / "ca.pem"))
    ctx.load_cert_chain(str(key_dir / role / "cert.pem"), str(key_dir / role / "key.pem"))
    try:
        with sock, ctx.wrap_socket(sock, server_hostname=host) as tls:
            der = tls.getpeercert(binary_form=True)
    except ssl.SSLCertVerificationError as exc:
        reason = exc.verify_message or str(exc)
        if "Hostname mismatch" in reason or "IP address mismatch" in reason:
            report.bad(f"{peer_role} at {address}: its certificate does not name {host} ({reason}): reissue it "
                       f"with `privswarm keys init ... --host {peer_role}={host}`")
        elif "not yet valid" in reason or "expired" in reason:
            report.bad(f"{peer_role} at {address}: its certificate is {reason} by this host's clock: check the "
                       f"clocks (NTP) of both hosts")
        else:
            report.bad(f"{peer_role} at {address}: TLS certificate check failed ({reason}): is it the same "
                       f"deployment's CA?")
        return
    except (ssl.SSLError, OSError) as exc:
        report.bad(f"{peer_role} at {address}: TLS handshake failed ({exc}): a plain-TCP (--insecure) peer, or "
                   f"one that refuses this role's certificate")
        return
    cert = x509.load_der_x509_certificate(der)
    cns = [str(a.value) for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if cns != [peer_role]:
        report.bad(f"{address} answers as {', '.join(cns) or 'no CN'}, expected {peer_role}: the addresses are "
                   f"out of party order")
        return
    now = dt.datetime.now(dt.timezone.utc)
    margin = min(now - cert.not_valid_before_utc, cert.not_valid_after_utc - now)
    report.good(f"{peer_role} at {address}: reachable, mutual TLS as {role} verified (host name, CA, CN); its "
                f"certificate is valid for another {margin.days} days by this host's clock")
