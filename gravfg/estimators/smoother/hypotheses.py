"""The online smoother's bank of hypotheses: a Gaussian sum of sliding windows.

Where the map fits two tracks equally well, one Gaussian window must pick one, and its own
shots, linearised there, hold it there. The bank holds each track the filter's cloud cannot
yet tell apart as its own window (:class:`~gravfg.estimators.smoother.solve.OnlineWindow`),
as a Gaussian-sum filter holds its components (Alspach and Sorenson 1972, IEEE TAC 17(4)) and
SITAN its parallel bank (Hostetler and Andreas 1983, IEEE TAC 28(3)); MH-iSAM2 (Hsiao and
Kaess, ICRA 2019) holds them in one Bayes tree, which GTSAM's Python API does not offer.

- **Weights:** each hypothesis's weight is multiplied at every keyframe by its own predictive
  likelihood of the keyframe's measurements (:func:`log_evidence`): the Gaussian evidence of
  its innovations, ``N(y; 0, H P H^T + R)``, linearised at its prediction. The PF's priors are
  information the shots already carry: they enter each window's update, not the weights.
- **Spawn:** at a PF prior, a component of the cloud's mixture (weight at least
  :data:`SPAWN_WEIGHT`) that lies outside every hypothesis's ellipse (:func:`uncovered`)
  becomes a new hypothesis, seeded with the component's mean and full covariance and the
  component's weight.
- **Prune and merge:** below :data:`PRUNE_WEIGHT` a hypothesis is dropped; two whose means lie
  within :data:`MERGE_CHI2` (squared Mahalanobis, their covariances summed) are one track:
  the lighter is dropped and its weight goes to the heavier.
- **Output:** the mixture's moment-matched mean and covariance (:func:`mixture_moments`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gtsam
import numpy as np

from gravfg import earth

#: A hypothesis whose weight falls below this is dropped (the bank keeps at least one).
PRUNE_WEIGHT = 1e-3
#: Two hypotheses whose means are within this squared Mahalanobis distance (2 dof, their
#: north/east covariances summed) are merged: within one sigma of their combined spread.
MERGE_CHI2 = 1.0
#: A mixture component is a candidate for a new hypothesis from this weight on.
SPAWN_WEIGHT = 0.1
#: A component of a multi-modal cloud lies outside a hypothesis's ellipse beyond this squared
#: Mahalanobis distance (2 dof, the component's and the hypothesis's covariances summed):
#: 11.83, the 3-sigma probability (0.9973) of a 2-D Gaussian.
SPAWN_CHI2 = 11.83
#: For a unimodal cloud the test is stricter: the PF rejecting the window's track outright
#: (chi-square 2 dof at 1e-5, as :data:`~gravfg.estimators.smoother.solve.RESTART_CHI2`),
#: so that a consistent window beside a consistent cloud spawns nothing.
SPAWN_CHI2_UNIMODAL = 23.03

_LOG_2PI = math.log(2.0 * math.pi)


def key_dim(values: gtsam.Values, key: int) -> int:
    """Tangent dimension of ``key``: 6 for poses (``x``) and biases (``b``), else the vector's."""
    c = chr(gtsam.Symbol(key).chr())
    if c in ("x", "b"):
        return 6
    return int(values.atVector(key).size)


def log_evidence(
    prior_keys: Sequence[int],
    prior_cov: np.ndarray,
    motion: Sequence,
    measurements: Sequence,
    values: gtsam.Values,
) -> float:
    """``log p(z | earlier data)`` of the ``measurements`` factors, linearised at ``values``.

    The earlier data are summarised by the joint Gaussian of ``prior_keys`` (mean at
    ``values``, covariance ``prior_cov`` in their tangent spaces, in that order: a window's
    filtered marginal of the last keyframe) and the ``motion`` factors that carry it to the
    new variables (the IMU, bias and error-state transitions; for a new window its priors).
    With every factor linearised to ``||A d - b||^2`` (whitened), the information before the
    measurements is ``J0``, after ``J1 = J0 + A_z^T A_z``; then

    ``log p(z) = -(c1 - c0) / 2 - (log det J1 - log det J0) / 2 - sum log N_z``,

    ``c`` the least-squares minimum of each and ``log N_z`` each measurement factor's noise
    normaliser (``negLogConstant``): for linear factors, exactly the Kalman filter's
    innovation log-likelihood ``log N(y; 0, H P H^T + R)`` (tested).

    Parameters
    ----------
    prior_keys : sequence of int
        Variables with a prior (may be empty: the motion factors then hold the prior).
    prior_cov : ndarray, shape (d, d)
        Their joint covariance (d the sum of their tangent dimensions).
    motion, measurements : sequence of gtsam.NonlinearFactor
    values : gtsam.Values
        Every variable the factors touch.

    Returns
    -------
    float
        Log-likelihood, natural units (``-inf`` if the measurements' information is singular).
    """
    index: dict[int, tuple[int, int]] = {}

    def place(key: int) -> None:
        if key not in index:
            d = key_dim(values, key)
            index[key] = (sum(v[1] for v in index.values()), d)

    for key in prior_keys:
        place(key)
    lin_m = [f.linearize(values) for f in motion]
    lin_z = [f.linearize(values) for f in measurements]
    for g in lin_m + lin_z:
        for key in g.keys():
            place(key)
    n = sum(v[1] for v in index.values())
    aug0 = np.zeros((n + 1, n + 1))
    if len(prior_keys):
        d0 = sum(index[k][1] for k in prior_keys)
        cov = np.asarray(prior_cov, float)
        if cov.shape != (d0, d0):
            raise ValueError(f"prior_cov: expected shape ({d0}, {d0}), got {cov.shape}")
        info = np.linalg.inv(cov)
        # the prior keys were placed first, in order: their block is the top left
        aug0[:d0, :d0] = 0.5 * (info + info.T)
    for g in lin_m:
        _scatter(aug0, g, index, n)
    aug1 = aug0.copy()
    for g in lin_z:
        _scatter(aug1, g, index, n)
    c0, ld0 = _min_and_logdet(aug0, n)
    c1, ld1 = _min_and_logdet(aug1, n)
    norm = sum(_neg_log_constant(f.noiseModel()) for f in measurements)
    return -0.5 * (c1 - c0) - 0.5 * (ld1 - ld0) - norm


