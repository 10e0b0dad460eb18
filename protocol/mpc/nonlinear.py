"""Nonlinear functions on shares: exp, reciprocal, rsqrt, GELU, softmax, LayerNorm.

Each documents its valid input range; outside it the result is unspecified
(garbage in the ring), never an exception, because the parties cannot see
the values.  Constants and their provenance live in `protocol.mpc.approx`.
"""

from __future__ import annotations

import math

import torch

from protocol.mpc import approx, arith
from protocol.mpc.arith import additive_matmul, mul, mul_many, mul_public, product_additive, truncate, truncate_many
from protocol.mpc.boolean import b2a, bit_mul, msb
from protocol.mpc.compare import maximum
from protocol.mpc.parallel import run_parallel
from protocol.mpc.ring import FRAC_BITS, RING_DTYPE, encode
from protocol.mpc.shares import AShare, BShare, cat, stack

GELU_COEF_FRAC = 30
"""Fractional bits of the GELU polynomial coefficients: the x^8 coefficient's rounding
(2^-31) times x^8 <= 1e4 stays below 5e-6.  The polynomial is summed at 18 + 30
bits and truncated once, so |x| < 2^(62 - 48) = 2^14 keeps the result exact."""


RSQRT_SCALE_FRAC = 32
"""Fractional bits of the rsqrt scale 2^(-(k - F + 1) / 2) (the normalisation's power of two):
its rounding (2^-33 relative at the smallest scale, 2^-11) stays far below the 20-bit mantissa's."""

SOFTMAX_NUMERATOR_FRAC = 30
"""Fractional bits of e * s in softmax (exp values in [0, 1] times the reciprocal's power-of-two
scale <= 1): 12 bits more than the output, so multiplying by the 20-bit mantissa last keeps the
probabilities exact to an ulp; e * s * y < 2 stays far below 2^62 at 30 + 20 bits."""

ATTENTION_CONTEXT_FRAC = FRAC_BITS + 6
"""Fractional bits of (e s) @ v in `attention` before the multiplication by the 20-bit reciprocal
mantissa: 6 bits over the output's; |(e s) @ v| <= max |v| < 2^13 keeps the product with the
mantissa (< 2^1 at 20 bits) below 2^(24 + 13 + 21) = 2^58."""

LAYERNORM_SCALED_FRAC = FRAC_BITS + 8
"""Fractional bits of (x - mean) * gamma * s in LayerNorm before the last multiplication by the
20-bit rsqrt mantissa: 8 bits of headroom over the output's; |(x - mean) * gamma * s| <=
1.42 sqrt(n) |gamma| < 2^12 for |gamma| < 64 and n <= 1024 keeps every product below 2^62."""

def _ring_coefs(coefs, frac: int) -> list[int]:
    return [int(encode(c, frac)) for c in coefs]


def _accumulate(terms: list[tuple[AShare, int]], frac: int) -> AShare:
    """sum_k c_k * t_k for integer-encoded public c_k, locally (frac = t.frac + coef frac)."""
    a = sum(t.a * c for t, c in terms)
    b = sum(t.b * c for t, c in terms)
    return AShare(terms[0][0].party, a, b, frac)


# -- exp --------------------------------------------------------------------------
def exp(x: AShare) -> AShare:
    """e^x for x <= 0 (0 below EXP_CLAMP).

    Error: <= 1 ulp + 1e-5 relative; so relative error <= 1e-3 wherever
    e^x >= 2^-8 (x >= -5.5) and absolute error <= 2^-17 on all of x <= 0.
    20 rounds (the clamp's comparison runs beside the polynomial).  Positive inputs are outside the range.
    """
    party = x.party
    f_in = x.frac
    internal = approx.EXP_INTERNAL_FRAC
    with party.label("exp"):

        def clamp() -> BShare:
            return msb(x - approx.EXP_CLAMP).not_bits()

        def power() -> AShare:
            # x / 2^h exactly: the same ring value read with h more fractional bits.
            y = x.with_frac(f_in + approx.EXP_HALVINGS)
            y = y.upscale(internal) if y.frac <= internal else truncate(y, y.frac - internal)
            y2 = mul(y, y)
            y34 = mul(stack([y2, y2]), stack([y, y2]))
            coefs = _ring_coefs(approx.EXP_COEFS, internal)
            poly = _accumulate([(y, coefs[1]), (y2, coefs[2]), (y34[0], coefs[3]), (y34[1], coefs[4])],
                               2 * internal)
            poly = truncate(poly.add_public_ring(coefs[0] << internal), internal)
            for step in range(approx.EXP_HALVINGS):
                # the last squaring truncates straight to the output's bits (one truncation, not two)
                poly = mul(poly, poly, out_frac=f_in if step == approx.EXP_HALVINGS - 1 else None)
            return poly

        keep, poly = run_parallel(party, clamp, power)  # the clamp's MSB rides on the polynomial's rounds
        return bit_mul(keep, poly)


