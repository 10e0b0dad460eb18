"""Boolean protocols: AND, bit-sliced adders (A2B, MSB), bit injection (B2A, b * x).

Bit-sliced layout: a tensor of n int64 words becomes 64 "bit planes", plane k
holding bit k of every element packed 8 per byte.  An AND on planes costs
exactly one bit per bit-AND on the wire, so a carry tree that only computes
what it needs is cheap:

- MSB of an arithmetic share (the basis of every comparison): 8 rounds and
  ~25 bytes per element per party (one 8-byte reshare by one party, one 63-bit
  AND for the generate bits, then a 6-level carry tree of 118 bit-ANDs).
- A2B of the low L bits (for normalisation): Kogge-Stone over L planes.
- Bit injection b * x (b a shared bit, x arithmetic): 2 rounds, 16 bytes from
  the helper, 8 + 1/8 from each opener (dealer-assisted, helper role rotates):
  the openers learn b xor rho for a random bit rho only the helper knows.
"""

from __future__ import annotations

import numpy as np
import torch

from protocol.mpc.arith import reshare_2of2
from protocol.mpc.errors import ShareError
from protocol.mpc.ring import RING_DTYPE
from protocol.mpc.shares import AShare, BShare

WORD_BITS = 64


# -- AND ------------------------------------------------------------------------
def and_(x: BShare, y: BShare) -> BShare:
    """Bitwise AND of two boolean shares of equal shape and dtype: 1 round, |x| bits per party."""
    if x.party is not y.party:
        raise ShareError("shares belong to different parties or sessions")
    if x.shape != y.shape or x.dtype != y.dtype:
        raise ShareError(f"AND needs equal shapes and dtypes, got {tuple(x.shape)}/{x.dtype} "
                         f"and {tuple(y.shape)}/{y.dtype}")
    party = x.party
    z = (x.a & (y.a ^ y.b)) ^ (x.b & y.a)
    z = z ^ party.prg_next.random(z.shape, z.dtype) ^ party.prg_prev.random(z.shape, z.dtype)
    with party.label("and"):
        got = party.exchange({party.prev: z}, {party.next: (tuple(z.shape), z.dtype)})
    return BShare(party, z, got[party.next])


# -- bit planes -----------------------------------------------------------------
_T8_STEPS = (
    (7, np.uint64(0x00AA00AA00AA00AA)),
    (14, np.uint64(0x0000CCCC0000CCCC)),
    (28, np.uint64(0x00000000F0F0F0F0)),
)
"""Masked-shift steps of an 8x8 bit-matrix transpose in a 64-bit word (Hacker's Delight 7-3)."""


def words_to_planes(words: torch.Tensor) -> torch.Tensor:
    """(n,) int64 -> (64, ceil(n/8)) uint8: plane k packs bit k of every word (little-endian bits).

    Vectorised bit transpose: gather byte j of 8 consecutive words into one 64-bit
    word, transpose that 8x8 bit matrix with masked shifts, and the result's byte b
    is the packed byte of plane 8j + b.  ~10x faster than unpackbits/packbits.
    """
    n = words.numel()
    groups = (n + 7) // 8
    flat = words.reshape(n).contiguous().numpy().view(np.uint64)
    if groups * 8 != n:
        flat = np.concatenate([flat, np.zeros(groups * 8 - n, dtype=np.uint64)])
    # (groups, 8 elements, 8 bytes) -> (8 bytes j, groups, 8 elements) -> one word per (j, group)
    gathered = flat.view(np.uint8).reshape(groups, 8, 8).transpose(2, 0, 1).copy().view(np.uint64)
    x = gathered.reshape(8, groups)
    for shift, mask in _T8_STEPS:
        t = (x ^ (x >> np.uint64(shift))) & mask
        x = x ^ t ^ (t << np.uint64(shift))
    # byte b of word (j, g) is plane 8j + b at group g
    planes = x.view(np.uint8).reshape(8, groups, 8).transpose(0, 2, 1).reshape(64, groups)
    return torch.from_numpy(np.ascontiguousarray(planes))


def plane_to_bits(plane: torch.Tensor, n: int) -> torch.Tensor:
    """(..., nbytes) uint8 packed bits -> (..., n) uint8 0/1."""
    bits = np.unpackbits(plane.contiguous().numpy(), axis=-1, count=n, bitorder="little")
    return torch.from_numpy(bits)


