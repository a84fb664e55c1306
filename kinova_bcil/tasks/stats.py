"""The evaluation's statistics: a success rate with its Wilson score interval, and the change an ablation makes.

A handful of seeds gives a success rate of k runs in n; the normal ("Wald") interval around k/n collapses to a point
at 0 of n or n of n and leaves [0, 1] for small n, so the rate is given with the Wilson score interval instead
(Wilson 1927; recommended for small n by Newcombe 1998 and Brown, Cai & DasGupta 2001): it stays inside [0, 1] and
has a width at 0 and n successes.
"""

from __future__ import annotations

import math
from statistics import NormalDist

Z95 = NormalDist().inv_cdf(0.975)  # 1.959964: the two-sided 95% quantile of the standard normal


def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion: k successes in n trials, at the two-sided quantile z
    (95% by default). With n = 0 nothing is known and the interval is [0, 1].

    :raises ValueError: k outside 0..n, or z not positive"""
    if not (0 <= k <= n) or z <= 0:
        raise ValueError(f"a Wilson interval needs 0 <= k <= n and z > 0, got k={k}, n={n}, z={z}")
    if n == 0:
        return 0.0, 1.0
    p, z2 = k / n, z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    # the bounds at k = 0 and k = n are exactly 0 and 1; rounding would put them a hair outside
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def rate(k: int, n: int) -> dict[str, float]:
    """k of n as the evaluation reports it: the rate and its 95% Wilson interval (NaN rate without runs)."""
    lo, hi = wilson_interval(k, n)
    return {"met_rate": k / n if n else float("nan"), "met_rate_lo": lo, "met_rate_hi": hi}


# keys of the summaries (`evaluate._summaries`): the success rate and the runs' mean strokes, length (m), contact share
DROP_KEYS = ("met_rate", "strokes_mean", "stroke_length_mean_mean", "stroke_contact_share_mean")


def drop(full: dict[str, float], held: dict[str, float]) -> dict[str, float]:
    """What holding an input costs, as full minus held for each of DROP_KEYS (positive: the input helped)."""
    return {k: float(full[k]) - float(held[k]) for k in DROP_KEYS}
