"""Getting values into and out of shares: party inputs, seed-compressed client
inputs, and reveals to everyone, to one party, or only to an outside client.

Client input (a UAV sharing its prompt at the source), for n int64 elements:
component 0 = PRG(seed0), component 1 = PRG(seed1), component 2 = x - c0 - c1.
  party 0 (holds c0, c1) receives seed0 + seed1            = 32 bytes
  party 1 (holds c1, c2) receives seed1 + c2               = 16 + 8n bytes
  party 2 (holds c2, c0) receives c2 + seed0               = 16 + 8n bytes
  total upload 16n + 64 bytes (plus one 88-byte frame header per message),
instead of 48n for sending every party both of its components.

Boolean client input (`client_share_bits`, for 0/1 tensors such as a prompt's one-hot): the same
scheme over XOR with bit-packed components, and component 2 is uploaded once, to party 1, which
relays it to party 2 (who is entitled to it) in one party-to-party round:
  party 0 receives seed0 + seed1 = 32 bytes, party 1 seed1 + c2 = 16 + n/8 bytes, party 2 seed0 = 16 bytes;
then the parties turn it into an arithmetic share with one B2A (2 rounds). A 64-token prompt over a
2048-token vocabulary uploads 16,448 bytes in all (plus headers) instead of 2 MiB.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import torch

from protocol.mpc.errors import ShareError
from protocol.mpc.party import Party
from protocol.mpc.prg import KEY_BYTES, NONCE_BYTES, PRG, fresh_key
from protocol.mpc.ring import FRAC_BITS, RING_DTYPE, encode
from protocol.mpc.shares import AShare, BShare


def _seed_nonce(session_id: bytes, input_id: int, component: int) -> bytes:
    digest = hashlib.sha256(session_id + input_id.to_bytes(8, "little") + bytes([component])).digest()
    return digest[:NONCE_BYTES]


def _expand(seed: bytes, session_id: bytes, input_id: int, component: int, shape) -> torch.Tensor:
    return PRG(seed, _seed_nonce(session_id, input_id, component)).random(tuple(shape))


def packed_bytes(shape) -> int:
    """Bytes of a bit-packed 0/1 tensor of `shape` (8 bits per byte, the last byte zero-padded)."""
    n = 1
    for d in shape:
        n *= int(d)
    return (n + 7) // 8


def _expand_bits(seed: bytes, session_id: bytes, input_id: int, component: int, shape) -> torch.Tensor:
    """A pseudorandom 0/1 uint8 tensor of `shape` (one PRG bit per element)."""
    from protocol.mpc.boolean import plane_to_bits

    n = packed_bytes(shape) * 8
    packed = PRG(seed, _seed_nonce(session_id, input_id, component)).random((n // 8,), torch.uint8)
    count = 1
    for d in shape:
        count *= int(d)
    return plane_to_bits(packed, count).reshape(tuple(shape))


# -- inputs from a party ------------------------------------------------------
def share_from_party(party: Party, owner: int, value, shape, frac: int = FRAC_BITS) -> AShare:
    """`owner` secret-shares `value` (ignored at the other parties). 1 round, 16 bytes/elem from owner.

    `value` may be a float tensor (fixed-point encoded at `frac`) or an int64
    ring tensor (taken as is).  Every party passes the same public `shape`.
    """
    shape = tuple(shape)
    i = party.index
    o, o1, o2 = owner, (owner + 1) % 3, (owner + 2) % 3
    with party.label("input"):
        if i == o:
            ring = _as_ring(value, frac)
            if tuple(ring.shape) != shape:
                raise ShareError(f"input has shape {tuple(ring.shape)}, declared {shape}")
            c_o = party.prg_prev.random(shape)  # K(o2, o)
            c_o1 = party.prg_next.random(shape)  # K(o, o1)
            c_o2 = ring - c_o - c_o1
            party.exchange({o1: c_o2, o2: c_o2}, {})
            return AShare(party, c_o, c_o1, frac)
        if i == o1:
            c_o1 = party.prg_prev.random(shape)
            got = party.exchange({}, {o: (shape, RING_DTYPE)})
            return AShare(party, c_o1, got[o], frac)
        c_o = party.prg_next.random(shape)
        got = party.exchange({}, {o: (shape, RING_DTYPE)})
        return AShare(party, got[o], c_o, frac)


def _as_ring(value, frac: int) -> torch.Tensor:
    value = torch.as_tensor(value)
    if value.dtype == RING_DTYPE:
        return value
    if value.is_floating_point():
        return encode(value, frac)
    raise ShareError(f"inputs must be float (to encode) or int64 ring values, got {value.dtype}")


# -- inputs from an outside client -------------------------------------------
@dataclass(frozen=True)
class ClientInput:
    """What one party receives from a client for one shared tensor."""

    input_id: int
    shape: tuple[int, ...]
    frac: int
    seeds: dict[int, bytes]  # component index -> 16-byte seed
    component: tuple[int, torch.Tensor] | None  # (component index, full component; bit-packed uint8 for "bits")
    kind: str = "ring"  # "ring": additive over Z_2^64; "bits": XOR-shared 0/1 values

    def upload_bytes(self) -> int:
        full = self.component[1].numel() * self.component[1].element_size() if self.component else 0
        return KEY_BYTES * len(self.seeds) + full


def client_share(value, session_id: bytes, input_id: int, frac: int = FRAC_BITS) -> list[ClientInput]:
    """Seed-compressed sharing of `value` by a client; returns the message for each party."""
    ring = _as_ring(value, frac)
    shape = tuple(ring.shape)
    seed0, seed1 = fresh_key(), fresh_key()
    c0 = _expand(seed0, session_id, input_id, 0, shape)
    c1 = _expand(seed1, session_id, input_id, 1, shape)
    c2 = ring - c0 - c1
    return [
        ClientInput(input_id, shape, frac, {0: seed0, 1: seed1}, None),
        ClientInput(input_id, shape, frac, {1: seed1}, (2, c2)),
        ClientInput(input_id, shape, frac, {0: seed0}, (2, c2)),
    ]


def client_share_bits(bits, session_id: bytes, input_id: int) -> list[ClientInput]:
    """Seed-compressed XOR sharing of a 0/1 tensor by a client, the third component bit-packed."""
    from protocol.mpc.boolean import bits_to_plane

    bits = torch.as_tensor(bits)
    if bits.is_floating_point() or bits.numel() and not bool(((bits == 0) | (bits == 1)).all()):
        raise ShareError("boolean client inputs must hold only 0 and 1")
    bits = bits.to(torch.uint8)
    shape = tuple(bits.shape)
    seed0, seed1 = fresh_key(), fresh_key()
    c2 = bits ^ _expand_bits(seed0, session_id, input_id, 0, shape) ^ _expand_bits(seed1, session_id, input_id, 1,
                                                                                    shape)
    packed = bits_to_plane(c2.reshape(-1))
    return [
        ClientInput(input_id, shape, 0, {0: seed0, 1: seed1}, None, "bits"),
        ClientInput(input_id, shape, 0, {1: seed1}, (2, packed), "bits"),
        ClientInput(input_id, shape, 0, {0: seed0}, None, "bits"),  # c2 comes from party 1 (RELAYED_BY)
    ]


RELAYED_COMPONENT = 2  # a boolean client input's full component, uploaded once to RELAYED_BY
RELAYED_BY = 1  # party 1 holds components 1 and 2 and forwards component 2 ...
RELAYED_TO = 2  # ... to party 2, which holds components 2 and 0


def own_upload_components(party: int, kind: str) -> set[int]:
    """The components a client uploads to `party` (as seeds or in full): both of its own, except that for a
    boolean input party 2 gets component 2 from party 1 instead."""
    own = {party, (party + 1) % 3}
    return own - {RELAYED_COMPONENT} if kind == "bits" and party == RELAYED_TO else own


def receive_client_input(
    party: Party, msg: ClientInput, shape, input_id: int, nonce_id: bytes | None = None
) -> AShare:
    """A client input of either kind as an arithmetic share (bits: converted with one B2A, 2 rounds)."""
    if msg.kind == "bits":
        from protocol.mpc.boolean import b2a

        return b2a(receive_client_bits(party, msg, shape, input_id, nonce_id))
    return receive_client_share(party, msg, shape, input_id, nonce_id)


def _client_components(msg: ClientInput, own: set[int], expand, take_component) -> dict[int, torch.Tensor]:
    """The components a client's message gives this party: its seeds expanded, its sent component checked.

    Exactly the components in `own` must arrive, each once; `expand(comp, seed)` and `take_component(tensor)`
    are the kind-specific parts (`take_component` raises ShareError on a wrong dtype or shape).
    """
    comps: dict[int, torch.Tensor] = {}
    for comp, seed in msg.seeds.items():
        if comp not in own or not isinstance(seed, bytes) or len(seed) != KEY_BYTES:
            raise ShareError("client input carries a malformed or misaddressed seed")
        comps[comp] = expand(comp, seed)
    if msg.component is not None:
        comp, tensor = msg.component
        if comp not in own or comp in comps:
            raise ShareError("client input carries a malformed or misaddressed component")
        comps[comp] = take_component(tensor)
    if set(comps) != own:
        raise ShareError("client input lacks a component this party must hold")
    return comps


def receive_client_bits(
    party: Party, msg: ClientInput, shape, input_id: int, nonce_id: bytes | None = None
) -> BShare:
    """Check a client's boolean input against the public metadata and expand it to 0/1 uint8 bit shares."""
    from protocol.mpc.boolean import plane_to_bits

    nonce_id = party.session_id if nonce_id is None else nonce_id
    shape = tuple(shape)
    if msg.kind != "bits" or msg.shape != shape or msg.input_id != input_id:
        raise ShareError(f"client input {msg.input_id} of shape {msg.shape} does not match "
                         f"the expected boolean input {input_id} of shape {shape}")
    count = math.prod(int(d) for d in shape)

    def unpack(packed: torch.Tensor) -> torch.Tensor:
        if packed.dtype != torch.uint8 or tuple(packed.shape) != (packed_bytes(shape),):
            raise ShareError("client input carries a malformed or misaddressed component")
        return plane_to_bits(packed, count).reshape(shape)

    if party.index == RELAYED_BY and (msg.component is None or msg.component[0] != RELAYED_COMPONENT):
        # Party 1 relays what it got in full as component 2: anything else would leave parties 1 and 2 holding
        # different component-2 shares (or, with no full component, fail the relay for the whole batch).
        raise ShareError(f"a boolean client input must carry component {RELAYED_COMPONENT} in full for party "
                         f"{RELAYED_BY} to relay")
    comps = _client_components(msg, own_upload_components(party.index, "bits"),
                               lambda comp, seed: _expand_bits(seed, nonce_id, input_id, comp, shape), unpack)
    # The relay round (every party takes part, so rounds stay in lock-step): party 1 -> party 2, component 2.
    receiver = RELAYED_TO
    nbytes = packed_bytes(shape)
    with party.label("relay"):
        got = party.exchange(
            {receiver: msg.component[1]} if party.index == RELAYED_BY else {},
            {RELAYED_BY: ((nbytes,), torch.uint8)} if party.index == receiver else {})
    if party.index == receiver:
        comps[RELAYED_COMPONENT] = plane_to_bits(got[RELAYED_BY], count).reshape(shape)
    return BShare(party, comps[party.index], comps[(party.index + 1) % 3])


