"""Tests of gravfg.instrument: constants, simulator, point-to-ellipse distance, ellipse fit.

Scales used in the tolerances: the normalised shot noise is sigma = 1/sqrt(N) = 1e-3, one Eötvös
is 0.1875 mrad of phase difference, and one shot resolves about 5 E.
"""

import dataclasses
import math

import numpy as np
import pytest

from gravfg import instrument, types
from gravfg.config import Gradiometer
from gravfg.estimators import ellipse_fit
from gravfg.sim import gradiometer

CFG = Gradiometer()  # the paper's instrument
EOTVOS = 1e-9
NOISE_FREE = dataclasses.replace(CFG, atom_number=1e30)  # relative shot noise 1e-15


def brute_distance(x, y, dphi, b0=0.0, b1=0.0, n=20000, newton=6):
    """Independent reference: dense sampling of u, then guarded Newton from every sampled local
    minimum of the squared distance (so near-evolute points with two close minima are safe)."""
    x = np.atleast_1d(np.asarray(x, float))[:, None]
    y = np.atleast_1d(np.asarray(y, float))[:, None]
    dphi, b0, b1 = (
        np.broadcast_to(np.asarray(v, float), x.shape[:1])[:, None] for v in (dphi, b0, b1)
    )
    u = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)[None, :]
    f = (x - b0 - np.sin(u)) ** 2 + (y - b1 - np.sin(u - dphi)) ** 2
    loc = (f <= np.roll(f, 1, axis=1)) & (f <= np.roll(f, -1, axis=1))
    rows, cols = np.nonzero(loc)
    uu = u[0, cols]
    xx = x[rows, 0] - b0[rows, 0]
    yy = y[rows, 0] - b1[rows, 0]
    dd = dphi[rows, 0]

    def sq(t):
        return (xx - np.sin(t)) ** 2 + (yy - np.sin(t - dd)) ** 2

    for _ in range(newton):
        s, c = np.sin(uu), np.cos(uu)
        s1, c1 = np.sin(uu - dd), np.cos(uu - dd)
        g1 = -2 * (xx - s) * c - 2 * (yy - s1) * c1
        g2 = 2 * c * c + 2 * (xx - s) * s + 2 * c1 * c1 + 2 * (yy - s1) * s1
        step = np.where(g2 > 0, -g1 / np.where(g2 > 0, g2, 1.0), 0.0)
        un = uu + np.clip(step, -4 * np.pi / n, 4 * np.pi / n)
        uu = np.where(sq(un) < sq(uu), un, uu)
    best = np.full(x.shape[0], np.inf)
    np.minimum.at(best, rows, sq(uu))
    return np.sqrt(best)


# ------------------------------------------------------------------------------------------
# Constants
# ------------------------------------------------------------------------------------------


def test_constants_match_design():
    # the paper's constants: k_eff ~ 1.4649e7 rad/m, 0.1875 mrad per E, background 0.576 rad.
    assert instrument.k_eff(CFG) == pytest.approx(1.4649e7, rel=1e-4)
    assert instrument.phase_scale(CFG) * EOTVOS == pytest.approx(1.875e-4, rel=1e-3)
    assert instrument.phase_scale(CFG) * 3.07e-6 == pytest.approx(0.576, abs=1e-3)
    assert instrument.sigma_s(CFG) == pytest.approx(1e-3)
    assert instrument.sigma_s(dataclasses.replace(CFG, phase_noise_rad=0.01)) == pytest.approx(
        math.sqrt(1e-6 + 1e-4)
    )


def test_constants_reject_wrong_config():
    with pytest.raises(instrument.GradiometerInputError, match="cfg"):
        instrument.phase_scale({"rate_hz": 1.0})


# ------------------------------------------------------------------------------------------
# Point-to-ellipse distance
# ------------------------------------------------------------------------------------------


