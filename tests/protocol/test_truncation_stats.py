"""Large-sample statistics of the fused multiplication + truncation (slow).

10^7 random fixed-point products in the documented range (|x * y| < 2^26 reals at
FRAC_BITS = 18, i.e. |encoded product| < 2^62) go through `x * y` (mul with the
fused 2-round truncation) in chunks of 10^6.  Every result is compared with the
exact floor of the encoded product / 2^18 (exact int64 arithmetic: no overflow
below 2^62).  Catastrophic failures (off by more than 2 ulp, as a wrap of the
local-truncation kind would be) must not occur at all; the error distribution
(-1 / 0 / +1 ulp from the exact floor) is printed (pytest -s).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from protocol.mpc import io, ring
from protocol.mpc.runner import run_local

F = ring.FRAC_BITS
TOTAL = 10_000_000
CHUNK = 1_000_000
MAX_LOG2_PRODUCT = ring.TRUNC_SAFE_BITS - 2 * F  # 26


def sample_chunk(rng: np.random.Generator, n: int, edge: bool) -> tuple[np.ndarray, np.ndarray]:
    """Random reals with |x*y| < 2^26: log-uniform magnitudes, random signs.

    Magnitudes of each factor from 2^-8 to 2^22 (so tiny times large is covered);
    in `edge` chunks the product's magnitude is within a factor 2 of the bound."""
    if edge:
        lp = rng.uniform(MAX_LOG2_PRODUCT - 1, MAX_LOG2_PRODUCT - 1e-3, n)
    else:
        lp = rng.uniform(-10, MAX_LOG2_PRODUCT - 1e-3, n)
    lx = rng.uniform(np.maximum(-8, lp - 22), np.minimum(22, lp + 8))
    ly = lp - lx
    x = np.exp2(lx) * rng.choice([-1.0, 1.0], n)
    y = np.exp2(ly) * rng.choice([-1.0, 1.0], n)
    return x, y


def _mul_program(party, xv, yv):
    n = xv.shape[0]
    x = io.share_from_party(party, 0, xv if party.index == 0 else None, (n,))
    y = io.share_from_party(party, 1, yv if party.index == 1 else None, (n,))
    z = x * y
    return io.reveal_to(z, 2)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_fused_mul_truncation_statistics():
    rng = np.random.default_rng(2024)
    counts: dict[int, int] = {}
    catastrophic = 0
    worst_quotient_err_ulp = 0.0
    sum_err_vs_quotient = 0.0
    expected_plus_one = 0.0
    edge_counts: dict[int, int] = {}
    t0 = time.monotonic()
    for chunk in range(TOTAL // CHUNK):
        edge = chunk % 5 == 4  # 2 of the 10 chunks at the top of the range
        x, y = sample_chunk(rng, CHUNK, edge)
        xv, yv = torch.from_numpy(x), torch.from_numpy(y)
        ex, ey = ring.encode(xv), ring.encode(yv)
        prod = ex * ey  # exact: |prod| < 2^62 checked next
        assert int(prod.abs().max()) < 1 << ring.TRUNC_SAFE_BITS
        assert np.all(np.abs(x * y) < 2.0**MAX_LOG2_PRODUCT)
        got = run_local(_mul_program, xv, yv)[2]
        err = got - (prod >> F)  # vs exact floor(prod / 2^F)
        values, freq = torch.unique(err, return_counts=True)
        target = edge_counts if edge else counts
        for v, c in zip(values.tolist(), freq.tolist(), strict=True):
            target[v] = target.get(v, 0) + c
        catastrophic += int((err.abs() > 2).sum())
        low = (prod & ((1 << F) - 1)).to(torch.float64) / 2.0**F  # fractional part of prod / 2^F
        expected_plus_one += float(low.sum())
        sum_err_vs_quotient += float((err.to(torch.float64) - low).sum())
        # |result - prod / 2^F| in ulp: the error of the truncation itself
        worst_quotient_err_ulp = max(worst_quotient_err_ulp, float((err.to(torch.float64) - low).abs().max()))
    elapsed = time.monotonic() - t0

    all_counts = {k: counts.get(k, 0) + edge_counts.get(k, 0) for k in set(counts) | set(edge_counts)}
    total = sum(all_counts.values())
    assert total == TOTAL
    frac = {k: all_counts.get(k, 0) / total for k in (-1, 0, 1)}
    print(
        f"\ntruncation statistics over {total:,} fused products (|x*y| < 2^{MAX_LOG2_PRODUCT}, F={F}) "
        f"in {elapsed:.1f} s:\n"
        f"  catastrophic (|error| > 2 ulp): {catastrophic}\n"
        f"  error vs exact floor: -1 ulp {frac[-1]:.6f}, 0 ulp {frac[0]:.6f}, +1 ulp {frac[1]:.6f}; "
        f"all values seen {dict(sorted(all_counts.items()))}\n"
        f"  edge chunks (|x*y| in [2^25, 2^26)): {dict(sorted(edge_counts.items()))}\n"
        f"  +1 count {all_counts.get(1, 0):,} vs sum of fractional parts {expected_plus_one:,.0f}; "
        f"mean error vs exact quotient {sum_err_vs_quotient / total:+.2e} ulp\n"
        f"  worst |result - exact quotient of the encoded product|: {worst_quotient_err_ulp:.6f} ulp"
    )
    assert catastrophic == 0
    assert set(all_counts) <= {-1, 0, 1}, f"errors beyond one ulp: {all_counts}"
    assert worst_quotient_err_ulp < 1.0 + 1e-9