def receive_client_share(
    party: Party, msg: ClientInput, shape, input_id: int, nonce_id: bytes | None = None
) -> AShare:
    """Check a client's message against the public metadata and expand it (no communication).

    `nonce_id` is the id the client shared under (`client_share`'s session_id): the
    request id when the client does not know the parties' MPC session; default
    this party's session id.
    """
    nonce_id = party.session_id if nonce_id is None else nonce_id
    shape = tuple(shape)
    if msg.kind != "ring" or msg.shape != shape or msg.input_id != input_id:
        raise ShareError(f"client input {msg.input_id} of shape {msg.shape} does not match "
                         f"the expected input {input_id} of shape {shape}")
    def checked(tensor: torch.Tensor) -> torch.Tensor:
        if tensor.dtype != RING_DTYPE or tuple(tensor.shape) != shape:
            raise ShareError("client input carries a malformed or misaddressed component")
        return tensor

    comps = _client_components(msg, {party.index, (party.index + 1) % 3},
                               lambda comp, seed: _expand(seed, nonce_id, input_id, comp, shape), checked)
    return AShare(party, comps[party.index], comps[(party.index + 1) % 3], msg.frac)


# -- outputs ------------------------------------------------------------------
def reveal(x: AShare) -> torch.Tensor:
    """Open x to all three parties (1 round, 8 bytes/elem per party); returns ring values."""
    party = x.party
    with party.label("reveal"):
        got = party.exchange({party.next: x.a}, {party.prev: (tuple(x.shape), RING_DTYPE)})
    return x.a + x.b + got[party.prev]