def _neg_log_constant(model) -> float:
    """A noise model's Gaussian normaliser (a robust one's: its base Gaussian's)."""
    if isinstance(model, gtsam.noiseModel.Robust):
        model = model.noise()
    return float(model.negLogConstant())


def _scatter(aug: np.ndarray, g, index: dict, n: int) -> None:
    """Add a linear factor's augmented information ``[A b]^T [A b]`` into ``aug``."""
    a = np.asarray(g.augmentedInformation())
    spans, o = [], 0
    for key in g.keys():
        start, d = index[key]
        spans.append((start, d, o))
        o += d
    for si, di, oi in spans:
        for sj, dj, oj in spans:
            aug[si : si + di, sj : sj + dj] += a[oi : oi + di, oj : oj + dj]
        aug[si : si + di, n] += a[oi : oi + di, o]
        aug[n, si : si + di] += a[o, oi : oi + di]
    aug[n, n] += a[o, o]


def _min_and_logdet(aug: np.ndarray, n: int) -> tuple[float, float]:
    """Least-squares minimum ``b'b - g'J^-1 g`` and ``log det J`` of an augmented information."""
    J, g, bb = aug[:n, :n], aug[:n, n], aug[n, n]
    try:
        L = np.linalg.cholesky(0.5 * (J + J.T))
    except np.linalg.LinAlgError:
        return math.inf, math.inf
    y = np.linalg.solve(L, g)
    return float(bb - y @ y), float(2.0 * np.sum(np.log(np.diag(L))))


def normalise(log_w: np.ndarray) -> np.ndarray:
    """Log weights shifted so that their weights sum to one."""
    log_w = np.asarray(log_w, float)
    m = np.max(log_w)
    return log_w - (m + math.log(np.sum(np.exp(log_w - m))))


def mahalanobis2(d: np.ndarray, cov: np.ndarray) -> float:
    """``d^T cov^-1 d`` for one 2-vector."""
    return float(d @ np.linalg.solve(cov, d))


def merge_pairs(w: np.ndarray, means_ne: np.ndarray, covs: np.ndarray) -> list[tuple[int, int]]:
    """Pairs ``(keep, drop)`` to merge: within :data:`MERGE_CHI2`, the heavier kept.

    Greedy from the heaviest: each hypothesis is dropped at most once, and a dropped one
    keeps nothing.
    """
    order = np.argsort(-np.asarray(w, float), kind="stable")
    dropped: set[int] = set()
    out = []
    for a, i in enumerate(order):
        if i in dropped:
            continue
        for j in order[a + 1 :]:
            if j in dropped:
                continue
            if mahalanobis2(means_ne[i] - means_ne[j], covs[i] + covs[j]) < MERGE_CHI2:
                out.append((int(i), int(j)))
                dropped.add(int(j))
    return out


def uncovered(mixture, means_ne: np.ndarray, covs: np.ndarray, multimodal: bool) -> list[int]:
    """Components of ``mixture`` that no hypothesis covers, heaviest first.

    ``means_ne``/``covs``: the hypotheses' predicted positions and covariances in the
    mixture's plane. A component of weight at least :data:`SPAWN_WEIGHT` is uncovered when
    it lies beyond :data:`SPAWN_CHI2` (:data:`SPAWN_CHI2_UNIMODAL` for a unimodal cloud) of
    every hypothesis.
    """
    chi2 = SPAWN_CHI2 if multimodal else SPAWN_CHI2_UNIMODAL
    w = np.asarray(mixture.weights, float)
    out = []
    for c in np.argsort(-w, kind="stable"):
        if w[c] < SPAWN_WEIGHT:
            continue
        mu, cc = mixture.means_ne[c], mixture.covs[c]
        if all(mahalanobis2(mu - m, cc + p) > chi2 for m, p in zip(means_ne, covs, strict=True)):
            out.append(int(c))
    return out


def mixture_moments(
    w: np.ndarray, r: np.ndarray, cov_ne: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Moment-matched ECEF mean and north/east covariance of weighted hypotheses.

    ``w`` (h,) normalised here, ``r`` (h, 3) ECEF positions, ``cov_ne`` (h, 2, 2) m^2. The
    spread of the means is taken in the north/east plane at the mean.
    """
    w = np.asarray(w, float)
    w = w / w.sum()
    r = np.asarray(r, float)
    mean = w @ r
    d = earth.horizontal_error_ne(earth.ecef_to_lla(r), earth.ecef_to_lla(mean[None]))
    cov = np.einsum("h,hij->ij", w, np.asarray(cov_ne, float)) + np.einsum("h,hi,hj->ij", w, d, d)
    return mean, cov
