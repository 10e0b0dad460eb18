"""One MPC party's runtime: identity, pairwise PRGs, lock-step message exchange.

Party i holds components i and i+1 of every arithmetic share.  It shares PRG
key K(i, i+1) with its next neighbour and K(i-1, i) with its previous one; the
keys are agreed at session set-up by X25519 Diffie-Hellman with each neighbour
(HKDF over the session id), so no key ever crosses the wire.  A fresh random
session id is the CTR nonce, so a key is never reused across sessions.
"""

from __future__ import annotations

import contextlib
import hashlib
import os

import torch
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey, X25519PublicKey
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from protocol.mpc import framing
from protocol.mpc.errors import ProtocolError
from protocol.mpc.meter import Meter
from protocol.mpc.prg import KEY_BYTES, NONCE_BYTES, PRG, private_prg
from protocol.mpc.round_profile import RoundProfile
from protocol.mpc.transport import NUM_PARTIES, Transport

DEFAULT_TIMEOUT_S = 30.0
"""How long a party waits for one expected message before naming the missing peer."""

_X25519_PUBLIC_BYTES = 32
_DIGEST_BYTES = 32


def engine_parameters_digest(extra: str = "") -> bytes:
    """What every party must agree on before computing: wire protocol version, ring and
    fixed-point parameters, plus `extra` (e.g. the model manifest hash of a deployment)."""
    from protocol.mpc.ring import FRAC_BITS, RING_BITS

    text = f"privswarm engine v{framing.PROTOCOL_VERSION} ring=2^{RING_BITS} frac={FRAC_BITS} {extra}"
    return hashlib.sha256(text.encode()).digest()


def new_session_id() -> bytes:
    return os.urandom(framing.SESSION_ID_BYTES)


