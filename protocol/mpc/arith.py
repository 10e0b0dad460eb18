"""Arithmetic protocols on replicated shares: multiplication, matmul, truncation.

Costs (per output element, per party, n = elements):
- mul / matmul without truncation: 1 round, 8 bytes (ABY3 resharing of the
  3-of-3 local product with a PRG zero-sharing).
- truncation (standalone): 2 rounds, 16 bytes on average (the helper role
  rotates among parties: two parties send 16, the helper 16).
- mul / matmul with truncation fused: 2 rounds, 64 bytes over all parties
  (21.3 on average per party), one round fewer than mul then truncate.

Truncation is the dealer-assisted protocol with a known-zero top bit
(Dalskov-Escudero-Keller 2020, as SPU's 2-round variant): the value is biased
by 2^62 so its top bit is 0, masked by a random r known only to the helper,
opened to the other two, and the wrap of x + r is computed from the public top
bit of the opening and the shared top bit of r.  The result is floor(x / 2^m)
or one more (rounded up with probability equal to the dropped fraction, so
unbiased on average), for every |x| < 2^62: it never fails catastrophically, unlike
ABY3's local truncation (failure probability ~2^-17 per element at realistic
magnitudes).  The helper never sees the opening, the openers never see r.
"""

from __future__ import annotations

import torch

from protocol.mpc import native
from protocol.mpc.errors import ShareError
from protocol.mpc.party import Party
from protocol.mpc.ring import FRAC_BITS, RING_DTYPE, TRUNC_SAFE_BITS, encode
from protocol.mpc.ring_matmul import RIGHT_LIMB_CACHE_BYTES, RightLimbs, right_limbs, ring_matmul
from protocol.mpc.shares import AShare, broadcasts

_LOW63 = (1 << 63) - 1
_BIAS = 1 << TRUNC_SAFE_BITS  # makes every |x| < 2^62 non-negative with top bit 0


def _pow2(exponent: int | torch.Tensor) -> int | torch.Tensor:
    """2^e for an int or an int64 tensor of exponents in 0..62."""
    if isinstance(exponent, torch.Tensor):
        return torch.ones((), dtype=RING_DTYPE) << exponent
    return 1 << exponent


def reshare(party: Party, z: torch.Tensor, frac: int) -> AShare:
    """Turn this party's 3-of-3 additive component z into a replicated share (1 round)."""
    alpha = party.prg_next.random(z.shape) - party.prg_prev.random(z.shape)
    mine = z + alpha
    with party.label("reshare"):
        got = party.exchange({party.prev: mine}, {party.next: (tuple(z.shape), RING_DTYPE)})
    return AShare(party, mine, got[party.next], frac)


def reshare_2of2(party: Party, roles: tuple[int, int, int], y: torch.Tensor | None, shape, frac: int) -> AShare:
    """Turn a 2-of-2 sharing held by the two openers into a replicated share (1 round).

    Component(opener1) comes from K(helper, opener1), component(helper) from
    K(opener2, helper); component(opener2) = y minus both, exchanged masked.
    """
    d, p1, p2 = roles
    i = party.index
    shape = tuple(shape)
    if i == d:
        comp_p1 = party.prg_next.random(shape)
        comp_d = party.prg_prev.random(shape)
        party.exchange({}, {})
        return AShare(party, comp_d, comp_p1, frac)
    if i == p1:
        comp_p1 = party.prg_prev.random(shape)
        masked = y - comp_p1
        got = party.exchange({p2: masked}, {p2: (shape, RING_DTYPE)})
        return AShare(party, comp_p1, masked + got[p2], frac)
    comp_d = party.prg_next.random(shape)
    masked = y - comp_d
    got = party.exchange({p1: masked}, {p1: (shape, RING_DTYPE)})
    return AShare(party, got[p1] + masked, comp_d, frac)


def _check_bits(bits: int | torch.Tensor) -> None:
    if isinstance(bits, torch.Tensor):
        if bits.numel() and not (0 < int(bits.min()) and int(bits.max()) < 63):
            raise ShareError("truncation bits must be in 1..62")
    elif not 0 < bits < 63:
        raise ShareError(f"truncation bits must be in 1..62, got {bits}")


