"""Swarm position sharing: each UAV node beacons its own state to the other nodes over UDP, signed and encrypted.

Why not the other options.  The parties' Zenoh routers deny every key a UAV has no business on
(`protocol.net.zenoh_acl`: a UAV may publish only its own requests), so positions cannot ride on
the MPC deployment's Zenoh without changing the parties' access control; and reading the other
vehicles' MAVLink would need their signing keys, which would let any UAV command any other.  So
the swarm gets its own tiny link: UAV i sends a beacon to every peer a few times a second
(`rate_hz`), from and to ``host:base_port + i`` by default (the MAVLink port scheme, shifted).

A beacon is one datagram, encrypted and authenticated with the mission's swarm key (ChaCha20-Poly1305,
`protocol.pki.swarm_key`: ``KEYS/swarm/swarm.key``, shared by the UAV nodes only), so that a radio
eavesdropper learns nothing of what the MPC hides from the parties (positions, phases)::

    MAGIC "PSE1" (4) | nonce (12) | ChaCha20-Poly1305(swarm key, nonce, aad=MAGIC) of
        u16 body length | body (compact JSON) | u16 cert length | certificate (DER) |
        u16 signature length | signature | zero padding

The body is ``{"v": 1, "uav": i, "n": sequence, "t": sender wall clock, "pos": [x, y, z],
"vel": [vx, vy, vz], "landed": bool, "phase": str, "reached": int}`` (NED metres; `reached` is
how many mission steps the sender has completed, see `uav_node.mission`).  The signature is
ECDSA-SHA256 over MAGIC and the plaintext up to the certificate's end, with the sender's deployment key
(``KEYS/uav-<i>/key.pem``, the same P-256 key its TLS certificate certifies); the certificate travels
inside the ciphertext, so a node needs only its own key directory entry, ``ca.pem`` and the swarm key.
In clear are only the magic, the nonce and the length (and, on the wire, the UDP addresses, which tell
who sends to whom anyway, but nothing of what).  The padding fills the plaintext up to a length that
depends on the certificate only (BODY_BUDGET bytes for the body, MAX_SIGNATURE for the signature,
rounded up to PAD_TO), so a sender's beacons all have one length whatever its phase or position says.
The signature stays because the swarm key is shared: the AEAD tag proves only that some member of the
swarm wrote the beacon, the signature that UAV i did (a captured airframe cannot speak for its
neighbours).

Nonces: 96 random bits from the OS (``os.urandom``) per beacon, sent beside the ciphertext.  They do
not depend on the sequence, the clock or a node's restarts; under one key the chance of any repeat is
about b^2 / 2^97 for b beacons (below 10^-11 for 10^9 beacons, half a year of a 16-UAV swarm at 4 Hz),
and the key is renewed per mission.

Replay: the sequence ``n`` is this process's beacon counter started at the wall clock in microseconds
(``n = max(n + 1, time_ns // 1000)``), so it keeps growing across a restart of the sender's node; a
receiver accepts a beacon only when its ``n`` is greater than the last accepted one of that UAV (kept
for as long as the receiver runs) and the sender's clock ``t`` is within MAX_CLOCK_SKEW_S of ours.  A
receiver that restarts has forgotten the sequences: the clock check then refuses anything captured
more than MAX_CLOCK_SKEW_S earlier, and a replay of a younger beacon can be accepted, each at most once
(it is a true, seconds-old state, and the sender's next beacon supersedes it).  A sender whose wall
clock was stepped back across its restart is refused (counted `replayed`) until its clock passes its
last sequence.  A receiver accepts a beacon when it decrypts under the swarm key, the certificate
chains to the deployment CA with CN ``uav-<i>`` for the body's ``uav`` (checked once per certificate,
`protocol.pki.deployment.verify_role_certificate`), the signature verifies and the replay checks pass.
A peer not heard for STALE_S is unknown again.

`insecure=True` sends and accepts unsigned, unencrypted beacons (MAGIC ``PSU1``: MAGIC | u16 body
length | body), for development without a PKI; a secure node never accepts an unsigned or an
unencrypted beacon (nor the signed-only ``PSB1`` of earlier versions).  Counters (`counters`) record
what was dropped and why; nothing is ever raised from the receive path.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

log = logging.getLogger("privswarm.uav.swarm")

MAGIC_SEALED = b"PSE1"  # signed, then encrypted under the swarm key
MAGIC_SIGNED = b"PSB1"  # signed only (earlier versions): refused
MAGIC_UNSIGNED = b"PSU1"
NONCE_BYTES = 12
TAG_BYTES = 16
BODY_BUDGET = 384  # bytes of JSON body the padding covers (a beacon's body is under 300)
MAX_SIGNATURE = 72  # DER ECDSA P-256 signatures are 70 to 72 bytes
PAD_TO = 64
STALE_S = 3.0  # a peer not heard for this long is unknown (three missed beacons at 1 Hz, twelve at 4 Hz)
MAX_CLOCK_SKEW_S = 5.0  # NTP-synchronised companions agree far better; replays older than this are refused
MAX_DATAGRAM = 4096
DEFAULT_RATE_HZ = 4.0
_U16 = struct.Struct("!H")


@dataclass(frozen=True)
class PeerState:
    """What the last accepted beacon of one peer said."""

    uav: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    landed: bool
    phase: str
    reached: int
    sent_at: float  # the sender's wall clock
    received_at: float  # our time.monotonic()

    @property
    def age_s(self) -> float:
        return time.monotonic() - self.received_at


@dataclass
class BeaconCounters:
    sent: int = 0
    accepted: int = 0
    malformed: int = 0
    unsigned: int = 0  # an unsigned beacon at a secure node
    unencrypted: int = 0  # a signed-only beacon (MAGIC_SIGNED) at a secure node
    undecryptable: int = 0  # not this mission's swarm key, or altered on the way (AEAD tag check failed)
    bad_certificate: int = 0
    bad_signature: int = 0
    stale: int = 0  # sender clock off by more than MAX_CLOCK_SKEW_S
    replayed: int = 0  # sequence not greater than the last accepted beacon of that UAV
    foreign: int = 0  # our own id, or a UAV outside the swarm
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class _Signer:
    """This node's deployment key and certificate; the CA for checking the peers' certificates."""

    def __init__(self, key_dir: Path, uav: int) -> None:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        role = Path(key_dir) / f"uav-{uav}"
        self.key = serialization.load_pem_private_key((role / "key.pem").read_bytes(), password=None)
        cert = x509.load_pem_x509_certificate((role / "cert.pem").read_bytes())
        self.cert_der = cert.public_bytes(serialization.Encoding.DER)
        self.ca_pem = (Path(key_dir) / "ca.pem").read_bytes()
        self._verified: dict[bytes, tuple[str, object]] = {}  # sha256(cert DER) -> (role, public key)

    def sign(self, data: bytes) -> bytes:
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec

        return self.key.sign(data, ec.ECDSA(hashes.SHA256()))

    def peer_key(self, cert_der: bytes, role: str):
        """The public key of a peer certificate of `role`, or None when it is not one of this deployment's."""
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        from protocol.pki.deployment import PkiError, verify_role_certificate

        digest = hashlib.sha256(cert_der).digest()
        cached = self._verified.get(digest)
        if cached is not None:
            return cached[1] if cached[0] == role else None
        try:
            cert = x509.load_der_x509_certificate(cert_der)
            verify_role_certificate(self.ca_pem, cert.public_bytes(serialization.Encoding.PEM), role)
        except (PkiError, ValueError, TypeError):
            return None
        if len(self._verified) > 256:  # bounded: a flood of foreign certificates cannot grow it
            self._verified.clear()
        self._verified[digest] = (role, cert.public_key())
        return cert.public_key()

    @staticmethod
    def verify(public_key, signature: bytes, data: bytes) -> bool:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec

        try:
            public_key.verify(signature, data, ec.ECDSA(hashes.SHA256()))
            return True
        except (InvalidSignature, ValueError, TypeError):
            return False