def test_distance_matches_brute_force_random_points():
    # 1e-12 normalised = 1e-9 of the shot-noise sigma: "exact" for any filter.
    rng = np.random.default_rng(1)
    m = 400
    dphi = rng.uniform(-4.0, 4.0, m)
    x, y = rng.uniform(-2.2, 2.2, (2, m))
    b0, b1 = rng.uniform(-0.3, 0.3, (2, m))
    r = instrument.ellipse_distance(x + b0, y + b1, dphi, b0, b1)
    ref = brute_distance(x + b0, y + b1, dphi, b0, b1)
    np.testing.assert_allclose(r.distance, ref, rtol=0, atol=1e-12)
    # The returned parameter attains the distance.
    cx = np.sin(r.phi) + b0
    cy = np.sin(r.phi - dphi) + b1
    np.testing.assert_allclose(np.hypot(x + b0 - cx, y + b1 - cy), r.distance, atol=1e-12)
    assert np.all((r.phi >= 0) & (r.phi < 2 * np.pi))


def test_distance_matches_brute_force_near_the_curve():
    # The filter's regime: measured pairs within a few sigma of ellipses near dphi = 0.576.
    rng = np.random.default_rng(2)
    m = 400
    dphi = rng.normal(0.576, 0.01, m)
    u = rng.uniform(0, 2 * np.pi, m)
    x = np.sin(u) + rng.normal(0, 3e-3, m)
    y = np.sin(u - 0.576) + rng.normal(0, 3e-3, m)
    r = instrument.ellipse_distance(x, y, dphi)
    np.testing.assert_allclose(r.distance, brute_distance(x, y, dphi), rtol=0, atol=1e-12)


def test_distance_matches_million_sample_brute_force():
    # A few points against 1e6 samples plus refinement, including hard ones: near the centre,
    # near the major axis inside (two close minima, the evolute) and on the minor axis.
    pts = [(0.3, -0.7, 0.576), (0.01, 0.012, 0.576), (0.5, 0.5 + 1e-9, 0.3), (0.4, -0.4, 1.0)]
    pts += [(1e-3, -1e-3, 2.5), (1.7, 1.7, 0.576), (0.0, 0.0, 0.576)]
    x, y, d = (np.array(v) for v in zip(*pts, strict=True))
    r = instrument.ellipse_distance(x, y, d)
    np.testing.assert_allclose(r.distance, brute_distance(x, y, d, n=1_000_000), atol=1e-12)


def test_circle_closed_form():
    # dphi = pi/2 (or -pi/2, or + 2 pi): the unit circle, distance | |r| - 1 |.
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-2, 2, (2, 300))
    rad = np.hypot(x, y)
    for dphi in (np.pi / 2, -np.pi / 2, np.pi / 2 + 2 * np.pi):
        r = instrument.ellipse_distance(x, y, dphi)
        np.testing.assert_allclose(r.distance, np.abs(rad - 1), atol=1e-14)
        np.testing.assert_allclose(r.signed, rad - 1, atol=1e-14)


def _segment_distance(x, y, ax, ay):
    """Distance from (x, y) to the segment from -(ax, ay) to (ax, ay)."""
    t = np.clip((x * ax + y * ay) / (ax * ax + ay * ay), -1, 1)
    return np.hypot(x - t * ax, y - t * ay)


def test_line_segment_closed_form():
    # dphi = 0: the segment from (-1,-1) to (1,1); dphi = pi: from (-1,1) to (1,-1).
    rng = np.random.default_rng(4)
    x, y = rng.uniform(-2, 2, (2, 300))
    x[:20] = y[:20]  # points on the segment's line, inside and beyond its ends
    r = instrument.ellipse_distance(x, y, 0.0)
    np.testing.assert_allclose(r.distance, _segment_distance(x, y, 1.0, 1.0), atol=1e-14)
    assert np.all(r.signed >= 0)  # a segment has no inside
    r = instrument.ellipse_distance(x, y, np.pi)
    np.testing.assert_allclose(r.distance, _segment_distance(x, y, 1.0, -1.0), atol=1e-14)
    # dphi -> 0: the thin ellipse converges to the segment within its minor semi-axis.
    for dphi in (1e-6, 1e-9, 1e-13):
        b = math.sqrt(2) * math.sin(dphi / 2)
        r = instrument.ellipse_distance(x, y, dphi)
        assert np.all(np.abs(r.distance - _segment_distance(x, y, 1.0, 1.0)) <= b + 1e-14)
        assert np.all(np.isfinite(r.d_signed_d_dphi))


