"""Arithmetic protocols (protocol.mpc.arith, AShare linear ops): exact and float64 references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.mpc import arith, io, ring, shares
from protocol.mpc.errors import ShareError
from protocol.mpc.party import Party, new_session_id
from protocol.mpc.shares import AShare
from tests.protocol.conftest import components, open_arith, random_int64, run, run0

F = ring.FRAC_BITS
ULP = 2.0**-F


def inp(party, owner, value, frac=F):
    """Share `value` from `owner` (every party passes the same value; only the owner's is used)."""
    return io.share_from_party(party, owner, value if party.index == owner else None, tuple(value.shape), frac)


def enc_ints(t: torch.Tensor, frac: int = F) -> np.ndarray:
    """Exact encodings as Python ints in an object array (reference arithmetic without overflow)."""
    return np.array(ring.encode(t, frac).tolist(), dtype=object)


def ring_ints(t: torch.Tensor) -> np.ndarray:
    return np.array(t.tolist(), dtype=object)


def floor_shift(a: np.ndarray, m: int) -> np.ndarray:
    return np.vectorize(lambda v: v >> m, otypes=[object])(a)


def assert_within_one_of_floor(got: torch.Tensor, exact_prod: np.ndarray, m: int):
    """got (ring values) is floor(exact/2^m) + delta with |delta| <= 1, elementwise."""
    ref = floor_shift(exact_prod, m)
    delta = ring_ints(got) - ref
    bad = [d for d in np.asarray(delta).reshape(-1) if abs(d) > 1]
    assert not bad, f"{len(bad)} elements off by more than one ulp, e.g. {bad[:5]}"


# -- linear ops -------------------------------------------------------------------
def test_linear_ops_exact(rng):
    xv = torch.from_numpy(rng.uniform(-1e6, 1e6, (3, 4)))
    yv = torch.from_numpy(rng.uniform(-1e6, 1e6, (3, 4)))
    cv = torch.from_numpy(rng.uniform(-100, 100, (4,)))

    def prog(party):
        x, y = inp(party, 0, xv), inp(party, 1, yv)
        outs = {
            "add": x + y,
            "sub": x - y,
            "neg": -x,
            "add_pub": x + 2.5,
            "radd_pub": 2.5 + x,
            "sub_pub": x - 2.5,
            "rsub_pub": 2.5 - x,
            "add_pub_tensor": x + cv,
            "add_pub_int_tensor": x + torch.tensor([1, 2, 3, 4]),
            "mul_int": x * 3,
            "mul_int_tensor": x.mul_int(torch.tensor([-1, 0, 1, 7])),
            "sum0": x.sum(0),
            "sum_all": x.sum(),
        }
        return {k: io.reveal(v) for k, v in outs.items()}

    got = run0(prog)
    ex, ey, ec = ring.encode(xv), ring.encode(yv), ring.encode(cv)
    e25 = ring.encode(2.5)
    ref = {
        "add": ex + ey,
        "sub": ex - ey,
        "neg": -ex,
        "add_pub": ex + e25,
        "radd_pub": ex + e25,
        "sub_pub": ex - e25,
        "rsub_pub": e25 - ex,
        "add_pub_tensor": ex + ec,
        "add_pub_int_tensor": ex + (torch.tensor([1, 2, 3, 4]) << F),
        "mul_int": ex * 3,
        "mul_int_tensor": ex * torch.tensor([-1, 0, 1, 7]),
        "sum0": ex.sum(0),
        "sum_all": ex.sum(),
    }
    for k in ref:
        assert torch.equal(got[k], ref[k]), k


def test_public_add_is_consistent_replicated_share():
    def prog(party):
        x = inp(party, 2, torch.tensor([1.0, -2.0]))
        return components(x + torch.tensor(0.75))

    parts = run(prog)
    assert torch.equal(open_arith(parts), ring.encode([1.75, -1.25]))


def test_add_aligns_fixed_point_scales():
    def prog(party):
        x = inp(party, 0, torch.tensor([1.5, -3.25]), frac=F)
        y = inp(party, 1, torch.tensor([0.5, 2.0]), frac=4)
        s = x + y
        return s.frac, io.reveal(s), io.reveal(y.upscale(F))

    frac, val, up = run0(prog)
    assert frac == F
    assert ring.decode(val).tolist() == [2.0, -1.25]
    assert torch.equal(up, ring.encode([0.5, 2.0]))


def test_upscale_rejects_fewer_bits():
    def prog(party):
        x = inp(party, 0, torch.tensor([1.0]))
        with pytest.raises(ShareError):
            x.upscale(F - 1)
        return True

    assert run0(prog)


def test_shape_views_are_free_and_consistent(rng):
    xv = torch.from_numpy(rng.uniform(-5, 5, (2, 3, 4)))

    def prog(party):
        x = inp(party, 0, xv)
        before = party.meter.snapshot().rounds
        views = [x.reshape(6, 4), x.transpose(0, 2), x.permute(2, 0, 1), x[1, :, 2:], x.flatten(),
                 x.unsqueeze(0).squeeze(0), x.T, shares.cat([x, x], 1), shares.stack([x, x], 0)]
        assert party.meter.snapshot().rounds == before
        return [io.reveal(v) for v in views]

    got = run0(prog)
    e = ring.encode(xv)
    refs = [e.reshape(6, 4), e.transpose(0, 2), e.permute(2, 0, 1), e[1, :, 2:], e.flatten(), e, e.transpose(-2, -1),
            torch.cat([e, e], 1), torch.stack([e, e], 0)]
    for g, r in zip(got, refs, strict=True):
        assert torch.equal(g, r)


# -- multiplication --------------------------------------------------------------------
@pytest.mark.parametrize("shapes", [((6,), (6,)), ((4, 1, 3), (5, 1)), ((3,), ()), ((2, 3), (1, 3))])
def test_mul_broadcasting_vs_exact_and_float64(shapes, rng):
    sx, sy = shapes
    xv = torch.from_numpy(rng.uniform(-3000, 3000, sx))
    yv = torch.from_numpy(rng.uniform(-3000, 3000, sy))

    def prog(party):
        z = inp(party, 0, xv) * inp(party, 1, yv)
        return z.frac, io.reveal(z)

    frac, got = run0(prog)
    assert frac == F
    assert got.shape == torch.broadcast_shapes(sx, sy)
    ex, ey = np.broadcast_arrays(enc_ints(xv), enc_ints(yv))
    assert_within_one_of_floor(got, ex * ey, F)
    ref = (xv * yv).numpy()
    bound = ULP * (1.0 + 0.5 * (np.abs(np.broadcast_to(xv.numpy(), ref.shape)) +
                                np.abs(np.broadcast_to(yv.numpy(), ref.shape))) + 0.25 * ULP) + 1e-12 * np.abs(ref)
    assert np.all(np.abs(ring.decode(got).numpy() - ref) <= bound)


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.floats(-8000, 8000), st.floats(-8000, 8000)), min_size=1, max_size=30))
def test_mul_property_within_one_ulp_of_exact_floor(pairs):
    xv = torch.tensor([p[0] for p in pairs], dtype=torch.float64)
    yv = torch.tensor([p[1] for p in pairs], dtype=torch.float64)

    def prog(party):
        return io.reveal(arith.mul(inp(party, 0, xv), inp(party, 2, yv)))

    assert_within_one_of_floor(run0(prog), enc_ints(xv) * enc_ints(yv), F)


