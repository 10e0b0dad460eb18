"""Fixed-point encoding on Z_2^64 (protocol.mpc.ring)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.mpc import ring

ULP = 2.0**-ring.FRAC_BITS
LIMIT = 2.0 ** (ring.TRUNC_SAFE_BITS - ring.FRAC_BITS - 1)  # 2^43 at 18 fractional bits
INT64_MIN = -(1 << 63)
INT64_MAX = (1 << 63) - 1


def exact_decode(v: int, frac: int = ring.FRAC_BITS) -> float:
    """Correctly rounded v / 2^frac, independent of the implementation."""
    return float(Fraction(v, 1 << frac))


def test_constants_consistent():
    assert ring.RING_BITS == 64
    assert ring.RING_DTYPE == torch.int64
    assert ring.MAX_ENCODE_MAGNITUDE == LIMIT == 2.0**43


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-LIMIT, max_value=LIMIT, allow_nan=False, allow_infinity=False, exclude_min=True,
                 exclude_max=True))
def test_encode_decode_round_trip_within_half_ulp(x):
    enc = ring.encode(torch.tensor([x], dtype=torch.float64))
    assert enc.dtype == torch.int64
    back = float(ring.decode(enc)[0])
    # exact |back - x| (as Fractions), so float rounding in the check cannot hide an error
    assert abs(Fraction(back) - Fraction(x)) <= Fraction(1, 2 << ring.FRAC_BITS)
    # the encoding is the nearest integer to x * 2^F
    assert abs(Fraction(int(enc[0])) - Fraction(x) * (1 << ring.FRAC_BITS)) <= Fraction(1, 2)


@pytest.mark.parametrize("frac", [0, 8, 16, 18, 24, 40])
def test_round_trip_other_frac_bits(frac, rng):
    limit = 2.0 ** (ring.TRUNC_SAFE_BITS - frac - 1)
    x = rng.uniform(-1, 1, 2000) * rng.choice([1e-3, 1.0, 1e3, limit * 0.999], 2000)
    enc = ring.encode(x, frac)
    back = ring.decode(enc, frac).numpy()
    assert np.all(np.abs(back - x) <= 0.5 * 2.0**-frac)


def test_encode_accepts_scalars_lists_numpy():
    assert ring.encode(1.5).item() == 3 << (ring.FRAC_BITS - 1)
    assert ring.encode([0.0, -1.0]).tolist() == [0, -(1 << ring.FRAC_BITS)]
    assert ring.encode(np.array([2.0])).tolist() == [2 << ring.FRAC_BITS]
    assert ring.encode(torch.empty(0)).shape == (0,)


def test_encode_values_just_inside_range():
    below = math.nextafter(LIMIT, 0.0)
    enc = ring.encode([below, -below])
    assert int(enc[0]) == int(Fraction(below) * (1 << ring.FRAC_BITS))
    assert int(enc[1]) == -int(enc[0])
    assert abs(int(enc[0])) < 1 << (ring.TRUNC_SAFE_BITS - 1)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_encode_rejects_non_finite(bad):
    with pytest.raises(ValueError, match="non-finite"):
        ring.encode(torch.tensor([1.0, bad, 2.0]))


@pytest.mark.parametrize("bad", [LIMIT, -LIMIT, 2 * LIMIT, 1e300, -1e20])
def test_encode_rejects_out_of_range(bad):
    with pytest.raises(ValueError, match="out of fixed-point range"):
        ring.encode([0.0, bad])


def test_encode_range_scales_with_frac_bits():
    ring.encode([2.0**50], frac_bits=10)  # 2^50 < 2^51: fine at 10 bits
    with pytest.raises(ValueError):
        ring.encode([2.0**50], frac_bits=11)


@pytest.mark.parametrize("v", [INT64_MIN, INT64_MIN + 1, -1, 0, 1, INT64_MAX - 1, INT64_MAX,
                               (1 << 53) + 1, -(1 << 53) - 1, (1 << 62) - 1, -(1 << 62)])
def test_decode_extremes_correctly_rounded(v):
    got = float(ring.decode(torch.tensor([v], dtype=torch.int64))[0])
    assert got == exact_decode(v)


def test_decode_extreme_values_exact():
    got = ring.decode(torch.tensor([INT64_MIN, INT64_MAX, -1], dtype=torch.int64)).tolist()
    assert got[0] == -(2.0 ** (63 - ring.FRAC_BITS))
    assert got[1] == 2.0 ** (63 - ring.FRAC_BITS)  # 2^63 - 1 rounds to 2^63
    assert got[2] == -ULP


@settings(max_examples=300, deadline=None)
@given(st.integers(min_value=INT64_MIN, max_value=INT64_MAX), st.integers(min_value=0, max_value=40))
def test_decode_matches_exact_rational(v, frac):
    assert float(ring.decode(torch.tensor([v], dtype=torch.int64), frac)[0]) == exact_decode(v, frac)


def test_decode_rejects_non_int64():
    with pytest.raises(TypeError):
        ring.decode(torch.tensor([1.0]))


def test_public_int_reduces_mod_2_64():
    assert ring.public_int(1 << 63) == INT64_MIN
    assert ring.public_int(-1) == -1
    assert ring.public_int((1 << 64) + 5) == 5
    assert ring.public_int(INT64_MAX) == INT64_MAX


def test_to_unsigned_float_maps_ring_to_unit_interval():
    vals = torch.tensor([0, 1 << 62, INT64_MIN, -1, INT64_MAX], dtype=torch.int64)
    u = ring.to_unsigned_float(vals)
    assert u[0] == 0.0
    assert u[1] == 0.25
    assert u[2] == 0.5
    assert u[3] == ((1 << 53) - 1) / 2.0**53
    assert u[4] == ((1 << 52) - 1) / 2.0**53
    assert np.all((u >= 0) & (u < 1))


def test_int64_arithmetic_wraps_mod_2_64():
    # the engine relies on torch int64 add/mul/matmul wrapping exactly
    a = torch.tensor([INT64_MAX, INT64_MIN, 3], dtype=torch.int64)
    b = torch.tensor([1, -1, INT64_MAX], dtype=torch.int64)
    assert (a + b).tolist() == [ring.public_int(int(x) + int(y)) for x, y in zip(a.tolist(), b.tolist(), strict=True)]
    assert (a * b).tolist() == [ring.public_int(int(x) * int(y)) for x, y in zip(a.tolist(), b.tolist(), strict=True)]
    g = torch.Generator().manual_seed(1)
    m1 = torch.randint(INT64_MIN, INT64_MAX, (5, 7), generator=g, dtype=torch.int64)
    m2 = torch.randint(INT64_MIN, INT64_MAX, (7, 3), generator=g, dtype=torch.int64)
    ref = [[ring.public_int(sum(int(m1[i, k]) * int(m2[k, j]) for k in range(7))) for j in range(3)] for i in range(5)]
    assert (m1 @ m2).tolist() == ref


def test_bits_needed():
    assert ring.bits_needed(0) == 0
    assert ring.bits_needed(1) == 1
    assert ring.bits_needed(255) == 8
    assert ring.bits_needed(256) == 9
