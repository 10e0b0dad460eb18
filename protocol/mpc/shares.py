"""Typed secret-shared tensors: arithmetic (additive mod 2^64) and boolean (XOR).

Replicated 2-out-of-3 sharing: x = x0 + x1 + x2 (or x0 ^ x1 ^ x2); party i holds
components i and i+1 (`a` and `b`).  Any single party's pair is uniformly
random given x; any two parties together hold all three components, so the
scheme tolerates one (semi-honest) corrupted party, not two.

Shape operations apply the same view to both components and are free.  An
arithmetic share carries `frac`, the number of fixed-point fractional bits of
the value it encodes (0 for integers such as bits and one-hot vectors), so that
products are truncated exactly when they need to be.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch

from protocol.mpc.errors import ShareError
from protocol.mpc.ring import FRAC_BITS, RING_DTYPE, encode

if TYPE_CHECKING:
    from protocol.mpc.party import Party

Public = torch.Tensor | float | int

MEAN_CONST_FRAC = 24
"""Fractional bits of 1/n in `mean`: 1/768 keeps a relative rounding error of 2e-5
(at 18 bits it would be 3e-3); sums stay valid while |sum| < 2^(62 - 18 - 24) = 2^20."""


def _check_same(x: _Share, y: _Share) -> None:
    if x.party is not y.party:
        raise ShareError("shares belong to different parties or sessions")


def broadcasts(x: Sequence[int], y: Sequence[int]) -> bool:
    """Whether two shapes broadcast (torch's rules: aligned from the last axis, each pair of
    sizes equal or one of them 1; missing leading axes broadcast).  Written out because
    torch.broadcast_shapes costs ~25 us a call and its first call imports sympy through
    torch.fx (several hundred ms per process)."""
    return all(a == b or a == 1 or b == 1 for a, b in zip(reversed(x), reversed(y), strict=False))


def broadcast_shape(*shapes: Sequence[int]) -> tuple[int, ...] | None:
    """The shape that `shapes` broadcast to under torch's rules, or None if they do not broadcast
    (for request validation, which runs before any torch op: see `broadcasts`)."""
    out: list[int] = []
    for sizes in itertools.zip_longest(*(reversed(tuple(s)) for s in shapes), fillvalue=1):
        big = {n for n in sizes if n != 1}
        if len(big) > 1:
            return None
        out.append(big.pop() if big else 1)
    return tuple(reversed(out))


def _check_broadcast(x: _Share, shape) -> None:
    if x.shape != shape and not broadcasts(x.shape, shape):  # equal shapes (the common case) broadcast
        raise ShareError(f"shapes {tuple(x.shape)} and {tuple(shape)} do not broadcast")


class _Share:
    __slots__ = ("party", "a", "b")

    def __init__(self, party: Party, a: torch.Tensor, b: torch.Tensor) -> None:
        if a.shape != b.shape or a.dtype != b.dtype:
            raise ShareError("the two components of a share must have equal shape and dtype")
        self.party = party
        self.a = a
        self.b = b

    # views -----------------------------------------------------------------
    @property
    def shape(self) -> torch.Size:
        return self.a.shape

    def dim(self) -> int:
        return self.a.dim()

    def numel(self) -> int:
        return self.a.numel()

    def _same_kind(self, a: torch.Tensor, b: torch.Tensor):
        raise NotImplementedError

    def reshape(self, *shape):
        return self._same_kind(self.a.reshape(*shape), self.b.reshape(*shape))

    def flatten(self, start_dim: int = 0, end_dim: int = -1):
        return self._same_kind(self.a.flatten(start_dim, end_dim), self.b.flatten(start_dim, end_dim))

    def transpose(self, d0: int, d1: int):
        return self._same_kind(self.a.transpose(d0, d1), self.b.transpose(d0, d1))

    @property
    def T(self):
        return self.transpose(-2, -1)

    def permute(self, *dims):
        return self._same_kind(self.a.permute(*dims), self.b.permute(*dims))

    def unsqueeze(self, dim: int):
        return self._same_kind(self.a.unsqueeze(dim), self.b.unsqueeze(dim))

    def squeeze(self, dim: int):
        return self._same_kind(self.a.squeeze(dim), self.b.squeeze(dim))

    def expand(self, *shape):
        return self._same_kind(self.a.expand(*shape), self.b.expand(*shape))

    def broadcast_to(self, shape):
        return self._same_kind(self.a.broadcast_to(shape), self.b.broadcast_to(shape))

    def contiguous(self):
        return self._same_kind(self.a.contiguous(), self.b.contiguous())

    def __getitem__(self, index):
        return self._same_kind(self.a[index], self.b[index])

    def __len__(self) -> int:
        return len(self.a)


class AShare(_Share):
    """An arithmetic replicated share of an int64 tensor (mod 2^64)."""

    __slots__ = ("frac", "_component_sum", "right_limbs")

    def __init__(self, party: Party, a: torch.Tensor, b: torch.Tensor, frac: int = FRAC_BITS) -> None:
        if a.dtype != RING_DTYPE:
            raise ShareError(f"arithmetic share components must be int64, got {a.dtype}")
        super().__init__(party, a, b)
        self.frac = frac
        self._component_sum: torch.Tensor | None = None
        # (limbs of component_sum(), limbs of a) for this exact share as a matmul's right operand, when a
        # protocol.mpc.arith.RightLimbCache attached them (a weight share); None otherwise.
        self.right_limbs = None

    def component_sum(self) -> torch.Tensor:
        """a + b, computed once per share object (shares are never mutated): a weight
        matrix used in many products pays for the sum only once."""
        if self._component_sum is None:
            self._component_sum = self.a + self.b
        return self._component_sum

    def __repr__(self) -> str:  # never print component values
        return f"AShare(party={self.party.index}, shape={tuple(self.shape)}, frac={self.frac})"

    def _same_kind(self, a: torch.Tensor, b: torch.Tensor) -> AShare:
        return AShare(self.party, a, b, self.frac)

    def with_frac(self, frac: int) -> AShare:
        """Reinterpret (no arithmetic): the same ring value read with `frac` bits."""
        return AShare(self.party, self.a, self.b, frac)

    def upscale(self, frac: int) -> AShare:
        """Exact local rescaling to more fractional bits (multiply by 2^(frac - self.frac))."""
        if frac < self.frac:
            raise ShareError("upscale can only add fractional bits; use truncate to remove them")
        shift = frac - self.frac
        return AShare(self.party, self.a << shift, self.b << shift, frac)

    # linear ops --------------------------------------------------------------
    def _align(self, other: AShare) -> tuple[AShare, AShare]:
        _check_same(self, other)
        frac = max(self.frac, other.frac)
        return self.upscale(frac), other.upscale(frac)

    def _public_ring(self, value: Public) -> torch.Tensor:
        return encode(value, self.frac) if not isinstance(value, torch.Tensor) or value.is_floating_point() \
            else value.to(RING_DTYPE) << self.frac

    def add_public_ring(self, ring_value: torch.Tensor | int) -> AShare:
        """Add a public ring value (already encoded) to component 0."""
        i = self.party.index
        a, b = self.a, self.b
        if i == 0:
            a = a + ring_value
        elif i == 2:
            b = b + ring_value
        else:
            zero = torch.zeros((), dtype=RING_DTYPE)
            a, b = a + zero * ring_value, b + zero * ring_value  # broadcast shape like the others
        return AShare(self.party, a, b, self.frac)

    def __add__(self, other: AShare | Public) -> AShare:
        if isinstance(other, AShare):
            _check_broadcast(self, other.shape)
            x, y = self._align(other)
            return AShare(x.party, x.a + y.a, x.b + y.b, x.frac)
        ring = self._public_ring(other)
        _check_broadcast(self, ring.shape)
        return self.add_public_ring(ring)

    __radd__ = __add__

    def __neg__(self) -> AShare:
        return AShare(self.party, -self.a, -self.b, self.frac)

    def __sub__(self, other: AShare | Public) -> AShare:
        if isinstance(other, AShare):
            return self + (-other)
        ring = self._public_ring(other)
        _check_broadcast(self, ring.shape)
        return self.add_public_ring(-ring)

    def __rsub__(self, other: Public) -> AShare:
        return (-self) + other

    def mul_int(self, k: torch.Tensor | int) -> AShare:
        """Multiply by a public integer (tensor); exact and local, frac unchanged."""
        if isinstance(k, torch.Tensor):
            if k.is_floating_point():
                raise ShareError("mul_int takes integers; use mul_public for reals")
            k = k.to(RING_DTYPE)
        return AShare(self.party, self.a * k, self.b * k, self.frac)

    def __mul__(self, other: AShare | Public) -> AShare:
        from protocol.mpc import arith

        if isinstance(other, AShare):
            return arith.mul(self, other)
        if isinstance(other, int) and not isinstance(other, bool):
            return self.mul_int(other)
        return arith.mul_public(self, other)

    __rmul__ = __mul__

    def __matmul__(self, other: AShare | torch.Tensor) -> AShare:
        from protocol.mpc import arith

        if isinstance(other, AShare):
            return arith.matmul(self, other)
        return arith.matmul_public(self, other)

    def __rmatmul__(self, other: torch.Tensor) -> AShare:
        from protocol.mpc import arith

        return arith.matmul_public_left(other, self)

    def sum(self, dim: int | Sequence[int] | None = None, keepdim: bool = False) -> AShare:
        if dim is None:
            return AShare(self.party, self.a.sum().reshape(()), self.b.sum().reshape(()), self.frac)
        return AShare(self.party, self.a.sum(dim, keepdim=keepdim), self.b.sum(dim, keepdim=keepdim), self.frac)

    def mean(self, dim: int, keepdim: bool = False) -> AShare:
        from protocol.mpc import arith

        n = self.shape[dim]
        return arith.mul_public(self.sum(dim, keepdim), 1.0 / n, frac=MEAN_CONST_FRAC)


class BShare(_Share):
    """A boolean (XOR) replicated share: int64 words or uint8 bytes/bits."""

    def __repr__(self) -> str:
        return f"BShare(party={self.party.index}, shape={tuple(self.shape)}, dtype={self.a.dtype})"

    def _same_kind(self, a: torch.Tensor, b: torch.Tensor) -> BShare:
        return BShare(self.party, a, b)

    @property
    def dtype(self) -> torch.dtype:
        return self.a.dtype

    def xor_public(self, value: torch.Tensor | int) -> BShare:
        i = self.party.index
        a, b = self.a, self.b
        if isinstance(value, torch.Tensor):
            value = value.to(self.a.dtype)
        if i == 0:
            a = a ^ value
        elif i == 2:
            b = b ^ value
        else:
            zero = torch.zeros((), dtype=self.a.dtype)
            a, b = a ^ (zero & value), b ^ (zero & value)
        return BShare(self.party, a, b)

    def __xor__(self, other: BShare | torch.Tensor | int) -> BShare:
        if isinstance(other, BShare):
            _check_same(self, other)
            _check_broadcast(self, other.shape)
            return BShare(self.party, self.a ^ other.a, self.b ^ other.b)
        if isinstance(other, torch.Tensor):
            _check_broadcast(self, other.shape)
        return self.xor_public(other)

    __rxor__ = __xor__

    def __and__(self, other: BShare | torch.Tensor | int) -> BShare:
        from protocol.mpc import boolean

        if isinstance(other, BShare):
            return boolean.and_(self, other)
        if isinstance(other, torch.Tensor):
            other = other.to(self.a.dtype)
        return BShare(self.party, self.a & other, self.b & other)

    def not_bits(self) -> BShare:
        """Logical NOT of a share of 0/1 values."""
        return self.xor_public(1)


def cat(shares: Sequence[AShare | BShare], dim: int = 0):
    first = shares[0]
    for s in shares[1:]:
        _check_same(first, s)
        if type(s) is not type(first):
            raise ShareError("cannot concatenate arithmetic and boolean shares")
    a = torch.cat([s.a for s in shares], dim)
    b = torch.cat([s.b for s in shares], dim)
    if isinstance(first, AShare):
        fracs = {s.frac for s in shares}
        if len(fracs) != 1:
            raise ShareError("cannot concatenate shares with different fixed-point scales")
        return AShare(first.party, a, b, first.frac)
    return BShare(first.party, a, b)


def stack(shares: Sequence[AShare | BShare], dim: int = 0):
    return cat([s.unsqueeze(dim) for s in shares], dim)


def zeros_like_public(party: Party, shape, frac: int = FRAC_BITS) -> AShare:
    z = torch.zeros(shape, dtype=RING_DTYPE)
    return AShare(party, z, z.clone(), frac)


def public_share(party: Party, value: Public, frac: int = FRAC_BITS) -> AShare:
    """A trivial sharing of a public value (component 0 = value)."""
    ring = encode(value, frac) if not (isinstance(value, torch.Tensor) and not value.is_floating_point()) \
        else value.to(RING_DTYPE) << frac
    return zeros_like_public(party, ring.shape, frac).add_public_ring(ring)
