"""Statistical linearisation of the map for the online smoother (``online_linearisation``).

A gradiometer factor linearised at a point uses the map's local gradient. When the position
is uncertain by a sizeable fraction of the map's correlation length (in the realistic world
the online smoother's sigma reaches 2 km against a 4.4 km half-value distance), that slope
says little about the map over the region the aircraft may be in, and a filter that trusts it
locks onto wrong slopes: measured, an online smoother 9.4 km off against the INS's 3.3 km
with NEES 22 (docs/modelling.md).

Statistical linearisation (Gelb 1974, Applied Optimal Estimation, sec. 6.2; SITAN's
stochastic linearisation of terrain, Hostetler & Andreas 1983, IEEE Trans. Automatic Control
28(3); the posterior-linearisation filters of García-Fernández et al. 2015, IEEE Trans.
Signal Processing 63(11)) replaces the map ``g(p)`` near a horizontal position ``p`` by its
best linear fit over the position's distribution ``N(p, Sigma)``::

    g(p + d) ~ gbar(p) + gradbar(p) . d + e,   gbar = E[g(p + d)],  gradbar = E[grad g(p + d)],
    var(e) = Omega = Var[g(p + d)] - gradbar^T Sigma gradbar   (the part the fit leaves)

(``gradbar`` is the fit's slope: for a Gaussian ``d``, ``Cov[g, d] Sigma^-1 = E[grad g]``,
Stein's lemma). The factor then evaluates the Gaussian-smoothed map ``gbar`` and its slope
around its current estimate, and its noise gains ``c^2 Omega`` (``c = d res / d g``).
``Sigma`` is fixed when the factor is made: the keyframe's predicted north/east covariance.
The expectations are a 5 x 5 Gauss-Hermite product rule along Sigma's principal axes
(exact for polynomials of degree 9 in each axis). The slope is computed as the regression
``Cov[g, d] Sigma^-1`` on the same nodes (statistical linear regression, as sigma-point
filters do), not as the mean of the local gradients: the two agree when the rule is exact,
but only the regression keeps ``Omega >= 0`` when it is not. That is the case of a cold
start, where ``Sigma`` (10 km) spans several correlation lengths: on 3 x 3 nodes the mean
gradient overstated the slope, ``Omega`` was clipped to 0, and each shot moved the online
smoother by 2-3 km (measured on a 14.6 km start; the estimate swung out to 38 km). Along an
axis narrower than 1 m the local gradient is used. As ``Sigma -> 0`` it is the local
linearisation. The batch smoother keeps the local one: it relinearises the whole flight from
the PF's solution and is consistent without it (docs/results.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from gravfg.earth.geodesy import radii_kernel
from gravfg.maps.database import flat_rows

#: 5-point Gauss-Hermite nodes and weights for N(0, 1) (probabilists').
_NODES, _WEIGHTS = np.polynomial.hermite_e.hermegauss(5)
_WEIGHTS = _WEIGHTS / _WEIGHTS.sum()
#: Below this standard deviation (m) along a principal axis, the local gradient is the slope.
_NARROW_M = 1.0


@dataclass(frozen=True)
class SmoothedValues:
    """What the gradiometer factor reads from a map (the fields of ``MapValues`` it uses)."""

    dgz_dz: np.ndarray
    d_north: np.ndarray | None
    d_east: np.ndarray | None


_GRID_Z = np.stack([a.ravel() for a in np.meshgrid(_NODES, _NODES, indexing="ij")])  # (2, 25)
_GRID_W = np.outer(_WEIGHTS, _WEIGHTS).ravel()


def _offsets(cov_ne: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The product rule for ``cov_ne``.

    Returns the north/east offsets (25, 2), m, their weights (25,), the standard nodes
    (25, 2) and the principal axes (2, 2: columns, unit vectors times their sigmas, m).
    """
    C = np.asarray(cov_ne, float)
    if C.shape != (2, 2) or not np.all(np.isfinite(C)):
        raise ValueError(f"cov_ne = {cov_ne!r}: expected a finite 2 x 2 covariance, m^2")
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    if w.min() < -1e-9 * max(1.0, w.max()):
        raise ValueError(f"cov_ne = {cov_ne!r}: not positive semi-definite")
    L = V * np.sqrt(np.maximum(w, 0.0))
    return np.ascontiguousarray((L @ _GRID_Z).T), _GRID_W, _GRID_Z.T, L


