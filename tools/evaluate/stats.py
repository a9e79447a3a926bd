"""Interval statistics for the harness's tables."""

from __future__ import annotations

import math
from typing import NamedTuple

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


class Proportion(NamedTuple):
    successes: int
    n: int
    rate: float  # NaN for n = 0
    low: float  # Wilson 95 % interval
    high: float


def wilson(successes: int, n: int, z: float = Z95) -> Proportion:
    """Wilson score interval: (p + z²/2n ± z sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n).
    Unlike the normal interval it stays inside [0, 1] and is not empty at 0 % or 100 %."""
    if not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        nan = math.nan
        return Proportion(0, 0, nan, nan, nan)
    p = successes / n
    z2 = z * z
    centre = p + z2 / (2 * n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    d = 1 + z2 / n
    low = 0.0 if successes == 0 else max(0.0, (centre - half) / d)  # exactly 0 / 1 at the edges, not 1 - ulp
    high = 1.0 if successes == n else min(1.0, (centre + half) / d)
    return Proportion(successes, n, p, low, high)
