"""Statistical linearisation of the map (online_linearisation = "statistical").

Reference: a quadratic field ``g(d) = a + b . d + d^T A d / 2`` in local north/east metres, for
which the Gaussian expectations are analytic: ``E[g] = a + tr(A Sigma) / 2``,
``E[grad g] = b``, and the variance the linear fit leaves, ``tr((A Sigma)^2) / 2``. The
3 x 3 Gauss-Hermite rule is exact for it (degree 4 per axis), so the tolerances are rounding
(relative 1e-9). And with no uncertainty the smoothed map is the map itself.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from gravfg.earth.geodesy import radii_kernel
from gravfg.estimators.smoother.linearisation import SmoothedMap
from gravfg.maps import default_database

LAT0, LON0, H0 = np.radians(47.0), np.radians(1.0), 3000.0
A0 = 3.1e-6  # s^-2
B = np.array([2.0e-10, -1.0e-10])  # s^-2 / m (0.2 and 0.1 E/km)
A = np.array([[3.0e-14, 1.0e-14], [1.0e-14, -2.0e-14]])  # s^-2 / m^2
SIGMA = np.array([[4.0e6, 1.5e6], [1.5e6, 2.25e6]])  # (2 km, 1.5 km), correlated


class _Quadratic:
    """A field quadratic in local north/east displacement from (LAT0, LON0)."""

    def __init__(self, curvature=A):
        self.A = curvature

    def evaluate(self, lat, lon, h, gradient=True, strict=False):
        r_n, r_e = radii_kernel(LAT0)
        d = np.stack([(np.asarray(lat) - LAT0) * (r_n + H0),
                      (np.asarray(lon) - LON0) * (r_e + H0) * np.cos(LAT0)], axis=-1)  # fmt: skip
        g = A0 + d @ B + 0.5 * np.einsum("...i,ij,...j->...", d, self.A, d)
        grad = B + d @ self.A
        return SimpleNamespace(dgz_dz=g, d_north=grad[..., 0], d_east=grad[..., 1])


def test_smoothed_quadratic_field_is_analytic():
    m = SmoothedMap(_Quadratic(), SIGMA)
    v = m.evaluate(LAT0, LON0, H0)
    assert float(v.dgz_dz) == pytest.approx(A0 + 0.5 * np.trace(A @ SIGMA), rel=1e-9)
    np.testing.assert_allclose([float(v.d_north), float(v.d_east)], B, rtol=1e-9)
    omega = m.residual_variance(LAT0, LON0, H0)
    AS = A @ SIGMA
    assert omega == pytest.approx(0.5 * np.trace(AS @ AS), rel=1e-9)
    # the linear fit explains a linear field entirely (rounding: 1e-9 of its variance)
    lin = SmoothedMap(_Quadratic(np.zeros((2, 2))), SIGMA)
    assert abs(lin.residual_variance(LAT0, LON0, H0)) <= 1e-9 * float(B @ SIGMA @ B)


def test_no_uncertainty_is_the_local_map():
    db = default_database()
    lat, lon, h = np.radians(50.0), np.radians(-1.0), 3000.0
    mv = db.evaluate(lat, lon, h, gradient=True, strict=False)
    sv = SmoothedMap(db, np.zeros((2, 2))).evaluate(lat, lon, h)
    for f in ("dgz_dz", "d_north", "d_east"):
        assert float(getattr(sv, f)) == pytest.approx(float(getattr(mv, f)), rel=1e-12)
    assert SmoothedMap(db, np.zeros((2, 2))).residual_variance(lat, lon, h) <= 1e-40  # rounding


def test_a_larger_uncertainty_smooths_the_real_map():
    """Over a 2 km sigma the slope the smoothed map offers is gentler than the local
    slopes along a track, and its residual variance is positive (E^2 scale)."""
    db = default_database()
    lat = np.radians(50.0) + np.linspace(0, 0.01, 40)
    lon = np.full(lat.size, np.radians(-1.0))
    local = db.evaluate(lat, lon, np.full(lat.size, 3000.0), gradient=True, strict=False)
    m = SmoothedMap(db, np.diag([4.0e6, 4.0e6]))
    sm = np.array([float(m.evaluate(a, b, 3000.0).d_north) for a, b in zip(lat, lon, strict=True)])
    assert np.std(sm) < np.std(local.d_north)
    om = np.array([m.residual_variance(a, b, 3000.0) for a, b in zip(lat, lon, strict=True)])
    assert np.all(om >= 0.0) and np.median(om) > (0.1e-9) ** 2


@pytest.mark.parametrize("bad", [np.ones((3, 3)), np.array([[1.0, 0.0], [0.0, np.nan]]),
                                 np.array([[-4.0, 0.0], [0.0, 1.0]])])  # fmt: skip
def test_bad_covariance_is_refused(bad):
    with pytest.raises(ValueError, match="cov_ne"):
        SmoothedMap(default_database(), bad)


def test_a_cold_start_uncertainty_leaves_a_positive_residual():
    """At a 10 km sigma (several correlation lengths) the fit is the regression on the nodes:
    the variance it explains never exceeds the map's variance over the nodes (Cauchy-Schwarz
    on the same quadrature), so Omega > 0 and the slope's information, slope^T Sigma slope /
    Omega, stays of order one; the mean of the local gradients on 3 x 3 nodes gave Omega = 0
    at points like these (each shot then moved the online smoother kilometres)."""
    db = default_database()
    cov = np.diag([1.0e8, 1.0e8])
    m = SmoothedMap(db, cov)
    for lat_deg, lon_deg in [(53.3, -2.9), (51.0, -1.5), (47.0, 0.5), (45.0, 1.0)]:
        lat, lon = np.radians(lat_deg), np.radians(lon_deg)
        v = m.evaluate(lat, lon, 3000.0)
        slope = np.array([float(v.d_north), float(v.d_east)])
        om = m.residual_variance(lat, lon, 3000.0)
        g = db.evaluate(*m._points(lat, lon, 3000.0), gradient=False, strict=False).dgz_dz
        var = float(m.weights @ (g - m.weights @ g) ** 2)
        explained = float(slope @ cov @ slope)
        assert om > 0.0
        assert explained <= var * (1 + 1e-9)
        assert om == pytest.approx(var - explained, rel=1e-6, abs=1e-30)


def test_equivalent_white_factor_is_the_markov_models():
    """The one equivalent-white factor (the PF's map error and the online slope use it):
    ``(1 + phi) / (1 - phi)`` at ``phi = exp(-1 / 58)`` is 116.0 (100 m shots, 5.8 km), about
    ``2 D / s``; a standstill shares one error between every shot: inf."""
    from gravfg.maps.accuracy import equivalent_white_factor

    phi = np.exp(-100.0 / 5800.0)
    assert equivalent_white_factor(100.0, 5800.0) == pytest.approx((1 + phi) / (1 - phi))
    assert equivalent_white_factor(100.0, 5800.0) == pytest.approx(2 * 5800.0 / 100.0, rel=1e-3)
    assert equivalent_white_factor(0.0, 5800.0) == np.inf


def test_points_in_one_call_are_each_points_own_evaluation():
    """The keyframe factor's batch of shots: an array call is the scalar call per point."""
    db = default_database()
    m = SmoothedMap(db, SIGMA)
    lat = np.radians([47.0, 48.5, 50.2])
    lon = np.radians([1.0, -0.5, 2.0])
    h = np.array([3000.0, 2950.0, 3100.0])
    many = m.evaluate(lat, lon, h)
    for i in range(3):
        one = m.evaluate(lat[i], lon[i], h[i])
        for f in ("dgz_dz", "d_north", "d_east"):
            assert getattr(many, f)[i] == float(getattr(one, f))
    assert m.evaluate(lat, lon, h, gradient=False).d_north is None


def _reference_fit(m, db, lat, lon, h):
    """The fit of one point as the per-point numpy form computes it (the module's notes)."""
    r_n, r_e = radii_kernel(lat)
    la = lat + m.offsets[:, 0] / (r_n + h)
    lo = lon + m.offsets[:, 1] / ((r_e + h) * np.cos(lat))
    mv = db.evaluate(la, lo, np.full(la.size, h), gradient=True, strict=False)
    w, g = m.weights, np.asarray(mv.dgz_dz, float)
    mean = float(w @ g)
    var = float(w @ (g - mean) ** 2)
    beta = (w * (g - mean)) @ m._z
    mean_grad = np.array([w @ mv.d_north, w @ mv.d_east])
    slope, explained = np.zeros(2), 0.0
    for j in range(2):
        sig = m._sig[j]
        unit = m._axes[:, j] / sig if sig > 0.0 else np.eye(2)[j]
        along = beta[j] / sig if sig > 1.0 else float(unit @ mean_grad)
        slope += along * unit
        explained += beta[j] ** 2 if sig > 1.0 else (sig * along) ** 2
    omega = max(var - explained, 0.0) if np.all(np.isfinite(g)) else 0.0
    return mean, slope, omega


@pytest.mark.parametrize("cov", [SIGMA, np.diag([0.25, 4.0e6]), np.diag([1.0e8, 1.0e8])],
                         ids=["correlated", "one narrow axis", "cold start"])  # fmt: skip
def test_a_keyframes_shots_fitted_at_once_are_the_per_point_fits_to_the_bit(cov):
    """The compiled pass over every shot's nodes (one map query, one fit per shot) gives each
    point's numpy fit exactly: the same nodes, BLAS's sums, NaN outside coverage (Omega 0)."""
    db = default_database()
    m = SmoothedMap(db, cov)
    lat = np.radians([47.0, 48.5, 50.2, 53.3, 10.0])  # (the last outside every layer)
    lon = np.radians([1.0, -0.5, 2.0, -2.9, 60.0])
    h = np.array([3000.0, 2950.0, 3100.0, 3000.0, 3000.0])
    many = m.evaluate(lat, lon, h)
    omegas = m.residual_variances(lat, lon, h)
    for i in range(lat.size):
        mean, slope, omega = _reference_fit(m, db, lat[i], lon[i], h[i])
        got = [many.dgz_dz[i], many.d_north[i], many.d_east[i], omegas[i]]
        np.testing.assert_array_equal(got, [mean, slope[0], slope[1], omega])
        assert m.residual_variance(lat[i], lon[i], h[i]) == omega
    assert np.isnan(many.dgz_dz[-1]) and omegas[-1] == 0.0