def bits_to_plane(bits: torch.Tensor) -> torch.Tensor:
    """(..., n) uint8 0/1 -> (..., ceil(n/8)) packed."""
    return torch.from_numpy(np.packbits(bits.contiguous().numpy(), axis=-1, bitorder="little"))


def _planes(x: BShare) -> BShare:
    return BShare(x.party, words_to_planes(x.a), words_to_planes(x.b))


def _two_operand_boolean(x: AShare) -> tuple[BShare, BShare]:
    """Boolean shares of A = c_s + c_(s+1) and B = c_(s+2) with A + B = x (1 round).

    Party s knows A and reshares it (component s from K(s-1, s), component s+1
    = A ^ that, sent to s+1); B is already held by parties s+1 and s+2.
    """
    party = x.party
    s = party.next_dealer()
    i = party.index
    flat_a, flat_b = x.a.reshape(-1), x.b.reshape(-1)
    shape = (flat_a.numel(),)
    zero = torch.zeros(shape, dtype=RING_DTYPE)
    with party.label("a2b_input"):
        if i == s:
            m = party.prg_prev.random(shape)
            masked = (flat_a + flat_b) ^ m
            party.exchange({(s + 1) % 3: masked}, {})
            return BShare(party, m, masked), BShare(party, zero, zero)
        if i == (s + 1) % 3:
            got = party.exchange({}, {s: (shape, RING_DTYPE)})
            return BShare(party, got[s], zero), BShare(party, zero, flat_b.clone())
        m = party.prg_next.random(shape)
        party.exchange({}, {})
        return BShare(party, zero, m), BShare(party, flat_a.clone(), zero)


def msb(x: AShare) -> BShare:
    """Shared top bit of x (1 iff x < 0 as a signed ring value), as 0/1 uint8 of x's shape.

    8 rounds: 1 reshare + 1 generate-AND + 6 carry-tree levels over bits 0..62.
    """
    party = x.party
    shape = tuple(x.shape)
    n = x.numel()
    with party.label("msb"):
        a_words, b_words = _two_operand_boolean(x)
        pa, pb = _planes(a_words), _planes(b_words)
        low_a, low_b = pa[: WORD_BITS - 1], pb[: WORD_BITS - 1]
        g = and_(low_a, low_b)  # generate bits of positions 0..62
        p = low_a ^ low_b  # propagate bits
        while g.shape[0] > 1:
            groups = g.shape[0]
            pairs = groups // 2
            g_lo, g_hi = g[0 : 2 * pairs : 2], g[1 : 2 * pairs : 2]
            p_lo, p_hi = p[0 : 2 * pairs : 2], p[1 : 2 * pairs : 2]
            # The lowest group never needs its propagate bit (no carry enters bit 0).
            left = _cat([p_hi, p_hi[1:]])
            right = _cat([g_lo, p_lo[1:]])
            prod = and_(left, right)
            new_g = g_hi ^ prod[:pairs]
            new_p = _cat([p_hi[:1], prod[pairs:]])  # slot 0 is a placeholder
            if groups % 2:
                new_g = _cat([new_g, g[groups - 1 :]])
                new_p = _cat([new_p, p[groups - 1 :]])
            g, p = new_g, new_p
        top = pa[WORD_BITS - 1] ^ pb[WORD_BITS - 1] ^ g[0]
        return BShare(party, plane_to_bits(top.a, n).reshape(shape), plane_to_bits(top.b, n).reshape(shape))


def _cat(parts: list[BShare]) -> BShare:
    return BShare(parts[0].party, torch.cat([q.a for q in parts]), torch.cat([q.b for q in parts]))


def a2b_low_bits(x: AShare, nbits: int) -> BShare:
    """Shared bits 0..nbits-1 of x as 0/1 uint8 of shape (nbits, *x.shape).

    Kogge-Stone prefix over nbits planes: 1 + 1 + ceil(log2 nbits) rounds.
    """
    if not 1 <= nbits <= WORD_BITS:
        raise ShareError("nbits must be in 1..64")
    party = x.party
    shape = tuple(x.shape)
    n = x.numel()
    with party.label("a2b"):
        a_words, b_words = _two_operand_boolean(x)
        pa, pb = _planes(a_words)[:nbits], _planes(b_words)[:nbits]
        g = and_(pa, pb)
        p = pa ^ pb
        dist = 1
        while dist < nbits:
            # positions k >= dist: G_k ^= P_k & G_(k-dist); P_k &= P_(k-dist) (P only if still needed)
            need_p = dist * 2 < nbits
            left = _cat([p[dist:], p[dist:]]) if need_p else p[dist:]
            right = _cat([g[:-dist], p[:-dist]]) if need_p else g[:-dist]
            prod = and_(left, right)
            m = nbits - dist
            g = _cat([g[:dist], g[dist:] ^ prod[:m]])
            if need_p:
                p = _cat([p[:dist], prod[m:]])
            dist *= 2
        # sum bit k = a_k ^ b_k ^ carry_into_k, carry_into_k = G_(k-1:0)
        carries = _cat([BShare(party, torch.zeros_like(g.a[:1]), torch.zeros_like(g.b[:1])), g[:-1]])
        sum_planes = pa ^ pb ^ carries
        return BShare(
            party,
            plane_to_bits(sum_planes.a, n).reshape(nbits, *shape),
            plane_to_bits(sum_planes.b, n).reshape(nbits, *shape),
        )


