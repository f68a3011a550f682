"""Resampling schemes for particle filters, chosen by name (after nchopin/particles).

Each scheme maps normalised weights ``w`` (shape (n,), sum 1) and a generator to ``n`` ancestor
indices. All four are unbiased: the expected number of copies of particle i is ``n w_i``.
Systematic and stratified use one sorted sweep (O(n)); residual keeps ``floor(n w_i)`` copies
and fills the rest multinomially.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def _sweep(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(w)
    cdf[-1] = 1.0  # guard against round-off leaving the last bin short
    return np.searchsorted(cdf, u, side="right").clip(max=w.size - 1)


def systematic(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform offset, n evenly spaced points."""
    n = w.size
    return _sweep(w, (rng.random() + np.arange(n)) / n)


def stratified(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One uniform draw in each of n equal strata."""
    n = w.size
    return _sweep(w, (rng.random(n) + np.arange(n)) / n)


def multinomial(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Draw n independent ancestors from the weights."""
    return _sweep(w, np.sort(rng.random(w.size)))


def residual(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Deterministic floor(n w) copies, the remainder multinomially."""
    n = w.size
    counts = np.floor(n * w).astype(np.int64)
    idx = np.repeat(np.arange(n), counts)
    rest = n - idx.size
    if rest:
        r = n * w - counts
        r /= r.sum()
        idx = np.concatenate([idx, _sweep(r, np.sort(rng.random(rest)))])
    return idx


SCHEMES: dict[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def resample(w: np.ndarray, rng: np.random.Generator, scheme: str = "systematic") -> np.ndarray:
    """Ancestor indices by the named scheme.

    Parameters
    ----------
    w : ndarray, shape (n,)
        Normalised weights.
    rng : numpy.random.Generator
    scheme : str
        One of :data:`SCHEMES`.

    Returns
    -------
    ndarray of int, shape (n,)
    """
    try:
        fn = SCHEMES[scheme]
    except KeyError:
        raise ValueError(
            f"resampling scheme {scheme!r}: expected one of {sorted(SCHEMES)}"
        ) from None
    return fn(np.asarray(w, float), rng)


def effective_sample_size(w: np.ndarray) -> float:
    """N_eff = 1 / sum(w^2) for normalised weights."""
    return 1.0 / float(np.dot(w, w))
