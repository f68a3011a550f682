"""The standard gradiometer method: a conic fitted to a sliding window of shots gives dg_z/dz.

Fitzgibbon's direct ellipse fit (batched over windows), then the differential phase of the
fitted ellipse and the gradient through the shot model's phase scale.

Ellipse-fit baseline (Foster et al. 2002)
    Direct least-squares conic fit with Fitzgibbon's ellipse-specific constraint
    ``4AC - B^2 = 1``, in the numerically stable partitioned form of Halir & Flusser (1998), each
    window centred on its mean first (a translation leaves A, B, C and so dphi unchanged).
    Batched over all windows with stacked 3x3 linear algebra. Alignment is causal: the estimate
    at shot k uses the ``window`` most recent valid shots up to and including k, as an instrument
    would report it in real time. On a moving platform it then lags the truth: for a gradient that
    changes linearly at ``r`` per shot the causal estimate is off by ``-r (window - 1) / 2``
    (mean of the window minus its end value). A centred window (``align="centred"``) cancels
    that linear term, leaving the curvature term ``~ g'' (window^2 - 1) / 24`` and the scatter
    of the field within the window, which the fit treats like noise.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from gravfg.config import Gradiometer, Scenario
from gravfg.instrument import GradiometerInputError, _check_cfg, phase_scale
from gravfg.types import Estimate, SensorData, Shots

ALIGNMENTS = ("causal", "centred")


# --------------------------------------------------------------------------------------------
# Ellipse-fit baseline
# --------------------------------------------------------------------------------------------


def _inv3(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched 3x3 inverse by cofactors; returns (inverse, det)."""
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    co = np.empty_like(m)
    co[..., 0, 0] = e * i - f * h
    co[..., 0, 1] = c * h - b * i
    co[..., 0, 2] = b * f - c * e
    co[..., 1, 0] = f * g - d * i
    co[..., 1, 1] = a * i - c * g
    co[..., 1, 2] = c * d - a * f
    co[..., 2, 0] = d * h - e * g
    co[..., 2, 1] = b * g - a * h
    co[..., 2, 2] = a * e - b * d
    det = a * co[..., 0, 0] + b * co[..., 1, 0] + c * co[..., 2, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = co / det[..., None, None]
    return inv, det


def fit_dphi(x, y) -> np.ndarray:
    """Phase difference from a direct ellipse fit to each set of signal pairs.

    Fitzgibbon's ellipse-specific least-squares conic fit (constraint ``4AC - B^2 = 1``) in Halir
    and Flusser's stable partitioned form, batched over the leading axes; each set is centred on
    its mean first. ``dphi = arccos(-B / (2 sqrt(AC)))`` with the conic's sign fixed by ``A > 0``.

    Parameters
    ----------
    x, y : array_like, (..., w)
        Normalised signals S0, S1 of each set of ``w >= 6`` finite pairs.

    Returns
    -------
    ndarray, (...)
        Fitted phase difference in [0, pi], rad; NaN where the points do not determine an
        ellipse (e.g. collinear or repeated points).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim < 1:
        raise GradiometerInputError(
            f"fit_dphi: x shape {x.shape} and y shape {y.shape}: expected equal shapes (..., w)"
        )
    w = x.shape[-1]
    if w < 6:
        raise GradiometerInputError(f"fit_dphi: {w} points per set: expected at least 6")
    lead = x.shape[:-1]
    x = x.reshape(-1, w)
    y = y.reshape(-1, w)
    x = x - x.mean(axis=1, keepdims=True)
    y = y - y.mean(axis=1, keepdims=True)
    d1 = np.stack([x * x, x * y, y * y], axis=-1)  # (m, w, 3)
    d2 = np.stack([x, y, np.ones_like(x)], axis=-1)
    s1 = np.einsum("mki,mkj->mij", d1, d1)
    s2 = np.einsum("mki,mkj->mij", d1, d2)
    s3 = np.einsum("mki,mkj->mij", d2, d2)
    s3inv, det = _inv3(s3)
    scale = np.einsum("mii->m", s3) ** 3
    good = np.isfinite(det) & (np.abs(det) > 1e-12 * scale)
    tmat = -np.matmul(s3inv, np.swapaxes(s2, 1, 2))  # (m, 3, 3): a2 = T a1
    mr = s1 + np.matmul(s2, tmat)  # reduced scatter, symmetric PSD
    mm = np.stack([0.5 * mr[:, 2, :], -mr[:, 1, :], 0.5 * mr[:, 0, :]], axis=1)  # C1^-1 Mr
    good &= np.all(np.isfinite(mm), axis=(1, 2))
    mm[~good] = np.eye(3)
    lam, vec = np.linalg.eig(mm)
    lam = lam.real
    vec = vec.real
    cond = 4.0 * vec[:, 0, :] * vec[:, 2, :] - vec[:, 1, :] ** 2  # (m, 3), one per eigenvector
    # Fitzgibbon: the ellipse is the eigenvector with 4AC - B^2 > 0 (its eigenvalue is the
    # algebraic residual, >= 0); pick the smallest such residual should rounding admit two.
    key = np.where(cond > 0.0, lam, np.inf)
    k = np.argmin(key, axis=1)
    ok = good & np.isfinite(np.take_along_axis(key, k[:, None], axis=1)[:, 0])
    a1 = np.take_along_axis(vec, k[:, None, None], axis=2)[:, :, 0]  # (m, 3): A, B, C
    aa, bb, cc = a1[:, 0], a1[:, 1], a1[:, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        cosd = -bb * np.sign(aa) / (2.0 * np.sqrt(aa * cc))
    out = np.arccos(np.clip(cosd, -1.0, 1.0))
    out[~ok | ~(aa * cc > 0.0)] = np.nan
    return out.reshape(lead)


def fit_gradient(
    shots: Shots,
    cfg: Gradiometer,
    window: int,
    *,
    align: Literal["causal", "centred"] = "causal",
) -> np.ndarray:
    """Ellipse-fit estimate of ``dg_z/dz`` at every shot (the paper's baseline).

    Parameters
    ----------
    shots : Shots
        Simulated (or measured) shots; failed shots are skipped, never interpolated.
    cfg : Gradiometer
        Instrument configuration (for :func:`phase_scale`).
    window : int
        Number of consecutive valid shots per fit, >= 6 (20 or more recommended).
    align : {"causal", "centred"}
        ``"causal"`` (default, what an instrument reports in real time): the estimate at shot k
        uses the ``window`` latest valid shots up to and including k. ``"centred"``: the window
        of valid shots centred on the latest valid shot at or before k (valid-shot indices
        ``c - (window-1)//2 .. c + window//2``), which cancels the linear lag bias.

    Returns
    -------
    ndarray, (n,)
        Fitted ``dg_z/dz``, s^-2; NaN where there are not enough valid shots for a window
        (the first ``window - 1`` valid shots when causal) or the window's fit is degenerate.
        Failed shots get the estimate of their window, like any other shot.
    """
    _check_cfg(cfg)
    if not isinstance(shots, Shots):
        raise GradiometerInputError(
            f"shots = {type(shots).__name__}: expected a gravfg.types.Shots"
        )
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 6:
        raise GradiometerInputError(f"window = {window!r}: expected an integer >= 6 (20 typical)")
    if align not in ALIGNMENTS:
        raise GradiometerInputError(f"align = {align!r}: expected one of {list(ALIGNMENTS)}")
    window = int(window)
    n = len(shots)
    out = np.full(n, np.nan)
    valid = ~shots.failed & np.isfinite(shots.s0) & np.isfinite(shots.s1)
    idx = np.flatnonzero(valid)
    m = idx.shape[0]
    if m < window:
        return out
    x = np.lib.stride_tricks.sliding_window_view(shots.s0[idx], window)
    y = np.lib.stride_tricks.sliding_window_view(shots.s1[idx], window)
    g = fit_dphi(x, y) / phase_scale(cfg)  # (m - window + 1,), window j = valid j..j+window-1
    c = np.cumsum(valid)  # valid shots at or before each shot
    j = c - window if align == "causal" else c - 1 - (window - 1) // 2
    ok = (j >= 0) & (j <= m - window) & (c > 0)
    out[ok] = g[j[ok]]
    return out


def run_ellipse_fit(scenario: Scenario, data: SensorData, database=None, rng=None) -> Estimate:
    """The standard method: a conic fitted to a sliding window of shots gives dg_z/dz."""
    from gravfg.estimators.ellipse_fit import fit_gradient

    dgz = fit_gradient(data.shots, scenario.gradiometer, scenario.ellipse_fit.window)
    return Estimate(t=np.asarray(data.shots.t, float), dgz_dz=dgz)
