"""Error bounds of the nonlinear approximations, secure and plaintext mirror."""

from __future__ import annotations

import math

import pytest
import torch

from protocol.mpc import approx, arith, io, nonlinear
from protocol.mpc.ring import FRAC_BITS, decode, encode
from protocol.mpc.runner import run_local

ULP = 2.0**-FRAC_BITS


def _fixed(values) -> torch.Tensor:
    return decode(encode(torch.as_tensor(values, dtype=torch.float64)))


def _secure(fn, x: torch.Tensor, *args) -> torch.Tensor:
    def prog(p):
        r = fn(io.share_from_party(p, 0, x, x.shape), *args)
        return decode(io.reveal(r), r.frac)

    results = run_local(prog)
    assert all(torch.equal(results[0], r) for r in results[1:])
    return results[0]


def _gelu_exact(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def test_exp_error_bounds_on_minus14_to_0():
    x = torch.cat([torch.linspace(-14.0, 0.0, 3001), torch.tensor([0.0, -ULP, -14.0])])
    got = _secure(nonlinear.exp, x)
    ref = torch.exp(_fixed(x))
    abs_err = (got - ref).abs()
    assert float(abs_err.max()) <= 2 * ULP
    # Relative 1e-3 holds wherever the result is well above an ulp (e^x >= 2^-8).
    big = ref >= 2.0**-8
    assert float((abs_err[big] / ref[big]).max()) <= 1e-3


def test_exp_clamps_far_below_threshold_to_zero():
    x = torch.tensor([-14.5, -20.0, -1000.0, -30000.0])
    assert torch.equal(_secure(nonlinear.exp, x), torch.zeros(4, dtype=torch.float64))


def test_reciprocal_relative_and_absolute_bounds():
    lo, hi = approx.RECIPROCAL_REL_RANGE
    inside = torch.logspace(math.log2(lo), math.log2(hi), 400, base=2.0)
    outside = torch.logspace(8.0, 21.9, 100, base=2.0)
    got_in = _secure(nonlinear.reciprocal, inside)
    ref_in = 1.0 / _fixed(inside)
    assert float(((got_in - ref_in).abs() / ref_in).max()) <= 1e-3
    got_out = _secure(nonlinear.reciprocal, outside)
    assert float((got_out - 1.0 / _fixed(outside)).abs().max()) <= 2 * ULP


def test_rsqrt_relative_bound():
    x = torch.cat([torch.logspace(-3, 3, 400), torch.rand(100) * 999 + 1e-3])
    got = _secure(nonlinear.rsqrt, x)
    ref = _fixed(x).rsqrt()
    assert float(((got - ref).abs() / ref).max()) <= 1e-3


def test_gelu_accurate_max_error_over_reals():
    x = torch.cat([torch.linspace(-20, 20, 8001), torch.tensor([-1e4, -500.0, 500.0, 1e4, 3.15, -3.15])])
    got = _secure(nonlinear.gelu, x)
    ref = _gelu_exact(_fixed(x))
    assert float((got - ref).abs().max()) <= approx.GELU_ACCURATE_MAX_ERROR
    # The secure GELU computes the plaintext mirror up to fixed-point rounding
    # (away from the exact breakpoints, where encoding decides the branch).
    off_break = (_fixed(x).abs() - approx.GELU_BOUND).abs() > 1e-3
    mirror = approx.gelu_plain(_fixed(x), "accurate")
    assert float((got - mirror)[off_break].abs().max()) <= 1e-4


def test_gelu_paper_matches_the_seed_formula_and_is_inaccurate():
    x = torch.cat([torch.linspace(-6, 6, 2401), torch.tensor([0.0, -3.0, -1.0, 1.0])])
    got = _secure(nonlinear.gelu, x, "paper")
    mirror = approx.gelu_plain(_fixed(x), "paper")
    assert float((got - mirror).abs().max()) <= 1e-4
    at_zero = got[x == 0.0]
    assert torch.allclose(at_zero, torch.full_like(at_zero, 0.1587), atol=1e-4)
    # As printed the formula jumps at -3: its error just right of -3 is ~1.5.
    assert float((got - _gelu_exact(_fixed(x))).abs().max()) > 1.0


def test_gelu_variant_errors():
    x = torch.zeros(2)
    with pytest.raises(ValueError, match="plaintext reference only"):
        _secure(nonlinear.gelu, x, "exact")
    with pytest.raises(ValueError, match="unknown GELU variant"):
        _secure(nonlinear.gelu, x, "tanh")


def test_plaintext_gelu_mirrors_meet_their_bounds():
    x = torch.linspace(-30, 30, 60001, dtype=torch.float64)
    exact = _gelu_exact(x)
    assert float((approx.gelu_plain(x, "accurate") - exact).abs().max()) <= approx.GELU_ACCURATE_MAX_ERROR
    # GPT-2's tanh form is within 1e-3 of the erf definition.
    assert float((approx.gelu_plain(x, "exact") - exact).abs().max()) <= 1e-3


@pytest.mark.parametrize("temperature", [1.0, 2.0])
def test_softmax_error_with_causal_mask(temperature):
    torch.manual_seed(5)
    logits = torch.rand(3, 16, 16, dtype=torch.float64) * 40 - 20
    mask = torch.tril(torch.ones(16, 16, dtype=torch.bool))
    got = _secure(nonlinear.softmax, logits, -1, mask, temperature)
    ref = torch.softmax((_fixed(logits) / temperature).masked_fill(~mask, -math.inf), dim=-1)
    assert float((got - ref).abs().max()) <= 1e-3
    assert torch.equal(got.masked_select(~mask.expand_as(got)), torch.zeros(int((~mask).sum()) * 3,
                                                                             dtype=torch.float64))


def test_softmax_plain_mirror_close_to_torch():
    torch.manual_seed(2)
    logits = torch.rand(4, 32, dtype=torch.float64) * 40 - 20
    assert float((approx.softmax_plain(logits) - torch.softmax(logits, -1)).abs().max()) <= 1e-5


def test_layernorm_relative_error_with_secret_and_public_affine():
    torch.manual_seed(9)
    x = torch.randn(8, 96, dtype=torch.float64) * 3 + 1.5
    gamma = torch.rand(96, dtype=torch.float64) + 0.5
    beta = torch.randn(96, dtype=torch.float64) * 0.1

    def prog(p):
        xs = io.share_from_party(p, 0, x, x.shape)
        gs = io.share_from_party(p, 1, gamma, gamma.shape)
        bs = io.share_from_party(p, 2, beta, beta.shape)
        secret = nonlinear.layernorm(xs, gs, bs)
        public = nonlinear.layernorm(xs, gamma, beta)
        return decode(io.reveal(secret)), decode(io.reveal(public))

    secret, public = run_local(prog)[0]
    ref = torch.nn.functional.layer_norm(_fixed(x), (96,), _fixed(gamma), _fixed(beta), eps=approx.LAYERNORM_EPS)
    for got in (secret, public):
        rel = (got - ref).abs() / ref.abs().clamp(min=0.1)
        assert float(rel.max()) <= 1e-2


def test_attention_equals_softmax_times_values_in_fewer_rounds():
    torch.manual_seed(12)
    scores = torch.randn(2, 3, 4, 40, dtype=torch.float64) * 20
    values = torch.randn(2, 3, 40, 16, dtype=torch.float64) * 3
    mask = torch.tril(torch.ones(4, 40, dtype=torch.bool), diagonal=36)[None, None]

    def prog(p):
        s = io.share_from_party(p, 0, scores, scores.shape)
        v = io.share_from_party(p, 1, values, values.shape)
        before = p.meter.snapshot().rounds
        fused = nonlinear.attention(s, v, mask=mask, temperature=8.0)
        middle = p.meter.snapshot().rounds
        plain = arith.matmul(nonlinear.softmax(s, mask=mask, temperature=8.0), v)
        after = p.meter.snapshot().rounds
        return decode(io.reveal(fused)), decode(io.reveal(plain)), middle - before, after - middle

    fused, plain, fused_rounds, plain_rounds = run_local(prog)[0]
    ref = torch.softmax((_fixed(scores) / 8.0).masked_fill(~mask, -1e4), -1) @ _fixed(values)
    assert float((fused - ref).abs().max()) <= 1e-3
    # At least as precise as softmax-then-matmul.  Compared on the mean error: the maxima of the two paths'
    # independently randomised truncation errors cross in ~1 run in 8 (measured over 25 runs: max 5-15e-5 for
    # both), while the means stay apart (fused 1.1-1.5e-5, plain 2.4-2.8e-5 over the same 25 runs).
    assert float((fused - ref).abs().mean()) <= float((plain - ref).abs().mean())
    assert fused_rounds == plain_rounds - 2


@pytest.mark.parametrize("secret", ["all", "none", "mixed"])
def test_layernorm_linear_equals_layernorm_then_matmul_in_two_rounds_fewer(secret):
    torch.manual_seed(13)
    x = torch.randn(2, 5, 64, dtype=torch.float64) * 3 + 1
    gamma, beta = torch.rand(64, dtype=torch.float64) + 0.5, torch.randn(64, dtype=torch.float64) * 0.3
    w, bias = torch.randn(64, 48, dtype=torch.float64) * 0.2, torch.randn(48, dtype=torch.float64)

    def prog(p):
        xs = io.share_from_party(p, 0, x, x.shape)
        shared = [io.share_from_party(p, 1, t, t.shape) for t in (gamma, beta, w, bias)]
        public = [gamma, beta, w, bias]
        args = shared if secret == "all" else public if secret == "none" else [shared[0], beta, shared[2], bias]
        before = p.meter.snapshot().rounds
        fused = nonlinear.layernorm_linear(xs, *args)
        middle = p.meter.snapshot().rounds
        ln = nonlinear.layernorm(xs, args[0], args[1])
        plain = (arith.matmul(ln, args[2]) if secret != "none" else arith.matmul_public(ln, w)) + args[3]
        after = p.meter.snapshot().rounds
        return decode(io.reveal(fused)), decode(io.reveal(plain)), middle - before, after - middle

    fused, plain, fused_rounds, plain_rounds = run_local(prog)[0]
    ln = torch.nn.functional.layer_norm(_fixed(x), (64,), _fixed(gamma), _fixed(beta), eps=approx.LAYERNORM_EPS)
    ref = ln @ _fixed(w) + _fixed(bias)
    assert float((fused - ref).abs().max()) <= 1e-4
    assert float((fused - ref).abs().max()) <= float((plain - ref).abs().max()) + 8 * ULP
    assert fused_rounds == plain_rounds - 2