# -- normalisation, reciprocal, rsqrt ------------------------------------------------
def _msb_onehot(x: AShare, nbits: int) -> AShare:
    """One-hot (frac 0, shape (nbits, *x.shape)) of the highest set bit of positive x (ring value < 2^nbits).

    A thermometer code h_k = [x >= 2^k] (ring values) for k < nbits from one batched MSB of the
    nbits differences x - 2^k (8 rounds; x < 2^62), one B2A (2 rounds), then onehot_k = h_k - h_(k+1),
    local: 10 rounds instead of a bit decomposition followed by a prefix OR (16).
    """
    party = x.party
    with party.label("normalize"):
        powers = (torch.ones((), dtype=RING_DTYPE) << torch.arange(nbits, dtype=RING_DTYPE))
        powers = powers.reshape(nbits, *([1] * x.dim()))
        stacked = AShare(party, x.a.expand(nbits, *x.shape), x.b.expand(nbits, *x.shape), x.frac)
        below = msb(stacked.add_public_ring(-powers))  # [x < 2^k]
        h = b2a(below.not_bits())
        zero = AShare(party, torch.zeros_like(h.a[:1]), torch.zeros_like(h.b[:1]), 0)
        return h - cat([h[1:], zero])


def _weighted_onehot(onehot: AShare, weights: list[int], frac: int) -> AShare:
    """sum_k onehot_k * w_k for public integer weights: an exact local combination."""
    w = torch.tensor(weights, dtype=RING_DTYPE).reshape(-1, *([1] * (onehot.dim() - 1)))
    return AShare(onehot.party, (onehot.a * w).sum(0), (onehot.b * w).sum(0), frac)


def _normalize_factor(x: AShare) -> tuple[AShare, AShare]:
    """(factor, onehot): x * factor = m at 58 fractional bits with m in [0.5, 1), x = m * 2^(k - F + 1)."""
    nbits = approx.NORM_BITS
    f = x.frac
    onehot = _msb_onehot(x, nbits)
    scale = 58 - f  # x_int * factor < 2^(k+1) * 2^(scale + f - k - 1) = 2^58
    return _weighted_onehot(onehot, [1 << (scale + f - k - 1) for k in range(nbits)], scale), onehot


def _normalize(x: AShare) -> tuple[AShare, AShare]:
    """(m, onehot) with x = m * 2^(k - F + 1), m in [0.5, 1) at NEWTON_FRAC bits."""
    factor, onehot = _normalize_factor(x)
    return mul(x, factor, out_frac=approx.NEWTON_FRAC), onehot


def _reciprocal_scale(onehot: AShare, f: int) -> tuple[AShare, int]:
    """s = 2^-(k - F + 1) (so 1/x = (1/m) * s) at NORM_BITS - F fractional bits."""
    s_frac = approx.NORM_BITS - f
    return _weighted_onehot(onehot, [1 << (s_frac - (k - f + 1)) for k in range(approx.NORM_BITS)], s_frac), s_frac


def _reciprocal_mantissa(m: AShare) -> AShare:
    """1/m for m in [0.5, 1) at NEWTON_FRAC bits; returns it at 20 bits (in (1, 2]).

    The linear initial guess y0 = a + b m, then RECIPROCAL_NEWTON_STEPS Newton steps
    y' = y (2 - m y) written as y_(n+1) = y_n (1 + e_n), e_(n+1) = e_n^2 with e_0 = 1 - m y0
    (the same iterates): each step's square and product share their rounds, so three
    steps cost 2 + 2 + 2 rounds after e_0 instead of 4 each.
    """
    nf = approx.NEWTON_FRAC
    a, b = approx.RECIPROCAL_INIT
    y = mul_public(m, b) + a
    e = (-mul(m, y)) + 1.0
    steps = approx.RECIPROCAL_NEWTON_STEPS
    for step in range(steps):
        last = step == steps - 1
        one_plus = e + 1.0
        if last:
            y = mul(y, one_plus, out_frac=20)
        else:
            y, e = mul_many([(y, one_plus, nf), (e, e, nf)])
    return y


