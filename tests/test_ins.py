"""Strapdown INS: error-free reproduction, stationary tolerance table, Schuler oscillation."""

import dataclasses
import math

import numpy as np
import pytest

from gravfg import earth, strapdown, units
from gravfg.earth import geodesy, rotations
from gravfg.sim.imu import ImuErrors

LOOP = strapdown.AltimeterLoop(interval_s=1.0, time_constant_s=20.0)


def stationary(lat, h, seconds, rate=100):
    """State and ideal IMU of a vehicle at rest on the rotating Earth (level, facing north)."""
    n = seconds * rate
    g = earth.gravity_n(lat, h)
    f_b = np.tile(-g, (n, 1))  # at rest: specific force balances gravity (centrifugal in g)
    w_b = np.tile(earth.earth_rate_n(lat), (n, 1))
    x0 = strapdown.pack(np.array([lat, 0.0, h]), np.zeros(3), np.eye(3))
    return x0, f_b, w_b, 1.0 / rate


def run(x0, f, w, dt, h, out_every=100):
    x = x0.copy()
    alt = np.full(f.shape[0] // int(round(1 / dt)), h)
    return strapdown.propagate(x, f, w, dt, alt, int(round(1 / dt)), LOOP, out_every)


# Per-state tolerances after one hour at rest with an ideal IMU (style of pyins' stationary
# test): each bound is orders of magnitude below what Table 1's sensors produce.
TOLERANCE = {
    "north_m": 1e-6,
    "east_m": 1e-6,
    "height_m": 1e-6,
    "v_north_mps": 1e-9,
    "v_east_mps": 1e-9,
    "v_down_mps": 1e-9,
    "roll_rad": 1e-12,
    "pitch_rad": 1e-12,
    "yaw_rad": 1e-12,
}


def test_stationary_tolerance_table():
    lat, h = math.radians(53.0), 100.0
    x0, f, w, dt = stationary(lat, h, 3600)
    out = run(x0, f, w, dt, h)
    lla, v, C = strapdown.unpack(out)
    ne = geodesy.horizontal_error_ne(lla, np.array([lat, 0.0, h]))
    eul = rotations.euler_from_C_nb(C)
    err = {
        "north_m": ne[:, 0],
        "east_m": ne[:, 1],
        "height_m": lla[:, 2] - h,
        "v_north_mps": v[:, 0],
        "v_east_mps": v[:, 1],
        "v_down_mps": v[:, 2],
        "yaw_rad": eul[:, 0],
        "pitch_rad": eul[:, 1],
        "roll_rad": eul[:, 2],
    }
    for k, tol in TOLERANCE.items():
        assert np.max(np.abs(err[k])) < tol, (k, np.max(np.abs(err[k])))


def test_error_free_imu_reproduces_whole_flight(paper_truth):
    """The whole 11,372 s flight with ideal sensors: within 1 cm horizontally (asked: 5 m)."""
    tr = paper_truth
    x = tr.initial_state.copy()
    out = strapdown.propagate(x, tr.f_ib_b, tr.omega_ib_b, tr.dt, tr.lla[1:, 2], 100, LOOP, 100)
    lla, v, C = strapdown.unpack(out)
    ne = geodesy.horizontal_error_ne(lla, tr.lla[1:])
    assert np.max(np.hypot(ne[:, 0], ne[:, 1])) < 0.01
    assert np.max(np.abs(v - tr.v_n[1:])) < 1e-6
    assert np.max(np.abs(C - tr.C_nb[1:])) < 1e-9


@pytest.mark.parametrize("kind", ["accel_bias", "tilt"])
def test_schuler_oscillation(kind):
    """A north accelerometer bias b (or a roll error d, an east force error b = g sin d) gives
    a position error b / w_s^2 (1 - cos w_s t) with w_s^2 = g / (R + h): period 84.4 min.

    At the equator so the Foucault coupling vanishes; the roll error is about the north axis,
    parallel to the Earth rate there, so it does not turn into a heading error (a pitch error
    would, at the 24 h rate, and shift the fitted period by about 1 %). Period within 0.5 %,
    amplitude within 2 %.
    """
    lat, h = 0.0, 0.0
    x0, f, w, dt = stationary(lat, h, 2 * 5100, rate=20)
    g = earth.normal_gravity(lat, h)
    axis = 0
    if kind == "accel_bias":
        b = 30 * units.MICRO_G
        f = f + np.array([b, 0.0, 0.0])
    else:
        axis = 1
        d = 20e-6  # rad of roll: the INS resolves part of the measured gravity as east
        x0 = x0.copy()
        c, s = math.cos(d), math.sin(d)
        C = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        x0[6:] = C.ravel()
        b = float((C @ f[0])[1])  # east force error as the tilted INS resolves it: g sin(d)
    out = run(x0, f, w, dt, h, out_every=20)
    lla, v, _ = strapdown.unpack(out)
    dn = geodesy.horizontal_error_ne(lla, np.array([lat, 0.0, h]))[:, axis]
    t = np.arange(1, dn.size + 1) * 1.0
    r = earth.radii(lat)[axis]  # R_N for the north channel, R_E for the east channel
    ws = math.sqrt(g / (r + h))
    expected = b / ws**2 * (1 - np.cos(ws * t))
    # period: least-squares fit of a (1 - cos w t) + c sin w t with w free
    from scipy.optimize import curve_fit

    def model(t, a, c, om):
        return a * (1 - np.cos(om * t)) + c * np.sin(om * t)

    (a, c, om), _ = curve_fit(model, t, dn, p0=(b / ws**2, 0.0, ws * 1.01))
    period = 2 * math.pi / om
    assert period == pytest.approx(2 * math.pi / ws, rel=5e-3)
    assert period / 60 == pytest.approx(84.4, abs=0.6)
    assert np.max(np.abs(dn)) == pytest.approx(np.max(np.abs(expected)), rel=0.02)
    assert np.max(np.abs(dn - expected)) < 0.02 * np.max(np.abs(expected))


def test_imu_error_draws_statistics(paper, rng):
    """Drawn errors have Table 1's sigmas (chi-square bounds, 1000 draws: within 10 %)."""
    draws = [ImuErrors.draw(paper.ins, rng) for _ in range(1000)]
    ab = np.array([d.accel_bias for d in draws])
    gb = np.array([d.gyro_bias for d in draws])
    am = np.array([d.accel_M for d in draws])
    assert ab.std() == pytest.approx(30 * units.MICRO_G, rel=0.1)
    assert gb.std() == pytest.approx(0.05e-6, rel=0.1)
    assert am[:, 0, 0].std() == pytest.approx(10e-6, rel=0.1)  # scale factor 10 ppm
    assert am[:, 0, 1].std() == pytest.approx(10e-6, rel=0.1)  # misalignment 10 urad
    d = draws[0]
    assert d.accel_noise_sd == pytest.approx(15 * units.MICRO_G * 10)  # 150 ug per 100 Hz sample
    assert d.gyro_noise_sd == pytest.approx(2e-6 * 10)


def test_imu_noise_chunking_invariant(paper):
    """Measuring a flight in blocks gives exactly the same samples as in one go."""
    e = ImuErrors.draw(paper.ins, np.random.default_rng(1))
    f = np.ones((1000, 3))
    w = np.ones((1000, 3)) * 1e-5
    a = e.measure(f, w, np.random.default_rng(7))
    r = np.random.default_rng(7)
    b1 = e.measure(f[:300], w[:300], r)
    b2 = e.measure(f[300:], w[300:], r)
    assert np.array_equal(a[0], np.vstack([b1[0], b2[0]]))
    assert np.array_equal(a[1], np.vstack([b1[1], b2[1]]))


def _blas_fuses() -> bool:
    """Whether numpy's matmul rounds each product-sum once (FMA), as OpenBLAS does on FMA CPUs."""
    a = np.array([[1.0, 1.0 + 2.0**-30, 0.0]])
    m = np.array([[-(1.0 + 2.0**-29), 1.0 + 2.0**-30, 0.0]] * 3)
    return bool((a @ m.T)[0, 0] != 0.0)


def test_imu_measure_is_the_numpy_form(paper, paper_truth):
    """The compiled corruption gives the numpy form's samples (to the bit where BLAS fuses)."""
    f, w = paper_truth.f_ib_b[:20000], paper_truth.omega_ib_b[:20000]
    big = np.random.default_rng(2).normal(0.0, 50.0, (5000, 3))
    no_accel_noise = dataclasses.replace(ImuErrors.draw(paper.ins, np.random.default_rng(4)),
                                         accel_noise_sd=0.0)  # fmt: skip
    for e in (ImuErrors.draw(paper.ins, np.random.default_rng(1)), ImuErrors.none(),
              no_accel_noise):  # fmt: skip
        for ff, ww in ((f, w), (big, -big), (f[::7], w[::7])):
            a = e.measure(ff, ww, np.random.default_rng(9))
            b = e.measure_reference(ff, ww, np.random.default_rng(9))
            for x, y in zip(a, b, strict=True):
                if _blas_fuses():
                    assert np.array_equal(x, y)
                else:
                    np.testing.assert_allclose(x, y, rtol=4e-16, atol=0.0)
    with pytest.raises(ValueError, match=r"f_true \(10, 3\) and w_true \(9, 3\)"):
        ImuErrors.none().measure(np.zeros((10, 3)), np.zeros((9, 3)), np.random.default_rng(0))


def test_propagate_refuses_a_state_or_samples_it_would_overrun():
    x0, f, w, dt = stationary(0.8, 100.0, 2)
    alt = np.full(2, 100.0)
    with pytest.raises(ValueError, match=r"x = array of shape \(14,\).*expected a float64"):
        strapdown.propagate(x0[:14].copy(), f, w, dt, alt, 100, LOOP)
    with pytest.raises(ValueError, match=r"x = list"):
        strapdown.propagate(list(x0), f, w, dt, alt, 100, LOOP)
    with pytest.raises(ValueError, match=r"f_ib_b \(200, 3\) and omega_ib_b \(150, 3\)"):
        strapdown.propagate(x0.copy(), f, w[:150], dt, alt, 100, LOOP)
    with pytest.raises(ValueError, match=r"steps_per_alt = 0"):
        strapdown.propagate(x0.copy(), f, w, dt, alt, 0, LOOP)
    x = x0.copy()
    strapdown.propagate(x, f, w, dt, alt, 100, LOOP)  # a good call still integrates in place
    assert x[0] == pytest.approx(0.8, abs=1e-9) and np.isfinite(x).all()