def test_mul_integer_shares_exact(gen):
    xv = random_int64((100,), gen)
    yv = random_int64((100,), gen)

    def prog(party):
        z = inp(party, 0, xv, frac=0) * inp(party, 1, yv, frac=0)
        return z.frac, io.reveal(z)

    frac, got = run0(prog)
    assert frac == 0
    assert got.tolist() == [ring.public_int(int(a) * int(b)) for a, b in zip(xv.tolist(), yv.tolist(), strict=True)]


def test_mul_without_truncation_keeps_double_scale(rng):
    xv = torch.from_numpy(rng.uniform(-100, 100, 50))
    yv = torch.from_numpy(rng.uniform(-100, 100, 50))

    def prog(party):
        z = arith.mul(inp(party, 0, xv), inp(party, 1, yv), out_frac=2 * F)
        return z.frac, io.reveal(z)

    frac, got = run0(prog)
    assert frac == 2 * F
    assert got.tolist() == list(enc_ints(xv) * enc_ints(yv))


def test_mul_value_by_integer_share_no_truncation(rng):
    xv = torch.from_numpy(rng.uniform(-100, 100, 20))
    bits = torch.from_numpy(rng.integers(0, 2, 20)).to(torch.int64)

    def prog(party):
        z = inp(party, 0, xv) * inp(party, 1, bits, frac=0)
        return z.frac, io.reveal(z)

    frac, got = run0(prog)
    assert frac == F
    assert torch.equal(got, ring.encode(xv) * bits)