def encode_beacon(body: dict, signer: _Signer | None, aead=None) -> bytes:
    """The datagram of `body`: signed by `signer` and sealed with `aead` (the swarm key's ChaCha20Poly1305), or,
    with neither, the insecure unsigned form."""
    raw = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
    if signer is None and aead is None:
        return MAGIC_UNSIGNED + _U16.pack(len(raw)) + raw
    if signer is None or aead is None:
        raise ValueError("a secure beacon needs both the signing key and the swarm key")
    inner = _U16.pack(len(raw)) + raw + _U16.pack(len(signer.cert_der)) + signer.cert_der
    sig = signer.sign(MAGIC_SEALED + inner)
    inner += _U16.pack(len(sig)) + sig
    size = 6 + max(len(raw), BODY_BUDGET) + len(signer.cert_der) + max(len(sig), MAX_SIGNATURE)
    inner += bytes(-(-size // PAD_TO) * PAD_TO - len(inner))  # one length per sender: the content stays hidden
    nonce = os.urandom(NONCE_BYTES)
    return MAGIC_SEALED + nonce + aead.encrypt(nonce, inner, MAGIC_SEALED)


def _vec3(v: object) -> tuple[float, float, float] | None:
    if not isinstance(v, list) or len(v) != 3:
        return None
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        return None
    return float(v[0]), float(v[1]), float(v[2])


@dataclass
class SwarmLink:
    """Beacons this UAV's state to its peers and keeps the peers' latest states (see the module docstring)."""

    uav: int
    swarm_size: int
    bind: tuple[str, int]
    peers: Mapping[int, tuple[str, int]]
    state_fn: Callable[[], dict | None]  # this node's current {"pos", "vel", "landed", "phase", "reached"}
    key_dir: Path | None = None  # the deployment key directory: uav-<i>/, ca.pem and swarm/swarm.key
    insecure: bool = False
    rate_hz: float = DEFAULT_RATE_HZ
    counters: BeaconCounters = field(default_factory=BeaconCounters)

    def __post_init__(self) -> None:
        if not self.insecure and self.key_dir is None:
            raise ValueError("a secure swarm link needs the key directory (or insecure=True)")
        self._signer = self._aead = None
        if not self.insecure:
            from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

            from protocol.pki.swarm_key import load_swarm_key

            self._aead = ChaCha20Poly1305(load_swarm_key(Path(self.key_dir)))  # SwarmKeyError: missing, too open
            self._signer = _Signer(Path(self.key_dir), self.uav)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(self.bind)
        self.sock.setblocking(False)
        self._lock = threading.Lock()
        self._states: dict[int, PeerState] = {}
        self._last: dict[int, int] = {}  # UAV -> sequence of its last accepted beacon
        self._seq = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def start(self) -> SwarmLink:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=f"swarm-link-{self.uav}", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with contextlib.suppress(OSError):
            self.sock.close()

    def peer_states(self, max_age_s: float = STALE_S) -> dict[int, PeerState]:
        """The peers heard within `max_age_s`, by UAV index."""
        now = time.monotonic()
        with self._lock:
            return {k: s for k, s in self._states.items() if now - s.received_at <= max_age_s}

    # ------------------------------------------------------------------ sending
    def send_now(self) -> None:
        state = self.state_fn()
        if state is None:
            return
        self._seq = max(self._seq + 1, time.time_ns() // 1000)  # grows across a restart too (module docstring)
        body = {"v": 1, "uav": self.uav, "n": self._seq, "t": time.time(), "pos": [float(v) for v in state["pos"]],
                "vel": [float(v) for v in state["vel"]], "landed": bool(state["landed"]),
                "phase": str(state["phase"]), "reached": int(state["reached"])}
        try:
            datagram = encode_beacon(body, self._signer, self._aead)
        except ValueError:  # a NaN in the telemetry: skip this beacon
            return
        for peer, address in self.peers.items():
            if peer == self.uav:
                continue
            try:
                self.sock.sendto(datagram, address)
                self.counters.sent += 1
            except OSError:
                self.counters.send_errors += 1

    # ------------------------------------------------------------------ receiving
    def receive(self, datagram: bytes) -> PeerState | None:
        """Check one datagram; the accepted peer state, or None (counted)."""
        c = self.counters
        if len(datagram) < 6:
            c.malformed += 1
            return None
        magic = datagram[:4]
        if magic == MAGIC_SEALED:
            if self._aead is None:  # an insecure node has no swarm key
                c.undecryptable += 1
                return None
            if len(datagram) < 4 + NONCE_BYTES + TAG_BYTES + 6:
                c.malformed += 1
                return None
            from cryptography.exceptions import InvalidTag

            try:
                plain = self._aead.decrypt(datagram[4:4 + NONCE_BYTES], datagram[4 + NONCE_BYTES:], MAGIC_SEALED)
            except (InvalidTag, ValueError, OverflowError):
                c.undecryptable += 1
                return None
            inner = MAGIC_SEALED + plain  # from here on parsed like the signed layout, MAGIC first
        elif magic == MAGIC_UNSIGNED:
            if not self.insecure:
                c.unsigned += 1
                return None
            inner = datagram
        elif magic == MAGIC_SIGNED:
            c.unencrypted += 1
            return None
        else:
            c.malformed += 1
            return None
        if len(inner) < 6:
            c.malformed += 1
            return None
        (blen,) = _U16.unpack_from(inner, 4)
        body_end = 6 + blen
        if magic == MAGIC_UNSIGNED:
            if len(inner) != body_end:
                c.malformed += 1
                return None
            cert_der = sig = b""
        else:
            if len(inner) < body_end + 2:
                c.malformed += 1
                return None
            (clen,) = _U16.unpack_from(inner, body_end)
            cert_end = body_end + 2 + clen
            if len(inner) < cert_end + 2:
                c.malformed += 1
                return None
            (slen,) = _U16.unpack_from(inner, cert_end)
            sig_end = cert_end + 2 + slen
            cert_der, sig = inner[body_end + 2:cert_end], inner[cert_end + 2:sig_end]
            if not cert_der or not sig or len(inner) < sig_end or inner[sig_end:].count(0) != len(inner) - sig_end:
                c.malformed += 1
                return None
        try:
            body = json.loads(inner[6:body_end])
        except (ValueError, UnicodeDecodeError):
            c.malformed += 1
            return None
        if not isinstance(body, dict) or body.get("v") != 1:
            c.malformed += 1
            return None
        uav, n, t = body.get("uav"), body.get("n"), body.get("t")
        pos, vel = _vec3(body.get("pos")), _vec3(body.get("vel"))
        if (not isinstance(uav, int) or isinstance(uav, bool) or not isinstance(n, int) or isinstance(n, bool)
                or not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t) or pos is None
                or vel is None or not isinstance(body.get("landed"), bool) or not isinstance(body.get("phase"), str)
                or not isinstance(body.get("reached"), int) or isinstance(body.get("reached"), bool)):
            c.malformed += 1
            return None
        if uav == self.uav or not 0 <= uav < self.swarm_size:
            c.foreign += 1
            return None
        if magic == MAGIC_SEALED:
            key = self._signer.peer_key(cert_der, f"uav-{uav}")
            if key is None:
                c.bad_certificate += 1
                return None
            if not _Signer.verify(key, sig, inner[:cert_end]):
                c.bad_signature += 1
                return None
        if abs(float(t) - time.time()) > MAX_CLOCK_SKEW_S:
            c.stale += 1
            return None
        with self._lock:
            last = self._last.get(uav)
            if last is not None and n <= last:
                c.replayed += 1
                return None
            self._last[uav] = n
            state = PeerState(uav, pos, vel, body["landed"], body["phase"], body["reached"], float(t),
                              time.monotonic())
            self._states[uav] = state
        c.accepted += 1
        return state

    def _run(self) -> None:
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else math.inf
        next_send = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_send:
                try:
                    self.send_now()
                except Exception:  # noqa: BLE001 (a state callback failing must not kill the link)
                    log.exception("swarm beacon not sent")
                next_send = now + period
            wait = max(0.0, min(0.05, next_send - time.monotonic()))
            try:
                ready, _, _ = select.select([self.sock], [], [], wait)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            while True:
                try:
                    datagram, _addr = self.sock.recvfrom(MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    return
                try:
                    self.receive(datagram)
                except Exception:  # noqa: BLE001 (receive counts what it drops; this is only a safety net)
                    self.counters.malformed += 1
                    log.exception("swarm beacon dropped")
