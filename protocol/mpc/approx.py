"""Approximation constants shared by the MPC protocols and their plaintext mirrors.

The plaintext mirrors compute exactly the same approximations in floating
point (without fixed-point rounding), so a model can be trained or evaluated
with the functions the secure runtime uses (MPC-aware training).
Coefficients come from `protocol.bench.approx_fit` (minimax fits).
"""

from __future__ import annotations

import math

import torch

# -- GELU -----------------------------------------------------------------------
GELU_VARIANTS = ("exact", "paper", "accurate")
DEFAULT_GELU = "accurate"

GELU_BOUND = 3.15
"""`accurate` GELU: outside [-B, B] GELU(x) is taken as 0 or x (error <= 0.0026 there).
B from a scan minimising the larger of the inside and outside errors."""

GELU_EVEN_COEFS = (
    0.0025549957275422244,
    0.38367167037549865,
    -0.051541734628333342,
    0.0044104145393266299,
    -0.00015203177263630342,
)
"""GELU(x) - x/2 is even; on [-B, B] it is approximated by sum_k c_k (x^2)^k.
Max abs error of the whole `accurate` GELU over all reals: 0.0026 (fit), bound
asserted in tests: 0.015 (the issue's target; PUMA's GELU reaches ~0.01)."""

GELU_ACCURATE_MAX_ERROR = 0.015

PAPER_GELU_BREAKS = (-3.0, -1.0, 1.0)
"""The seed's piecewise-linear GELU, exactly as printed:
0 (x < -3); 0.5x (-3 <= x < -1); 0.8413x + 0.1587 (-1 <= x < 1); x - 0.1587 (x >= 1).
As printed it is discontinuous at -3, -1 and 1 and gives 0.1587 at 0; its max abs
error is ~1.5 (just right of -3).  Kept only for comparison."""

# -- exp ------------------------------------------------------------------------
EXP_CLAMP = -14.0
"""exp(x) for x < -14 is returned as 0 (e^-14 = 8.3e-7, a fifth of an ulp at 18 bits)."""

EXP_HALVINGS = 6
"""exp(x) = p(x / 2^6)^(2^6): x / 64 in [-0.21875, 0], where p is a degree-4 minimax fit."""

EXP_COEFS = (
    0.99999999184671629,
    0.99999819620416619,
    0.49993520590653717,
    0.16584302591999522,
    0.037331137228657454,
)
"""Relative error 8.2e-9 on [-0.21875, 0]; after 6 squarings at most 64x that (5.2e-7)."""

EXP_INTERNAL_FRAC = 30
"""Fractional bits used inside exp: every intermediate lies in (0, 1], so products
stay below 2^60 < 2^62 and rounding stays far below the output ulp."""

# -- reciprocal / rsqrt -----------------------------------------------------------
NORM_BITS = 40
"""Normalisation (for reciprocal and rsqrt) decomposes the low 40 bits of x: valid for
0 < x < 2^(40 - 18) = 2^22 at 18 fractional bits."""

NEWTON_FRAC = 28
"""Fractional bits of the normalised mantissa m in [0.5, 1) and its Newton iterates."""

RECIPROCAL_INIT = (2.8234036564212479, -1.8822682031011948)
"""1/m ~ a + b m on [0.5, 1): relative error 0.059; 3 Newton steps take it below 1e-9."""
RECIPROCAL_NEWTON_STEPS = 3

RSQRT_INIT = (2.6053046592564764, -3.6396254368604781, 2.9905086189737284, -0.95666720700271823)
"""1/sqrt(m) ~ cubic on [0.5, 1): relative error 4.8e-4 (approx_fit); one Newton step takes it to
1.5 * (4.8e-4)^2 = 3.5e-7, half an ulp of the 20-bit mantissa the parties keep.  (The quadratic fit,
error 0.0032, needed 2 steps: 4 rounds more for the same 20-bit result.)"""
RSQRT_NEWTON_STEPS = 1

RECIPROCAL_REL_RANGE = (2.0**-10, 2.0**8)
"""Where reciprocal meets relative error 1e-3: above 2^8 the result 1/x < 2^-8 is
within 1e-3 * 1/x of one ulp (2^-18), so only the absolute bound (<= 2 ulp) holds."""

RSQRT_REL_RANGE = (1e-3, 1e3)

LAYERNORM_EPS = 1e-5  # GPT-2's layer_norm_epsilon


# -- plaintext mirrors ----------------------------------------------------------
def gelu_plain(x: torch.Tensor, variant: str = DEFAULT_GELU) -> torch.Tensor:
    """GELU in floating point, in the named variant (what the MPC computes, minus rounding)."""
    if variant == "exact":
        # GPT-2's tanh form ("gelu_new").
        return 0.5 * x * (1.0 + torch.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x.pow(3))))
    if variant == "accurate":
        t = x * x
        poly = sum(c * t.pow(k) for k, c in enumerate(GELU_EVEN_COEFS))
        core = 0.5 * x + poly
        return torch.where(x > GELU_BOUND, x, torch.where(x < -GELU_BOUND, torch.zeros_like(x), core))
    if variant == "paper":
        return torch.where(
            x < -3.0,
            torch.zeros_like(x),
            torch.where(x < -1.0, 0.5 * x, torch.where(x < 1.0, 0.8413 * x + 0.1587, x - 0.1587)),
        )
    raise ValueError(f"unknown GELU variant '{variant}' (choose from {GELU_VARIANTS})")


def exp_plain(x: torch.Tensor) -> torch.Tensor:
    """The secure exp's approximation for x <= 0."""
    y = x / 2.0**EXP_HALVINGS
    r = sum(c * y.pow(k) for k, c in enumerate(EXP_COEFS))
    for _ in range(EXP_HALVINGS):
        r = r * r
    return torch.where(x < EXP_CLAMP, torch.zeros_like(x), r)


def softmax_plain(x: torch.Tensor, dim: int = -1, mask: torch.Tensor | None = None,
                  temperature: float = 1.0) -> torch.Tensor:
    """The seed's max-stabilised, temperature-scaled softmax with the secure exp."""
    x = x / temperature
    if mask is not None:
        x = x.masked_fill(~mask, -1e4)
    z = x - x.amax(dim=dim, keepdim=True)
    e = exp_plain(z)
    if mask is not None:
        e = e * mask
    return e / e.sum(dim=dim, keepdim=True)
