"""χ² quantiles and tails for 2 and 3 degrees of freedom in closed form, for the target estimator's
error bound and innovation gate (``swarmgcs.estimation``), without importing scipy.stats (which
costs the ground station's start about a second: docs/results.md, "Suite time")."""

from __future__ import annotations

import math

__all__ = ["chi2_ppf", "chi2_sf"]


def chi2_sf(x: float, dof: int) -> float:
    """P(X > x) for X ~ χ² with ``dof`` = 2 or 3 degrees of freedom (closed forms)."""
    if x <= 0.0:
        return 1.0
    if dof == 2:
        return math.exp(-x / 2.0)
    if dof == 3:
        return math.erfc(math.sqrt(x / 2.0)) + math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)
    raise ValueError(f"dof must be 2 or 3, got {dof}")


def chi2_ppf(p: float, dof: int) -> float:
    """The χ² quantile: x with P(X <= x) = p, ``dof`` = 2 or 3, p in (0, 1).

    The same figure as ``scipy.stats.chi2.ppf`` (to 1e-12 relative for p >= 0.5) without importing
    scipy.stats, which costs the ground station's start about a second (docs/results.md,
    "Suite time"). Bisection on the survival function, so p close to 1 keeps its precision."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if dof == 2:
        return -2.0 * math.log1p(-p)
    q = 1.0 - p
    lo, hi = 0.0, 1.0
    while chi2_sf(hi, dof) > q:  # bracket: sf falls below q somewhere (sf(x) -> 0)
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_sf(mid, dof) > q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)
