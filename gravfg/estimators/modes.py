"""How many hypotheses an estimator holds, and which one its estimate sits in.

A cold start leaves the gravity field ambiguous for minutes: the PF's cloud splits into several
modes along the track, and the mixture priors the smoothers receive carry them. Each estimator
that knows its modes reports, at the epochs it fits them (``pf.mode_diagnostics_s``; the
smoothers at each PF prior):

- ``n_modes``: components of the mixture fitted to the cloud (BIC-selected, at most
  ``smoother.mixture_components``; :meth:`gravfg.factors.GaussianMixture2D.from_particles`);
- ``lead_mode_weight``: the heaviest component's weight;
- ``mode_north_m``, ``mode_east_m``, ``mode_cov_nn/ne/ee``: the component the estimate sits in
  (the highest density at the estimate: the one a max-mixture factor selects there), as its
  mean's offset from the estimate (m) and its covariance (m^2).

The estimators never see the truth; :func:`gravfg.analysis.evaluation.compare` turns the last
group into ``in_true_mode`` (is the truth inside that component's 99 % ellipse?).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from gravfg import earth
from gravfg.estimators.resampling import resample
from gravfg.factors import GaussianMixture2D

#: Most particles a diagnostic fit uses (a systematic subsample of the weighted cloud): EM on
#: 20,000 particles costs ~0.1 s, on 2,000 ~10 ms, and the modes of interest (kilometres apart)
#: hold hundreds of particles each.
FIT_PARTICLES = 2000
#: Names of the per-epoch diagnostics (``Estimate.extra`` keys).
KEYS = (
    "n_modes",
    "lead_mode_weight",
    "mode_north_m",
    "mode_east_m",
    "mode_cov_nn",
    "mode_cov_ne",
    "mode_cov_ee",
)


@dataclass(frozen=True)
class ModeSummary:
    """One epoch's modes (module docstring)."""

    n_modes: int
    lead_weight: float
    offset_ne: np.ndarray
    cov_ne: np.ndarray

    def values(self) -> tuple[float, ...]:
        """The diagnostics in the order of :data:`KEYS`."""
        c = self.cov_ne
        return (float(self.n_modes), self.lead_weight, *map(float, self.offset_ne),
                float(c[0, 0]), float(c[0, 1]), float(c[1, 1]))  # fmt: skip


def summarise(mixture: GaussianMixture2D, lla_est: np.ndarray) -> ModeSummary:
    """The modes of ``mixture`` seen from the estimate ``lla_est`` (rad, rad, m)."""
    ne = mixture.to_ne(earth.lla_to_ecef(np.asarray(lla_est, float)[None]))[0]
    j = int(np.argmax(mixture.component_scores(ne[None])[0]))
    return ModeSummary(
        n_modes=mixture.k,
        lead_weight=float(np.max(mixture.weights)),
        offset_ne=np.asarray(mixture.means_ne[j], float) - ne,
        cov_ne=np.asarray(mixture.covs[j], float),
    )


def cloud_modes(
    lla: np.ndarray,
    weights: np.ndarray,
    lla_est: np.ndarray,
    rng: np.random.Generator,
    k_max: int = 3,
) -> ModeSummary:
    """Fit the weighted cloud's modes (on at most :data:`FIT_PARTICLES`) and summarise them."""
    w = np.asarray(weights, float)
    if w.size > FIT_PARTICLES:
        idx = resample(w / w.sum(), rng, "systematic", FIT_PARTICLES)
        lla, w = np.asarray(lla)[idx], np.full(FIT_PARTICLES, 1.0 / FIT_PARTICLES)
    mix = GaussianMixture2D.from_particles(lla, w, k_max=k_max, rng=rng, n_init=1)
    return summarise(mix, lla_est)


class ModeLog:
    """Per-epoch mode diagnostics, NaN where none was fitted."""

    def __init__(self, n_epochs: int) -> None:
        self.table = np.full((n_epochs, len(KEYS)), np.nan)

    def record(self, epoch: int, summary: ModeSummary) -> None:
        """Store ``summary`` at ``epoch``."""
        self.table[epoch] = summary.values()

    def extras(self) -> dict[str, np.ndarray]:
        """``Estimate.extra`` entries, one array per key of :data:`KEYS`."""
        return {k: self.table[:, i].copy() for i, k in enumerate(KEYS)}


def diagnostics_rng(rng: np.random.Generator) -> np.random.Generator:
    """A generator for the fits derived from a *copy* of ``rng``: the filter's draws unchanged."""
    return copy.deepcopy(rng).spawn(1)[0]