def test_axes_centre_and_vertices():
    # Points exactly on the principal axes and at the centre, where naive solvers break.
    dphi = 0.576
    a = math.sqrt(2) * math.cos(dphi / 2)  # semi-major along (1, 1)
    b = math.sqrt(2) * math.sin(dphi / 2)  # semi-minor along (1, -1)
    t = np.array([0.0, 0.1, 0.5, 1.0, 2.0, -0.3])
    r = instrument.ellipse_distance(t, -t, dphi)  # minor axis: nearest is the minor vertex
    np.testing.assert_allclose(r.distance, np.abs(np.sqrt(2) * np.abs(t) - b), atol=1e-14)
    r = instrument.ellipse_distance(t, t, dphi)  # major axis, inside and outside
    np.testing.assert_allclose(r.distance, brute_distance(t, t, dphi), atol=1e-12)
    r = instrument.ellipse_distance(0.0, 0.0, dphi)  # centre: the minor semi-axis
    assert float(r.distance) == pytest.approx(b, abs=1e-15)
    assert float(r.signed) == pytest.approx(-b, abs=1e-15)
    r = instrument.ellipse_distance(a / math.sqrt(2), a / math.sqrt(2), dphi)  # on the major vertex
    assert float(r.distance) < 1e-15


def test_points_a_hair_off_the_axes_and_centre():
    # Offsets down to 1e-300 from the principal axes and the centre: the root of the 1-D
    # function is then ~1e-300 and must keep full relative precision (a regression: Eberly's
    # s = w - 1 variable rounds it to zero). Same 1e-12 criterion as above.
    rng = np.random.default_rng(8)
    m = 300
    d = rng.uniform(0.1, 3.0, m)
    t = rng.uniform(-2, 2, m)
    eps = 10.0 ** rng.uniform(-300, -5, m) * rng.choice([-1, 1], m)
    for x, y in ((t + eps, t - eps), (t + eps, -t + eps), (eps, eps * rng.uniform(-1, 1, m))):
        r = instrument.ellipse_distance(x, y, d)
        np.testing.assert_allclose(r.distance, brute_distance(x, y, d), atol=1e-12)
        assert np.all(np.isfinite(r.d_signed_d_dphi)) and np.all(np.isfinite(r.phi))


def test_signed_distance_inside_outside():
    rng = np.random.default_rng(5)
    dphi = rng.uniform(0.05, 3.0, 2000)
    x, y = rng.uniform(-1.6, 1.6, (2, 2000))
    r = instrument.ellipse_distance(x, y, dphi)
    implicit = x * x - 2 * np.cos(dphi) * x * y + y * y - np.sin(dphi) ** 2  # < 0 inside
    clear = np.abs(implicit) > 1e-9
    np.testing.assert_array_equal((r.signed < 0)[clear], (implicit < 0)[clear])
    np.testing.assert_array_equal(np.abs(r.signed), r.distance)


def test_derivative_matches_central_differences():
    # Points within 0.2 of their ellipse (the filter and smoother regime: far from the evolute,
    # where the distance is smooth), on both sides and on the curve itself. Central differences
    # with h = 1e-5 rad are good to ~1e-9; the derivative is O(1) normalised units per rad.
    rng = np.random.default_rng(6)
    m = 2000
    dphi = rng.uniform(0.2, 2.9, m)
    u = rng.uniform(0, 2 * np.pi, m)
    off = rng.uniform(-0.2, 0.2, m)
    off[:100] = 0.0
    nx, ny = np.cos(u), np.cos(u - dphi)  # a normal to the curve at u
    nn = np.hypot(nx, ny)
    x = np.sin(u) + off * nx / nn
    y = np.sin(u - dphi) + off * ny / nn
    h = 1e-5
    r = instrument.ellipse_distance(x, y, dphi)
    fd = (
        instrument.ellipse_distance(x, y, dphi + h).signed
        - instrument.ellipse_distance(x, y, dphi - h).signed
    ) / (2 * h)
    np.testing.assert_allclose(r.d_signed_d_dphi, fd, atol=1e-8)
    # On the curve the derivative is that of the signed distance, which is smooth there.
    assert np.all(np.abs(r.distance[:100]) < 1e-14)
    assert np.all(np.abs(r.d_signed_d_dphi[:100]) > 0)