def _truncate(
    party: Party,
    roles: tuple[int, int, int],
    own: torch.Tensor | None,
    bits: int | torch.Tensor,
    frac_out: int,
    helper_contributes: bool,
    shape: tuple[int, ...] | None = None,
    checked: bool = False,
) -> AShare:
    """Core of truncation: the openers' contributions `own` (and the helper's, if
    `helper_contributes`) add up to the value v; returns floor(v / 2^bits) (or one more).
    `bits` may be a tensor of per-element amounts (broadcast against `own`).
    The helper may pass own=None when it does not contribute (then `shape` is required);
    `checked` skips the range check of `bits` when the caller has done it.

    The arithmetic is written with few torch calls (this runs on nearly every round), using
    ring identities that give the same values mod 2^64 as the textbook form, with
    c_msb = [c < 0] and the arithmetic shift c >> m = ((c & (2^63 - 1)) >> m) - c_msb 2^(63-m):
      opener 1: y = (c >> m) - u1 - 2^(62-m) + where(c_msb, 2 - v1, v1) 2^(63-m)
                  (the textbook (c & low63) >> m - u1 + (c_msb + (1 - 2 c_msb) v1) 2^(63-m) - 2^(62-m));
      opener 2: y = where(c_msb, -v2, v2) 2^(63-m) - u2   (the textbook -u2 + (1 - 2 c_msb) v2 2^(63-m));
      helper: v = [r < 0] as r's arithmetic shift by 63, negated.
    Every message carries exactly the textbook values, and the PRG draws are unchanged.
    """
    if not checked:
        _check_bits(bits)
    tensor_bits = isinstance(bits, torch.Tensor)
    if tensor_bits:
        bits = bits.to(RING_DTYPE)  # no copy when already int64, as truncate_many's are
    d, p1, p2 = roles
    i = party.index
    if shape is None:
        shape = tuple(own.shape)
    with party.label("trunc"):
        if i == d:
            # K(d, p1) = prg_next, K(p2, d) = prg_prev.
            # One draw per PRG for all its masks: the same keystream bytes, in the same order, as one draw
            # per mask (the rows of the batch), for one PRG call instead of up to four.
            if helper_contributes:
                r1, u1, v1, mask_d1 = party.prg_next.random((4, *shape))
                r2, mask_d2 = party.prg_prev.random((2, *shape))
            else:
                r1, u1, v1 = party.prg_next.random((3, *shape))
                r2 = party.prg_prev.random(shape)
            r = r1 + r2
            # u - u1 with u = (r & (2^63 - 1)) >> m; v - v1 with v = [r < 0] = -(r >> 63); in place on fresh tensors.
            u_masked = torch.bitwise_and(r, _LOW63).bitwise_right_shift_(bits).sub_(u1)
            v_masked = r.bitwise_right_shift_(63).neg_().sub_(v1)
            if helper_contributes:
                party.exchange({p1: own + mask_d2, p2: torch.stack([u_masked, v_masked, own + mask_d1])}, {})
            else:
                party.exchange({p2: torch.stack([u_masked, v_masked])}, {})
            return reshare_2of2(party, roles, None, shape, frac_out)
        if i == p1:
            if helper_contributes:
                r1, u1, v1, mask_d1 = party.prg_prev.random((4, *shape))
            else:
                r1, u1, v1 = party.prg_prev.random((3, *shape))
            mine = r1.add_(own).add_(_BIAS)  # own + r1 + 2^62; r1 is this call's own buffer
            expect = {p2: (shape, RING_DTYPE)}
            if helper_contributes:
                expect[d] = (shape, RING_DTYPE)
            got = party.exchange({p2: mine - mask_d1 if helper_contributes else mine}, expect)
            c = mine + got[p2]
            if helper_contributes:
                c.add_(got[d])
            w = torch.where(c < 0, 2 - v1, v1)
            y = c.bitwise_right_shift_(bits).sub_(u1)
            if tensor_bits:
                y.add_(w.mul_(_pow2(63 - bits))).sub_(_pow2(TRUNC_SAFE_BITS - bits))
            else:
                y.add_(w, alpha=1 << (63 - bits)).sub_(1 << (TRUNC_SAFE_BITS - bits))
            return reshare_2of2(party, roles, y, shape, frac_out)
        # opener 2: K(p2, d) = prg_next.
        if helper_contributes:
            r2, mask_d2 = party.prg_next.random((2, *shape))
        else:
            r2 = party.prg_next.random(shape)
        mine = r2.add_(own)
        got = party.exchange(
            {p1: mine - mask_d2 if helper_contributes else mine},
            {p1: (shape, RING_DTYPE), d: ((3 if helper_contributes else 2, *shape), RING_DTYPE)},
        )
        from_d = got[d]
        c = mine + got[p1]
        if helper_contributes:
            c.add_(from_d[2])
        v2 = from_d[1] * _pow2(63 - bits)
        y = torch.where(c < 0, -v2, v2).sub_(from_d[0])
        return reshare_2of2(party, roles, y, shape, frac_out)


