"""Multi-modal horizontal position prior: a 2-D Gaussian mixture and its max-mixture factor.

The particle filter's cloud is summarised as a few Gaussian components in a local north/east
tangent plane (metres) at ``origin_lla``; a point's plane coordinates are the exact tangent-plane
projection ``p_ne = (C_en(origin)^T (r_e - r_origin))[:2]``.

Max-mixture (Olson & Agarwal, "Inference on networks of mixtures for robust robot mapping",
2013): the mixture density is replaced by its largest weighted component at the current
estimate, ``-log p(x) ~ min_k [-log c_k + |L_k^-1 (p_ne - mu_k)|^2 / 2]`` with
``c_k = w_k / sqrt(det(2 pi S_k))``, ``S_k = inflation * Sigma_k = L_k L_k^T``. As a 3-dim
unit-noise factor::

    e = [L_k^-1 (p_ne - mu_k),  sqrt(2 (log c_max - log c_k))]

so that ``|e|^2 / 2`` is the negative log of the chosen component up to the constant
``-log c_max`` (the third entry is a constant >= 0 that keeps component costs comparable).
The selection is re-made at every linearisation, so the solver moves between modes; the cost is
continuous although its gradient switches. Jacobian (3 x 6): rotation part 0, translation part
``[L_k^-1 P R; 0]`` with ``P`` the first two rows of ``C_en(origin)^T``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numba import njit

from gravfg import earth
from gravfg.factors.altimeter import _check_finite, _check_key
from gravfg.factors.geodesy import _check_r, local_frame

_LOG_2PI = math.log(2.0 * math.pi)


def _plane(origin_lla: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ECEF origin (3,) and the 2 x 3 projection onto the north/east plane at ``origin_lla``."""
    r0 = earth.lla_to_ecef(origin_lla)
    c_en = earth.C_en(origin_lla[0], origin_lla[1])
    return r0, np.ascontiguousarray(c_en.T[:2])