def test_derivative_matches_central_differences_with_bias():
    rng = np.random.default_rng(7)
    b0, b1 = 0.2, -0.1
    dphi = np.full(200, 0.6)
    u = rng.uniform(0, 2 * np.pi, 200)
    x = np.sin(u) + b0 + rng.normal(0, 0.01, 200)
    y = np.sin(u - 0.6) + b1 + rng.normal(0, 0.01, 200)
    h = 1e-5
    der = instrument.ellipse_distance(x, y, dphi, b0, b1).d_signed_d_dphi
    fd = (
        instrument.ellipse_distance(x, y, dphi + h, b0, b1).signed
        - instrument.ellipse_distance(x, y, dphi - h, b0, b1).signed
    ) / (2 * h)
    np.testing.assert_allclose(der, fd, atol=1e-8)


def test_distance_broadcasting_and_shapes():
    r = instrument.ellipse_distance(0.3, -0.2, 0.576)
    assert r.distance.shape == ()
    dphi = np.linspace(0.5, 0.6, 500)
    r = instrument.ellipse_distance(0.3, -0.2, dphi)  # the particle filter's call
    assert r.distance.shape == (500,)
    ref = [float(instrument.ellipse_distance(0.3, -0.2, d).distance) for d in dphi[::50]]
    np.testing.assert_array_equal(r.distance[::50], ref)
    s0 = np.linspace(-1, 1, 3)[:, None]
    r = instrument.ellipse_distance(
        s0, 0.1, np.array([0.5, 0.6, 0.7, 0.8]), bias0=[0.0, 0.1, 0.0, 0.1]
    )
    assert r.phi.shape == (3, 4)
    assert float(r.distance[2, 1]) == float(
        instrument.ellipse_distance(1.0, 0.1, 0.6, 0.1).distance
    )
    assert instrument.ellipse_distance(np.empty(0), 0.0, 0.5).distance.shape == (0,)


def test_distance_bad_input():
    with pytest.raises(instrument.GradiometerInputError, match=r"s0\(3,\).*dphi\(4,\)"):
        instrument.ellipse_distance(np.zeros(3), 0.0, np.zeros(4))
    with pytest.raises(ValueError, match="dphi"):
        instrument.ellipse_distance(0.0, 0.0, "a lot")


def test_distance_nan_in_nan_out():
    r = instrument.ellipse_distance(np.array([np.nan, 0.3]), np.array([0.1, 0.1]), 0.576)
    assert np.all(np.isnan([r.distance[0], r.signed[0], r.phi[0], r.d_signed_d_dphi[0]]))
    assert np.isfinite(r.distance[1])


# ------------------------------------------------------------------------------------------
# Simulator
# ------------------------------------------------------------------------------------------


def _flight(n=2000, amp=20e-9):
    t = np.arange(n, dtype=float)
    return t, 3.07e-6 + amp * np.sin(2 * np.pi * t / 300.0)


def test_simulator_noise_free_signals_are_on_the_ellipse():
    t, g = _flight(500)
    u = np.linspace(0, 2 * np.pi, 500, endpoint=False)
    cfg = dataclasses.replace(NOISE_FREE, bias_s0=0.1, bias_s1=-0.05)
    s = gradiometer.simulate_shots(t, g, cfg, np.random.default_rng(0), laser_phase=u)
    dphi = instrument.phase_scale(cfg) * g
    np.testing.assert_allclose(s.dphi_true, dphi)
    np.testing.assert_allclose(s.laser_phase, u)
    np.testing.assert_allclose(s.s0, np.sin(u) + 0.1, atol=1e-13)
    np.testing.assert_allclose(s.s1, np.sin(u - dphi) - 0.05, atol=1e-13)
    d = instrument.ellipse_distance(s.s0, s.s1, dphi, 0.1, -0.05).distance
    assert np.all(d < 1e-13)
    assert not s.failed.any()