def truncate_additive(party: Party, z: torch.Tensor, bits: int, frac_out: int) -> AShare:
    """Truncate a value given as 3-of-3 additive components z (one per party) by `bits`.

    2 rounds, 64 bytes per element over all parties.  Requires |v| < 2^62; the result
    is floor(v / 2^bits) or one more, as a replicated share.
    """
    return _truncate(party, party.dealer_roles(), z, bits, frac_out, helper_contributes=True)


def product_additive(x: AShare, y: AShare) -> torch.Tensor:
    """This party's 3-of-3 additive part of x * y (element-wise, broadcasting), at frac x.frac + y.frac:
    local, no communication; the three parties' parts sum to the product."""
    if x.party is not y.party:
        raise ShareError("shares belong to different parties or sessions")
    return x.a * (y.a + y.b) + x.b * y.a


def truncate_many(party: Party, terms: list[tuple[torch.Tensor, int, int]]) -> list[AShare]:
    """Several independent truncations in one 2-round protocol.

    Each term is (this party's 3-of-3 additive part z, frac of z, frac wanted); a replicated
    share x enters as (x.a, x.frac, ...), a product as (product_additive(x, y), ...).  Every
    term is truncated exactly as truncate_additive would (same bound |v| < 2^62); they
    share the rounds and the helper.
    """
    if not terms:
        return []
    amounts = [frac_in - frac_out for _, frac_in, frac_out in terms]
    for m in amounts:
        if m < 1:
            raise ShareError("truncate_many terms must drop at least one fractional bit")
        _check_bits(m)  # here in Python, not as a min/max over a tensor of per-element amounts
    roles = party.dealer_roles()
    uniform = all(m == amounts[0] for m in amounts)
    if len(terms) == 1:  # the same values as the flattened batch of one, without the copies
        z, _, frac_out = terms[0]
        return [_truncate(party, roles, z, amounts[0], frac_out, helper_contributes=True, checked=True)]
    flat = torch.cat([z.reshape(-1) for z, _, _ in terms])
    # A shift by an int where all terms drop the same number of bits (mul_many's usual case) is the
    # same as by a tensor of that amount, in fewer torch calls.
    bits = amounts[0] if uniform else torch.cat(
        [torch.full((z.numel(),), m, dtype=RING_DTYPE) for (z, _, _), m in zip(terms, amounts, strict=True)])
    out = _truncate(party, roles, flat, bits, 0, helper_contributes=True, checked=True)
    shares, start = [], 0
    for z, _, frac_out in terms:
        end = start + z.numel()
        shares.append(AShare(party, out.a[start:end].reshape(z.shape), out.b[start:end].reshape(z.shape), frac_out))
        start = end
    return shares


def mul_many(pairs: list[tuple[AShare, AShare, int]]) -> list[AShare]:
    """Independent products (x, y, out_frac), each truncated to its out_frac, in one 2-round protocol."""
    if not pairs:
        return []
    return truncate_many(pairs[0][0].party, [(product_additive(x, y), x.frac + y.frac, f) for x, y, f in pairs])


def truncate(x: AShare, bits: int) -> AShare:
    """Divide by 2^bits: floor(x / 2^bits) or one more (at most 1 ulp off); frac drops by `bits`.

    2 rounds, 48 bytes per element over all parties (16 on average): the openers
    hold a 2-of-2 sharing of x already (c_p1 + c_p2 and c_d), so the helper only
    deals the mask's shares.
    """
    roles = x.party.dealer_roles()
    d, p1, _ = roles
    i = x.party.index
    own = None if i == d else (x.a + x.b if i == p1 else x.b)  # the helper contributes nothing
    return _truncate(x.party, roles, own, bits, x.frac - bits, helper_contributes=False, shape=tuple(x.shape))


def rescale(x: AShare, frac: int) -> AShare:
    """Bring x to `frac` fractional bits (truncate down, or shift up exactly)."""
    if frac == x.frac:
        return x
    if frac > x.frac:
        return x.upscale(frac)
    return truncate(x, x.frac - frac)