@dataclass(frozen=True, eq=False)
class GaussianMixture2D:
    """Gaussian mixture over horizontal position in a local north/east plane.

    Attributes
    ----------
    weights : ndarray, shape (k,)
        Component weights, > 0, normalised to sum 1 on construction.
    means_ne : ndarray, shape (k, 2)
        Component means (north, east) in the plane, m.
    covs : ndarray, shape (k, 2, 2)
        Component covariances, m^2 (symmetric positive definite).
    origin_lla : ndarray, shape (3,)
        Tangent point of the plane: lat rad, lon rad, h m.
    """

    weights: np.ndarray
    means_ne: np.ndarray
    covs: np.ndarray
    origin_lla: np.ndarray

    def __post_init__(self):
        w = np.array(self.weights, dtype=np.float64).reshape(-1)
        k = w.shape[0]
        mu = np.array(self.means_ne, dtype=np.float64)
        cov = np.array(self.covs, dtype=np.float64)
        org = np.array(self.origin_lla, dtype=np.float64)
        if k == 0 or not np.all(np.isfinite(w)) or np.any(w <= 0.0):
            raise ValueError(
                f"GaussianMixture2D.weights = {self.weights!r}: expected >= 1 finite weights > 0"
            )
        if mu.shape != (k, 2) or not np.all(np.isfinite(mu)):
            raise ValueError(
                f"GaussianMixture2D.means_ne: expected finite shape ({k}, 2), got {mu.shape}"
            )
        if cov.shape != (k, 2, 2) or not np.all(np.isfinite(cov)):
            raise ValueError(
                f"GaussianMixture2D.covs: expected finite shape ({k}, 2, 2), got {cov.shape}"
            )
        if not np.allclose(cov, cov.transpose(0, 2, 1), rtol=1e-9, atol=0.0):
            raise ValueError("GaussianMixture2D.covs: expected symmetric matrices")
        det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
        if np.any(cov[:, 0, 0] <= 0.0) or np.any(det <= 0.0):
            bad = int(np.flatnonzero((cov[:, 0, 0] <= 0.0) | (det <= 0.0))[0])
            raise ValueError(
                f"GaussianMixture2D.covs[{bad}] = {cov[bad].tolist()}: expected positive definite"
            )
        if org.shape != (3,) or not np.all(np.isfinite(org)) or abs(org[0]) > math.pi / 2:
            raise ValueError(
                f"GaussianMixture2D.origin_lla = {self.origin_lla!r}: expected finite "
                "(lat rad, lon rad, h m) with |lat| <= pi/2"
            )
        for name, v in (("weights", w / w.sum()), ("means_ne", mu), ("covs", cov),
                        ("origin_lla", org)):  # fmt: skip
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "_plane_cache", _plane(org))  # (r_origin, P), not a field

    @property
    def k(self) -> int:
        """Number of components."""
        return int(self.weights.shape[0])

    def moment_matched(self) -> GaussianMixture2D:
        """The single Gaussian with this mixture's mean and covariance (same plane).

        ``mu = sum w_k mu_k``, ``P = sum w_k (P_k + (mu_k - mu)(mu_k - mu)^T)``: the ablation
        of a multi-modal prior (``smoother.prior_form = "gaussian"``).
        """
        w = self.weights
        mu = w @ self.means_ne
        d = self.means_ne - mu
        cov = np.einsum("k,kij->ij", w, self.covs + d[:, :, None] * d[:, None, :])
        return GaussianMixture2D(
            weights=np.ones(1), means_ne=mu[None], covs=0.5 * (cov + cov.T)[None],
            origin_lla=self.origin_lla,
        )  # fmt: skip

    # ------------------------------------------------------------------ geometry
    def to_ne(self, r_e: np.ndarray) -> np.ndarray:
        """Tangent-plane (north, east), m, ``(..., 2)`` of ECEF points ``(..., 3)``."""
        r = _check_r("r_e", r_e)
        r0, proj = self._plane_cache
        return (r - r0) @ proj.T

    def to_ecef(self, ne: np.ndarray, h: float | None = None) -> np.ndarray:
        """ECEF points ``(..., 3)`` whose tangent-plane coordinates are exactly ``ne``, m.

        The point is ``r_origin + P^T ne + s u_origin`` (``u_origin`` the plane's normal), with
        ``s`` solved by Newton's method for the ellipsoidal height ``h`` (default the
        origin's), so :meth:`to_ne` inverts it to rounding.
        """
        ne = np.asarray(ne, dtype=np.float64)
        if ne.ndim < 1 or ne.shape[-1] != 2 or not np.all(np.isfinite(ne)):
            raise ValueError(f"ne: expected a finite array of shape (..., 2), m, got {ne.shape}")
        h_t = self.origin_lla[2] if h is None else _check_finite("h", h)
        r0, proj = self._plane_cache
        up0 = -earth.C_en(self.origin_lla[0], self.origin_lla[1])[:, 2]
        base = r0 + ne @ proj
        s = np.zeros(ne.shape[:-1])
        for _ in range(4):
            lla, _, _, u_e = local_frame(base + s[..., None] * up0)
            s = s - (lla[..., 2] - h_t) / (u_e @ up0)
        return base + s[..., None] * up0

    def mean_ecef(self, h: float | None = None) -> np.ndarray:
        """ECEF positions (k, 3) of the component means at height ``h`` (default the origin's)."""
        return self.to_ecef(self.means_ne, h)

    # ------------------------------------------------------------------ densities
    def _chol(self, inflation: float) -> tuple[np.ndarray, np.ndarray]:
        """Inverse Cholesky factors L_k^-1 (k, 2, 2) and log c_k (k,) for ``inflation``."""
        cov = self.covs * inflation
        a = np.sqrt(cov[:, 0, 0])
        b = cov[:, 1, 0] / a
        c = np.sqrt(cov[:, 1, 1] - b * b)
        linv = np.zeros((self.k, 2, 2))
        linv[:, 0, 0] = 1.0 / a
        linv[:, 1, 0] = -b / (a * c)
        linv[:, 1, 1] = 1.0 / c
        log_c = np.log(self.weights) - _LOG_2PI - np.log(a * c)
        return linv, log_c

    def component_scores(self, ne: np.ndarray, inflation: float = 1.0) -> np.ndarray:
        """Log weighted densities ``log c_k - |L_k^-1 (ne - mu_k)|^2 / 2``, shape (m, k)."""
        ne = np.asarray(ne, dtype=np.float64)
        if ne.ndim != 2 or ne.shape[1] != 2:
            raise ValueError(f"ne: expected shape (m, 2), m, got {ne.shape}")
        infl = _check_inflation(inflation)
        linv, log_c = self._chol(infl)
        z = np.einsum("kij,mkj->mki", linv, ne[:, None, :] - self.means_ne[None])
        return log_c[None, :] - 0.5 * np.einsum("mki,mki->mk", z, z)

    def loglik(self, ne: np.ndarray, inflation: float = 1.0) -> np.ndarray:
        """Log density of the mixture at plane points.

        Parameters
        ----------
        ne : array_like, shape (m, 2)
            (north, east) in the mixture's plane, m.
        inflation : float
            Covariance inflation factor (> 0), as in :func:`max_mixture_factor`.

        Returns
        -------
        ndarray, shape (m,)
            ``log sum_k w_k N(ne; mu_k, inflation Sigma_k)``, log m^-2.
        """
        s = self.component_scores(ne, inflation)
        top = s.max(axis=1)
        return top + np.log(np.exp(s - top[:, None]).sum(axis=1))

    # ------------------------------------------------------------------ fitting
    @classmethod
    def from_particles(
        cls,
        lla: np.ndarray,
        weights: np.ndarray,
        k_max: int = 3,
        rng: np.random.Generator | None = None,
        min_weight: float = 0.01,
        origin_lla: np.ndarray | None = None,
        cov_floor_m2: float = 1.0,
        n_init: int = 3,
        max_iter: int = 100,
    ) -> GaussianMixture2D:
        """Fit a mixture to a weighted particle cloud by weighted EM in the local N/E plane.

        For every ``k = 1 .. k_max`` (with at least ``6 k`` distinct particles), ``n_init``
        weighted k-means++ initialisations are refined by weighted EM; the best likelihood is
        kept, components lighter than ``min_weight`` are dropped (and EM re-run on the rest),
        and the ``k`` with the smallest BIC, ``-2 n_eff L + (6 k - 1) log n_eff`` with the
        Kish effective sample size ``n_eff = 1 / sum w^2`` and ``L`` the weighted mean log
        density, is returned.

        Parameters
        ----------
        lla : array_like, shape (n, 3)
            Particle positions (lat rad, lon rad, h m).
        weights : array_like, shape (n,)
            Particle weights, >= 0, not all zero (normalised here).
        k_max : int
            Largest number of components, >= 1.
        rng : numpy.random.Generator, optional
            For the k-means++ seeds; default ``numpy.random.default_rng(0)`` (deterministic).
        min_weight : float
            Components below this weight are dropped, in [0, 1).
        origin_lla : array_like, shape (3,), optional
            Tangent point; default the weighted mean position (height: weighted mean height).
        cov_floor_m2 : float
            Added to the diagonal of every covariance, m^2 (> 0): resampled clouds hold
            duplicates and a component can collapse onto a few particles.
        n_init : int
            Initialisations per ``k``.
        max_iter : int
            EM iterations per run.

        Returns
        -------
        GaussianMixture2D
        """
        x, w = _check_cloud(lla, weights)
        rng = _check_fit_options(k_max, min_weight, cov_floor_m2, rng)
        w = w / w.sum()
        r = earth.lla_to_ecef(x)
        org = _tangent_origin(x, w, r, origin_lla)
        r0, proj = _plane(org)
        ne = (r - r0) @ proj.T
        n_eff = 1.0 / float(w @ w)
        n_distinct = _n_distinct(ne[w > 0], 6 * int(k_max))  # enough for the test below
        best = None
        for k in range(1, int(k_max) + 1):
            if k > 1 and n_distinct < 6 * k:
                break
            fit = _fit_k(ne, w, k, rng, n_init, min_weight, cov_floor_m2, max_iter)
            kk = fit[0].shape[0]
            bic = -2.0 * n_eff * fit[3] + (6 * kk - 1) * math.log(max(n_eff, 1.0 + 1e-12))
            if best is None or bic < best[0] - 1e-9:
                best = (bic, fit)
        wts, mu, cov, _ = best[1]
        return cls(weights=wts, means_ne=mu, covs=cov, origin_lla=org)