def reciprocal(x: AShare, split: bool = False):
    """1/x for 0 < x < 2^22 (x >= 2^-18).

    Relative error <= 1e-3 on RECIPROCAL_REL_RANGE; absolute error <= 2 ulp elsewhere.
    With split=True returns (y, s) with 1/x = y * s, y in (1, 2] at 20 bits and s
    at 22 bits, so a caller can multiply by y first and keep precision (softmax).
    """
    party = x.party
    f = x.frac
    with party.label("reciprocal"):
        m, onehot = _normalize(x)
        y = _reciprocal_mantissa(m)
        s, _ = _reciprocal_scale(onehot, f)
        if split:
            return y, s
        return mul(y, s, out_frac=f)


def _rsqrt_mantissa(m: AShare, out_frac: int, extra: list[tuple[torch.Tensor, int, int]] | None = None):
    """1/sqrt(m) for m in [0.5, 1) at NEWTON_FRAC bits, returned at out_frac bits.

    Cubic initial guess (approx.RSQRT_INIT) c0 + c1 m + m^2 (c2 + c3 m) in 4 rounds (m^2 and
    c2 + c3 m share theirs), then RSQRT_NEWTON_STEPS Newton steps y' = (3y - (m y) y^2) / 2:
    y^2 and m y share their rounds, then one fused product-and-truncation gives y' (4 rounds a step).
    With `extra` truncation terms (truncate_many's), they ride on the first round and
    (y, their results) is returned.
    """
    party = m.party
    nf = approx.NEWTON_FRAC
    c0, c1, c2, c3 = approx.RSQRT_INIT
    k1, k3 = int(encode(c1, FRAC_BITS)), int(encode(c3, FRAC_BITS))
    m2, u, *riders = truncate_many(party, [(product_additive(m, m), 2 * nf, nf), (m.a * k3, nf + FRAC_BITS, nf),
                                           *(extra or [])])
    u = u + c2
    # c1 m at 2 nf bits plus m^2 (c2 + c3 m) at 2 nf bits, one truncation (|sum| < 4 * 2^56).
    z = ((m.a * k1) << (nf - FRAC_BITS)) + product_additive(m2, u)
    y = truncate_many(party, [(z, 2 * nf, nf)])[0] + c0
    steps = approx.RSQRT_NEWTON_STEPS
    for step in range(steps):
        target = out_frac if step == steps - 1 else nf
        y2, my = mul_many([(y, y, nf), (m, y, nf)])
        # 3y at 2 nf bits minus (m y) y^2 at 2 nf bits, read at 2 nf + 1 bits: the halving is exact.
        z = ((y.a * 3) << nf) - product_additive(my, y2)
        y = truncate_many(party, [(z, 2 * nf + 1, target)])[0]
    return y if extra is None else (y, riders)


def _rsqrt_scale(onehot: AShare, f: int, factor: float = 1.0) -> tuple[AShare, int]:
    """s = factor * 2^(-(k - F + 1) / 2) at 32 fractional bits (1/sqrt(x) = s / sqrt(m))."""
    g_frac = RSQRT_SCALE_FRAC
    g = [round(factor * 2.0 ** (g_frac - (k - f + 1) / 2)) for k in range(approx.NORM_BITS)]
    return _weighted_onehot(onehot, g, g_frac), g_frac


def rsqrt(x: AShare) -> AShare:
    """1/sqrt(x) for 0 < x < 2^22; relative error <= 1e-3 on [1e-3, 1e3]."""
    party = x.party
    f = x.frac
    with party.label("rsqrt"):
        m, onehot = _normalize(x)
        y = _rsqrt_mantissa(m, 20)
        s, _ = _rsqrt_scale(onehot, f)
        return mul(y, s, out_frac=f)


