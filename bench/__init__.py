"""Benchmarks of gravfg; ``python -m bench`` runs them all and prints one table."""

import time

import numpy as np


def median_time(f, repeats: int, number: int = 1) -> float:
    """Median over ``repeats`` of the mean wall time of ``number`` calls of ``f``, s."""
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            f()
        ts.append((time.perf_counter() - t0) / number)
    return float(np.median(ts))


def row(name: str, median: float, unit: str, target: float | None = None) -> dict:
    """One benchmark row for the table; ``passed`` is ``median <= target`` (None without one)."""
    return dict(name=name, median=median, unit=unit, target=target,
                passed=None if target is None else median <= target)  # fmt: skip