def _finish_product(party: Party, z: torch.Tensor, frac_in: int, out_frac: int) -> AShare:
    if out_frac > frac_in:
        raise ShareError("a product cannot gain fractional bits")
    if out_frac == frac_in:
        return reshare(party, z, out_frac)
    return truncate_additive(party, z, frac_in - out_frac, out_frac)


def _default_out_frac(x: AShare, y: AShare, out_frac: int | None) -> int:
    return max(x.frac, y.frac) if out_frac is None else out_frac


def mul(x: AShare, y: AShare, out_frac: int | None = None) -> AShare:
    """Element-wise product (broadcasting); truncated to out_frac (default max of the inputs')."""
    if x.party is not y.party:
        raise ShareError("shares belong to different parties or sessions")
    if x.shape != y.shape and not broadcasts(x.shape, y.shape):
        raise ShareError(f"cannot multiply shapes {tuple(x.shape)} and {tuple(y.shape)}")
    with x.party.label("mul"):
        z = x.a * (y.a + y.b) + x.b * y.a
        return _finish_product(x.party, z, x.frac + y.frac, _default_out_frac(x, y, out_frac))


def matmul(x: AShare, y: AShare, out_frac: int | None = None) -> AShare:
    """Batched matrix product (torch.matmul broadcasting rules), truncated like mul.

    Local work per party: two ring products, x_i @ (y_i + y_(i+1)) + x_(i+1) @ y_i
    (additive_matmul below; with a weight's cached limbs when it has them).
    """
    if x.party is not y.party:
        raise ShareError("shares belong to different parties or sessions")
    if x.dim() < 2 or y.dim() < 2 or x.shape[-1] != y.shape[-2]:
        raise ShareError(f"cannot matmul shapes {tuple(x.shape)} and {tuple(y.shape)}")
    with x.party.label("matmul"):
        z = additive_matmul(x, y)
        return _finish_product(x.party, z, x.frac + y.frac, _default_out_frac(x, y, out_frac))


def _encode_public(value, frac: int) -> torch.Tensor:
    if isinstance(value, torch.Tensor) and not value.is_floating_point():
        return value.to(RING_DTYPE) << frac
    return encode(value, frac)


def mul_public(x: AShare, value, frac: int = FRAC_BITS) -> AShare:
    """Multiply by a public real (scalar or tensor): local product, then one truncation.

    The constant is encoded with `frac` fractional bits (not x's), so integer
    shares can be scaled too; the result keeps x's scale.
    """
    k = _encode_public(value, frac)
    with x.party.label("mul_public"):
        return truncate(AShare(x.party, x.a * k, x.b * k, x.frac + frac), frac)


def matmul_public(x: AShare, w: torch.Tensor, frac: int = FRAC_BITS) -> AShare:
    """x @ W for a public real matrix W (public-weights mode): local, then truncation."""
    k = _encode_public(w, frac)
    with x.party.label("matmul_public"):
        return truncate(AShare(x.party, ring_matmul(x.a, k), ring_matmul(x.b, k), x.frac + frac), frac)


def matmul_public_left(w: torch.Tensor, x: AShare, frac: int = FRAC_BITS) -> AShare:
    k = _encode_public(w, frac)
    with x.party.label("matmul_public"):
        return truncate(AShare(x.party, k @ x.a, k @ x.b, x.frac + frac), frac)


# -- share-level matrix products on the pure int64 kernel (protocol.mpc.ring_matmul) ----------------
def additive_matmul(x: AShare, y: AShare) -> torch.Tensor:
    """This party's 3-of-3 additive part of x @ y (frac x.frac + y.frac), local: x_i @ (y_i + y_(i+1)) +
    x_(i+1) @ y_i, with y's limbs if a RightLimbCache attached them."""
    sum_limbs, a_limbs = y.right_limbs if y.right_limbs is not None else (None, None)
    return ring_matmul(x.a, y.component_sum(), sum_limbs) + ring_matmul(x.b, y.a, a_limbs)