def test_mul_truncates_to_requested_frac(rng):
    xv = torch.from_numpy(rng.uniform(-100, 100, 40))
    yv = torch.from_numpy(rng.uniform(-100, 100, 40))

    def prog(party):
        z = arith.mul(inp(party, 0, xv), inp(party, 1, yv), out_frac=10)
        return z.frac, io.reveal(z)

    frac, got = run0(prog)
    assert frac == 10
    assert_within_one_of_floor(got, enc_ints(xv) * enc_ints(yv), 2 * F - 10)


def test_product_cannot_gain_fractional_bits():
    def prog(party):
        x = inp(party, 0, torch.ones(2))
        with pytest.raises(ShareError):
            arith.mul(x, x, out_frac=2 * F + 1)
        return True

    assert run0(prog)


# -- matmul ------------------------------------------------------------------------------
MATMUL_SHAPES = [((4, 5), (5, 6)), ((2, 3, 4, 5), (2, 3, 5, 6)), ((2, 3, 4, 5), (5, 6)), ((4, 5), (3, 5, 2)),
                 ((1, 64), (64, 1)), ((3, 1, 2, 7), (4, 7, 2))]


@pytest.mark.parametrize("sx,sy", MATMUL_SHAPES)
def test_matmul_vs_exact_and_float64(sx, sy, rng):
    xv = torch.from_numpy(rng.uniform(-50, 50, sx))
    yv = torch.from_numpy(rng.uniform(-50, 50, sy))

    def prog(party):
        z = inp(party, 1, xv) @ inp(party, 2, yv)
        return z.frac, io.reveal(z)

    frac, got = run0(prog)
    ref = torch.matmul(xv, yv).numpy()
    assert frac == F and tuple(got.shape) == ref.shape
    # exact: one truncation of the exact integer dot products
    exact = np.matmul(enc_ints(xv), enc_ints(yv))
    assert_within_one_of_floor(got, exact, F)
    # float64: encoding errors of the inputs (0.5 ulp each, per term) plus one truncation ulp
    k = sx[-1]
    bound = ULP * (1.0 + k * 0.5 * (np.abs(xv.numpy()).max() + np.abs(yv.numpy()).max() + ULP))
    assert np.abs(ring.decode(got).numpy() - ref).max() <= bound


def test_matmul_integer_exact(gen):
    xv = random_int64((3, 4), gen)
    yv = random_int64((4, 2), gen)

    def prog(party):
        return io.reveal(inp(party, 0, xv, 0) @ inp(party, 0, yv, 0))

    got = run0(prog)
    ref = [[ring.public_int(sum(int(xv[i, k]) * int(yv[k, j]) for k in range(4))) for j in range(2)] for i in range(3)]
    assert got.tolist() == ref


def test_public_multiplications(rng):
    xv = torch.from_numpy(rng.uniform(-100, 100, (3, 4)))
    w = torch.from_numpy(rng.uniform(-2, 2, (4, 5)))
    wl = torch.from_numpy(rng.uniform(-2, 2, (2, 3)))
    c = torch.from_numpy(rng.uniform(-2, 2, (4,)))

    def prog(party):
        x = inp(party, 0, xv)
        return {
            "scalar": io.reveal(arith.mul_public(x, 0.3)),
            "dunder": io.reveal(x * 0.3),
            "tensor": io.reveal(arith.mul_public(x, c)),
            "matmul": io.reveal(arith.matmul_public(x, w)),
            "dunder_matmul": io.reveal(x @ w),
            "left": io.reveal(wl @ x),
            "mean": io.reveal(x.mean(1)),
        }

    got = run0(prog)
    ex = enc_ints(xv)
    assert_within_one_of_floor(got["scalar"], ex * int(ring.encode(0.3)), F)
    assert_within_one_of_floor(got["dunder"], ex * int(ring.encode(0.3)), F)
    assert_within_one_of_floor(got["tensor"], ex * enc_ints(c), F)
    assert_within_one_of_floor(got["matmul"], np.matmul(ex, enc_ints(w)), F)
    assert_within_one_of_floor(got["dunder_matmul"], np.matmul(ex, enc_ints(w)), F)
    assert_within_one_of_floor(got["left"], np.matmul(enc_ints(wl), ex), F)
    assert_within_one_of_floor(got["mean"], ex.sum(axis=1) * int(ring.encode(1 / 4)), F)
    # float64: encoding errors (0.5 ulp per factor per term) plus one truncation ulp
    ref = {"scalar": (xv * 0.3, 1, 0.3), "matmul": (xv @ w, 4, 2.0), "left": (wl @ xv, 3, 2.0),
           "mean": (xv.mean(1), 4, 0.25)}
    for k, (r, terms, wmax) in ref.items():
        bound = ULP * (1.0 + 0.5 * terms * (100.0 + wmax + ULP))
        assert np.abs(ring.decode(got[k]).numpy() - r.numpy()).max() <= bound, k