def _check_cloud(lla, weights) -> tuple[np.ndarray, np.ndarray]:
    """The particles' positions (n, 3) and weights (n,) as float64, refused unless usable."""
    x = np.asarray(lla, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"lla: expected a finite array of shape (n, 3), got {x.shape}")
    n = x.shape[0]
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(
            f"weights: expected shape ({n},), finite, >= 0 and not all zero, got shape {w.shape}"
        )
    return x, w


def _check_fit_options(k_max, min_weight, cov_floor_m2, rng) -> np.random.Generator:
    """Refuse a fit option out of range; the generator to use (default seed 0)."""
    if isinstance(k_max, bool) or not isinstance(k_max, int | np.integer) or k_max < 1:
        raise ValueError(f"k_max = {k_max!r}: expected an integer >= 1")
    if not (isinstance(min_weight, int | float) and 0.0 <= min_weight < 1.0):
        raise ValueError(f"min_weight = {min_weight!r}: expected a number in [0, 1)")
    if not (isinstance(cov_floor_m2, int | float) and cov_floor_m2 > 0.0):
        raise ValueError(f"cov_floor_m2 = {cov_floor_m2!r}: expected a number > 0 (m^2)")
    if rng is None:
        return np.random.default_rng(0)
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng = {rng!r}: expected a numpy.random.Generator or None")
    return rng