# -- bit injection ---------------------------------------------------------------
def bit_mul(bits: BShare, x: AShare | None) -> AShare:
    """b * x for shared bits b (0/1 uint8) and arithmetic x of the same shape; x=None gives B2A.

    2 rounds.  Helper d draws a random bit rho = rho1 ^ rho2 (rho1 known to opener
    p1, rho2 to p2), gives the openers additive shares of rho and of rho * x, and the
    openers open e = b ^ rho to each other; then b*x = e*x + (1 - 2e) * rho*x.
    """
    party = bits.party
    if bits.dtype != torch.uint8:
        raise ShareError("bit_mul expects 0/1 uint8 bit shares")
    shape = tuple(bits.shape)
    if x is not None:
        if x.party is not party:
            raise ShareError("shares belong to different parties or sessions")
        if tuple(x.shape) != shape:
            raise ShareError(f"bit_mul needs equal shapes, got {shape} and {tuple(x.shape)}")
    frac = 0 if x is None else x.frac
    n = int(np.prod(shape, dtype=np.int64))
    nbytes = (n + 7) // 8
    d, p1, p2 = roles = party.dealer_roles()
    i = party.index
    with party.label("bit_inject"):
        if i == d:
            rho1 = plane_to_bits(party.prg_next.random((nbytes,), torch.uint8), n).reshape(shape)
            g1 = party.prg_next.random(shape)
            rho2 = plane_to_bits(party.prg_prev.random((nbytes,), torch.uint8), n).reshape(shape)
            rho = (rho1 ^ rho2).to(RING_DTYPE)
            sends = {p2: rho - g1}
            if x is not None:
                kappa = party.prg_prev.random(shape)
                sends[p1] = rho * (x.a + x.b) + kappa
            party.exchange(sends, {})
            return reshare_2of2(party, roles, None, shape, frac)
        if i == p1:
            rho1 = plane_to_bits(party.prg_prev.random((nbytes,), torch.uint8), n).reshape(shape)
            g1 = party.prg_prev.random(shape)
            mine = bits.a ^ bits.b ^ rho1
            expect = {p2: ((nbytes,), torch.uint8)}
            if x is not None:
                expect[d] = (shape, RING_DTYPE)
            got = party.exchange({p2: bits_to_plane(mine.reshape(-1))}, expect)
            e = (mine ^ plane_to_bits(got[p2], n).reshape(shape)).to(RING_DTYPE)
            if x is None:
                y = e + (1 - 2 * e) * g1
            else:
                y = e * (x.a + x.b) + (1 - 2 * e) * (g1 * x.b + got[d])
            return reshare_2of2(party, roles, y, shape, frac)
        rho2 = plane_to_bits(party.prg_next.random((nbytes,), torch.uint8), n).reshape(shape)
        kappa = party.prg_next.random(shape) if x is not None else None
        mine = bits.b ^ rho2
        got = party.exchange(
            {p1: bits_to_plane(mine.reshape(-1))}, {p1: ((nbytes,), torch.uint8), d: (shape, RING_DTYPE)}
        )
        e = (mine ^ plane_to_bits(got[p1], n).reshape(shape)).to(RING_DTYPE)
        g2 = got[d]
        y = (1 - 2 * e) * g2 if x is None else e * x.b + (1 - 2 * e) * (g2 * x.a - kappa)
        return reshare_2of2(party, roles, y, shape, frac)


def b2a(bits: BShare) -> AShare:
    """Arithmetic share (frac 0) of shared 0/1 bits: 2 rounds."""
    return bit_mul(bits, None)

