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
  becomes a new hypothesis with the component's weight. It is seeded from the heaviest
  hypothesis's joint state and covariance of the last keyframe with only the horizontal
  position replaced by the component's mean and covariance (:func:`seeded_covariance`,
  :func:`dense_prior`): the new window differs from its parent only where the cloud says it
  should, so their evidence compares tracks, not how much each is told of its velocity.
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


def seeded_covariance(
    cov: np.ndarray, R: np.ndarray, C_ne: np.ndarray, cov_ne: np.ndarray
) -> np.ndarray:
    """A joint covariance whose horizontal position is ``cov_ne``, the rest as in ``cov``.

    ``cov``: a joint covariance whose first block is a Pose3's tangent [rotation,
    translation in the body frame] (then any other variables); ``R`` the pose's ``C_eb``,
    ``C_ne`` the ECEF-to-NED rotation at it. The translation is taken to NED and the
    north/east marginal replaced by ``cov_ne`` (m^2), the other states keeping their
    regression on it (``p(h) p(o | h)``, with ``p(o | h)`` the one ``cov`` implies):
    ``P_oh = L cov_ne``, ``P_oo = D - L P_ho + L cov_ne L^T``, ``L = P_oh P_hh^-1``. The
    result is taken back to the body frame. It equals ``cov`` when ``cov_ne`` is its own
    north/east marginal, and is positive definite whenever ``cov`` and ``cov_ne`` are.

    Zeroing the correlations instead (the horizontal position independent of the rest) is
    not a seed that the parent's own data support: measured on the symmetric map's flight,
    a clone of a window seeded so lost 80 % of its along-track sigma in six keyframes and
    its evidence fell behind its parent's, where one seeded by regression tracks it.
    """
    cov = np.asarray(cov, float)
    T = np.eye(cov.shape[0])
    T[3:6, 3:6] = C_ne @ R  # body-frame translation -> NED
    P = T @ cov @ T.T
    h = np.array([3, 4])
    o = np.setdiff1d(np.arange(P.shape[0]), h)
    A, B, D = P[np.ix_(h, h)], P[np.ix_(o, h)], P[np.ix_(o, o)]
    A_new = np.asarray(cov_ne, float)
    L = np.linalg.solve(A, B.T).T
    Q = np.empty_like(P)
    Q[np.ix_(h, h)] = A_new
    Q[np.ix_(o, h)] = L @ A_new
    Q[np.ix_(h, o)] = (L @ A_new).T
    Q[np.ix_(o, o)] = D - L @ B.T + L @ A_new @ L.T
    Q = T.T @ Q @ T  # (T is orthogonal)
    return 0.5 * (Q + Q.T)


def dense_prior(keys: Sequence[int], values: gtsam.Values, cov: np.ndarray):
    """A Gaussian prior on several variables jointly: mean ``values``, covariance ``cov``.

    ``cov`` is in the variables' tangent spaces in the order of ``keys``. Its information
    is summed from pairwise Hessian blocks into one dense factor (GTSAM's Python API builds
    Hessian and Jacobian factors of at most three keys), converted to a Jacobian factor and
    held at ``values`` by a ``LinearContainerFactor``, which relinearises it as iSAM2 moves
    the variables (as :class:`~gravfg.estimators.smoother.solve.SlidingWindow`'s marginals).
    """
    dims = [key_dim(values, k) for k in keys]
    info = np.linalg.inv(np.asarray(cov, float))
    info = 0.5 * (info + info.T)
    o = np.concatenate([[0], np.cumsum(dims)])
    blk = [[info[o[i] : o[i + 1], o[j] : o[j + 1]] for j in range(len(keys))]
           for i in range(len(keys))]  # fmt: skip
    g = gtsam.GaussianFactorGraph()
    if len(keys) == 1:
        g.push_back(gtsam.HessianFactor(keys[0], blk[0][0], np.zeros(dims[0]), 0.0))
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            # each diagonal block once, with its first pair
            gi = blk[i][i] if j == i + 1 and i == 0 else np.zeros((dims[i], dims[i]))
            gj = blk[j][j] if i == 0 else np.zeros((dims[j], dims[j]))
            g.push_back(gtsam.HessianFactor(keys[i], keys[j], gi, blk[i][j], np.zeros(dims[i]),
                                            gj, np.zeros(dims[j]), 0.0))  # fmt: skip
    jf = gtsam.JacobianFactor(gtsam.HessianFactor(g))
    lin = gtsam.Values()
    for k in keys:
        insert_from(lin, values, k)
    return gtsam.LinearContainerFactor(jf, lin)


def insert_from(dst: gtsam.Values, src: gtsam.Values, key: int) -> None:
    """Copy one variable (Pose3 ``x``, bias ``b``, else a vector) from ``src`` to ``dst``."""
    c = chr(gtsam.Symbol(key).chr())
    if c == "x":
        dst.insert(key, src.atPose3(key))
    elif c == "b":
        dst.insert(key, src.atConstantBias(key))
    else:
        dst.insert(key, src.atVector(key))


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