def _tangent_origin(x: np.ndarray, w: np.ndarray, r: np.ndarray, origin_lla) -> np.ndarray:
    """The tangent point: ``origin_lla`` checked, or the weighted mean position and height."""
    if origin_lla is None:
        org = earth.ecef_to_lla(w @ r)
        org[2] = float(w @ x[:, 2])
        return org
    org = np.asarray(origin_lla, dtype=np.float64)
    if org.shape != (3,) or not np.all(np.isfinite(org)):
        raise ValueError(f"origin_lla = {origin_lla!r}: expected finite shape (3,)")
    return org


def _fit_k(ne, w, k, rng, n_init, min_weight, floor, max_iter) -> tuple:
    """The best of ``n_init`` EM fits with ``k`` components, light components dropped.

    Returns (weights, means, covs, mean loglik) as :func:`_em`.
    """
    fit = None
    for _ in range(max(1, int(n_init)) if k > 1 else 1):  # k = 1: EM is exact
        cand = _em(ne, w, _kmeanspp(ne, w, k, rng), floor, max_iter)
        if fit is None or cand[3] > fit[3]:
            fit = cand
    keep = fit[0] >= min_weight
    if not keep.all():
        if not keep.any():
            keep[np.argmax(fit[0])] = True
        fit = _em(ne, w, fit[1][keep], floor, max_iter, covs=fit[2][keep], wts=fit[0][keep])
    return fit


def _n_distinct(ne: np.ndarray, cap: int) -> int:
    """Number of distinct rows of ``ne`` (m, 2) rounded to the micrometre, at most ``cap``."""
    return int(_n_distinct_kernel(np.round(ne, 6), cap))


@njit(cache=True)
def _n_distinct_kernel(r, cap):  # pragma: no cover - compiled
    """Distinct rows of ``r`` (m, 2) counted up to ``cap`` (as ``==``: -0.0 is 0.0)."""
    seen = np.empty((cap, 2))
    m = 0
    for i in range(r.shape[0]):
        new = True
        for j in range(m):
            if r[i, 0] == seen[j, 0] and r[i, 1] == seen[j, 1]:
                new = False
                break
        if new:
            if m == cap:
                return cap
            seen[m, 0], seen[m, 1] = r[i, 0], r[i, 1]
            m += 1
    return m


def _check_inflation(inflation) -> float:
    v = _check_finite("inflation", inflation)
    if v <= 0.0:
        raise ValueError(f"inflation = {inflation!r}: expected a covariance factor > 0")
    return v


