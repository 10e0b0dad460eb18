"""protocol.mpc.ring_matmul: exact int64 products mod 2^64 through float64 limbs, and the weights' limb cache.

These are the kernels used where the native one is not built (protocol.mpc.native, tested in test_native.py), so
every test here runs with it switched off."""

from __future__ import annotations

import pytest
import torch

from protocol.mpc import arith, native
from protocol.mpc import ring_matmul as rm
from protocol.mpc.party import Party, new_session_id
from protocol.mpc.shares import AShare
from tests.protocol.conftest import random_int64


@pytest.fixture(autouse=True)
def torch_kernels(monkeypatch):
    monkeypatch.setattr(native, "library", lambda: None)


@pytest.fixture
def limbs_always(monkeypatch):
    monkeypatch.setattr(rm, "LIMB_MATMUL_MIN_ROWS", 1)  # the float64 limb path for every shape
    monkeypatch.setattr(rm, "LIMB_MATMUL_MIN_MACS", 0)


@pytest.mark.parametrize("sa,sb", [((60, 256), (256, 768)), ((2, 4, 60, 64), (2, 4, 64, 60)),
                                   ((1, 3, 40, 2048), (2048, 32)), ((3, 5), (5, 2))])
def test_ring_matmul_is_exact_mod_2_64(sa, sb, gen, limbs_always):
    a, b = random_int64(sa, gen), random_int64(sb, gen)
    a.view(-1)[0], b.view(-1)[0] = -(1 << 63), -(1 << 63)  # extremes of the ring
    assert torch.equal(rm.ring_matmul(a, b), a @ b)
    assert torch.equal(rm.ring_matmul(a, b.transpose(-1, -2).contiguous().transpose(-1, -2)), a @ b)


@pytest.mark.parametrize("k", [rm.LIMB_INNER_MAX, rm.LIMB_INNER_MAX + 1, 3 * rm.LIMB_INNER_MAX + 7])
def test_limb_sums_are_exact_at_their_bound(k, limbs_always):
    """Limbs at their maximum (-1 has all 64 bits set, -2 all but bit 0) over an inner slice of LIMB_INNER_MAX
    elements give the largest float64 sums the limb products form: they must still be exact; longer inner axes
    are sliced (342 as two slices of 171; 1030 as four).  (With 700-element slices this product is wrong.)"""
    a = torch.full((9, k), -1, dtype=torch.int64)
    b = torch.full((k, 5), -2, dtype=torch.int64)  # B0 even, so each element's bit-43 sum is odd: no rounding slack
    b[0, 0] = -(1 << 63)
    assert torch.equal(rm.ring_matmul(a, b), a @ b)


def test_a_large_weight_in_column_slices_is_exact(monkeypatch):
    """A right operand above LIMB_CHUNK_ELEMENTS goes through the limbs a column slice at a time (here slices of
    64 columns and a last one of 44): the product is still exact mod 2^64."""
    monkeypatch.setattr(rm, "LIMB_CHUNK_ELEMENTS", 1 << 12)
    g = torch.Generator().manual_seed(5)
    a = torch.randint(-(2**62), 2**62, (64, 64), generator=g, dtype=torch.int64)
    b = torch.randint(-(2**62), 2**62, (64, 300), generator=g, dtype=torch.int64)
    assert a.shape[0] * a.shape[1] * b.shape[1] >= rm.LIMB_MATMUL_MIN_MACS  # the limb path, not torch's
    assert torch.equal(rm.ring_matmul(a, b), a @ b)


@pytest.mark.parametrize("rows", [1, 2, 4, 9])
@pytest.mark.parametrize("k,n", [(256, 96), (1024, 32), (5, 7)])
def test_prepared_right_limbs_give_the_exact_product(rows, k, n, gen, monkeypatch):
    monkeypatch.setattr(rm, "PREPARED_MIN_ROWS", 1)  # the prepared limbs for every row count here
    a, b = random_int64((3, rows, k), gen), random_int64((k, n), gen)
    b[0, 0] = -(1 << 63)
    assert torch.equal(rm.ring_matmul(a, b, rm.right_limbs(b)), a @ b)


def _share(gen, shape) -> AShare:
    party = Party(0, None, new_session_id())
    return AShare(party, random_int64(shape, gen), random_int64(shape, gen))


def test_the_cache_makes_a_weights_limbs_once_and_gives_them_to_later_wrappers(gen):
    """Each session wraps the same component tensors in a new AShare (and a new transposed view): both get the
    limbs made the first time, and the product through them is exact."""
    w = _share(gen, (64, 48))
    cache = arith.RightLimbCache()
    first = cache.attach("w", AShare(w.party, w.a, w.b))
    again = cache.attach("w", AShare(w.party, w.a, w.b))
    assert first.right_limbs is not None and again.right_limbs is first.right_limbs
    t1, t2 = cache.attach("w^T", AShare(w.party, w.a, w.b).T), cache.attach("w^T", AShare(w.party, w.a, w.b).T)
    assert t2.right_limbs is t1.right_limbs is not None
    assert cache.nbytes == 2 * 2 * 3 * 8 * 64 * 48
    x = _share(gen, (5, 64))
    expect = x.a @ (w.a + w.b) + x.b @ w.a
    assert torch.equal(arith.additive_matmul(x, again), expect)
    xt = _share(gen, (5, 48))
    assert torch.equal(arith.additive_matmul(xt, t2), xt.a @ (w.a + w.b).T + xt.b @ w.a.T)


def test_the_cache_never_gives_limbs_made_for_other_components(gen):
    """A different tensor under a cached name (e.g. reloaded shares), a non-matrix, or a matrix past the byte
    budget gets no limbs, so it takes the plain product instead of another weight's."""
    cache = arith.RightLimbCache(max_bytes=2 * 3 * 8 * 64 * 48)
    cache.attach("w", _share(gen, (64, 48)))
    other = cache.attach("w", _share(gen, (64, 48)))
    assert other.right_limbs is None
    assert cache.attach("v", _share(gen, (4, 64, 48))).right_limbs is None
    assert cache.attach("u", _share(gen, (8, 8))).right_limbs is None  # over the budget
    x = _share(gen, (3, 64))
    assert torch.equal(arith.additive_matmul(x, other), x.a @ (other.a + other.b) + x.b @ other.a)
