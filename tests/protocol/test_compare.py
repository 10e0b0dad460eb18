"""Comparisons, ReLU, select, max and argmax against plaintext references."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.mpc import compare, io
from protocol.mpc.ring import FRAC_BITS, decode, encode
from protocol.mpc.runner import run_local

ULP = 2.0**-FRAC_BITS


def _shared(party, values: torch.Tensor, owner: int = 0):
    return io.share_from_party(party, owner, values, values.shape)


def _fixed(values) -> torch.Tensor:
    """Values exactly as the engine represents them."""
    return decode(encode(torch.as_tensor(values, dtype=torch.float64)))


def test_lt_gt_ge_between_shares_at_edges():
    x = torch.tensor([0.0, ULP, -ULP, 5.0, -5.0, 1e6, -1e6, 3.0, 3.0 + ULP])
    y = torch.tensor([0.0, 0.0, 0.0, 5.0 - ULP, -5.0 + ULP, 1e6 + ULP, -1e6, 3.0 + ULP, 3.0])

    def prog(p):
        xs, ys = _shared(p, x, 0), _shared(p, y, 1)
        return [io.reveal_boolean(f(xs, ys)) for f in (compare.lt, compare.gt, compare.ge)]

    lt, gt, ge = run_local(prog)[0]
    xf, yf = _fixed(x), _fixed(y)
    assert torch.equal(lt.bool(), xf < yf)
    assert torch.equal(gt.bool(), xf > yf)
    assert torch.equal(ge.bool(), xf >= yf)


def test_compare_with_public_constant():
    x = torch.tensor([-3.0, -1.0, 0.0, 0.999, 1.0, 2.5])

    def prog(p):
        xs = _shared(p, x)
        return io.reveal_boolean(compare.lt(xs, 1.0)), io.reveal_boolean(compare.gt(xs, -1.0))

    lt1, gtm1 = run_local(prog)[0]
    assert lt1.bool().tolist() == [True, True, True, True, False, False]
    assert gtm1.bool().tolist() == [False, False, True, True, True, True]


def test_relu_and_select():
    torch.manual_seed(3)
    x = torch.randn(257) * 50
    y = torch.randn(257) * 50

    def prog(p):
        xs, ys = _shared(p, x, 0), _shared(p, y, 2)
        r = compare.relu(xs)
        s = compare.select(compare.gt(xs, ys), xs, ys)
        return decode(io.reveal(r)), decode(io.reveal(s))

    relu, sel = run_local(prog)[0]
    xf, yf = _fixed(x), _fixed(y)
    assert torch.equal(relu, torch.relu(xf))
    assert torch.equal(sel, torch.maximum(xf, yf))


@pytest.mark.parametrize("shape,dim", [((3, 7), -1), ((5, 4), 0), ((2, 3, 33), -1), ((1, 1), -1)])
def test_maximum_along_dims(shape, dim):
    torch.manual_seed(sum(shape))
    x = torch.randn(*shape) * 10

    def prog(p):
        return decode(io.reveal(compare.maximum(_shared(p, x), dim=dim)))

    got = run_local(prog)[0]
    assert torch.equal(got, _fixed(x).amax(dim=dim))


def test_argmax_one_hot_first_occurrence_on_ties():
    x = torch.tensor([[1.0, 5.0, 5.0, -2.0, 5.0], [0.0, 0.0, 0.0, 0.0, 0.0], [-7.0, -3.0, -9.0, -3.0, -10.0]])

    def prog(p):
        return io.reveal(compare.argmax(_shared(p, x)))

    onehot = run_local(prog)[0]
    assert onehot.tolist() == [[0, 1, 0, 0, 0], [1, 0, 0, 0, 0], [0, 1, 0, 0, 0]]


def test_argmax_vocabulary_sized_rows_and_rounds():
    torch.manual_seed(11)
    x = torch.randn(3, 2048) * 4
    plan = compare.fan_ins(2048, rows=3, argmax=True)
    expected_rounds, _ = compare.tournament_cost(plan, 2048, 3, argmax=True)

    def prog(p):
        xs = _shared(p, x)
        before = p.meter.snapshot()
        oh = compare.argmax(xs)
        rounds = p.meter.snapshot().rounds - before.rounds
        return io.reveal(oh), rounds

    onehot, rounds = run_local(prog)[0]
    assert torch.equal(onehot.argmax(-1), _fixed(x).argmax(-1))
    assert torch.equal(onehot.sum(-1), torch.ones(3, dtype=torch.int64))
    assert rounds == expected_rounds
    # the k-ary tournament: far fewer rounds than the 12 per halving of a binary one
    assert len(plan) < math.ceil(math.log2(2048)) and rounds <= 60


@pytest.mark.parametrize("fan_in", [2, 3, 4, 7, 16])
def test_kary_argmax_and_max_equal_torch_with_ties_to_the_lowest_index(fan_in, monkeypatch):
    """Every fan-in, with rows full of ties and widths that leave a short last group."""
    monkeypatch.setattr(compare, "fan_ins", lambda n, rows=1, argmax=False: _fixed_plan(n, fan_in))
    torch.manual_seed(fan_in)
    x = torch.randint(-3, 3, (6, 37)).to(torch.float64)  # few distinct values: many ties
    x[0] = 2.0  # all equal
    x[1, 36] = 9.0  # the maximum in the padded last group
    x[2, 0] = 9.0

    def prog(p):
        xs = _shared(p, x)
        return io.reveal(compare.argmax(xs)), decode(io.reveal(compare.maximum(xs, keepdim=True)))

    onehot, m = run_local(prog)[0]
    assert torch.equal(onehot, torch.nn.functional.one_hot(x.argmax(-1), 37))  # torch: first maximal index
    assert torch.equal(m, x.amax(-1, keepdim=True))


def _fixed_plan(n: int, k: int) -> list[int]:
    plan, m = [], n
    while m > 1:
        plan.append(min(k, m))
        m = -(-m // min(k, m))
    return plan


def test_fan_ins_trade_rounds_against_comparisons():
    one = compare.fan_ins(2048, rows=1, argmax=True)
    many = compare.fan_ins(2048, rows=64, argmax=True)
    assert math.prod(one) >= 2048 and math.prod(many) >= 2048
    assert len(one) < len(many)  # a bigger batch affords fewer comparisons per row: more, narrower levels
    assert compare.fan_ins(1) == [] and compare.fan_ins(2) == [2]
    rounds, pairs = compare.tournament_cost([2] * 3, 8, 1, argmax=False)
    assert (rounds, pairs) == (3 * 10, 4 + 2 + 1)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=1, max_size=17))
def test_max_and_argmax_property(values):
    x = torch.tensor(values, dtype=torch.float64)

    def prog(p):
        xs = _shared(p, x)
        return decode(io.reveal(compare.maximum(xs))), io.reveal(compare.argmax(xs))

    m, onehot = run_local(prog)[0]
    xf = _fixed(x)
    assert float(m) == float(xf.max())
    assert int(onehot.argmax()) == int(xf.argmax())
    assert int(onehot.sum()) == 1
