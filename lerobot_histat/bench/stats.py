"""Intervals for success counts."""

from __future__ import annotations

from lerobot_histat.experts.evaluate import wilson_interval

__all__ = ["wilson"]


def wilson(successes: int, n: int) -> tuple[float, float]:
    """95% Wilson score interval (0-1, scipy's, as the experts' evaluation reports it); (0, 1) for no trials,
    so that a cell that was not run prints as uninformative instead of failing the table."""
    return wilson_interval(successes, n) if n else (0.0, 1.0)
