"""Resampling schemes for particle filters, chosen by name (after nchopin/particles).

Each scheme maps normalised weights ``w`` (shape (n,), sum 1) and a generator to ``m``
ancestor indices (``m = n`` unless a size is given: the adaptive PF changes its count). All
four are unbiased: the expected number of copies of particle i is ``m w_i``. Systematic and
stratified use one sorted sweep (O(m)); residual keeps ``floor(m w_i)`` copies and fills the
rest multinomially.

:func:`kld_size` is Fox's KLD-sampling rule (D. Fox, "Adapting the sample size in particle
filters through KLD-sampling", IJRR 22(12), 2003): the number of samples such that, with
probability ``quantile``, the Kullback-Leibler divergence between the sample-based
(histogram) estimate and the true posterior stays below ``epsilon``, given the ``k`` histogram
bins the samples occupy (Wilson-Hilferty approximation of the chi-square quantile):
``n = (k - 1) / (2 epsilon) (1 - 2 / (9 (k - 1)) + sqrt(2 / (9 (k - 1))) z_quantile)^3``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.special import ndtri


def _sweep(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(w)
    cdf[-1] = 1.0  # guard against round-off leaving the last bin short
    return np.searchsorted(cdf, u, side="right").clip(max=w.size - 1)


def systematic(w: np.ndarray, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """One uniform offset, m evenly spaced points."""
    n = w.size if size is None else size
    return _sweep(w, (rng.random() + np.arange(n)) / n)


def stratified(w: np.ndarray, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """One uniform draw in each of m equal strata."""
    n = w.size if size is None else size
    return _sweep(w, (rng.random(n) + np.arange(n)) / n)


def multinomial(w: np.ndarray, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Draw m independent ancestors from the weights."""
    return _sweep(w, np.sort(rng.random(w.size if size is None else size)))


def residual(w: np.ndarray, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
    """Deterministic floor(m w) copies, the remainder multinomially."""
    n = w.size if size is None else size
    counts = np.floor(n * w).astype(np.int64)
    idx = np.repeat(np.arange(w.size), counts)
    rest = n - idx.size
    if rest:
        r = n * w - counts
        r /= r.sum()
        idx = np.concatenate([idx, _sweep(r, np.sort(rng.random(rest)))])
    return idx


SCHEMES: dict[str, Callable[..., np.ndarray]] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def resample(
    w: np.ndarray, rng: np.random.Generator, scheme: str = "systematic", size: int | None = None
) -> np.ndarray:
    """Ancestor indices by the named scheme.

    Parameters
    ----------
    w : ndarray, shape (n,)
        Normalised weights.
    rng : numpy.random.Generator
    scheme : str
        One of :data:`SCHEMES`.
    size : int, optional
        Number of ancestors to draw, m >= 1 (default n).

    Returns
    -------
    ndarray of int, shape (m,)
    """
    if size is not None and (isinstance(size, bool) or int(size) != size or size < 1):
        raise ValueError(f"size = {size!r}: expected an integer >= 1")
    try:
        fn = SCHEMES[scheme]
    except KeyError:
        raise ValueError(
            f"resampling scheme {scheme!r}: expected one of {sorted(SCHEMES)}"
        ) from None
    return fn(np.asarray(w, float), rng, None if size is None else int(size))


def kld_size(k: np.ndarray | int, epsilon: float, quantile: float) -> np.ndarray:
    """Fox's KLD-sampling count for ``k`` occupied bins (module docstring); 1 for ``k <= 1``."""
    k1 = np.maximum(np.asarray(k, float) - 1.0, 1.0)
    a = 2.0 / (9.0 * k1)
    n = k1 / (2.0 * epsilon) * (1.0 - a + np.sqrt(a) * ndtri(quantile)) ** 3
    return np.where(np.asarray(k) <= 1, 1.0, np.ceil(n))


def kld_count(
    w: np.ndarray,
    bins: np.ndarray,
    rng: np.random.Generator,
    n_min: int,
    n_max: int,
    epsilon: float,
    quantile: float,
) -> int:
    """How many particles Fox's rule asks for, from i.i.d. draws of the weighted cloud.

    Ancestors are drawn one after another from ``w`` (in batches that double, so a converged
    cloud costs a few hundred draws, not ``n_max``); the count is the first ``m`` at which
    ``m >= n_min`` and ``m >= kld_size(k(m))``, ``k(m)`` the distinct ``bins`` among the
    first ``m`` draws (Fox's loop), at most ``n_max``.

    Parameters
    ----------
    w : ndarray, shape (n,)
        Normalised weights.
    bins : ndarray of int, shape (n,)
        Histogram bin of each particle (any integer label).
    rng : numpy.random.Generator
    n_min, n_max : int
        Fewest and most particles.
    epsilon, quantile : float
        Fox's error bound and its probability.
    """
    m = max(1, min(int(n_min), int(n_max)) // 2)
    while True:
        m = min(2 * m, int(n_max))
        labels = np.asarray(bins)[_sweep(w, rng.random(m))]
        _, first = np.unique(labels, return_index=True)
        first.sort()
        k = np.searchsorted(first, np.arange(m), side="right")  # bins among the first j + 1
        j = np.arange(1, m + 1)
        ok = np.flatnonzero((j >= n_min) & (j >= kld_size(k, epsilon, quantile)))
        if ok.size:
            return int(min(ok[0] + 1, n_max))
        if m >= n_max:
            return int(n_max)


def effective_sample_size(w: np.ndarray) -> float:
    """N_eff = 1 / sum(w^2) for normalised weights."""
    return 1.0 / float(np.dot(w, w))