def test_mul_public_on_integer_share():
    # An integer (frac 0) share times a public integer-valued real is exact; frac-0
    # shares are first-class (bits, one-hot vectors), so this must not crash.
    def prog(party):
        x = inp(party, 0, torch.tensor([1, -2, 3], dtype=torch.int64), frac=0)
        return io.reveal(arith.mul_public(x, 3.0))

    assert run0(prog).tolist() == [3, -6, 9]


# -- truncation ---------------------------------------------------------------------------
EDGE = [0, 1, -1, 2, -2, (1 << 18) - 1, 1 << 18, -(1 << 18), -(1 << 18) - 1, (1 << 62) - 1, -(1 << 62),
        -(1 << 62) + 1, (1 << 62) - (1 << 18), 123456789012345, -123456789012345]
COPIES = 400


def _truncate_values(values: torch.Tensor, bits: int, path: str = "standalone"):
    """Truncate ring values by `bits`: standalone `truncate`, or fused into a product by 1."""

    def prog(party):
        x = inp(party, 0, values, frac=bits + 2)
        if path == "standalone":
            t = arith.truncate(x, bits)
        else:  # mul by an integer share of 1: exact product, then the fused truncation
            one = inp(party, 1, torch.ones(values.shape, dtype=torch.int64), frac=0)
            t = arith.mul(x, one, out_frac=2)
        return t.frac, io.reveal(t), components(t)

    return run(prog)


PATHS = ["standalone", "fused"]


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("bits", [1, 18, 36, 61])
def test_truncate_at_most_one_ulp_from_floor(bits, path, gen):
    vals = torch.cat([torch.tensor(EDGE, dtype=torch.int64).repeat_interleave(COPIES),
                      random_int64((2000,), gen) >> 2])  # random values with |v| < 2^62
    res = _truncate_values(vals, bits, path)
    frac, got, _ = res[0]
    assert frac == 2
    for r in res:
        assert torch.equal(r[1], got)
    assert torch.equal(open_arith([r[2] for r in res]), got)
    delta = got - (vals >> bits)  # vals >> bits is the exact floor (arithmetic shift)
    assert int(delta.abs().max()) <= 1


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("bits", [1, 18])
def test_truncate_result_is_floor_or_floor_plus_one(bits, path, gen):
    # The documented contract (arith module docstring, truncate_additive, _truncate):
    # the result is floor(v / 2^bits) or floor(v / 2^bits) + 1, for every |v| < 2^62.
    vals = torch.cat([torch.tensor(EDGE, dtype=torch.int64).repeat_interleave(COPIES),
                      random_int64((2000,), gen) >> 2])
    got = _truncate_values(vals, bits, path)[0][1]
    delta = got - (vals >> bits)
    outside = (delta != 0) & (delta != 1)
    minus_one = vals == -1
    assert not bool(outside.any()), (
        f"{int(outside.sum())} of {len(vals)} results outside {{floor, floor+1}}; deltas seen "
        f"{sorted(set(delta.tolist()))}; e.g. v=-1: floor(-1/2^{bits}) = -1, results "
        f"{sorted(set(got[minus_one].tolist()))}"
    )


@pytest.mark.parametrize("bits", [0, 63, -1])
def test_truncate_rejects_bad_bit_counts(bits):
    def prog(party):
        x = inp(party, 0, torch.ones(2))
        with pytest.raises(ShareError):
            arith.truncate(x, bits)
        return True

    assert run0(prog)


