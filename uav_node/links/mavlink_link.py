"""MAVLink 2 over UDP with message signing: the link layer of the simulated vehicle and of the companion.

`MavlinkLink` owns one non-blocking UDP socket.  `receive()` drains it and returns only the
messages that pass every check; `send()` packs (and signs) a pymavlink message for each peer.
Nothing here raises on bad input: every datagram is split into frames, and each frame is
either accepted or dropped and counted in `LinkCounters` under exactly one reason:

* ``malformed``: bad framing (truncated, garbage between frames, unknown incompatibility flags),
  wrong length or CRC -- anything pymavlink's decoder refuses;
* ``unsigned``: signing is on and the frame carries no signature (MAVLink 1 frames included);
* ``bad_signature``: the 48-bit signature is not SHA-256(secret, frame)[:6] (tampered, or another key);
* ``replayed``: correctly signed, but its timestamp is not newer than the last one accepted on the
  same stream (link id, system id, component id): a replay or a duplicate;
* ``stale_timestamp``: correctly signed, first frame of a stream, but more than one minute behind
  our own signing clock (an old capture replayed after a restart of the stream);
* ``unknown``: authentic, but a message id that the common dialect does not define (ignored);
* ``own``: the frame carries this endpoint's own system and component id: our own frame come back (a loop,
  or a captured frame replayed from another address).  Dropped before it is authenticated or can make
  its sender a peer, so a replayed vehicle frame never makes the vehicle stream telemetry to its sender.
  (The pair, not the system id alone: an onboard companion shares its vehicle's system id, with
  another component id, as MAVLink has it.)

Signing follows https://mavlink.io/en/guide/message_signing.html: the timestamp is 48 bits of
10 us units since 2015-01-01 UTC.  Ours starts at the wall clock and is raised to the wall clock
again before every send (pymavlink only adds 1 per message, which would fall behind real time on a
long-lived link), and to any newer accepted timestamp.  The check order differs from pymavlink's
own `check_signature`, on purpose: the signature is checked first, and a stream's last timestamp
is updated only by an authentic frame (pymavlink records the timestamp before comparing the
signature, so one forged frame with a far-future timestamp would lock a stream out).

Peers: a link either has a fixed peer (the companion talks to one vehicle address) or learns
its peers (the vehicle answers whoever sent it an accepted frame, e.g. a companion and a
ground station, and forgets a peer silent for `PEER_TIMEOUT_S`).  With signing on only
authenticated frames make a peer, so telemetry is never sent to an unauthenticated address.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import socket
import threading
import time
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger("privswarm.mavlink")

SIGNING_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z, the MAVLink signing epoch
SIGNING_UNITS_PER_S = 100_000  # timestamp unit: 10 microseconds
NEW_STREAM_MAX_AGE = 60 * SIGNING_UNITS_PER_S  # a new stream may be at most one minute behind our clock
PEER_TIMEOUT_S = 10.0  # a learnt peer silent this long (wall clock) gets no more telemetry
MAX_DATAGRAM = 65535
MAX_DATAGRAMS_PER_RECEIVE = 1000  # bound one receive() so a flood cannot starve the simulation loop
_V1, _V2 = 0xFE, 0xFD
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN  # 13: link id, 6-byte timestamp, 6-byte signature
_IFLAG_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED


def signing_timestamp_now() -> int:
    """The current wall-clock time as a MAVLink signing timestamp."""
    return int((max(time.time(), SIGNING_EPOCH_S) - SIGNING_EPOCH_S) * SIGNING_UNITS_PER_S)


@dataclass
class LinkCounters:
    """Frames and datagrams seen by a link; see the module docstring for the rejection reasons."""

    datagrams: int = 0
    frames: int = 0
    accepted: int = 0
    malformed: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale_timestamp: int = 0
    unknown: int = 0
    own: int = 0
    sent: int = 0
    send_errors: int = 0

    @property
    def rejected(self) -> int:
        return self.malformed + self.unsigned + self.bad_signature + self.replayed + self.stale_timestamp

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


def split_frames(data: bytes) -> tuple[list[bytes], int]:
    """Split a datagram into MAVLink frames by their headers; returns (frames, number of malformed pieces).

    Bytes before a start marker and a frame cut short count as one malformed piece each; a frame with
    incompatibility flags other than "signed" is malformed (MAVLink says such frames must be dropped).
    """
    frames: list[bytes] = []
    bad = 0
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b not in (_V1, _V2):
            j = i + 1
            while j < n and data[j] not in (_V1, _V2):
                j += 1
            bad += 1
            i = j
            continue
        if b == _V2:
            if n - i < 10:
                bad += 1
                break
            length, iflags = data[i + 1], data[i + 2]
            size = 12 + length + (_SIGNATURE_LEN if iflags & _IFLAG_SIGNED else 0)
            if iflags & ~_IFLAG_SIGNED:
                bad += 1
                i += 1  # resynchronise on the next start marker
                continue
        else:
            if n - i < 6:
                bad += 1
                break
            size = 8 + data[i + 1]
        if n - i < size:
            bad += 1
            break
        frames.append(data[i:i + size])
        i += size
    return frames, bad


class MavlinkLink:
    """A MAVLink 2 endpoint on one UDP socket.  One thread may receive while others send (the signing state is
    locked); `receive` itself is for one thread at a time."""

    def __init__(self, sock: socket.socket, *, system_id: int, component_id: int, key: bytes | None,
                 link_id: int = 0, peer: tuple[str, int] | None = None,
                 counters: LinkCounters | None = None) -> None:
        if key is not None and len(key) != 32:
            raise ValueError("a MAVLink signing key is 32 bytes")
        if not 0 <= link_id <= 255:
            raise ValueError("link_id is one byte")
        self.sock = sock
        self.sock.setblocking(False)
        self.key = key
        self.counters = counters if counters is not None else LinkCounters()
        self.fixed_peer = peer
        self._peers: dict[tuple[str, int], float] = {}
        # Encoder: our system/component, signing state (pymavlink signs outgoing frames itself).
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.link_id = link_id
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = signing_timestamp_now()
        # Decoder without a key: it checks framing, length and CRC; the signature is checked here instead.
        self._decoder = mavlink.MAVLink(None)
        self._streams: dict[tuple[int, int, int], int] = {}
        self._signing_lock = threading.Lock()  # our timestamp is raised by receive() and used by pack()

    @classmethod
    def udp(cls, host: str = "127.0.0.1", port: int = 0, **kwargs: object) -> MavlinkLink:
        """A link on a new UDP socket bound to (host, port); port 0 picks a free one."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((host, port))
        except OSError:
            sock.close()
            raise
        return cls(sock, **kwargs)  # type: ignore[arg-type]

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    @property
    def signing(self) -> bool:
        return self.key is not None

    @property
    def system_id(self) -> int:
        return self.mav.srcSystem

    @property
    def component_id(self) -> int:
        return self.mav.srcComponent

    def peers(self) -> list[tuple[str, int]]:
        if self.fixed_peer is not None:
            return [self.fixed_peer]
        now = time.monotonic()
        for addr in [a for a, t in self._peers.items() if now - t > PEER_TIMEOUT_S]:
            del self._peers[addr]
        return list(self._peers)

    def close(self) -> None:
        self.sock.close()

    # ---------------------------------------------------------------- receiving
    def receive(self) -> list[tuple[mavlink.MAVLink_message, tuple[str, int]]]:
        """Every accepted message waiting on the socket, with the address it came from (never raises on data)."""
        out = []
        for _ in range(MAX_DATAGRAMS_PER_RECEIVE):
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ECONNREFUSED reported for an earlier send: not fatal
                log.debug("recvfrom: %s", exc)
                continue
            self.counters.datagrams += 1
            frames, bad = split_frames(data)
            self.counters.malformed += bad
            for frame in frames:
                self.counters.frames += 1
                msg = self.accept(frame)
                if msg is not None:
                    if self.fixed_peer is None:
                        self._peers[addr] = time.monotonic()
                    out.append((msg, addr))
        return out

    def accept(self, frame: bytes) -> mavlink.MAVLink_message | None:
        """Decode and authenticate one frame; None (and a counter) if it is rejected."""
        c = self.counters
        try:
            msg = self._decoder.decode(bytearray(frame))
        except Exception:  # MAVError, struct.error, ...: whatever the decoder refuses
            c.malformed += 1
            return None
        if (msg.get_srcSystem(), msg.get_srcComponent()) == (self.system_id, self.component_id):
            c.own += 1  # before the signature check and before receive() could make the sender a peer
            return None
        if self.key is not None:
            with self._signing_lock:
                reason = self._check_signature(frame)
            if reason is not None:
                setattr(c, reason, getattr(c, reason) + 1)
                return None
        if isinstance(msg, mavlink.MAVLink_unknown):
            c.unknown += 1
            return None
        c.accepted += 1
        return msg

    def _check_signature(self, frame: bytes) -> str | None:
        if frame[0] != _V2 or not frame[2] & _IFLAG_SIGNED:
            return "unsigned"
        sig = frame[-6:]
        if not hmac.compare_digest(hashlib.sha256(self.key + frame[:-6]).digest()[:6], sig):
            return "bad_signature"
        link_id = frame[-13]
        timestamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])
        last = self._streams.get(stream)
        if last is not None:
            if timestamp <= last:
                return "replayed"
        elif timestamp + NEW_STREAM_MAX_AGE < max(self.mav.signing.timestamp, signing_timestamp_now()):
            return "stale_timestamp"
        self._streams[stream] = timestamp
        self.mav.signing.timestamp = max(self.mav.signing.timestamp, timestamp)
        return None

    # ---------------------------------------------------------------- sending
    def pack(self, msg: mavlink.MAVLink_message) -> bytes:
        """The frame of `msg` from our system/component, signed if we have a key (advances seq and timestamp)."""
        with self._signing_lock:
            if self.key is not None:
                self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp_now())
            buf = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send(self, msg: mavlink.MAVLink_message, to: tuple[str, int] | None = None) -> int:
        """Send `msg` to `to`, or to every current peer; returns the number of datagrams sent."""
        targets = [to] if to is not None else self.peers()
        if not targets:
            return 0
        buf = self.pack(msg)
        sent = 0
        for addr in targets:
            try:
                self.sock.sendto(buf, addr)
                sent += 1
            except OSError as exc:  # a full buffer or an unreachable peer must not stop the caller
                self.counters.send_errors += 1
                log.debug("sendto %s: %s", addr, exc)
        self.counters.sent += sent
        return sent