# -- GELU ---------------------------------------------------------------------------
def gelu(x: AShare, variant: str = approx.DEFAULT_GELU) -> AShare:
    """GELU in the `accurate` (default) or `paper` variant; `exact` is plaintext only.

    accurate: x/2 + P(x^2) on [-B, B], x above, 0 below; max abs error 0.0026
    (fit), valid for |x| < 2^13.  ~173 bytes per element per party.
    """
    if variant == "exact":
        raise ValueError("the 'exact' GELU is the plaintext reference only; use 'accurate' or 'paper'")
    if variant == "paper":
        return _gelu_paper(x)
    if variant != "accurate":
        raise ValueError(f"unknown GELU variant '{variant}' (choose from {approx.GELU_VARIANTS})")
    party = x.party
    cf = GELU_COEF_FRAC
    with party.label("gelu"):
        bound = approx.GELU_BOUND

        def powers() -> tuple[AShare, AShare, AShare]:
            t = mul(x, x)
            t2 = mul(t, t)
            return t, t2, mul(stack([t2, t2]), stack([t, t2]))

        def inside() -> AShare:
            t, t2, t34 = powers()
            c = _ring_coefs(approx.GELU_EVEN_COEFS, cf)
            half = int(encode(0.5, cf))
            core = _accumulate([(x, half), (t, c[1]), (t2, c[2]), (t34[0], c[3]), (t34[1], c[4])], x.frac + cf)
            return truncate(core.add_public_ring(c[0] << x.frac), cf)

        # [x > B], [x < -B]: the range MSB (8 rounds) rides on the polynomial's rounds (8); the selection
        # then works on the truncated polynomial (x above B and 0 below are still exact).
        flags, core = run_parallel(party, lambda: msb(stack([(-x) + bound, x + bound])), inside)
        chosen = bit_mul(flags, stack([x - core, -core]))
        return core + chosen[0] + chosen[1]


def _gelu_paper(x: AShare) -> AShare:
    """The seed's piecewise-linear GELU as printed (discontinuous; see approx.PAPER_GELU_BREAKS)."""
    party = x.party
    cf = GELU_COEF_FRAC
    with party.label("gelu_paper"):
        lo, mid, hi = approx.PAPER_GELU_BREAKS
        below = msb(stack([x - lo, x - mid, x - hi]))  # [x < -3], [x < -1], [x < 1]
        at_least = below.not_bits()

        def linear(slope: float, offset: float) -> AShare:
            k = int(encode(slope, cf))
            return AShare(party, x.a * k, x.b * k, x.frac + cf).add_public_ring(int(encode(offset, x.frac + cf)))

        # Increments between consecutive segments: f1 - f0, f2 - f1, f3 - f2.
        steps = stack([linear(0.5, 0.0), linear(0.8413 - 0.5, 0.1587), linear(1.0 - 0.8413, -0.1587 - 0.1587)])
        chosen = bit_mul(at_least, steps)
        return truncate(chosen[0] + chosen[1] + chosen[2], cf)


# -- softmax, LayerNorm -----------------------------------------------------------------
def softmax(x: AShare, dim: int = -1, mask: torch.Tensor | None = None, temperature: float = 1.0) -> AShare:
    """The seed's softmax: exp(x/T - max(x/T)) / sum, with an optional public boolean
    mask (True = attend); masked entries get probability exactly 0.
    Max abs error <= 1e-3 for logits in [-20, 20].

    A power-of-two temperature is a truncation of x (2 rounds, exact to an ulp) rather
    than a multiplication by 1/T; the exp values are scaled by the reciprocal's power of
    two, and the reciprocal's initial guess is formed, in the same round as the mantissa's
    normalisation, so one multiplication by the reciprocal mantissa finishes the probabilities.
    """
    party = x.party
    with party.label("softmax"):
        moved = dim not in (-1, x.dim() - 1)
        if moved:
            x = x.transpose(dim, -1)
        es, y, _ = _softmax_parts(x, mask, temperature, None)
        p = mul(es, y.broadcast_to(es.shape), out_frac=x.frac)
        return p.transpose(dim, -1) if moved else p


def attention(scores: AShare, v: AShare, mask: torch.Tensor | None = None, temperature: float = 1.0) -> AShare:
    """softmax(scores / T) @ v over the last axis of scores (..., Tq, Tk) and v (..., Tk, d).

    The same softmax, but the reciprocal mantissa y (one per query row) is applied after the
    product: (e s) @ v is computed in the rounds of the reciprocal's Newton steps, then one
    multiplication by y gives the context, so the probabilities are never materialised
    (2 rounds fewer than softmax then matmul).  Valid while |v| < 2^13.
    """
    party = scores.party
    with party.label("softmax"):
        _, y, esv = _softmax_parts(scores, mask, temperature, v)
        assert esv is not None
        return mul(esv, y.broadcast_to(esv.shape), out_frac=v.frac)