def test_rescale(rng):
    xv = torch.from_numpy(rng.uniform(-100, 100, 30))

    def prog(party):
        x = inp(party, 0, xv)
        return [(y.frac, io.reveal(y)) for y in (arith.rescale(x, F), arith.rescale(x, 24), arith.rescale(x, 10))]

    (f0, v0), (f1, v1), (f2, v2) = run0(prog)
    e = ring.encode(xv)
    assert (f0, f1, f2) == (F, 24, 10)
    assert torch.equal(v0, e) and torch.equal(v1, e << 6)
    assert int((v2 - (e >> 8)).abs().max()) <= 1


# -- errors --------------------------------------------------------------------------------
def test_mul_and_matmul_shape_mismatch():
    def prog(party):
        x, y = inp(party, 0, torch.ones(3, 4)), inp(party, 1, torch.ones(5, 6))
        v = inp(party, 1, torch.ones(4))
        for op in (lambda: x * y, lambda: arith.mul(x, y), lambda: x @ y, lambda: x @ v, lambda: v @ x.T):
            with pytest.raises(ShareError):
                op()
        return True

    assert run0(prog)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.sampled_from([0, 1, 2, 3]), max_size=4), min_size=1, max_size=3))
def test_broadcast_shape_follows_torchs_rules(shape_list):
    try:
        expected = tuple(torch.broadcast_shapes(*shape_list))
    except RuntimeError:
        expected = None
    assert shares.broadcast_shape(*shape_list) == expected
    if len(shape_list) == 2:
        assert shares.broadcasts(*shape_list) == (expected is not None)


def test_programs_refuse_shapes_that_do_not_broadcast():
    from parties.programs import ProgramError, lookup

    lookup("ops.mul", ["x", "y"], {}, [(4, 1, 3), (5, 1)])
    lookup("ops.matmul", ["x", "y"], {}, [(2, 1, 4, 3), (5, 3, 2)])
    with pytest.raises(ProgramError, match="do not broadcast"):
        lookup("ops.mul", ["x", "y"], {}, [(4, 3), (2,)])
    with pytest.raises(ProgramError, match="do not broadcast"):
        lookup("ops.matmul", ["x", "y"], {}, [(2, 4, 3), (5, 3, 2)])


def test_add_shape_mismatch_raises_share_error():
    # errors.ShareError: "shares were combined incorrectly (different ... shapes ...)"
    def prog(party):
        x, y = inp(party, 0, torch.ones(4)), inp(party, 1, torch.ones(3))
        with pytest.raises(ShareError):
            x + y
        with pytest.raises(ShareError):
            x - y
        return True

    assert run0(prog)


def test_cat_rejects_mixed_scales():
    def prog(party):
        x, y = inp(party, 0, torch.ones(2)), inp(party, 0, torch.ones(2), frac=4)
        with pytest.raises(ShareError):
            shares.cat([x, y])
        return True

    assert run0(prog)


def _keep_share(party):
    x = inp(party, 0, torch.ones(2, 2))
    return x


def test_mixing_shares_from_different_sessions_or_parties():
    run1, run2 = run(_keep_share), run(_keep_share)
    pairs = [(run1[0], run2[0]), (run1[0], run1[1]), (run1[2], run2[2])]
    ops = (lambda x, y: x + y, lambda x, y: x - y, lambda x, y: x * y, lambda x, y: x @ y, arith.mul,
           lambda x, y: shares.cat([x, y]))
    for x, y in pairs:
        for op in ops:
            with pytest.raises(ShareError, match="different parties or sessions"):
                op(x, y)


def test_share_components_must_agree():
    p = Party(0, None, new_session_id())
    with pytest.raises(ShareError):
        AShare(p, torch.zeros(2, dtype=torch.int64), torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ShareError):
        AShare(p, torch.zeros(2, dtype=torch.int32), torch.zeros(2, dtype=torch.int32))
    assert "AShare(party=0" in repr(AShare(p, torch.full((2,), 123456789, dtype=torch.int64),
                                           torch.zeros(2, dtype=torch.int64)))
    assert "123456789" not in repr(AShare(p, torch.full((2,), 123456789, dtype=torch.int64),
                                          torch.zeros(2, dtype=torch.int64)))