class SmoothedMap:
    """The map seen through a horizontal position uncertainty ``cov_ne``.

    ``gbar`` and its slope at any point (:meth:`evaluate`), and the fit's residual variance
    ``Omega`` there (:meth:`residual_variance`).

    Drop-in for the ``database`` of :func:`gravfg.factors.gradiometer_factor`
    (``evaluate(lat, lon, h, gradient, strict)`` on scalars).

    Parameters
    ----------
    database : GravityDatabase
    cov_ne : array_like, shape (2, 2)
        North/east position covariance, m^2.
    """

    def __init__(self, database, cov_ne) -> None:
        self.database = database
        self.offsets, self.weights, self._z, self._axes = _offsets(cov_ne)
        self._sig = np.linalg.norm(self._axes, axis=0)  # sigma along each principal axis, m
        self.cov_ne = np.asarray(cov_ne, float)

    def _points(self, lat: float, lon: float, h: float) -> tuple:
        """The rule's nodes around one point: geodetic arrays (25,)."""
        return _points_kernel(np.array([lat], float), np.array([lon], float),
                              np.array([h], float), self.offsets)  # fmt: skip

    def _fits(self, lat, lon, h, strict: bool) -> tuple:
        """Mean, slope (N, E; s^-2/m) and residual variance of the fit at each point (1-D).

        One map query for every point's nodes, the fits in one compiled pass (NaN mean and
        slope, variance 0 where a node is outside coverage).
        """
        la, lo, hh = _points_kernel(lat, lon, h, self.offsets)
        mv = self.database.evaluate(la, lo, hh, gradient=True, strict=strict)
        return _fit_kernel(np.ascontiguousarray(mv.dgz_dz, float).reshape(-1),
                           np.ascontiguousarray(mv.d_north, float).reshape(-1),
                           np.ascontiguousarray(mv.d_east, float).reshape(-1), self.weights,
                           self._z, self._axes, self._sig, _NARROW_M)  # fmt: skip

    def evaluate(self, lat, lon, h, gradient: bool = True, strict: bool = False) -> SmoothedValues:
        """Smoothed ``dgz_dz`` (s^-2) and slope (s^-2/m) at points (NaN outside coverage).

        ``lat``, ``lon`` (rad) and ``h`` (m) are scalars or arrays of one shape; the values
        have that shape.
        """
        if flat_rows(lat, lon, h):
            shape = lat.shape  # (the keyframe factor's call, as it comes)
            g, dn, de, _ = self._fits(lat, lon, h, strict)
        else:
            la, lo, hh = np.broadcast_arrays(*(np.asarray(x, float) for x in (lat, lon, h)))
            shape = la.shape
            g, dn, de, _ = self._fits(*(np.ascontiguousarray(x).reshape(-1)
                                        for x in (la, lo, hh)), strict)  # fmt: skip
        g = g.reshape(shape)
        if not gradient:
            return SmoothedValues(g, None, None)
        return SmoothedValues(g, dn.reshape(shape), de.reshape(shape))

    def residual_variance(self, lat: float, lon: float, h: float) -> float:
        """``Omega``: the part of ``g``'s variance the linear fit leaves, s^-4.

        0 outside coverage.
        """
        return float(self.residual_variances([lat], [lon], [h])[0])

    def residual_variances(self, lat, lon, h) -> np.ndarray:
        """:meth:`residual_variance` at many points (1-D arrays of one length), s^-4."""
        pts = (np.ascontiguousarray(x, dtype=np.float64).reshape(-1) for x in (lat, lon, h))
        return self._fits(*pts, False)[3]


@njit(cache=True)
def _points_kernel(lat, lon, h, offsets):  # pragma: no cover - compiled
    """The rule's nodes around each point: geodetic arrays of ``points x nodes``."""
    n, q = lat.size, offsets.shape[0]
    la = np.empty(n * q)
    lo = np.empty(n * q)
    hh = np.empty(n * q)
    for i in range(n):
        r_n, r_e = radii_kernel(lat[i])
        cl = math.cos(lat[i])
        for j in range(q):
            la[i * q + j] = lat[i] + offsets[j, 0] / (r_n + h[i])
            lo[i * q + j] = lon[i] + offsets[j, 1] / ((r_e + h[i]) * cl)
            hh[i * q + j] = h[i]
    return la, lo, hh


@njit(cache=True)
def _fit_kernel(g, dn, de, w, z, axes, sig, narrow):  # pragma: no cover - compiled
    """The fit of each point's ``q = w.size`` nodes (see the module notes).

    Returns the mean, the slope's north and east parts and ``Omega`` (0 where a node is
    outside coverage, where the others are NaN). The sums are ``np.dot`` s, BLAS's as in the
    per-point numpy form, so the values are that form's to the bit.
    """
    q = w.size
    n = g.size // q
    mean = np.empty(n)
    s_n = np.empty(n)
    s_e = np.empty(n)
    omega = np.empty(n)
    for i in range(n):
        gi = g[i * q : (i + 1) * q]
        m = np.dot(w, gi)
        d = gi - m
        var = np.dot(w, d * d)
        beta = np.dot(w * d, z)  # Cov[g, z] along each principal axis, s^-2
        gn = np.dot(w, dn[i * q : (i + 1) * q])
        ge = np.dot(w, de[i * q : (i + 1) * q])
        sl_n = 0.0
        sl_e = 0.0
        explained = 0.0
        for k in range(2):
            s = sig[k]
            if s > 0.0:
                u0, u1 = axes[0, k] / s, axes[1, k] / s
            else:
                u0, u1 = (1.0, 0.0) if k == 0 else (0.0, 1.0)
            if s > narrow:
                along = beta[k] / s
                explained += beta[k] ** 2
            else:
                along = u0 * gn + u1 * ge
                explained += (s * along) ** 2
            sl_n += along * u0
            sl_e += along * u1
        mean[i] = m
        s_n[i] = sl_n
        s_e[i] = sl_e
        omega[i] = max(var - explained, 0.0) if np.all(np.isfinite(gi)) else 0.0
    return mean, s_n, s_e, omega
