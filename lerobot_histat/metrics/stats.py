"""Confidence intervals for success counts, shared by the expert evaluation, the metrics, the suite and
the benchmarks so that every table reports the same interval."""

from __future__ import annotations

__all__ = ["format_share", "wilson", "wilson_interval"]


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy's implementation)."""
    if n <= 0:
        raise ValueError(f"need at least one trial for an interval, got n={n}")
    from scipy.stats import binomtest  # scipy.stats is slow to import; only load it when needed

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def wilson(successes: int, n: int) -> tuple[float, float]:
    """95% :func:`wilson_interval` (0-1); (0, 1) for no trials, so that a cell that was not run prints as
    uninformative instead of failing the table."""
    return wilson_interval(successes, n) if n else (0.0, 1.0)


def format_share(k: int, n: int) -> str:
    """``"k/n = r% (lo-hi%)"`` with the 95% Wilson interval, as the tables print a success count."""
    lo, hi = wilson(k, n)
    rate = 100 * k / n if n else 0.0
    return f"{k}/{n} = {rate:.0f}% ({100 * lo:.0f}-{100 * hi:.0f}%)"