def _additive_plus_public(party, z: torch.Tensor, ring_value: int) -> torch.Tensor:
    """This party's 3-of-3 additive part of (value + public ring_value): party 0 adds it."""
    return z + ring_value if party.index == 0 else z


def _softmax_parts(x: AShare, mask: torch.Tensor | None, temperature: float,
                   v: AShare | None) -> tuple[AShare, AShare, AShare | None]:
    """(e s, y, (e s) @ v or None): softmax over the last axis = (e s) * y with e the masked exp
    values, s the reciprocal's power of two and y its mantissa (20 bits, one per row).

    The reciprocal of the sum, inlined: after the normalisation's one-hot, one multiplication
    round gives m, y0 = a + b m (as sum * (b factor), the public b folded into the one-hot's
    weights) and e s; the next gives e0 = 1 - m y0 (and (e s) @ v); then the Newton steps
    y_(n+1) = y_n (1 + e_n), e_(n+1) = e_n^2 as in `reciprocal`.
    """
    party = x.party
    nf = approx.NEWTON_FRAC
    if temperature != 1.0:
        x = _scale_by(x, 1.0 / temperature)
    if mask is not None:
        keep = torch.broadcast_to(mask, x.shape).to(RING_DTYPE)
        x = x.mul_int(keep).add_public_ring((1 - keep) * int(encode(-1e4, x.frac)))
    z = x - maximum(x, dim=-1, keepdim=True)
    e = exp(z)
    if mask is not None:
        e = e.mul_int(keep)
    total = e.sum(-1, keepdim=True)
    f = total.frac
    with party.label("reciprocal"):
        factor, onehot = _normalize_factor(total)
        a, b = approx.RECIPROCAL_INIT
        scale = 58 - f  # as _normalize_factor: total * factor = m at 58 bits
        factor_b = _weighted_onehot(onehot, [round(b * (1 << (scale + f - k - 1))) for k in range(approx.NORM_BITS)],
                                    scale)
        s, _ = _reciprocal_scale(onehot, f)
        m, y, es = mul_many([(total, factor, nf), (total, factor_b, nf),
                             (e, s.broadcast_to(e.shape), SOFTMAX_NUMERATOR_FRAC)])
        y = y + a
        one_minus = _additive_plus_public(party, -product_additive(m, y), 1 << (2 * nf))  # 1 - m y0 at 2 nf bits
        terms = [(one_minus, 2 * nf, nf)]
        if v is not None:
            esv_z = additive_matmul(es, v)
            terms.append((esv_z, es.frac + v.frac, ATTENTION_CONTEXT_FRAC))
        out = truncate_many(party, terms)
        err = out[0]
        steps = approx.RECIPROCAL_NEWTON_STEPS
        for step in range(steps):
            one_plus = err + 1.0
            if step == steps - 1:
                y = mul(y, one_plus, out_frac=20)
            else:
                y, err = mul_many([(y, one_plus, nf), (err, err, nf)])
    return es, y, (out[1] if v is not None else None)


def _scale_by(x: AShare, value: float) -> AShare:
    """x * value for a public real; a power of two 2^-j (j >= 1) is the truncation by j bits."""
    mantissa, exponent = math.frexp(value)
    if mantissa == 0.5 and exponent <= 0:
        return truncate(x.with_frac(x.frac + 1 - exponent), 1 - exponent)
    return mul_public(x, value)