# -- metered costs -----------------------------------------------------------------------------
def _cost(op_builder):
    """Run op_builder(party) -> (setup, op); return per-party (rounds, bytes) of op only."""

    def prog(party):
        args = op_builder(party)
        before = party.meter.snapshot()
        args()
        after = party.meter.snapshot()
        return after.rounds - before.rounds, after.bytes_sent - before.bytes_sent

    return run(prog)


N = 1000


def test_cost_mul_integer_no_truncation():
    def build(party):
        x, y = inp(party, 0, torch.ones(N, dtype=torch.int64), 0), inp(party, 1, torch.ones(N, dtype=torch.int64), 0)
        return lambda: arith.mul(x, y)

    assert _cost(build) == [(1, 8 * N)] * 3


def test_cost_mul_out_frac_sum_no_truncation():
    def build(party):
        x, y = inp(party, 0, torch.ones(N)), inp(party, 1, torch.ones(N))
        return lambda: arith.mul(x, y, out_frac=x.frac + y.frac)

    assert _cost(build) == [(1, 8 * N)] * 3


def test_cost_fused_mul_truncation():
    def build(party):
        x, y = inp(party, 0, torch.ones(N)), inp(party, 1, torch.ones(N))
        return lambda: x * y

    costs = _cost(build)
    assert [c[0] for c in costs] == [2, 2, 2]
    assert sum(c[1] for c in costs) == 64 * N  # documented: 64 bytes per element over all parties


def test_cost_standalone_truncation():
    def build(party):
        x = inp(party, 0, torch.ones(N))
        return lambda: arith.truncate(x, 5)

    costs = _cost(build)
    assert [c[0] for c in costs] == [2, 2, 2]
    # documented: 48 bytes per element over all parties, 16 from each (helper deals only the mask's shares)
    assert [c[1] for c in costs] == [16 * N] * 3


def test_cost_matmul():
    def build(party):
        x, y = inp(party, 0, torch.ones(20, 30)), inp(party, 1, torch.ones(30, 10))
        return lambda: (x @ y, arith.matmul(x, y, out_frac=2 * F))

    costs = _cost(build)
    # fused matmul: 2 rounds, 64 bytes per output element in total; plain: 1 round, 8 bytes each
    assert [c[0] for c in costs] == [3, 3, 3]
    assert sum(c[1] for c in costs) == 64 * 200 + 3 * 8 * 200


def test_cost_public_ops_local_except_truncation():
    def build(party):
        x = inp(party, 0, torch.ones(N))
        return lambda: (x + x, x - 1.0, -x, x * 3, x.sum(), x.reshape(10, 100))

    assert _cost(build) == [(0, 0)] * 3


# -- batched truncations, limb matmul -------------------------------------------------------
def test_truncate_many_gives_each_term_its_own_floor_in_one_protocol(gen):
    a = torch.cat([torch.tensor(EDGE, dtype=torch.int64), random_int64((300,), gen) >> 2])
    b = (random_int64((7, 5), gen) >> 2)
    x = torch.randn(6, 3, dtype=torch.float64)
    y = torch.randn(3, dtype=torch.float64)

    def prog(party):
        sa, sb = inp(party, 0, a, frac=20), inp(party, 1, b, frac=40)
        xs, ys = inp(party, 2, x), inp(party, 0, y)
        before = party.meter.snapshot().rounds
        ta, tb = arith.truncate_many(party, [(sa.a, 20, 2), (sb.a, 40, 3)])
        (prod,) = arith.mul_many([(xs, ys, F)])
        rounds = party.meter.snapshot().rounds - before
        return (ta.frac, tb.frac, prod.frac), io.reveal(ta), io.reveal(tb), io.reveal(prod), rounds

    fracs, ta, tb, prod, rounds = run(prog)[0]
    assert fracs == (2, 3, F)
    assert rounds == 2 + 2
    for got, vals, bits in ((ta, a, 18), (tb, b, 37)):
        delta = got - (vals >> bits)
        assert bool(((delta == 0) | (delta == 1)).all())
    exact = enc_ints(x) * enc_ints(y)
    assert_within_one_of_floor(prod, exact, F)


def test_truncate_many_rejects_terms_that_keep_their_bits():
    def prog(party):
        x = inp(party, 0, torch.ones(2))
        with pytest.raises(ShareError):
            arith.truncate_many(party, [(x.a, F, F)])
        return True

    assert run0(prog)
