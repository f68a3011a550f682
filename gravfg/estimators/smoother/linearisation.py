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

from dataclasses import dataclass

import numpy as np

from gravfg.earth.geodesy import radii_kernel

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
    a, b = np.meshgrid(_NODES, _NODES, indexing="ij")
    z = np.stack([a.ravel(), b.ravel()])  # (2, 25)
    wt = np.outer(_WEIGHTS, _WEIGHTS).ravel()
    return (L @ z).T, wt, z.T, L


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

    def _fit(self, mv) -> tuple[float, np.ndarray, float]:
        """Mean, slope (N, E; s^-2/m) and residual variance of the fit on the nodes."""
        w = self.weights
        g = np.asarray(mv.dgz_dz, float)
        mean = float(w @ g)
        var = float(w @ (g - mean) ** 2)
        beta = (w * (g - mean)) @ self._z  # Cov[g, z] along each principal axis, s^-2
        mean_grad = np.array([w @ mv.d_north, w @ mv.d_east])
        slope = np.zeros(2)
        explained = 0.0
        for j in range(2):
            sig = self._sig[j]
            unit = self._axes[:, j] / sig if sig > 0.0 else np.eye(2)[j]
            along = beta[j] / sig if sig > _NARROW_M else float(unit @ mean_grad)
            slope += along * unit
            explained += beta[j] ** 2 if sig > _NARROW_M else (sig * along) ** 2
        return mean, slope, max(var - explained, 0.0)

    def _points(self, lat: float, lon: float, h: float):
        r_n, r_e = radii_kernel(lat)
        dn, de = self.offsets[:, 0], self.offsets[:, 1]
        la = lat + dn / (r_n + h)
        lo = lon + de / ((r_e + h) * np.cos(lat))
        return la, lo, np.full(la.size, h)

    def evaluate(self, lat, lon, h, gradient: bool = True, strict: bool = False) -> SmoothedValues:
        """Smoothed ``dgz_dz`` (s^-2) and slope (s^-2/m) at points (NaN outside coverage).

        ``lat``, ``lon`` (rad) and ``h`` (m) are scalars or arrays of one shape; the values
        have that shape.
        """
        la, lo, hh = np.broadcast_arrays(*(np.asarray(x, float) for x in (lat, lon, h)))
        if la.ndim == 0:
            mv = self.database.evaluate(*self._points(float(la), float(lo), float(hh)),
                                        gradient=True, strict=strict)  # fmt: skip
            g, slope, _ = self._fit(mv)
            if not gradient:
                return SmoothedValues(np.asarray(g), None, None)
            return SmoothedValues(np.asarray(g), np.asarray(slope[0]), np.asarray(slope[1]))
        shape = la.shape
        pts = [self._points(float(a), float(b), float(c))
               for a, b, c in zip(la.ravel(), lo.ravel(), hh.ravel(), strict=True)]  # fmt: skip
        q = len(self.weights)
        mv = self.database.evaluate(*(np.concatenate([p[i] for p in pts]) for i in range(3)),
                                    gradient=True, strict=strict)  # fmt: skip
        g = np.empty(len(pts))
        dn = np.empty(len(pts))
        de = np.empty(len(pts))
        for i in range(len(pts)):
            sl = slice(i * q, (i + 1) * q)
            g[i], slope, _ = self._fit(_Slice(mv, sl))
            dn[i], de[i] = slope
        g = g.reshape(shape)
        if not gradient:
            return SmoothedValues(g, None, None)
        return SmoothedValues(g, dn.reshape(shape), de.reshape(shape))

    def residual_variance(self, lat: float, lon: float, h: float) -> float:
        """``Omega``: the part of ``g``'s variance the linear fit leaves, s^-4.

        0 outside coverage.
        """
        mv = self.database.evaluate(*self._points(float(lat), float(lon), float(h)),
                                    gradient=True, strict=False)  # fmt: skip
        if not np.all(np.isfinite(np.asarray(mv.dgz_dz, float))):
            return 0.0
        return self._fit(mv)[2]


class _Slice:
    """The nodes of one point among a batch's map values (what :meth:`SmoothedMap._fit` reads)."""

    __slots__ = ("dgz_dz", "d_north", "d_east")

    def __init__(self, mv, sl: slice) -> None:
        self.dgz_dz = np.asarray(mv.dgz_dz)[sl]
        self.d_north = np.asarray(mv.d_north)[sl]
        self.d_east = np.asarray(mv.d_east)[sl]
