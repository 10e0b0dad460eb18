"""protocol.mpc.parallel: independent branches share rounds and give the sequential results."""

from __future__ import annotations

import pytest
import torch

from protocol.mpc import arith, compare, io
from protocol.mpc.parallel import run_parallel
from protocol.mpc.ring import decode, encode
from protocol.mpc.runner import run_local


def _fixed(v: torch.Tensor) -> torch.Tensor:
    return decode(encode(v))


def test_branches_overlap_their_rounds_and_compute_what_they_would_alone():
    torch.manual_seed(4)
    x = torch.randn(50, dtype=torch.float64) * 3
    y = torch.randn(7, 3, dtype=torch.float64)

    def prog(p):
        xs = io.share_from_party(p, 0, x, x.shape)
        ys = io.share_from_party(p, 1, y, y.shape)

        def chain():  # 3 multiplications with truncation: 6 rounds
            z = arith.mul(ys, ys)
            return arith.mul(arith.mul(z, ys), ys)

        before = p.meter.snapshot().rounds
        with p.label("outer"):
            bits, power, m = run_parallel(p, lambda: compare.ltz(xs), chain, lambda: compare.maximum(xs))
        rounds = p.meter.snapshot().rounds - before
        assert p.meter.path == "-"  # the caller's label stack is back
        return (io.reveal_boolean(bits), decode(io.reveal(power)), decode(io.reveal(m)), rounds,
                set(p.meter.by_label))

    results = run_local(prog)
    bits, power, m, rounds, labels = results[0]
    assert torch.equal(bits.bool(), _fixed(x) < 0)
    assert torch.allclose(power, _fixed(y) ** 4, atol=1e-4)
    assert float(m) == float(_fixed(x).max())
    # maximum over 50 in one row is the longest branch; the others ride on its rounds
    longest, _ = compare.tournament_cost(compare.fan_ins(50), 50, 1, argmax=False)
    assert rounds == longest
    assert labels == {"setup", "input", "outer", "reveal"}  # merged rounds metered under the caller's label
    assert all(r[3] == rounds for r in results)


def test_a_failing_branch_raises_and_leaves_the_party_usable():
    def prog(p):
        xs = io.share_from_party(p, 0, torch.ones(4, dtype=torch.float64), (4,))

        def broken():
            arith.mul(xs, xs)
            raise ValueError("branch failed")

        with pytest.raises(ValueError, match="branch failed"):
            run_parallel(p, lambda: arith.mul(xs, arith.mul(xs, xs)), broken)
        assert "exchange" not in vars(p)
        return decode(io.reveal(arith.mul(xs, xs)))

    # the failure happens at the same point at every party, so all three carry on in step
    assert torch.equal(run_local(prog)[0], torch.ones(4, dtype=torch.float64))


def test_one_branch_runs_directly():
    def prog(p):
        return run_parallel(p, lambda: 7), run_parallel(p)

    assert run_local(prog)[0] == ([7], [])
