"""Boolean protocols (protocol.mpc.boolean): AND/XOR, bit planes, A2B, MSB, B2A and bit injection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.mpc import boolean, io, ring
from protocol.mpc.errors import ShareError
from protocol.mpc.shares import BShare
from tests.protocol.conftest import (
    ashare_from,
    bshare_from,
    components,
    open_arith,
    open_bool,
    random_int64,
    run,
    split_arith,
    split_bool,
)

INT64 = st.integers(min_value=-(1 << 63), max_value=(1 << 63) - 1)
I64_MIN, I64_MAX = -(1 << 63), (1 << 63) - 1


def bits_of(values: list[int], nbits: int) -> np.ndarray:
    """(nbits, n) 0/1 reference: bit k of each value's two's complement."""
    return np.array([[(v >> k) & 1 for v in values] for k in range(nbits)], dtype=np.uint8)


def split_bits(bits: torch.Tensor, gen: torch.Generator) -> list[torch.Tensor]:
    """Three 0/1 uint8 components XOR-ing to `bits`."""
    c0 = torch.randint(0, 2, bits.shape, generator=gen, dtype=torch.uint8)
    c1 = torch.randint(0, 2, bits.shape, generator=gen, dtype=torch.uint8)
    return [c0, c1, bits ^ c0 ^ c1]


def gen_(seed: int = 7) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# -- AND / XOR ---------------------------------------------------------------------
def _and_xor(party, xc, yc):
    x, y = bshare_from(party, xc), bshare_from(party, yc)
    before = party.meter.snapshot()
    z = x & y
    after = party.meter.snapshot()
    w = x ^ y
    return components(z), components(w), io.reveal_boolean(z), (after.rounds - before.rounds,
                                                                after.bytes_sent - before.bytes_sent)


@pytest.mark.parametrize("dtype,shape", [(torch.int64, (1000,)), (torch.int64, (3, 5)), (torch.uint8, (777,)),
                                         (torch.uint8, (2, 3, 4))])
def test_and_xor_random(dtype, shape):
    g = gen_()
    if dtype == torch.int64:
        xv, yv = random_int64(shape, g), random_int64(shape, g)
    else:
        xv = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
        yv = torch.randint(0, 256, shape, generator=g, dtype=torch.uint8)
    res = run(_and_xor, split_bool(xv, g), split_bool(yv, g))
    assert torch.equal(open_bool([r[0] for r in res]), xv & yv)
    assert torch.equal(open_bool([r[1] for r in res]), xv ^ yv)
    elem = torch.empty((), dtype=dtype).element_size()
    for r in res:
        assert torch.equal(r[2], xv & yv)
        assert r[3] == (1, math.prod(shape) * elem)  # 1 round, |x| bytes per party


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(INT64, INT64), min_size=1, max_size=20))
def test_and_xor_property(pairs):
    g = gen_(len(pairs))
    xv = torch.tensor([p[0] for p in pairs], dtype=torch.int64)
    yv = torch.tensor([p[1] for p in pairs], dtype=torch.int64)
    res = run(_and_xor, split_bool(xv, g), split_bool(yv, g))
    assert open_bool([r[0] for r in res]).tolist() == [a & b for a, b in pairs]
    assert open_bool([r[1] for r in res]).tolist() == [a ^ b for a, b in pairs]


def test_public_boolean_ops():
    g = gen_()
    xv = random_int64((64,), g)
    pub = random_int64((64,), g)

    def prog(party, xc):
        x = bshare_from(party, xc)
        return [components(v) for v in (x ^ pub, pub ^ x, x ^ 5, x & pub, x & 0xFF)]

    res = run(prog, split_bool(xv, g))
    refs = [xv ^ pub, xv ^ pub, xv ^ 5, xv & pub, xv & 0xFF]
    for k, ref in enumerate(refs):
        assert torch.equal(open_bool([r[k] for r in res]), ref)


def test_not_bits():
    g = gen_()
    bits = torch.randint(0, 2, (50,), generator=g, dtype=torch.uint8)

    def prog(party, bc):
        return components(bshare_from(party, bc).not_bits())

    assert torch.equal(open_bool(run(prog, split_bits(bits, g))), 1 - bits)


def test_and_rejects_mismatch():
    g = gen_()

    def prog(party, a, b, c):
        x, y, z = bshare_from(party, a), bshare_from(party, b), bshare_from(party, c)
        with pytest.raises(ShareError):
            boolean.and_(x, y)  # shapes differ
        with pytest.raises(ShareError):
            boolean.and_(x, z)  # dtypes differ
        return True

    a = split_bool(random_int64((4,), g), g)
    b = split_bool(random_int64((5,), g), g)
    c = split_bool(torch.zeros(4, dtype=torch.uint8), g)
    assert all(run(prog, a, b, c))


def test_xor_shape_mismatch_raises_share_error():
    g = gen_()

    def prog(party, a, b):
        x, y = bshare_from(party, a), bshare_from(party, b)
        with pytest.raises(ShareError):
            x ^ y
        return True

    assert all(run(prog, split_bool(random_int64((4,), g), g), split_bool(random_int64((3,), g), g)))


def test_boolean_ops_reject_shares_of_other_sessions():
    def prog(party):
        z = torch.zeros(3, dtype=torch.int64)
        return BShare(party, z, z.clone())

    r1, r2 = run(prog), run(prog)
    with pytest.raises(ShareError):
        r1[0] ^ r2[0]
    with pytest.raises(ShareError):
        boolean.and_(r1[0], r2[0])
    with pytest.raises(ShareError):
        r1[0] & r1[1]


# -- bit planes ---------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 7, 8, 9, 63, 64, 65, 1000])
def test_words_to_planes_matches_reference(n):
    words = random_int64((n,), gen_(n))
    words[0] = I64_MIN
    planes = boolean.words_to_planes(words).numpy()
    assert planes.shape == (64, (n + 7) // 8) and planes.dtype == np.uint8
    ref = bits_of(words.tolist(), 64)  # (64, n)
    for k in range(64):
        assert np.array_equal(np.unpackbits(planes[k], count=n, bitorder="little"), ref[k]), f"plane {k}"
        # padding bits beyond n are zero
        assert np.all(np.unpackbits(planes[k], bitorder="little")[n:] == 0)


def test_plane_bit_packing_round_trip():
    bits = torch.randint(0, 2, (3, 21), generator=gen_(), dtype=torch.uint8)
    plane = boolean.bits_to_plane(bits)
    assert plane.shape == (3, 3)
    assert torch.equal(boolean.plane_to_bits(plane, 21), bits)


# -- A2B ------------------------------------------------------------------------------
def _a2b(party, xc, nbits):
    x = ashare_from(party, xc, 0)
    before = party.meter.snapshot().rounds
    b = boolean.a2b_low_bits(x, nbits)
    return components(b), party.meter.snapshot().rounds - before


@settings(max_examples=25, deadline=None)
@given(st.lists(INT64, min_size=1, max_size=20), st.integers(1, 64))
def test_a2b_low_bits_property(values, nbits):
    g = gen_(len(values) + nbits)
    xv = torch.tensor(values, dtype=torch.int64)
    res = run(_a2b, split_arith(xv, g), nbits)
    got = open_bool([r[0] for r in res])
    assert got.dtype == torch.uint8 and tuple(got.shape) == (nbits, len(values))
    assert np.array_equal(got.numpy(), bits_of(values, nbits))
    for r in res:
        assert r[1] == 2 + math.ceil(math.log2(nbits))


@pytest.mark.parametrize("nbits", [1, 2, 5, 16, 37, 64])
def test_a2b_low_bits_shapes_and_edges(nbits):
    g = gen_(nbits)
    xv = random_int64((3, 11), g)
    xv[0, :6] = torch.tensor([0, -1, 1, I64_MIN, I64_MAX, 1 << 40])

    def prog(party, xc):
        return components(boolean.a2b_low_bits(ashare_from(party, xc, ring.FRAC_BITS), nbits))

    got = open_bool(run(prog, split_arith(xv, g)))
    ref = bits_of(xv.reshape(-1).tolist(), nbits).reshape(nbits, 3, 11)
    assert np.array_equal(got.numpy(), ref)


def test_a2b_rejects_bad_nbits():
    def prog(party):
        x = io.share_from_party(party, 0, torch.zeros(2) if party.index == 0 else None, (2,))
        for nbits in (0, 65):
            with pytest.raises(ShareError):
                boolean.a2b_low_bits(x, nbits)
        return True

    assert all(run(prog))


# -- MSB --------------------------------------------------------------------------------
MSB_EDGES = [0, 1, -1, int(ring.encode(2.0**-18)), int(ring.encode(-(2.0**-18))), (1 << 62) - 1, -(1 << 62),
             -(1 << 62) + 1, int(ring.encode(ring.MAX_ENCODE_MAGNITUDE - 1)),
             int(ring.encode(-ring.MAX_ENCODE_MAGNITUDE + 1)), I64_MIN, I64_MAX, 1 << 62, -(1 << 62) - 1, 2, -2]


def _msb(party, xc, frac):
    x = ashare_from(party, xc, frac)
    before = party.meter.snapshot().rounds
    m = boolean.msb(x)
    return components(m), party.meter.snapshot().rounds - before


def test_msb_edge_values():
    g = gen_()
    xv = torch.tensor(MSB_EDGES, dtype=torch.int64)
    res = run(_msb, split_arith(xv, g), ring.FRAC_BITS)
    got = open_bool([r[0] for r in res])
    assert got.dtype == torch.uint8
    assert got.tolist() == [1 if v < 0 else 0 for v in MSB_EDGES]
    assert [r[1] for r in res] == [8, 8, 8]


@pytest.mark.parametrize("shape", [(), (1,), (13,), (4, 5), (2, 3, 7), (1000,)])
def test_msb_shapes(shape):
    g = gen_(len(shape))
    xv = random_int64(shape, g) >> 1
    res = run(_msb, split_arith(xv, g), 0)
    got = open_bool([r[0] for r in res])
    assert tuple(got.shape) == shape
    assert torch.equal(got, (xv < 0).to(torch.uint8))
    assert [r[1] for r in res] == [8, 8, 8]


@settings(max_examples=25, deadline=None)
@given(st.lists(INT64, min_size=1, max_size=30))
def test_msb_property(values):
    g = gen_(len(values))
    res = run(_msb, split_arith(torch.tensor(values, dtype=torch.int64), g), 0)
    assert open_bool([r[0] for r in res]).tolist() == [int(v < 0) for v in values]


def test_msb_of_fixed_point_input_is_sign(rng):
    vals = torch.from_numpy(np.concatenate([rng.normal(0, 1e3, 500), [0.0, 2.0**-18, -(2.0**-18), 8e12, -8e12]]))

    def prog(party):
        x = io.share_from_party(party, 1, vals if party.index == 1 else None, tuple(vals.shape))
        return io.reveal_boolean(boolean.msb(x))

    got = run(prog)[2]
    assert torch.equal(got, (ring.encode(vals) < 0).to(torch.uint8))
    assert torch.equal(got, (vals < 0).to(torch.uint8))


# -- bit injection ---------------------------------------------------------------------------
def _inject(party, bc, xc, frac):
    b = bshare_from(party, bc)
    x = ashare_from(party, xc, frac) if xc is not None else None
    before = party.meter.snapshot()
    y = boolean.bit_mul(b, x) if x is not None else boolean.b2a(b)
    after = party.meter.snapshot()
    return components(y), y.frac, (after.rounds - before.rounds, after.bytes_sent - before.bytes_sent)


@pytest.mark.parametrize("shape", [(1,), (7,), (9,), (4, 6), (1000,)])
def test_b2a(shape):
    g = gen_(len(shape))
    bits = torch.randint(0, 2, shape, generator=g, dtype=torch.uint8)
    res = run(_inject, split_bits(bits, g), None, 0)
    assert torch.equal(open_arith([r[0] for r in res]), bits.to(torch.int64))
    assert all(r[1] == 0 for r in res)
    assert all(r[2][0] == 2 for r in res)


@pytest.mark.parametrize("shape", [(1,), (13,), (3, 5), (1000,)])
def test_bit_mul(shape):
    g = gen_(len(shape) + 100)
    bits = torch.randint(0, 2, shape, generator=g, dtype=torch.uint8)
    xv = random_int64(shape, g)
    xv.reshape(-1)[0] = I64_MIN
    res = run(_inject, split_bits(bits, g), split_arith(xv, g), ring.FRAC_BITS)
    assert torch.equal(open_arith([r[0] for r in res]), bits.to(torch.int64) * xv)
    assert all(r[1] == ring.FRAC_BITS for r in res)
    n = math.prod(shape)
    costs = sorted(r[2] for r in res)
    # 2 rounds; helper 16 bytes/elem, openers 8 bytes/elem + the packed bit opening
    assert costs == sorted([(2, 16 * n), (2, 8 * n + (n + 7) // 8), (2, 8 * n + (n + 7) // 8)])


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1), INT64), min_size=1, max_size=20))
def test_bit_mul_property(pairs):
    g = gen_(len(pairs))
    bits = torch.tensor([p[0] for p in pairs], dtype=torch.uint8)
    xv = torch.tensor([p[1] for p in pairs], dtype=torch.int64)
    res = run(_inject, split_bits(bits, g), split_arith(xv, g), 0)
    assert open_arith([r[0] for r in res]).tolist() == [b * v for b, v in pairs]


def test_bit_mul_rejects_bad_inputs():
    g = gen_()

    def prog(party, bc, xc, wc):
        b, x, w = bshare_from(party, bc), ashare_from(party, xc, 0), bshare_from(party, wc)
        with pytest.raises(ShareError):
            boolean.bit_mul(b, x)  # shape mismatch
        with pytest.raises(ShareError):
            boolean.bit_mul(w, None)  # not uint8 bits
        return True

    bc = split_bits(torch.zeros(4, dtype=torch.uint8), g)
    xc = split_arith(torch.zeros(5, dtype=torch.int64), g)
    wc = split_bool(torch.zeros(4, dtype=torch.int64), g)
    assert all(run(prog, bc, xc, wc))


def test_relu_pipeline_msb_then_bit_mul(rng):
    vals = torch.from_numpy(rng.normal(0, 100, 300))

    def prog(party):
        x = io.share_from_party(party, 0, vals if party.index == 0 else None, (300,))
        pos = boolean.msb(x).not_bits()
        return io.reveal(boolean.bit_mul(pos, x))

    got = run(prog)[0]
    assert torch.equal(got, ring.encode(vals).clamp(min=0))
