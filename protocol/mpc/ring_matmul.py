"""Exact int64 matrix products mod 2^64, and the additive part of a product of two replicated shares.

torch's int64 matmul is exact mod 2^64 but not BLAS: ~0.2-0.5 G multiply-adds per second on this CPU.  Above
a few rows the product is faster as float64 BLAS products of the operands' limbs (LIMB_BITS), every partial
sum an integer below 2^53.  A right operand used many times (a model's weight share: every decode step uses
each matrix once) keeps its limb stacks (`RightLimbCache`), so a step of PREPARED_MIN_ROWS or more rows converts
only the activations. All of this is the fallback: where the native ring kernel is built (protocol.mpc.native), a
matrix right operand goes to it, and no limbs are made.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from protocol.mpc import native
from protocol.mpc.ring import RING_DTYPE

LIMB_BITS = (22, 21, 21)
"""Three limbs (bits 0-21, 22-42, 43-63) in float64.  Of the nine limb products only those landing below bit
64 count: A0 B0 at bit 0, A0 B1 + A1 B0 at bit 22, and at bit 43 A0 B2 + A2 B0 + 2 A1 B1 (A1 B1 lands at bit
44: doubling A1 is exact).  Each term is below 2^44 (A0 B0) or 2^43 (the rest), so a sum over an inner slice
of LIMB_INNER_MAX elements stays below 2^53, exact in float64's mantissa: 6 limb products in 3 BLAS calls,
where 16-bit limbs need 10 in 4."""
_LIMB_SHIFTS = (0, LIMB_BITS[0], LIMB_BITS[0] + LIMB_BITS[1])
_LIMB_MASKS = tuple((1 << w) - 1 for w in LIMB_BITS)
LIMB_INNER_MAX = (1 << 53) // (3 << 43)
"""341: inner elements per limb product call; the bit-43 sum has 3 terms below 2^43 per element.  A longer
inner axis is summed in int64 (mod 2^64) over slices of at most this many."""

LIMB_CHUNK_ELEMENTS = 1 << 22
"""ring_matmul takes a 2-D right operand larger than this many elements in column slices: its float64 limbs
(3 x 8 bytes per element, held twice while stacked) would otherwise add ~48 bytes per weight element at once,
1.8 GB for GPT-2 base's 768 x 50257 LM head; a slice of 2^22 elements keeps that to 192 MiB."""

LIMB_MATMUL_MIN_ROWS = 8
LIMB_MATMUL_MIN_MACS = 1 << 20
"""Below 8 output rows (e.g. one decode position) or 2^20 multiply-adds torch's int64 kernel is faster when
the right operand's limbs must be made for the call (their conversion costs more than the product saves);
above, the limbs are 2-5x faster on this CPU (280 x 1024 @ 1024 x 256: 328 ms int64, 63 ms in limbs, measured
beside a running demo)."""

PREPARED_MIN_ROWS = LIMB_MATMUL_MIN_ROWS
"""Even with the right operand's limbs made beforehand, few rows stay on torch's int64 kernel: the limb products
read 6 float64 copies of the matrix where int64 reads one, and three parties on two cores share the memory
bandwidth.  Alone in one process, 4 x 256 @ 256 x 768 took 4.4 ms in int64 and 2.7 ms from cached limbs; but in the
secure urban-4 demo, with cached limbs from 2 rows up, a 4-request decode of 4,639 rounds took 7.9-9.3 s where
int64 took 6.9-7.4 s."""

RIGHT_LIMB_CACHE_BYTES = 1 << 30
"""Per party: the shipped 4 x 256 model's matrices (c_attn, both c_proj, c_fc per layer, the embedding and
the transposed LM head, 4.2 M elements) take 201 MB of limbs (2 operands x 3 limbs x 8 bytes per element);
GPT-2 base's would take ~4 GB, so only the matrices that fit in the first GiB are kept."""


def _limbs(t: torch.Tensor) -> tuple[torch.Tensor, ...]:
    return tuple(((t >> shift) & mask).to(torch.float64) for shift, mask in zip(_LIMB_SHIFTS, _LIMB_MASKS, strict=True))


