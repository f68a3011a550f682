"""``[map_error] kind = "egm2008_error"``: EGM2008's published error at flight height.

The spectral model (Tscherning & Rapp 1974 omission, Pavlis et al. 2012 commission level), its
conversion to the vertical gradient, its flat-earth spectrum, the omission's scaling to the
navigation map's regional power, the realised field and its seeding per flight;
docs/map_error_model.md.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.special import eval_legendre

from gravfg.maps import accuracy
from gravfg.sim import maperror as me
from gravfg.units import EOTVOS, MGAL

H = 3000.0  # the paper's flight height, m

#: The documented statistics at 3000 m (docs/map_error_model.md): RMS, E; half-value
#: distance, km. A change of the model must change the doc too. The global model (omission
#: scale 1):
RMS_3000_E = 11.742
HALF_3000_KM = 3.188
#: The omission scaled to the embedded map's regional power over Liverpool-Toulouse (what
#: truth_field uses): scale, total RMS, omission RMS, half-value distance.
ROUTE_SCALE = 0.0501
ROUTE_RMS_3000_E = 4.166
ROUTE_OMISSION_3000_E = 2.522
ROUTE_HALF_3000_KM = 4.440


def test_tscherning_rapp_point_anomaly_variance():
    """Model 4 with A = 425.28 mGal^2, B = 24, s = 0.999617 and c_2 = 7.5 mGal^2 sums to the
    point free-air anomaly variance C0 = 1795 mGal^2 it was fitted to (Tscherning & Rapp
    1974, OSU Report 208); its Bjerhammar sphere lies R (1 - sqrt(s)) = 1.22 km below R."""
    n = np.arange(2, 400_001)
    c0 = accuracy.tscherning_rapp_anomaly_variances(n).sum() / MGAL**2
    assert c0 == pytest.approx(accuracy.TR_POINT_VARIANCE_MGAL2, rel=1e-3)
    assert accuracy.R_SPHERE * (1 - math.sqrt(accuracy.TR_S)) == pytest.approx(1220.0, abs=5.0)
    # degree 3 by hand: 425.28 * 2 / (1 * 27) * 0.999617^5
    c3 = accuracy.tscherning_rapp_anomaly_variances(np.array([3]))[0] / MGAL**2
    assert c3 == pytest.approx(425.28 * 2 / 27 * 0.999617**5, rel=1e-12)


def test_degree_variances_bands():
    """Commission in 181..2190 summing to its stated RMS^2; omission above 2190 only."""
    dv = accuracy.egm2008_error_degree_variances(commission_rms_mGal=3.0)
    assert dv.commission.sum() == pytest.approx((3.0 * MGAL) ** 2, rel=1e-12)
    assert np.all(dv.commission[(dv.n < 181) | (dv.n > 2190)] == 0)
    assert np.all(dv.omission[dv.n <= 2190] == 0) and np.all(dv.omission[dv.n > 2190] > 0)
    # EGM2008's anomaly omission under this model: ~11 mGal RMS
    assert math.sqrt(dv.omission.sum()) / MGAL == pytest.approx(11.05, abs=0.05)


def _point_mass_tzz(r, b, psi):
    """d^2/dr^2 of 1/l, l = |x - x_b|: the vertical gradient of a unit point mass (G m = 1) at
    radius b on the axis, seen at radius r and angle psi, minus its degree-0 and -1 parts
    (which no anomaly has: Delta g_0, Delta g_1 are not (n - 1)/R T_n)."""
    t = math.cos(psi)
    ell2 = r * r + b * b - 2 * r * b * t
    full = -1 / ell2**1.5 + 3 * (r - b * t) ** 2 / ell2**2.5
    return full - 2 / r**3 - 6 * b * t / r**4


@pytest.mark.parametrize("psi_km", [0.0, 3.0, 10.0, 40.0])
def test_gradient_factor_against_point_mass(psi_km):
    """Independent route to Delta g_n = (n - 1)/R T_n and T_zz,n = (n + 1)(n + 2)/r^2 (R/r)^(n+1)
    T_n: a point mass 20 km inside the sphere has T_n(R) = (b/R)^n / R P_n(cos psi) exactly;
    its anomaly degrees times gradient_degree_factor, summed, equal the closed-form second
    radial derivative at 3000 m to 1e-9 (the series' rounding; terms beyond n = 12000 are
    below 1e-17 of the sum)."""
    R, b, r = accuracy.R_SPHERE, accuracy.R_SPHERE - 20e3, accuracy.R_SPHERE + H
    psi = psi_km * 1e3 / R
    n = np.arange(2, 12_001)
    t_n = (b / R) ** n / R * eval_legendre(n, math.cos(psi))
    dg_n = (n - 1) / R * t_n
    series = np.sum(accuracy.gradient_degree_factor(n, H) * dg_n)
    exact = _point_mass_tzz(r, b, psi)
    scale = abs(_point_mass_tzz(r, b, 0.0))
    assert series == pytest.approx(exact, abs=1e-9 * scale)


def test_flat_spectrum_carries_the_degree_variances():
    """int P(k) k dk / 2 pi over all k equals sum_n C_n (1e-4: the trapezoid rule on a 0.05-
    degree mesh), and the flat-earth covariance sum C_n J0((n + 1/2) d/R) equals the Legendre
    series to 1e-6 of C(0) at 1-20 km (the O(psi^2) error of Hilb's formula)."""
    n, var = accuracy.gradient_error_degree_variances(H)
    nn = np.arange(2.5, 40_000, 0.05)
    k = (nn + 0.5) / accuracy.R_SPHERE
    p = me._power_spectrum(k, H, accuracy.COMMISSION_RMS_MGAL)
    assert np.trapezoid(p * k / (2 * math.pi), k) == pytest.approx(var.sum(), rel=1e-4)
    d = np.array([1e3, 3e3, 5e3, 20e3])
    flat = accuracy.gradient_error_covariance(d, H)
    sph = accuracy.gradient_error_covariance(d, H, spherical=True)
    np.testing.assert_allclose(flat, sph, rtol=0, atol=1e-6 * var.sum())


def test_statistics_at_flight_height():
    """RMS 11.74 E (omission 11.26 E, commission 3.32 E, in quadrature) and half-value
    distance 3.19 km at 3000 m; both shrink / grow with height as upward continuation says."""
    rms, corr = accuracy.gradient_error_statistics(H)
    assert rms == pytest.approx(RMS_3000_E, abs=0.01)
    assert corr == pytest.approx(HALF_3000_KM, abs=0.01)
    om, _ = accuracy.gradient_error_statistics(H, commission_rms_mGal=0.0)
    assert om == pytest.approx(11.264, abs=0.01)
    assert math.hypot(om, 3.315) == pytest.approx(rms, abs=0.01)
    rms_hi, corr_hi = accuracy.gradient_error_statistics(6000.0)
    assert rms_hi < rms and corr_hi > corr
    assert me.egm2008_error_spacing(H) == 650.0


def _half_value_km(f, step_m):
    """Half-value distance of a periodic grid's sample autocorrelation (mean of both axes)."""
    f = f - f.mean()
    acf = np.fft.irfft2(np.abs(np.fft.rfft2(f)) ** 2, s=f.shape)
    acf /= acf[0, 0]
    row = 0.5 * (acf[0, :40] + acf[:40, 0])
    i = int(np.argmax(row < 0.5))
    x = (i - 1) + (row[i - 1] - 0.5) / (row[i - 1] - row[i])  # linear between cells
    return x * step_m / 1e3


def test_realised_field_statistics():
    """A 1000 x 1000 km realisation has the spectrum's RMS within 2 % and its half-value
    distance within 3 % (about 1e5 independent cells of the 3 km field; the commission's longer
    waves, a tenth of the variance, add about 0.5 %), on the grid and bicubically interpolated
    at random points between the nodes."""
    rms, corr = accuracy.gradient_error_statistics(H)
    north, east, f = me.egm2008_error_field(1000.0, 1000.0, H, np.random.default_rng(7))
    step = north[1] - north[0]
    assert step == me.egm2008_error_spacing(H)
    assert f.std() / EOTVOS == pytest.approx(rms, rel=0.02)
    assert _half_value_km(f, step) == pytest.approx(corr, rel=0.03)
    from scipy.interpolate import RectBivariateSpline

    spline = RectBivariateSpline(north, east, f, kx=3, ky=3)
    rng = np.random.default_rng(8)
    y, x = rng.uniform(10e3, 990e3, (2, 200_000))
    assert spline.ev(y, x).std() / EOTVOS == pytest.approx(rms, rel=0.02)


class _SyntheticMap:
    """A map whose ``T_zz`` disturbance is a realisation of ``factor`` x the Tscherning-Rapp
    signal at ``height_m`` in degrees ``band``, on the sinusoidal plane about ``origin``
    (a 500 m grid 100 km beyond it south and west, bicubic)."""

    def __init__(self, factor, rng, origin, n_km, e_km, height_m=H, band=(200, 2190)):
        def spectrum(k):
            n = k * accuracy.R_SPHERE - 0.5
            c = accuracy.tscherning_rapp_gradient_variances(np.maximum(n, 3.0), height_m)
            p = 2.0 * math.pi * accuracy.R_SPHERE**2 * c / (np.maximum(n, 3.0) + 0.5)
            return np.where((n >= band[0] - 0.5) & (n < band[1] + 0.5), factor * p, 0.0)

        from scipy.interpolate import RectBivariateSpline

        north, east, f = me.realise_isotropic(n_km, e_km, 500.0, spectrum, rng)
        self.spline = RectBivariateSpline(north - 100e3, east - 100e3, f, kx=3, ky=3)
        self.origin = origin

    def evaluate(self, lat, lon, h, gradient=False, strict=True):
        from gravfg import earth

        lat, lon = np.asarray(lat, float), np.asarray(lon, float)
        r_n, r_e = earth.radii(lat)
        n = (lat - self.origin[0]) * r_n
        e = (lon - self.origin[1]) * r_e * np.cos(lat)
        return SimpleNamespace(disturbance=self.spline.ev(n.ravel(), e.ravel()).reshape(n.shape))


@pytest.mark.parametrize("seed", [0, 1])
def test_regional_scale_recovers_a_known_factor(seed):
    """On a map that is 0.1 x the TR signal (degrees 200-2190, 3000 m) over a 333 x 227 km
    route box, regional_omission_scale returns 0.1 within 15 %: over six seeds it gave 0.098
    mean, 0.005 standard deviation (the band 1000-2150 holds some 2000 Fourier modes of the
    windowed box, a 5 % sampling scatter; 15 % is three of it)."""
    lat = np.radians(np.linspace(47.0, 50.0, 50))
    lon = np.radians(np.linspace(0.0, 3.0, 50))
    db = _SyntheticMap(0.1, np.random.default_rng(seed), (lat.min(), lon.min()), 600.0, 450.0)
    assert accuracy.regional_omission_scale(db, lat, lon, H) == pytest.approx(0.1, rel=0.15)
    assert accuracy.REGIONAL_BAND == (1000, 2150)


def test_regional_scale_of_the_route(paper, paper_truth):
    """The embedded EGM2008 map over Liverpool-Toulouse holds 0.050 of TR's T_zz power in
    degrees 1000-2150 at 3000 m (measured 0.0501; TR's signal below 2190 is 21.4 E RMS there,
    the map's disturbance 6.4 E), cached per (map, route); scaled, the error at 3000 m has the
    stated RMS and half-value distance (omission and commission in quadrature)."""
    from gravfg.maps import default_database

    db = default_database()
    scale = accuracy.route_omission_scale(db, paper_truth.lla)
    assert 0.02 < scale < 0.5
    assert scale == pytest.approx(ROUTE_SCALE, abs=5e-4)
    assert accuracy.route_omission_scale(db, paper_truth.lla) == scale
    lat, lon = paper_truth.lla[:, 0], paper_truth.lla[:, 1]
    assert accuracy.regional_omission_scale(db, lat, lon, H) == pytest.approx(scale, rel=1e-12)
    rms, corr = accuracy.gradient_error_statistics(H, omission_scale=scale)
    assert rms == pytest.approx(ROUTE_RMS_3000_E, abs=0.01)
    assert corr == pytest.approx(ROUTE_HALF_3000_KM, abs=0.01)
    om, _ = accuracy.gradient_error_statistics(H, commission_rms_mGal=0.0, omission_scale=scale)
    assert om == pytest.approx(ROUTE_OMISSION_3000_E, abs=0.01)
    assert om == pytest.approx(11.264 * math.sqrt(scale), rel=1e-3)
    assert math.hypot(om, 3.315) == pytest.approx(rms, abs=0.01)
    dv = accuracy.egm2008_error_degree_variances(omission_scale=scale)
    np.testing.assert_array_equal(
        dv.commission, accuracy.egm2008_error_degree_variances().commission
    )


def _route_error(scenario, db, truth, flight_index, regional=True):
    tf = me.truth_field(
        scenario, db, truth, flight_index=flight_index, instrument=False, regional=regional
    )
    lla = truth.lla
    return tf.error.ev(*tf._ne(lla[:, 0], lla[:, 1]))


def test_reproducible_per_flight(paper, paper_truth):
    """Same (seed, flight) -> the same field (and from the cache, the same object); another
    flight or another seed -> an independent field (correlation along the route < 0.1, checked
    on the global model, whose 3 km omission gives some 400 independent samples; the regional
    one, three fifths commission with 100 km waves, has too few for so tight a bound)."""
    from gravfg.maps import default_database

    db = default_database()
    s = paper.with_overrides({"map_error.kind": "egm2008_error"})
    a = _route_error(s, db, paper_truth, 0)
    me._EGM2008_CACHE.clear()
    np.testing.assert_array_equal(a, _route_error(s, db, paper_truth, 0))
    a = _route_error(s, db, paper_truth, 0, regional=False)
    b = _route_error(s, db, paper_truth, 1, regional=False)
    c = _route_error(s.with_overrides({"seed": s.seed + 1}), db, paper_truth, 0, regional=False)
    for other in (b, c):
        assert not np.array_equal(a, other)
        assert abs(np.corrcoef(a, other)[0, 1]) < 0.1


#: random_field's error along the paper route (every 1000th epoch; seed 1, defaults), computed
#: with the code before egm2008_error existed: that kind must stay bit for bit.
RANDOM_FIELD_REFERENCE = np.array(
    [
        -1.0165295198041060e-09, 1.3807613054810016e-09, 2.6480371151519154e-09,
        -1.3739032109550894e-09, -5.6659667048965560e-10, -3.5985331425969909e-09,
        3.9651900602606984e-10, -1.1816276075153768e-09, 3.1708668867430746e-09,
        -2.3429965829795715e-09, -3.5690736385332020e-09, -4.2557555453624781e-09,
    ]
)  # fmt: skip


def test_random_field_unchanged(paper, paper_truth):
    """random_field stays one draw per scenario seed, whatever the flight, as before."""
    from gravfg.maps import default_database

    db = default_database()
    s = paper.with_overrides({"map_error.kind": "random_field", "map_error.amplitude_E": 2.0})
    lla = paper_truth.lla[::1000]
    for k in (0, 3):
        tf = me.truth_field(s, db, paper_truth, flight_index=k)
        e = tf.error.ev(*tf._ne(lla[:, 0], lla[:, 1]))
        # the same draw: a different one differs by O(1); FFT and BLAS builds round the same
        # draw differently by ~1e-15 (numpy 2.4 against the reference's), hence 1e-12
        np.testing.assert_allclose(e, RANDOM_FIELD_REFERENCE, rtol=1e-12, atol=0)


def test_egm2008_error_end_to_end(paper):
    """Through simulate_flight: the shots measure map + the flight's error field (their true
    phase differences differ from a map-only world's by phase_scale x the field, to 1e-9 of
    the phase), the IMU does not change, and the error along the 1137 km route has the
    stated RMS within 15 % (about 400 correlation lengths; the commission's 100 km waves
    make the along-route RMS scatter by some 5 % between flights; flights 0-7 gave 0.92-1.09 of
    it). The stated RMS is the regionally scaled model's (truth_field's default); with
    ``regional=False`` the field follows the global model."""
    from gravfg.instrument import phase_scale
    from gravfg.maps import default_database
    from gravfg.runs import runner
    from gravfg.sim.sensors import shot_epochs

    db = default_database()
    s = paper.with_overrides({"map_error.kind": "egm2008_error"})
    ta, a = runner.simulate_flight(paper, 0, db)
    tb, b = runner.simulate_flight(s, 0, db)
    assert np.array_equal(a.f_ib_b, b.f_ib_b)
    at = shot_epochs(s, tb.t.size)
    lla = tb.lla[at]
    tf = me.truth_field(s, db, tb, instrument=False)
    err = tf.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    err = err - db.evaluate(lla[:, 0], lla[:, 1], lla[:, 2]).dgz_dz
    k = phase_scale(s.gradiometer)
    np.testing.assert_allclose(tb.shots.dphi - ta.shots.dphi, k * err, rtol=0, atol=1e-9)
    scale = accuracy.route_omission_scale(db, tb.lla)
    rms, _ = accuracy.gradient_error_statistics(s.route.height_m, omission_scale=scale)
    assert rms == pytest.approx(ROUTE_RMS_3000_E, abs=0.01)
    assert np.sqrt(np.mean(err**2)) / EOTVOS == pytest.approx(rms, rel=0.15)
    tg = me.truth_field(s, db, tb, instrument=False, regional=False)
    err_g = tg.error.ev(*tg._ne(lla[:, 0], lla[:, 1]))
    rms_g, _ = accuracy.gradient_error_statistics(s.route.height_m)
    assert np.sqrt(np.mean(err_g**2)) / EOTVOS == pytest.approx(rms_g, rel=0.15)
