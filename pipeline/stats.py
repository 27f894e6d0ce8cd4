"""Confidence intervals shared by the benchmarks and the evaluations."""

import math

WILSON_Z = 1.96
"""Normal quantile of a two-sided 95 % interval."""


def wilson_interval(successes: int, n: int, z: float = WILSON_Z) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion successes / n ((0, 1) for n = 0)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # the interval holds p; clamped so that rounding cannot put p outside it or the bounds outside [0, 1]
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))