class RightLimbCache:
    """The limb stacks of long-lived right operands, by name, within RIGHT_LIMB_CACHE_BYTES.

    A party's model shares outlive its sessions, but each session wraps them in new AShare objects (and the
    LM head in a new transposed view): `attach` gives such a share the limbs made for the same components
    (same storage, shape and strides) the first time, so they are converted once per daemon, not per step.
    An entry keeps the components it was made for alive: a freed tensor's address could otherwise be reused by
    a new one (reloaded shares), which would then match the entry and get another tensor's limbs.
    """

    def __init__(self, max_bytes: int = RIGHT_LIMB_CACHE_BYTES) -> None:
        self.max_bytes = max_bytes
        self.nbytes = 0
        # name -> (identity, the components it was taken from, their limbs)
        self._entries: dict[str, tuple[tuple, tuple[torch.Tensor, torch.Tensor], tuple[RightLimbs, RightLimbs]]] = {}

    @staticmethod
    def _identity(w: AShare) -> tuple:
        return (w.a.data_ptr(), w.b.data_ptr(), tuple(w.shape), w.a.stride(), w.b.stride())

    def _contiguous(self, name: str, w: AShare) -> AShare:
        """With the native kernel: w itself, or for a strided view (the transposed LM head) its components made
        contiguous once and kept by name, so a product does not copy the matrix every step."""
        if w.a.is_contiguous() and w.b.is_contiguous():
            return w
        ident = self._identity(w)
        entry = self._entries.get(name)
        if entry is None or entry[0] != ident:
            if entry is not None or self.nbytes + 2 * 8 * w.numel() > self.max_bytes:
                return w
            made = (w.a.contiguous(), w.b.contiguous())
            self._entries[name] = (ident, (w.a, w.b), made)  # type: ignore[assignment]
            self.nbytes += 2 * 8 * w.numel()
            entry = self._entries[name]
        a, b = entry[2]  # type: ignore[misc]
        return AShare(w.party, a, b, w.frac)

    def attach(self, name: str, w: AShare) -> AShare:
        """w, with its limbs attached if they are (or can be) cached; a 2-D share only. With the native ring
        kernel a matrix is multiplied in one pass (protocol.mpc.native): no limbs are made or kept."""
        if native.library() is not None:
            return self._contiguous(name, w)
        ident = self._identity(w)
        entry = self._entries.get(name)
        if entry is not None and entry[0] == ident:
            w.right_limbs = entry[2]
            return w
        if w.dim() != 2 or entry is not None:  # not a matrix, or another tensor under a known name: leave it
            return w
        size = 2 * 3 * 8 * w.numel()
        if self.nbytes + size > self.max_bytes:
            return w
        limbs = (right_limbs(w.component_sum()), right_limbs(w.a))
        self._entries[name] = (ident, (w.a, w.b), limbs)
        self.nbytes += sum(x.nbytes for x in limbs)
        w.right_limbs = limbs
        return w


# -- layers whose parameters are secret or public -------------------------------------------------------------
Operand = AShare | torch.Tensor
"""A layer's parameter: secret-shared, or public (a model served with public weights, as the benchmarks do)."""


def operand(v: Operand) -> AShare | torch.Tensor:
    """v as a share's operand: a share as it is, a public tensor as float64 (added or multiplied as a constant)."""
    return v if isinstance(v, AShare) else v.to(torch.float64)


def frac_of(v: Operand) -> int:
    """The fixed-point scale v takes part in a product with: a share's own, FRAC_BITS for a public tensor."""
    return v.frac if isinstance(v, AShare) else FRAC_BITS


def linear(x: AShare, w: Operand, b: Operand | None = None) -> AShare:
    """x @ w + b for a secret or public w and b: the secret product reshares and truncates (matmul), the public
    one is local before its truncation (matmul_public); adding b is local either way."""
    y = matmul(x, w) if isinstance(w, AShare) else matmul_public(x, w)
    return y if b is None else y + operand(b)


def additive_product(party: Party, u: Operand, w: Operand) -> torch.Tensor:
    """This party's 3-of-3 additive part of u @ w (frac: frac_of(u) + frac_of(w)), for shared or public u and w
    (a public one encoded at FRAC_BITS); local, for a caller that truncates several products in one round."""
    if isinstance(u, AShare) and isinstance(w, AShare):
        return additive_matmul(u, w)
    if isinstance(u, AShare):
        return ring_matmul(u.a, encode(w.to(torch.float64), FRAC_BITS))
    u_ring = encode(u.to(torch.float64), FRAC_BITS)
    if isinstance(w, AShare):
        return ring_matmul(u_ring.reshape(1, -1), w.a).reshape(w.shape[-1])
    prod = ring_matmul(u_ring.reshape(1, -1), encode(w.to(torch.float64), FRAC_BITS)).reshape(w.shape[-1])
    return prod if party.index == 0 else torch.zeros_like(prod)