def layernorm(
    x: AShare,
    gamma: AShare | torch.Tensor | None = None,
    beta: AShare | torch.Tensor | None = None,
    eps: float = approx.LAYERNORM_EPS,
    mean: AShare | None = None,
) -> AShare:
    """LayerNorm over the last axis: (x - mean) * rsqrt(var + eps) * gamma + beta.

    `mean`, if given, is x's mean over the last axis (keepdim) already computed by the caller
    (parties.gpt2 gets it in the truncation round of the projection that produced x).

    The variance is accumulated at 2F bits before one truncation, so it is exact
    to an ulp; valid while sum((x - mean)^2) < 2^22, |x - mean| < 2^13 and |gamma| < 64.

    Rounds (27, was 51): the mean (2); the sum of squares and (x - mean) * gamma in one
    truncation (2); rsqrt of n var + n eps = sum((x - mean)^2) + n eps, whose 1/n is folded
    into the public power-of-two scale as sqrt(n) (10 to normalise; the mantissa and
    (x - mean) * gamma * scale in one multiplication, 2; the mantissa's rsqrt, 8); and one
    last multiplication by the rsqrt mantissa (2).
    """
    party = x.party
    with party.label("layernorm"):
        scaled, y, _ = _layernorm_parts(x, gamma, eps, mean, None)
        out = mul(scaled, y.broadcast_to(scaled.shape), out_frac=x.frac)
        if beta is not None:
            out = out + (beta.broadcast_to(out.shape) if isinstance(beta, AShare) else beta)
        return out


def layernorm_linear(
    x: AShare,
    gamma: AShare | torch.Tensor,
    beta: AShare | torch.Tensor,
    w: AShare | torch.Tensor,
    bias: AShare | torch.Tensor | None = None,
    eps: float = approx.LAYERNORM_EPS,
    mean: AShare | None = None,
) -> AShare:
    """layernorm(x, gamma, beta) @ w + bias (w of shape (n, out)), 2 rounds fewer than both.

    The rsqrt mantissa y is one scalar per row, so LN(x) @ w = y * (scaled @ w) + beta @ w:
    scaled @ w and beta @ w are truncated in the first round of y's initial guess, and one
    multiplication by y after the Newton step finishes the product.  Valid while
    |LN(x) @ w| < 2^13 (and as layernorm)."""
    party = x.party
    f = x.frac
    with party.label("layernorm"):
        scaled, y, (scaled_w, beta_w) = _layernorm_parts(
            x, gamma, eps, mean,
            lambda sc: [(arith.additive_product(party, sc, w), sc.frac + arith.frac_of(w), LAYERNORM_SCALED_FRAC),
                        (arith.additive_product(party, beta, w), arith.frac_of(beta) + arith.frac_of(w), f)])
        out = mul(scaled_w, y.broadcast_to(scaled_w.shape), out_frac=f) + beta_w
        if bias is not None:
            out = out + arith.operand(bias)
        return out


def _layernorm_parts(x: AShare, gamma: AShare | torch.Tensor | None, eps: float, mean: AShare | None,
                     riders) -> tuple[AShare, AShare, list[AShare]]:
    """(scaled, y, riders' results): LN(x) = scaled * y + beta with scaled = (x - mean) * gamma *
    sqrt(n) * 2^(-(k - F + 1) / 2) at LAYERNORM_SCALED_FRAC bits and y the rsqrt mantissa at 20 bits.
    `riders(scaled)` may return truncation terms to ride on the rsqrt's first round."""
    party = x.party
    f = x.frac
    n = x.shape[-1]
    centred = x - (x.mean(-1, keepdim=True) if mean is None else mean)
    sq = product_additive(centred, centred).sum(-1, keepdim=True)  # frac 2f, exact
    if gamma is None:
        var_n, scaled = truncate_many(party, [(sq, 2 * f, f)])[0], centred
    elif isinstance(gamma, AShare):
        var_n, scaled = truncate_many(party, [(sq, 2 * f, f),
                                              (product_additive(centred, gamma.broadcast_to(centred.shape)),
                                               f + gamma.frac, f)])
    else:
        k = encode(gamma.to(torch.float64), FRAC_BITS)
        var_n, scaled = truncate_many(party, [(sq, 2 * f, f), (centred.a * k, f + FRAC_BITS, f)])
    var_n = var_n + n * eps  # n (var + eps)
    with party.label("rsqrt"):
        factor, onehot = _normalize_factor(var_n)
        s, _ = _rsqrt_scale(onehot, f, factor=math.sqrt(n))
        m, scaled = mul_many([(var_n, factor, approx.NEWTON_FRAC),
                              (scaled, s.broadcast_to(scaled.shape), LAYERNORM_SCALED_FRAC)])
        if riders is None:
            return scaled, _rsqrt_mantissa(m, 20), []
        y, results = _rsqrt_mantissa(m, 20, riders(scaled))
        return scaled, y, results


__all__ = ["exp", "reciprocal", "rsqrt", "gelu", "softmax", "attention", "layernorm", "layernorm_linear",
           "FRAC_BITS"]
