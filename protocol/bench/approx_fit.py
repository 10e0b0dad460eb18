"""Reproduces the polynomial coefficients stored in `protocol.mpc.approx`.

Run `python -m protocol.bench.approx_fit` to refit; the constants were produced by it.
Fits are minimax (Lawson's iteratively reweighted least squares on a dense grid),
absolute error for GELU, relative error for exp, rsqrt and reciprocal.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.special import erf


def minimax(
    f: Callable[[np.ndarray], np.ndarray],
    lo: float,
    hi: float,
    degree: int,
    variable: Callable[[np.ndarray], np.ndarray] = lambda x: x,
    relative: bool = False,
    points: int = 20001,
    iterations: int = 300,
) -> tuple[np.ndarray, float]:
    """Coefficients (increasing powers of `variable(x)`) and the max error on [lo, hi]."""
    x = np.linspace(lo, hi, points)
    v, y = variable(x), f(x)
    basis = np.vander(v, degree + 1, increasing=True)
    scale = 1.0 / np.abs(y) if relative else np.ones_like(x)
    weights = np.ones_like(x)
    coef = np.zeros(degree + 1)
    for _ in range(iterations):
        w = np.sqrt(weights) * scale
        coef, *_ = np.linalg.lstsq(basis * w[:, None], y * w, rcond=None)
        resid = np.abs(basis @ coef - y) * scale
        weights = weights * (resid + 1e-15)
        weights /= weights.sum()
    return coef, float(np.max(np.abs(basis @ coef - y) * scale))


def gelu_exact(x: np.ndarray) -> np.ndarray:
    return 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))


def fit_all() -> dict[str, tuple[np.ndarray, float]]:
    bound = 3.15  # chosen by a scan over [2.6, 3.4] minimising max(inside, outside) error
    return {
        "gelu_even": minimax(lambda x: gelu_exact(x) - x / 2, -bound, bound, 4, variable=lambda x: x * x),
        "exp": minimax(np.exp, -14 / 64, 0.0, 4, relative=True),
        "rsqrt": minimax(lambda m: 1 / np.sqrt(m), 0.5, 1.0, 3, relative=True),
        "reciprocal": minimax(lambda m: 1 / m, 0.5, 1.0, 1, relative=True),
    }


if __name__ == "__main__":
    for name, (coef, err) in fit_all().items():
        print(name, f"max error {err:.3g}:", ", ".join(f"{c:.17g}" for c in coef))
