"""Statistical checks shared by the profile tests (no SciPy): 99.9 % acceptance at a fixed seed."""

from __future__ import annotations

import math
from statistics import NormalDist

ALPHA = 0.001  # 99.9 % acceptance: a correct sampler fails one check in a thousand seeds, never at a fixed one
Z = NormalDist().inv_cdf(1 - ALPHA / 2)  # 3.2905


def binomial_ok(k: int, n: int, p: float) -> bool:
    """Whether k successes in n trials lie in the two-sided 99.9 % normal-approximation interval."""
    return abs(k - n * p) <= Z * math.sqrt(n * p * (1 - p))


def chi2_sf(x: float, df: int) -> float:
    """P(χ²_df > x) = 1 − P(df/2, x/2), the lower regularised gamma by its power series (exact to ~1e-12)."""
    a, y = df / 2, x / 2
    if y <= 0:
        return 1.0
    term = total = 1.0 / a
    for n in range(1, 2000):
        term *= y / (a + n)
        total += term
        if term < 1e-16 * total:
            break
    return max(0.0, 1.0 - math.exp(a * math.log(y) - y - math.lgamma(a)) * total)
