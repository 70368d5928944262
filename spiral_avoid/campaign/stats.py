"""Confidence intervals for campaign counts (95 %): Wilson for proportions, Katz for risk ratios."""

from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n; (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def risk_ratio(k1: int, n1: int, k0: int, n0: int, z: float = Z95) -> tuple[float, tuple[float, float]]:
    """Risk ratio (k1/n1)/(k0/n0) with Katz's log interval; adds 0.5 to every cell when a count is 0.

    Returns ``(nan, (nan, nan))`` when a group is empty.
    """
    if n1 <= 0 or n0 <= 0:
        return math.nan, (math.nan, math.nan)
    if k1 == 0 or k0 == 0 or k1 == n1 or k0 == n0:
        a, b, c, d = k1 + 0.5, n1 + 1.0, k0 + 0.5, n0 + 1.0
    else:
        a, b, c, d = float(k1), float(n1), float(k0), float(n0)
    rr = (a / b) / (c / d)
    se = math.sqrt(1 / a - 1 / b + 1 / c - 1 / d)
    return rr, (rr * math.exp(-z * se), rr * math.exp(z * se))