def reveal_to(x: AShare, receiver: int) -> torch.Tensor | None:
    """Open x to one party only (1 round, 8 bytes/elem from one party)."""
    party = x.party
    with party.label("reveal_to"):
        if party.index == (receiver - 1) % 3:
            party.exchange({receiver: x.a}, {})
            return None
        if party.index == receiver:
            got = party.exchange({}, {(receiver - 1) % 3: (tuple(x.shape), RING_DTYPE)})
            return x.a + x.b + got[(receiver - 1) % 3]
        party.exchange({}, {})
        return None


def output_for_client(x: AShare) -> torch.Tensor:
    """This party's message to an outside client entitled to x: one component,
    re-randomised by a fresh zero-sharing so the three messages are uniform given x."""
    party = x.party
    alpha = party.prg_next.random(x.shape) - party.prg_prev.random(x.shape)
    return x.a + alpha


def client_reconstruct(messages: list[torch.Tensor]) -> torch.Tensor:
    """A client's reconstruction from the three parties' `output_for_client` messages."""
    if len(messages) != 3:
        raise ShareError("need exactly one message from each of the three parties")
    shapes = {tuple(m.shape) for m in messages}
    if len(shapes) != 1 or any(m.dtype != RING_DTYPE for m in messages):
        raise ShareError("client output messages disagree in shape or dtype")
    return messages[0] + messages[1] + messages[2]


def reveal_boolean(x: BShare) -> torch.Tensor:
    """Open a boolean share to all three parties (1 round, |x| bytes per party)."""
    party = x.party
    with party.label("reveal"):
        got = party.exchange({party.next: x.a}, {party.prev: (tuple(x.shape), x.dtype)})
    return x.a ^ x.b ^ got[party.prev]