class Party:
    """The context every protocol function runs in (one per party per session)."""

    def __init__(
        self,
        index: int,
        transport: Transport,
        session_id: bytes,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        parameters: str = "",
    ) -> None:
        if index not in range(NUM_PARTIES):
            raise ValueError(f"party index must be 0, 1 or 2, got {index}")
        if len(session_id) != framing.SESSION_ID_BYTES:
            raise ValueError("session id must be 16 bytes")
        self.index = index
        self.transport = transport
        self.session_id = session_id
        self.timeout_s = timeout_s
        self.parameters_digest = engine_parameters_digest(parameters)
        self.meter = Meter()
        self._send_seq = [0] * NUM_PARTIES
        self._recv_seq = [0] * NUM_PARTIES
        self.prg_next: PRG | None = None  # key K(i, i+1), shared with party i+1
        self.prg_prev: PRG | None = None  # key K(i-1, i), shared with party i-1
        self.prg_private: PRG = private_prg()
        self._op_counter = 0
        self.profile: RoundProfile | None = None
        """A benchmark's per-round breakdown (protocol.mpc.round_profile); None on deployed paths."""

    def __repr__(self) -> str:
        return f"Party({self.index}, session={self.session_id.hex()[:8]})"

    @property
    def next(self) -> int:
        return (self.index + 1) % NUM_PARTIES

    @property
    def prev(self) -> int:
        return (self.index - 1) % NUM_PARTIES

    # -- set-up ---------------------------------------------------------------
    def setup(self) -> None:
        """Check both neighbours run the same protocol and parameters, and agree pairwise
        PRG keys with them (one round: an X25519 public key and a parameters digest each)."""
        secret = X25519PrivateKey.generate()
        public = secret.public_key().public_bytes(
            serialization.Encoding.Raw, serialization.PublicFormat.Raw
        )
        hello = torch.frombuffer(bytearray(public + self.parameters_digest), dtype=torch.uint8)
        size = ((_X25519_PUBLIC_BYTES + _DIGEST_BYTES,), torch.uint8)
        with self.meter.label("setup"):
            got = self.exchange({self.next: hello, self.prev: hello}, {self.next: size, self.prev: size})
        for peer in (self.next, self.prev):
            if bytes(got[peer][_X25519_PUBLIC_BYTES:].numpy().tobytes()) != self.parameters_digest:
                raise ProtocolError(f"party {peer} runs a different protocol version or engine/model parameters")
        self.prg_next = self._derive_prg(secret, got[self.next][:_X25519_PUBLIC_BYTES], low=self.index, high=self.next)
        self.prg_prev = self._derive_prg(secret, got[self.prev][:_X25519_PUBLIC_BYTES], low=self.prev, high=self.index)

    def _derive_prg(self, secret: X25519PrivateKey, peer_public: torch.Tensor, low: int, high: int) -> PRG:
        shared = secret.exchange(X25519PublicKey.from_public_bytes(bytes(peer_public.numpy().tobytes())))
        material = HKDF(
            algorithm=hashes.SHA256(),
            length=KEY_BYTES + NONCE_BYTES,
            salt=self.session_id,
            info=f"privswarm prg K({low},{high})".encode(),
        ).derive(shared)
        return PRG(material[:KEY_BYTES], material[KEY_BYTES:])

    def prg_with(self, peer: int) -> PRG:
        """The PRG this party shares with `peer`."""
        if self.prg_next is None or self.prg_prev is None:
            raise ProtocolError("session not set up: call setup() first")
        if peer == self.next:
            return self.prg_next
        if peer == self.prev:
            return self.prg_prev
        raise ProtocolError(f"party {self.index} shares no PRG with party {peer}")

    def next_dealer(self) -> int:
        """Rotate the helper role of dealer-assisted protocols to balance traffic."""
        dealer = self._op_counter % NUM_PARTIES
        self._op_counter += 1
        return dealer

    def dealer_roles(self) -> tuple[int, int, int]:
        """(helper, opener1, opener2) for the next dealer-assisted op; the same at all parties."""
        d = self.next_dealer()
        return d, (d + 1) % NUM_PARTIES, (d + 2) % NUM_PARTIES

    # -- communication --------------------------------------------------------
    def label(self, name: str) -> contextlib.AbstractContextManager[None]:
        """The meter's label context itself (not wrapped in a second generator: ops open one per round)."""
        return self.meter.label(name)

    def exchange(
        self,
        sends: dict[int, torch.Tensor],
        expect: dict[int, tuple[tuple[int, ...], torch.dtype]],
    ) -> dict[int, torch.Tensor]:
        """One communication round: send to some peers, then receive from some.

        Every party calls this in lock-step (possibly with nothing to send or
        receive), so all parties count the same rounds.  Each received frame is
        validated against the expected shape and dtype before use.
        """
        if self.profile is not None and self.profile.active:
            return self._exchange_profiled(sends, expect, self.profile)
        label = self.meter.current
        sent: dict[int, int] = {}
        for to, tensor in sends.items():
            frame = self._frame_to(to, tensor, label)
            self.transport.send(to, frame)
            sent[to] = len(frame) - framing.HEADER_BYTES
        self.meter.record_round(sent)
        return {frm: self._tensor_from(frm, self.transport.recv(frm, self.timeout_s, label), label, shape, dtype)
                for frm, (shape, dtype) in expect.items()}

    def _frame_to(self, to: int, tensor: torch.Tensor, label: str) -> bytes:
        """The next frame of the link to `to` (its sequence number taken)."""
        frame = framing.encode_frame(tensor, session_id=self.session_id, seq=self._send_seq[to], sender=self.index,
                                     receiver=to, label=label)
        self._send_seq[to] += 1
        return frame

    def _tensor_from(self, frm: int, frame: bytes, label: str, shape: tuple[int, ...], dtype: torch.dtype
                     ) -> torch.Tensor:
        """A received frame checked against what the protocol expects (then its sequence number counted)."""
        tensor = framing.decode_frame(frame, session_id=self.session_id, seq=self._recv_seq[frm], sender=frm,
                                      receiver=self.index, label=label, shape=tuple(shape), dtype=dtype)
        self._recv_seq[frm] += 1
        return tensor

    def _exchange_profiled(self, sends: dict[int, torch.Tensor], expect: dict[int, tuple[tuple[int, ...], torch.dtype]],
                           prof: RoundProfile) -> dict[int, torch.Tensor]:
        """exchange() with each phase timed (the same frames, checks and counts)."""
        label = self.meter.current
        t = prof.begin_round()
        sent: dict[int, int] = {}
        for to, tensor in sends.items():
            frame = self._frame_to(to, tensor, label)
            t = prof.phase("encode", t)
            self.transport.send(to, frame)
            t = prof.phase("send", t)
            sent[to] = len(frame) - framing.HEADER_BYTES
        self.meter.record_round(sent)
        received: dict[int, torch.Tensor] = {}
        for frm, (shape, dtype) in expect.items():
            frame = self.transport.recv(frm, self.timeout_s, label)
            t = prof.phase("wait", t)
            received[frm] = self._tensor_from(frm, frame, label, shape, dtype)
            t = prof.phase("decode", t)
        prof.end_round()
        return received