def _kmeanspp(x: np.ndarray, w: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Weighted k-means++ seeds followed by a few weighted Lloyd iterations; means (k, 2).

    Each seed is drawn as ``rng.choice(n, p=...)`` would draw it: one uniform per seed, the
    index found in the normalised cumulative weights (:func:`_choose`).
    """
    u = rng.random(k)
    c = np.empty((k, 2))
    _kmeanspp_kernel(x, w, u, c)
    return c


@njit(cache=True)
def _choose(p, u):  # pragma: no cover - compiled
    """The index ``numpy.random.Generator.choice(p.size, p=p)`` returns for its uniform ``u``."""
    n = p.size
    cdf = np.empty(n)
    acc = 0.0
    for i in range(n):
        acc += p[i]
        cdf[i] = acc
    last = cdf[n - 1]
    for i in range(n):  # searchsorted(cdf / cdf[-1], u, side="right")
        if cdf[i] / last > u:
            return i
    return n - 1


@njit(cache=True)
def _kmeanspp_kernel(x, w, u, c):  # pragma: no cover - compiled
    """Seeds ``c`` (k, 2) from the uniforms ``u`` (k,), then 10 Lloyd iterations, in place."""
    n, k = x.shape[0], c.shape[0]
    xs, ys = np.ascontiguousarray(x[:, 0]), np.ascontiguousarray(x[:, 1])
    i0 = _choose(w, u[0])
    c[0, 0], c[0, 1] = xs[i0], ys[i0]
    d2 = np.empty(n)
    for i in range(n):
        dx, dy = xs[i] - c[0, 0], ys[i] - c[0, 1]
        d2[i] = dx * dx + dy * dy
    p = np.empty(n)
    for j in range(1, k):
        tot = 0.0
        for i in range(n):
            p[i] = w[i] * d2[i]
            tot += p[i]
        if tot > 0:
            for i in range(n):
                p[i] /= tot
            ij = _choose(p, u[j])
        else:
            ij = _choose(w, u[j])
        c[j, 0], c[j, 1] = xs[ij], ys[ij]
        for i in range(n):
            dx, dy = xs[i] - c[j, 0], ys[i] - c[j, 1]
            d2[i] = min(d2[i], dx * dx + dy * dy)
    _lloyd_kernel(xs, ys, w, c, 10)


@njit(cache=True)
def _lloyd_kernel(xs, ys, w, c, n_iter):  # pragma: no cover - compiled
    """``n_iter`` weighted Lloyd iterations on the centres ``c`` (k, 2), in place.

    A centre that holds no weight stays where it is; a point equidistant from two centres
    goes to the first (as ``numpy.argmin``).
    """
    n, k = xs.shape[0], c.shape[0]
    lab = np.empty(n, np.int64)
    sw = np.empty(k)
    sx = np.empty(k)
    sy = np.empty(k)
    for _ in range(n_iter):
        for i in range(n):
            dx, dy = xs[i] - c[0, 0], ys[i] - c[0, 1]
            best, best_d = 0, dx * dx + dy * dy
            for j in range(1, k):
                dx, dy = xs[i] - c[j, 0], ys[i] - c[j, 1]
                d = dx * dx + dy * dy
                if d < best_d:
                    best, best_d = j, d
            lab[i] = best
        sw[:] = 0.0
        sx[:] = 0.0
        sy[:] = 0.0
        for i in range(n):
            j = lab[i]
            sw[j] += w[i]
            sx[j] += w[i] * xs[i]
            sy[j] += w[i] * ys[i]
        for j in range(k):
            if sw[j] > 0.0:
                c[j, 0] = sx[j] / sw[j]
                c[j, 1] = sy[j] / sw[j]


def _em(x, w, means, floor, max_iter, covs=None, wts=None, tol=1e-7):
    """Weighted EM for a 2-D Gaussian mixture; returns (weights, means, covs, mean loglik).

    The iterations run in :func:`_em_kernel`; without ``covs`` every component starts with
    the cloud's per-axis variance over ``k^2`` (plus ``floor``), without ``wts`` with equal
    weights. A component whose weight reaches 0 is dropped from the result.
    """
    k = means.shape[0]
    mu = np.array(means, dtype=np.float64)
    cov = np.empty((k, 2, 2)) if covs is None else np.array(covs, dtype=np.float64)
    pi = np.full(k, 1.0 / k) if wts is None else wts / wts.sum()
    ll, _ = _em_kernel(x, w, mu, cov, pi, float(floor), int(max_iter), float(tol), covs is None)
    live = pi > 0
    return pi[live], mu[live], cov[live], ll


@njit(cache=True)
def _initial_covs(xs, ys, w, cov, floor):  # pragma: no cover - compiled
    """Every component's covariance: the weighted variance per axis over ``k^2``, + ``floor``."""
    k, n = cov.shape[0], xs.shape[0]
    cx = cy = 0.0
    for i in range(n):
        cx += w[i] * xs[i]
        cy += w[i] * ys[i]
    vx = vy = 0.0
    for i in range(n):
        vx += w[i] * (xs[i] - cx) ** 2
        vy += w[i] * (ys[i] - cy) ** 2
    for j in range(k):
        cov[j, 0, 0] = vx / max(k * k, 1) + floor
        cov[j, 1, 1] = vy / max(k * k, 1) + floor
        cov[j, 0, 1] = cov[j, 1, 0] = 0.0


@njit(cache=True)
def _em_kernel(x, w, mu, cov, pi, floor, max_iter, tol, init_cov):  # pragma: no cover
    """Weighted EM iterations on ``mu`` (k, 2), ``cov`` (k, 2, 2), ``pi`` (k,) in place.

    With ``init_cov`` the covariances start diagonal, the cloud's weighted variance per axis
    over ``k^2`` plus ``floor``.

    Each iteration is an E step (per particle the log of ``pi_j N(x; mu_j, cov_j)`` by the
    2 x 2 closed forms, log-sum-exp over the components) and an M step (weighted moments,
    covariances about the new means, ``floor`` added to their diagonals); a component that
    lost all its mass keeps its parameters. Stops when the weighted mean log density moves by
    at most ``tol`` relative (absolute below 1), or after ``max_iter`` iterations. Returns the
    mean log density of the last E step and the number of iterations.

    The moments are summed about the component's mean of the E step, then moved to the new
    mean: the means move little between iterations, so this loses nothing to cancellation and
    needs no second pass over the particles.
    """
    k, n = mu.shape[0], x.shape[0]
    xs, ys = np.ascontiguousarray(x[:, 0]), np.ascontiguousarray(x[:, 1])
    if init_cov:
        _initial_covs(xs, ys, w, cov, floor)
    e = np.empty((k, n))  # log densities, then responsibilities
    prev = -np.inf
    ll = -np.inf
    it = 0
    while it < max_iter:
        it += 1
        for j in range(k):
            a, b, c = cov[j, 0, 0], cov[j, 0, 1], cov[j, 1, 1]
            det = a * c - b * b
            qa, qb, qc = c / det, -2.0 * b / det, a / det
            const = math.log(max(pi[j], 1e-300)) - _LOG_2PI - 0.5 * math.log(det)
            mx, my = mu[j, 0], mu[j, 1]
            ej = e[j]
            for i in range(n):
                dx = xs[i] - mx
                dy = ys[i] - my
                ej[i] = const - 0.5 * (qa * dx * dx + qb * dx * dy + qc * dy * dy)
        ll = 0.0
        for i in range(n):
            top = e[0, i]
            for j in range(1, k):
                top = max(top, e[j, i])
            s = 0.0
            for j in range(k):
                # exp(0) is 1 exactly: the leading component needs no exponential
                v = 1.0 if e[j, i] == top else math.exp(e[j, i] - top)
                e[j, i] = v
                s += v
            ll += w[i] * (top + math.log(s))
            wi = w[i] / s
            for j in range(k):
                e[j, i] *= wi
        tot = 0.0
        for j in range(k):
            mx, my = mu[j, 0], mu[j, 1]
            ej = e[j]
            nk = s1x = s1y = sxx = sxy = syy = 0.0
            for i in range(n):
                r = ej[i]
                dx = xs[i] - mx
                dy = ys[i] - my
                nk += r
                s1x += r * dx
                s1y += r * dy
                sxx += r * dx * dx
                sxy += r * dx * dy
                syy += r * dy * dy
            pi[j] = nk
            tot += nk
            if nk <= 1e-12:
                continue
            mx, my = s1x / nk, s1y / nk
            mu[j, 0] += mx
            mu[j, 1] += my
            cov[j, 0, 0] = sxx / nk - mx * mx + floor
            cov[j, 0, 1] = cov[j, 1, 0] = sxy / nk - mx * my
            cov[j, 1, 1] = syy / nk - my * my + floor
        for j in range(k):
            pi[j] /= tot
        if abs(ll - prev) <= tol * max(1.0, abs(ll)):
            break
        prev = ll
    return ll, it


def max_mixture_factor(
    pose_key: int, mixture: GaussianMixture2D, inflation: float = 1.0
) -> gtsam.CustomFactor:
    """Max-mixture prior on the horizontal position of a Pose3 (ECEF navigation frame).

    Parameters
    ----------
    pose_key : int
        Key of the ``gtsam.Pose3`` (R = C_eb, t = ECEF position, m).
    mixture : GaussianMixture2D
        The prior over (north, east) in the mixture's tangent plane.
    inflation : float
        Every component covariance is multiplied by this (> 0); > 1 down-weights a prior whose
        information the graph partly holds already (e.g. the same gradiometer shots).

    Returns
    -------
    gtsam.CustomFactor
        3-dim error ``[L_k^-1 (p_ne - mu_k), sqrt(2 (log c_max - log c_k))]`` with the best
        component ``k`` at the current estimate, unit noise, Jacobian 3 x 6 (rotation part 0).
    """
    key = _check_key(pose_key)
    if not isinstance(mixture, GaussianMixture2D):
        raise ValueError(f"mixture = {mixture!r}: expected a gravfg.factors.GaussianMixture2D")
    infl = _check_inflation(inflation)
    linv, log_c = mixture._chol(infl)
    gap = np.sqrt(2.0 * (log_c.max() - log_c))
    mu = mixture.means_ne
    r0, proj = mixture._plane_cache
    # fold the projection into the whitening: A_k = L_k^-1 P (k, 2, 3), b_k = L_k^-1 (P r0 + mu_k)
    a_k = np.einsum("kij,jl->kil", linv, proj)
    b_k = np.einsum("kij,kj->ki", linv, proj @ r0 + mu)
    a_list = [np.ascontiguousarray(a_k[j]) for j in range(mixture.k)]
    b_list = [b_k[j].copy() for j in range(mixture.k)]
    lc = log_c.tolist()
    gaps = gap.tolist()
    noise = gtsam.noiseModel.Unit.Create(3)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        t = pose.translation()
        best = 0
        best_s = -math.inf
        best_z = None
        for j in range(len(lc)):
            z = a_list[j] @ t - b_list[j]
            s = lc[j] - 0.5 * (z[0] * z[0] + z[1] * z[1])
            if s > best_s:
                best, best_s, best_z = j, s, z
        if H is not None:
            jac = np.zeros((3, 6))
            jac[:2, 3:] = a_list[best] @ pose.rotation().matrix()
            H[0] = jac
        return np.array([best_z[0], best_z[1], gaps[best]])

    return gtsam.CustomFactor(noise, [key], error)


def max_mixture_residuals(
    r_e: np.ndarray, mixture: GaussianMixture2D, inflation: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched max-mixture residuals (whitened) and their ECEF Jacobians.

    Parameters
    ----------
    r_e : array_like, shape (m, 3)
        ECEF positions, m.
    mixture : GaussianMixture2D
    inflation : float
        Covariance inflation (> 0), as in :func:`max_mixture_factor`.

    Returns
    -------
    res : ndarray, shape (m, 3)
        ``[L_k^-1 (p_ne - mu_k), sqrt(2 (log c_max - log c_k))]`` (unit noise).
    jac : ndarray, shape (m, 3, 3)
        ``d res / d r_e`` (third row zero), per m.
    k : ndarray of int, shape (m,)
        Selected component per point.
    """
    r = _check_r("r_e", r_e)
    if r.ndim != 2:
        raise ValueError(f"r_e: expected shape (m, 3), got {r.shape}")
    if not isinstance(mixture, GaussianMixture2D):
        raise ValueError(f"mixture = {mixture!r}: expected a gravfg.factors.GaussianMixture2D")
    infl = _check_inflation(inflation)
    linv, log_c = mixture._chol(infl)
    r0, proj = mixture._plane_cache
    ne = (r - r0) @ proj.T
    z = np.einsum("kij,mkj->mki", linv, ne[:, None, :] - mixture.means_ne[None])
    score = log_c[None, :] - 0.5 * np.einsum("mki,mki->mk", z, z)
    k = np.argmax(score, axis=1)
    m = r.shape[0]
    res = np.empty((m, 3))
    res[:, :2] = z[np.arange(m), k]
    res[:, 2] = np.sqrt(2.0 * (log_c.max() - log_c[k]))
    jac = np.zeros((m, 3, 3))
    jac[:, :2, :] = np.einsum("mij,jl->mil", linv[k], proj)
    return res, jac, k