def test_simulator_is_deterministic_and_common_random_numbers():
    t, g = _flight()
    a = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(42))
    b = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(42))
    for f in dataclasses.fields(types.Shots):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    # Sweeping the failure probability keeps the signals of the surviving shots.
    c = gradiometer.simulate_shots(
        t, g, dataclasses.replace(CFG, failure_probability=0.3), np.random.default_rng(42)
    )
    np.testing.assert_array_equal(a.s0[~c.failed], c.s0[~c.failed])
    np.testing.assert_array_equal(a.laser_phase, c.laser_phase)


def test_simulator_shot_noise_and_phase_noise_levels():
    # Relative atom-number noise 1/sqrt(N) = 1e-3 on each signal, independent between clouds;
    # phase noise sigma_phi on interferometer 1. Checked to 5 % (n = 20000: SE 0.5 %).
    n = 20000
    t, g = np.arange(n, dtype=float), np.full(n, 3.07e-6)
    s = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(1))
    u, d = s.laser_phase, s.dphi_true
    sel = (np.abs(np.sin(u)) > 0.5) & (np.abs(np.sin(u - d)) > 0.5)
    e0 = (s.s0 / np.sin(u) - 1)[sel]
    e1 = (s.s1 / np.sin(u - d) - 1)[sel]
    assert np.std(e0) == pytest.approx(1e-3, rel=0.05)
    assert np.std(e1) == pytest.approx(1e-3, rel=0.05)
    assert abs(np.corrcoef(e0, e1)[0, 1]) < 0.05
    sc = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(1), common_atom_noise=True)
    e0c = sc.s0 / np.sin(u) - 1
    e1c = sc.s1 / np.sin(u - d) - 1
    np.testing.assert_allclose(e0c[sel], e1c[sel], atol=1e-10)
    cfg = dataclasses.replace(NOISE_FREE, phase_noise_rad=5e-3)
    s = gradiometer.simulate_shots(t, g, cfg, np.random.default_rng(1))
    sel = np.abs(np.cos(u - d)) > 0.7
    dph = (np.arcsin(np.clip(s.s1, -1, 1)) - np.arcsin(np.sin(u - d)))[sel]
    # arcsin branch: near |cos| > 0.7 the phase maps back directly up to the sign of cos.
    dph *= np.sign(np.cos(u - d))[sel]
    assert np.std(dph) == pytest.approx(5e-3, rel=0.05)


def test_simulator_laser_phase_models():
    t, g = _flight(5000)
    s = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(3))
    # Uniform on [0, 2 pi): each quarter holds 25 % +- 4 SE.
    frac = np.histogram(s.laser_phase, bins=4, range=(0, 2 * np.pi))[0] / 5000
    assert np.all(np.abs(frac - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 5000))
    w = gradiometer.simulate_shots(
        t, g, CFG, np.random.default_rng(3), laser_phase="random_walk", laser_walk_rad=0.1
    )
    steps = np.angle(np.exp(1j * np.diff(w.laser_phase)))
    assert np.std(steps) == pytest.approx(0.1, rel=0.05)
    with pytest.raises(instrument.GradiometerInputError, match="laser_phase = 'fixed'"):
        gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(3), laser_phase="fixed")


def test_no_failures_by_default():
    t, g = _flight()
    s = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(4))
    assert CFG.cloud_walk_m_rts == 0 and CFG.failure_probability == 0
    assert not s.failed.any() and np.all(np.isfinite(s.s0))


def test_explicit_failures_flagged_not_dropped():
    n = 20000
    t, g = np.arange(n, dtype=float), np.full(n, 3.07e-6)
    cfg = dataclasses.replace(CFG, failure_probability=0.2)
    s = gradiometer.simulate_shots(t, g, cfg, np.random.default_rng(5))
    assert len(s) == n  # nothing dropped
    assert abs(s.failed.mean() - 0.2) < 4 * math.sqrt(0.2 * 0.8 / n)
    assert np.all(np.isnan(s.s0[s.failed])) and np.all(np.isnan(s.s1[s.failed]))
    assert np.all(np.isfinite(s.s0[s.valid]))
    assert np.all(np.isfinite(s.dphi_true))


