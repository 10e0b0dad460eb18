"""The ring Z_2^64 on torch int64, and the fixed-point encoding used on it.

Why int64: torch int64 add/mul/matmul wrap around mod 2^64 exactly (two's
complement), and torch's int64 matmul is ~10x faster than numpy uint64 here.
Every share component in the engine is an int64 tensor interpreted mod 2^64.
"""

from __future__ import annotations

import math

import numpy as np
import torch

RING_BITS = 64
"""Ring size: Z_2^64, as ABY3 and SecretFlow SPU (FM64) use; one torch int64 word."""

RING_DTYPE = torch.int64

FRAC_BITS = 18
"""Default fractional bits of the fixed-point encoding.

SPU's FM64 default is 18, CrypTen's 16.  18 gives an ulp of 2^-18 ~ 3.8e-6, which
the nonlinear error bounds need (rsqrt to 1e-3 relative down to 1/sqrt(1e3)), while
leaving products of two encoded values (2F = 36 fractional bits) room up to
|x*y| < 2^(TRUNC_SAFE_BITS - 36) = 2^26 ~ 6.7e7 before truncation fails.
"""

TRUNC_SAFE_BITS = 62
"""Truncation is within one ulp (floor or floor + 1) for ring values with |v| < 2^62 (see
`protocol.mpc.arith.truncate`): the protocol adds a public bias of 2^62 and relies on
the biased value having a zero top bit."""

MAX_ENCODE_MAGNITUDE = 2.0 ** (TRUNC_SAFE_BITS - FRAC_BITS - 1)
"""Largest |x| accepted by `encode` at the default FRAC_BITS (2^43): any larger
value could not be truncated correctly even before it is multiplied."""

_TWO_64 = 1 << 64


def encode(values: torch.Tensor | np.ndarray | float | list, frac_bits: int = FRAC_BITS) -> torch.Tensor:
    """Encode real values as fixed point: round(x * 2^frac_bits) as int64.

    Raises ValueError for non-finite values or values whose encoding would leave
    the range in which truncation is exact (|x| >= 2^(61 - frac_bits)).
    """
    x = torch.as_tensor(values, dtype=torch.float64)
    if not bool(torch.isfinite(x).all()):
        raise ValueError("cannot encode non-finite values (nan or inf) as fixed point")
    limit = 2.0 ** (TRUNC_SAFE_BITS - frac_bits - 1)
    if x.numel() and float(x.abs().max()) >= limit:
        raise ValueError(
            f"value out of fixed-point range: |x| must be < 2^{TRUNC_SAFE_BITS - frac_bits - 1} "
            f"at {frac_bits} fractional bits"
        )
    return torch.round(x * (2.0**frac_bits)).to(RING_DTYPE)


def decode(ring_values: torch.Tensor, frac_bits: int = FRAC_BITS) -> torch.Tensor:
    """Decode int64 ring values (two's complement) to float64 reals."""
    if ring_values.dtype != RING_DTYPE:
        raise TypeError(f"ring values must be int64, got {ring_values.dtype}")
    # Split into high and low 32-bit halves so that no float64 rounding happens
    # before the scaling (values up to 2^63 are not exact in float64).
    hi = (ring_values >> 32).to(torch.float64)
    lo = (ring_values & 0xFFFFFFFF).to(torch.float64)
    return (hi * 4294967296.0 + lo) / (2.0**frac_bits)


def public_int(value: int) -> int:
    """Reduce a Python int into the signed int64 range (mod 2^64)."""
    value %= _TWO_64
    return value - _TWO_64 if value >= 1 << 63 else value


def to_unsigned_float(ring_values: torch.Tensor) -> np.ndarray:
    """Map ring elements to [0, 1) (as x mod 2^64 / 2^64) for statistical tests."""
    u = ring_values.numpy().view(np.uint64)
    return (u >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def bits_needed(max_abs: float) -> int:
    """Bits needed for |x| <= max_abs (used for range documentation)."""
    return max(0, math.ceil(math.log2(max_abs + 1)))
