"""``[map_error] kind = "egm2008_error"``: EGM2008's published error at flight height.

The spectral model (Tscherning & Rapp 1974 omission, Pavlis et al. 2012 commission level), its
conversion to the vertical gradient, its flat-earth spectrum, the realised field and its
seeding per flight; docs/map_error_model.md.
"""

import math

import numpy as np
import pytest
from scipy.special import eval_legendre

from gravfg.sim import maperror as me
from gravfg.units import EOTVOS

H = 3000.0  # the paper's flight height, m

#: The documented statistics at 3000 m (docs/map_error_model.md): RMS, E; half-value
#: distance, km. A change of the model must change the doc too.
RMS_3000_E = 11.742
HALF_3000_KM = 3.188


def test_tscherning_rapp_point_anomaly_variance():
    """Model 4 with A = 425.28 mGal^2, B = 24, s = 0.999617 and c_2 = 7.5 mGal^2 sums to the
    point free-air anomaly variance C0 = 1795 mGal^2 it was fitted to (Tscherning & Rapp
    1974, OSU Report 208); its Bjerhammar sphere lies R (1 - sqrt(s)) = 1.22 km below R."""
    n = np.arange(2, 400_001)
    c0 = me.tscherning_rapp_anomaly_variances(n).sum() / me.MGAL**2
    assert c0 == pytest.approx(me.TR_POINT_VARIANCE_MGAL2, rel=1e-3)
    assert me.R_SPHERE * (1 - math.sqrt(me.TR_S)) == pytest.approx(1220.0, abs=5.0)
    # degree 3 by hand: 425.28 * 2 / (1 * 27) * 0.999617^5
    c3 = me.tscherning_rapp_anomaly_variances(np.array([3]))[0] / me.MGAL**2
    assert c3 == pytest.approx(425.28 * 2 / 27 * 0.999617**5, rel=1e-12)


def test_degree_variances_bands():
    """Commission in 181..2190 summing to its stated RMS^2; omission above 2190 only."""
    dv = me.egm2008_error_degree_variances(commission_rms_mGal=3.0)
    assert dv.commission.sum() == pytest.approx((3.0 * me.MGAL) ** 2, rel=1e-12)
    assert np.all(dv.commission[(dv.n < 181) | (dv.n > 2190)] == 0)
    assert np.all(dv.omission[dv.n <= 2190] == 0) and np.all(dv.omission[dv.n > 2190] > 0)
    # EGM2008's anomaly omission under this model: ~11 mGal RMS
    assert math.sqrt(dv.omission.sum()) / me.MGAL == pytest.approx(11.05, abs=0.05)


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
    R, b, r = me.R_SPHERE, me.R_SPHERE - 20e3, me.R_SPHERE + H
    psi = psi_km * 1e3 / R
    n = np.arange(2, 12_001)
    t_n = (b / R) ** n / R * eval_legendre(n, math.cos(psi))
    dg_n = (n - 1) / R * t_n
    series = np.sum(me.gradient_degree_factor(n, H) * dg_n)
    exact = _point_mass_tzz(r, b, psi)
    scale = abs(_point_mass_tzz(r, b, 0.0))
    assert series == pytest.approx(exact, abs=1e-9 * scale)


def test_flat_spectrum_carries_the_degree_variances():
    """int P(k) k dk / 2 pi over all k equals sum_n C_n (1e-4: the trapezoid rule on a 0.05-
    degree mesh), and the flat-earth covariance sum C_n J0((n + 1/2) d/R) equals the Legendre
    series to 1e-6 of C(0) at 1-20 km (the O(psi^2) error of Hilb's formula)."""
    n, var = me.gradient_error_degree_variances(H)
    nn = np.arange(2.5, 40_000, 0.05)
    k = (nn + 0.5) / me.R_SPHERE
    p = me._power_spectrum(k, H, me.COMMISSION_RMS_MGAL)
    assert np.trapezoid(p * k / (2 * math.pi), k) == pytest.approx(var.sum(), rel=1e-4)
    d = np.array([1e3, 3e3, 5e3, 20e3])
    flat = me.gradient_error_covariance(d, H)
    sph = me.gradient_error_covariance(d, H, spherical=True)
    np.testing.assert_allclose(flat, sph, rtol=0, atol=1e-6 * var.sum())


def test_statistics_at_flight_height():
    """RMS 11.74 E (omission 11.26 E, commission 3.32 E, in quadrature) and half-value
    distance 3.19 km at 3000 m; both shrink / grow with height as upward continuation says."""
    rms, corr = me.gradient_error_statistics(H)
    assert rms == pytest.approx(RMS_3000_E, abs=0.01)
    assert corr == pytest.approx(HALF_3000_KM, abs=0.01)
    om, _ = me.gradient_error_statistics(H, commission_rms_mGal=0.0)
    assert om == pytest.approx(11.264, abs=0.01)
    assert math.hypot(om, 3.315) == pytest.approx(rms, abs=0.01)
    rms_hi, corr_hi = me.gradient_error_statistics(6000.0)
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
    rms, corr = me.gradient_error_statistics(H)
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


def _route_error(scenario, db, truth, flight_index):
    tf = me.truth_field(scenario, db, truth, flight_index=flight_index, instrument=False)
    lla = truth.lla
    return tf.error.ev(*tf._ne(lla[:, 0], lla[:, 1]))


def test_reproducible_per_flight(paper, paper_truth):
    """Same (seed, flight) -> the same field (and from the cache, the same object); another
    flight or another seed -> an independent field (correlation along the route < 0.1)."""
    from gravfg.maps import default_database

    db = default_database()
    s = paper.with_overrides({"map_error.kind": "egm2008_error"})
    a = _route_error(s, db, paper_truth, 0)
    me._EGM2008_CACHE.clear()
    np.testing.assert_array_equal(a, _route_error(s, db, paper_truth, 0))
    b = _route_error(s, db, paper_truth, 1)
    c = _route_error(s.with_overrides({"seed": s.seed + 1}), db, paper_truth, 0)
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
        np.testing.assert_array_equal(e, RANDOM_FIELD_REFERENCE)


def test_egm2008_error_end_to_end(paper):
    """Through simulate_flight: the shots measure map + the flight's error field (their true
    phase differences differ from a map-only world's by phase_scale x the field, to 1e-9 of
    the phase), the IMU does not change, and the error along the 1137 km route has the
    stated RMS within 15 % (about 400 correlation lengths; the commission's 100 km waves
    make the along-route RMS scatter by some 5 % between flights)."""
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
    rms, _ = me.gradient_error_statistics(s.route.height_m)
    assert np.sqrt(np.mean(err**2)) / EOTVOS == pytest.approx(rms, rel=0.15)