def test_cloud_walk_failures():
    # The cloud's 2-D walk over 2T = 0.32 s: sigma per axis at the end = w sqrt(0.32).
    # Exit probability lies between the end-point (Rayleigh) probability exp(-R^2 / 2 sigma^2)
    # and the union bound 2 axes x 2 sides x 2 (reflection principle) x Phi_c(R / (sqrt2 sigma)).
    n = 20000
    t, g = np.arange(n, dtype=float), np.full(n, 3.07e-6)
    cfg = dataclasses.replace(CFG, cloud_walk_m_rts=5e-3)
    s = gradiometer.simulate_shots(t, g, cfg, np.random.default_rng(6))
    sig = 5e-3 * math.sqrt(0.32)
    lower = math.exp(-(cfg.beam_radius_m**2) / (2 * sig**2))
    upper = 8 * 0.5 * math.erfc(cfg.beam_radius_m / math.sqrt(2) / sig / math.sqrt(2))
    se = math.sqrt(0.25 / n)
    assert lower - 4 * se < s.failed.mean() < upper + 4 * se
    tiny = dataclasses.replace(CFG, cloud_walk_m_rts=1e-5)  # 6 um rms against a 5 mm beam
    assert not gradiometer.simulate_shots(t, g, tiny, np.random.default_rng(6)).failed.any()


def test_simulator_bad_input():
    t, g = _flight(10)
    rng = np.random.default_rng(0)
    with pytest.raises(instrument.GradiometerInputError, match=r"dgz_dz_true.*\(10,\)"):
        gradiometer.simulate_shots(t, g[:5], CFG, rng)
    bad = t.copy()
    bad[3] = np.nan
    with pytest.raises(instrument.GradiometerInputError, match=r"t\[3\]"):
        gradiometer.simulate_shots(bad, g, CFG, rng)
    with pytest.raises(instrument.GradiometerInputError, match="rng"):
        gradiometer.simulate_shots(t, g, CFG, 42)
    with pytest.raises(instrument.GradiometerInputError, match="walk_steps"):
        gradiometer.simulate_shots(t, g, CFG, rng, walk_steps=0)


# ------------------------------------------------------------------------------------------
# Ellipse fit
# ------------------------------------------------------------------------------------------


def test_fit_noise_free_is_exact():
    # Points exactly on ellipses of known dphi, with biases: exact to 1e-9 rad (5e-6 E).
    rng = np.random.default_rng(10)
    m, w = 300, 20
    dphi = rng.uniform(0.05, 3.05, m)
    u = rng.uniform(0, 2 * np.pi, (m, w))
    b0, b1 = rng.uniform(-0.5, 0.5, (2, m, 1))
    x = np.sin(u) + b0
    y = np.sin(u - dphi[:, None]) + b1
    np.testing.assert_allclose(ellipse_fit.fit_dphi(x, y), dphi, atol=1e-9)
    np.testing.assert_allclose(ellipse_fit.fit_dphi(x[:, :6], y[:, :6]), dphi, atol=1e-9)


def test_fit_with_shot_noise_is_unbiased():
    # Constant gradient, shot noise only: 11,000 causal fits (overlapping windows of 20). The
    # mean error must be within 4 standard errors, where the SE is estimated from 550
    # non-overlapping windows; the per-fit scatter is about 2 E.
    n, w = 11000, 20
    t, g = np.arange(n, dtype=float), np.full(n, 3.07e-6)
    s = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(11))
    err = (ellipse_fit.fit_gradient(s, CFG, w) - g) / EOTVOS
    assert np.isnan(err[: w - 1]).all() and np.isfinite(err[w - 1 :]).all()
    independent = err[w - 1 :: w]
    se = np.std(independent) / math.sqrt(independent.size)
    assert 1.0 < np.std(independent) < 4.0  # E per 20-shot fit
    assert abs(np.mean(independent)) < 4 * se
    assert abs(np.nanmean(err)) < 4 * se