@dataclass(frozen=True)
class RightLimbs:
    """A right operand b (..., K, N) as `_limb_matmul` uses it: per inner slice of `step` rows, [B2; B0; B1]."""

    step: int
    stacks: tuple[torch.Tensor, ...]

    @property
    def nbytes(self) -> int:
        return sum(s.numel() * s.element_size() for s in self.stacks)


def _inner_step(k: int) -> int:
    slices = -(-k // LIMB_INNER_MAX)
    return -(-k // slices)  # equal slices: 1024 = 4 x 256, not 3 x 341 + 1


def right_limbs(b: torch.Tensor) -> RightLimbs:
    """b's limb stacks, one per inner slice."""
    step = _inner_step(b.shape[-2])
    stacks = []
    for j in range(0, b.shape[-2], step):
        b0, b1, b2 = _limbs(b[..., j:j + step, :])
        stacks.append(torch.cat([b2, b0, b1], dim=-2))
    return RightLimbs(step, tuple(stacks))


def ring_matmul(a: torch.Tensor, b: torch.Tensor, prepared: RightLimbs | None = None) -> torch.Tensor:
    """a @ b mod 2^64 (int64, torch.matmul broadcasting), exactly; `prepared`: right_limbs(b), made beforehand.

    A matrix right operand goes to the native kernel when it is built (protocol.mpc.native); otherwise, and for
    batched right operands (attention's q k^T and weights @ v):
    With enough rows, as float64 BLAS products of the operands' limbs: per inner slice of at most
    LIMB_INNER_MAX elements, [A1 A0 A2 2A1] against [B2; B0; B1] in three calls whose integer sums are all
    below 2^53, summed with their shifts in int64.
    """
    if b.dim() == 2 and a.dim() >= 1 and a.dtype == RING_DTYPE and b.dtype == RING_DTYPE:
        out = native.ring_gemm(a, b)  # one exact pass in C, 6-10x torch's int64 kernel (protocol.mpc.native)
        if out is not None:
            return out
    k = a.shape[-1]
    rows = a.numel() // max(k, 1)
    if prepared is not None and a.dim() >= 2 and rows >= PREPARED_MIN_ROWS:
        return _limb_matmul(a, prepared)
    if a.dim() < 2 or b.dim() < 2 or rows < LIMB_MATMUL_MIN_ROWS or rows * k * b.shape[-1] < LIMB_MATMUL_MIN_MACS:
        return a @ b
    n = b.shape[-1]
    if b.dim() == 2 and k * n > LIMB_CHUNK_ELEMENTS:  # a large weight: its limb copies a slice at a time
        step = max(1, LIMB_CHUNK_ELEMENTS // k)
        out = torch.empty((*a.shape[:-1], n), dtype=RING_DTYPE)
        for j in range(0, n, step):
            out[..., j:j + step] = _limb_matmul(a, right_limbs(b[:, j:j + step]))
        return out
    return _limb_matmul(a, right_limbs(b))


def _limb_matmul(a: torch.Tensor, right: RightLimbs) -> torch.Tensor:
    """The limb products of `ring_matmul`, one inner slice at a time."""
    out: torch.Tensor | None = None
    for j, stack in zip(range(0, a.shape[-1], right.step), right.stacks, strict=True):
        a0, a1, a2 = _limbs(a[..., j:j + right.step])
        w = a0.shape[-1]
        left = torch.cat([a1, a0, a2, a1 * 2], dim=-1)  # [A1 A0 A2 2A1]
        s0 = left[..., w:2 * w] @ stack[..., w:2 * w, :]  # A0 B0
        s1 = left[..., : 2 * w] @ stack[..., w:, :]  # A1 B0 + A0 B1
        s2 = left[..., w:] @ stack  # A0 B2 + A2 B0 + 2 A1 B1
        term = (s0.to(RING_DTYPE) + (s1.to(RING_DTYPE) << _LIMB_SHIFTS[1])
                + (s2.to(RING_DTYPE) << _LIMB_SHIFTS[2]))
        out = term if out is None else out + term
    assert out is not None
    return out