def test_fit_moving_platform_lag_bias():
    # The gradient ramps linearly by r per shot (0.5 E/s, i.e. 5 E/km at 100 m/s): the causal
    # fit lags by (window - 1)/2 shots, an error of -r (window - 1)/2 = -4.75 E; the centred
    # window cancels it. Noise-free, so only the ramp acts; the mean over the flight is checked
    # to 0.1 E (the per-window scatter comes from the random laser phases weighting the window's
    # points unequally).
    n, w, r = 4000, 20, 0.5 * EOTVOS
    t = np.arange(n, dtype=float)
    g = 3.0e-6 + r * t
    s = gradiometer.simulate_shots(t, g, NOISE_FREE, np.random.default_rng(12))
    err = (ellipse_fit.fit_gradient(s, NOISE_FREE, w) - g) / EOTVOS
    assert np.nanmean(err) == pytest.approx(-0.5 * (w - 1) / 2, abs=0.1)
    # Centred: valid shots c - 9 .. c + 10 for an even window, whose mean lies half a shot
    # ahead of c, so +r/2 = +0.25 E; an odd window (21) is exactly centred.
    errc = (ellipse_fit.fit_gradient(s, NOISE_FREE, w, align="centred") - g) / EOTVOS
    assert np.nanmean(errc) == pytest.approx(0.25, abs=0.1)
    err21 = (ellipse_fit.fit_gradient(s, NOISE_FREE, 21, align="centred") - g) / EOTVOS
    assert abs(np.nanmean(err21)) < 0.1
    # The centred estimate is defined from the (w-1)//2-th shot to the w//2-th from the end.
    valid = np.flatnonzero(np.isfinite(errc))
    assert valid[0] == (w - 1) // 2 and valid[-1] == n - 1 - w // 2


def test_fit_skips_failed_shots():
    n, w = 400, 20
    t, g = np.arange(n, dtype=float), np.full(n, 3.07e-6)
    cfg = dataclasses.replace(NOISE_FREE, failure_probability=0.3)
    s = gradiometer.simulate_shots(t, g, cfg, np.random.default_rng(13))
    est = ellipse_fit.fit_gradient(s, cfg, w)
    first = np.flatnonzero(s.valid)[w - 1]  # the w-th valid shot
    assert np.isnan(est[:first]).all()
    np.testing.assert_allclose(est[first:], 3.07e-6, atol=1e-9 / instrument.phase_scale(cfg))
    # A failed shot reports the window of the valid shots before it.
    k = np.flatnonzero(s.failed[first:])[0] + first
    assert est[k] == est[k - 1]


def test_fit_bad_input_and_too_few_shots():
    t, g = _flight(30)
    s = gradiometer.simulate_shots(t, g, CFG, np.random.default_rng(14))
    with pytest.raises(instrument.GradiometerInputError, match="window = 5"):
        ellipse_fit.fit_gradient(s, CFG, 5)
    with pytest.raises(instrument.GradiometerInputError, match="align"):
        ellipse_fit.fit_gradient(s, CFG, 20, align="middle")
    assert np.isnan(ellipse_fit.fit_gradient(s, CFG, 31)).all()
    # Degenerate windows (all points at the same laser phase) give NaN, not garbage.
    same = gradiometer.simulate_shots(
        t, g, NOISE_FREE, np.random.default_rng(14), laser_phase=np.ones(30)
    )
    assert np.isnan(ellipse_fit.fit_gradient(same, NOISE_FREE, 20)).all()


def test_one_shot_against_a_cloud_is_the_general_path_to_the_bit():
    # The particle filter's call (scalar signals and biases, a 1-D dphi) takes a short path.
    rng = np.random.default_rng(11)
    dphi = np.concatenate([rng.normal(0.6, 0.3, 200), [0.0, np.pi, np.pi / 2, np.nan]])
    for s0, s1, b0, b1 in ((0.31, -0.22, 0.0, 0.0), (np.float64(0.9), 1, 0.01, np.float64(-0.02)),
                           (math.nan, 0.1, 0.0, 0.0), (0, 0, 0, 0)):  # fmt: skip
        fast = instrument.ellipse_distance(s0, s1, dphi, b0, b1)
        slow = instrument.ellipse_distance(*(np.array([v], float) for v in (s0, s1)), dphi,
                                           np.array(b0, float), np.array([b1], float))  # fmt: skip
        for f in dataclasses.fields(fast):
            a, b = getattr(fast, f.name), getattr(slow, f.name)
            assert a.shape == dphi.shape and np.array_equal(a, b, equal_nan=True), f.name
