"""The moving-platform gradiometer (gravfg.platform): physics against independent references.

References: the continuous Mach-Zehnder triangle (closed-form integrals), the gradiometer at
rest on the Earth (it must measure the ideal dg_z/dz: the Earth-rate terms cancel), the normal
field's gravitation differenced along a tilted axis in ECEF (an independent route to
``k' (Gamma + Omega_ie^2) k``), the standard-turn sizes of the module's table, and the
statistics of the estimators' prediction against the simulated truth (the stated variance is
the measured one).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gravfg import config, earth, instrument, platform
from gravfg.sim.imu import ImuErrors
from gravfg.units import EOTVOS

T = 0.16
DT = 0.01


@pytest.fixture(scope="module")
def paper():
    return config.load("gravfg/scenarios/liverpool_toulouse.toml")


class _NormalOnly:
    """A database of the normal field alone (no disturbance): analytic everywhere."""

    def evaluate(self, lat, lon, h, gradient=True, strict=True):
        from types import SimpleNamespace

        g = earth.normal_gradient(np.asarray(lat, float), np.asarray(h, float))
        z = np.zeros_like(g)
        return SimpleNamespace(dgz_dz=g, disturbance=z, d_north=z, d_east=z)

    def disturbance_tensor(self, lat, lon, h, strict=True):
        return np.zeros(np.broadcast(np.asarray(lat), np.asarray(h)).shape + (3, 3))


def test_pulse_weights_are_the_triangle():
    first, w = platform.pulse_weights(T, DT)
    assert first == -16 and w.size == 32
    assert w.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(w, w[::-1], atol=1e-15)  # symmetric about the middle pulse
    # closed form: interval j's integral of (T - |tau|) / T^2; sum w^2 -> 2 dt / (3 T)
    assert (w**2).sum() == pytest.approx(2 * DT / (3 * T), rel=2e-3)
    # a T that is not a whole number of intervals: partial intervals, still the exact integral
    first, w = platform.pulse_weights(0.155, DT)
    assert first == -16 and w.sum() == pytest.approx(1.0, abs=1e-14)
    assert w[0] == pytest.approx(0.5 * 0.005**2 / 0.155**2, rel=1e-12)


def test_strapdown_moments_of_a_constant_rate():
    """Rolling at 0.05 rad/s: M_yy = int w sin^2(omega tau), rotation = omega^2 (0 about z)."""
    om = np.zeros((1000, 3))
    om[:, 0] = 0.05
    am = platform.strapdown_moments(om, DT, np.array([5.0]), T)
    tau = np.linspace(-T, T, 400001)
    w = (T - np.abs(tau)) / T**2
    expected = np.trapezoid(w * np.sin(0.05 * tau) ** 2, tau)
    # midpoint sampling of the 100 Hz intervals: 0.2 % of 1e-5 (1e-4 E on a 4600 E contrast)
    assert am.M[0, 1, 1] == pytest.approx(expected, rel=3e-3)
    assert np.trace(am.M[0]) == pytest.approx(1.0, abs=1e-14)
    assert am.rotation[0] == pytest.approx(0.05**2, rel=1e-12)
    om[:, 0] = 0.0
    om[:, 2] = 0.05  # yawing about the axis itself: no tilt, no centrifugal term
    am = platform.strapdown_moments(om, DT, np.array([5.0]), T)
    np.testing.assert_allclose(am.M[0], np.diag([0.0, 0.0, 1.0]), atol=1e-15)
    assert am.rotation[0] == 0.0


def test_at_rest_on_the_earth_it_measures_dgz_dz():
    """Earth-fixed and level, the gyros feel only omega_ie: Gamma_eff is the ideal dg_z/dz.

    The rotation term |omega_ie x k|^2 (2.7 E at 50 deg) and the gravitational tensor's
    Omega_ie^2 cancel exactly; what is left is the axis turning with the Earth within the
    pulses (omega_ie T ~ 1e-5 rad: far below 1e-6 E).
    """
    lat, lon, h = math.radians(50.0), math.radians(-2.0), 3000.0
    C_nb = np.eye(3)
    w_b = C_nb.T @ earth.earth_rate_n(lat)
    om = np.tile(w_b, (400, 1))
    am = platform.strapdown_moments(om, DT, np.array([2.0]), T)
    db = _NormalOnly()
    G_t = platform.tensor_parts(db, np.array([lat]), np.array([lon]), np.array([h]))
    dgz = db.evaluate(lat, lon, h).dgz_dz
    M_n = platform.project(am.M, C_nb[None])
    g_eff = platform.effective_gradient(G_t, dgz, M_n, am.rotation)
    assert am.rotation[0] / EOTVOS == pytest.approx(earth.OMEGA_E**2 * math.cos(lat) ** 2 / EOTVOS,
                                                    rel=1e-9)  # fmt: skip
    assert abs(g_eff[0] - dgz) / EOTVOS < 1e-6


def test_tilted_axis_against_gravitation_differenced_in_ecef():
    """<G_t + dgz split, k k'> = k' grad(gravitation) k, the latter by central differences.

    An independent route: the zonal gravitation in ECEF (no centrifugal part) differenced
    along the tilted axis over +-5 m; truncation ~ (5 m)^2 / 6 * 1.4e-18 s^-2/m^2 -> 1e-5 E.
    """
    db = _NormalOnly()
    lat, lon, h = math.radians(44.0), math.radians(6.5), 3200.0
    C_en = earth.C_en(lat, lon)
    r0 = earth.lla_to_ecef(np.array([[lat, lon, h]]))[0]
    for tilt_deg, az_deg in ((0.0, 0.0), (3.3, 0.0), (28.0, 90.0), (60.0, 210.0)):
        th, az = math.radians(tilt_deg), math.radians(az_deg)
        k_n = np.array([math.sin(th) * math.cos(az), math.sin(th) * math.sin(az), math.cos(th)])
        k_e = C_en @ k_n
        step = 5.0
        g_plus = earth.gravitation_e((r0 + step * k_e)[None])[0]
        g_minus = earth.gravitation_e((r0 - step * k_e)[None])[0]
        ref = k_e @ (g_plus - g_minus) / (2 * step)
        G_t = platform.tensor_parts(db, np.array([lat]), np.array([lon]), np.array([h]))
        dgz = db.evaluate(lat, lon, h).dgz_dz
        M_n = np.outer(k_n, k_n)[None]
        got = platform.effective_gradient(G_t, dgz, M_n, 0.0)[0]
        assert abs(got - ref) / EOTVOS < 1e-3, (tilt_deg, got / EOTVOS, ref / EOTVOS)


def test_standard_turn_term_sizes():
    """The module's table: a strapdown axis in a 3 deg/s coordinated turn at 100 m/s."""
    rate = math.radians(3.0)
    bank = math.atan(100.0 * rate / 9.81)
    assert math.degrees(bank) == pytest.approx(28.1, abs=0.1)
    # body rates of a steady turn: the turn rate about the vertical, seen in the banked body
    w_b = rate * np.array([0.0, math.sin(bank), math.cos(bank)])
    am = platform.strapdown_moments(np.tile(w_b, (400, 1)), DT, np.array([2.0]), T)
    assert am.rotation[0] / EOTVOS == pytest.approx(6.0e5, rel=0.02)
    db = _NormalOnly()
    lat, h = math.radians(45.0), 3000.0
    G_t = platform.tensor_parts(db, np.array([lat]), np.array([0.0]), np.array([h]))
    dgz = db.evaluate(lat, 0.0, h).dgz_dz
    C_nb = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(bank), -math.sin(bank)], [0.0, math.sin(bank),
         math.cos(bank)]]
    )  # fmt: skip
    tilt = platform.effective_gradient(G_t, dgz, platform.project(am.M, C_nb[None]), 0.0)[0]
    assert (tilt - dgz) / EOTVOS == pytest.approx(-1020.0, rel=0.03)


def _turn_rates(n: int, rng) -> np.ndarray:
    """Body rates of a gentle turn with a roll oscillation: rates of order 1-3 deg/s."""
    t = np.arange(n) * DT
    w = np.empty((n, 3))
    w[:, 0] = 0.02 * np.sin(2 * np.pi * t / 7.0)
    w[:, 1] = 0.01 + 0.005 * np.cos(2 * np.pi * t / 3.0)
    w[:, 2] = 0.03
    return w


def test_strapdown_prediction_statistics_match_its_stated_variance(paper):
    """The gyros' Table 1 errors: the estimator's rotation term is unbiased, its spread stated.

    Over 300 draws of the IMU's errors (static and white) on the same true rates, the error of
    the rotation term predicted from the measured rates has a mean within 4 standard errors of
    zero and a standard deviation within 15 % of the stated one (the white part; the static
    part is included in both).
    """
    rng = np.random.default_rng(7)
    n = 2000
    w_true = _turn_rates(n, rng)
    t_shot = np.arange(2.0, 19.0, 1.0)
    truth = platform.strapdown_moments(w_true, DT, t_shot, T)
    errs, stated = [], None
    f = np.zeros((n, 3))
    for _ in range(300):
        e = ImuErrors.draw(paper.ins, rng)
        _, w_meas = e.measure(f, w_true, rng)
        est = platform.strapdown_moments(w_meas, DT, t_shot, T, paper.ins)
        errs.append(est.rotation - truth.rotation)
        stated = est.rotation_var_shot
    errs = np.array(errs)
    sd = errs.std(axis=0)
    se = sd / math.sqrt(errs.shape[0])
    assert np.all(np.abs(errs.mean(axis=0)) < 4 * se + 1e-3 * EOTVOS)
    np.testing.assert_allclose(sd, np.sqrt(stated), rtol=0.15)
    # the estimators carry more: the static part shared with the neighbours (equivalent white)
    assert np.all(est.rotation_var >= est.rotation_var_shot - 1e-30)
    # the size: about 140 E per deg/s of rate across the axis (module notes)
    perp = np.degrees(np.hypot(w_true[:, 0], w_true[:, 1]).mean())
    assert np.sqrt(stated).mean() / EOTVOS / perp == pytest.approx(140.0, rel=0.35)


def test_static_gyro_errors_are_carried_as_shared(paper):
    """Shots that turn alike share the gyros' static errors: each carries the covariance it
    shares within STATIC_CORRELATION_S (k shots either side), so a steady turn's 2k + 1 shots
    weigh as one against that error; the shots near a record's ends share with fewer."""
    ins = paper.ins.__class__(**{**paper.ins.__dict__, "gyro_noise_urad_s_rthz": 0.0})
    k = int(platform.STATIC_CORRELATION_S)
    w = np.tile([0.0, 0.02, 0.04], ((2 * k + 300) * 100, 1))  # a steady turn's body rates
    t = np.arange(1.0, 2 * k + 250.0, 1.0)
    est = platform.strapdown_moments(w, DT, t, T, ins)
    mid = slice(k, t.size - k)
    np.testing.assert_allclose(est.rotation_var[mid], (2 * k + 1) * est.rotation_var_shot[mid],
                               rtol=1e-9)  # fmt: skip
    assert est.rotation_var[0] == pytest.approx((k + 1) * est.rotation_var_shot[0], rel=1e-9)


def test_gimballed_tilt_bias_and_variance():
    """A Rayleigh tilt: mean bias -(G_DD - G_h) tilt^2 (-15 E at 3.3 deg), sd equal to it."""
    db = _NormalOnly()
    m = 20000
    lat = np.full(m, math.radians(45.0))
    lla = np.stack([lat, np.zeros(m), np.full(m, 3000.0)], axis=1)
    v = np.zeros((m, 3))
    tilt = math.radians(3.3)
    am, drawn = platform.gimballed_truth_moments(lla, v, tilt, 1e-3, 1.0,
                                                 np.random.default_rng(3))  # fmt: skip
    assert np.sqrt(np.mean(np.sum(drawn**2, axis=1))) == pytest.approx(tilt, rel=0.02)
    G_t = platform.tensor_parts(db, lat[:1], lla[:1, 1], lla[:1, 2])
    dgz = db.evaluate(lat[0], 0.0, 3000.0).dgz_dz
    # the rotation term (the Earth's rate across the axis, at rest) cancels G_t's Omega_ie^2
    g_true = platform.effective_gradient(np.broadcast_to(G_t, (m, 3, 3)), dgz, am.M, am.rotation)
    err = (g_true - dgz) / EOTVOS
    assert err.mean() == pytest.approx(-15.3, rel=0.03)
    assert err.std() == pytest.approx(15.3, rel=0.05)
    model = platform.gimballed_model_moments(1, tilt, 1e-3, 1.0)
    pred = platform.effective_gradient(G_t, dgz, model.M, platform.level_rate_term(lla[:1], v[:1]))[
        0
    ]
    assert (pred - dgz) / EOTVOS == pytest.approx(err.mean(), abs=0.5)
    var = platform.tilt_variance(platform.full_tensor(G_t, dgz), model)[0]
    assert math.sqrt(var) / EOTVOS == pytest.approx(err.std(), rel=0.05)
    # correlated over shots: the equivalent-white inflation (1 + rho^2) / (1 - rho^2)
    slow = platform.gimballed_model_moments(1, tilt, 10.0, 1.0)
    rho2 = math.exp(-0.2)
    assert slow.tilt_white == pytest.approx((1 + rho2) / (1 - rho2))


def test_body_increments_and_earth_turn():
    om = np.zeros((300, 3))
    om[:, 2] = 0.1
    dC = platform.body_increments(om, DT, [0.0, 0.5], [1.0, 0.5])
    a = 0.1
    np.testing.assert_allclose(dC[0], [[math.cos(a), -math.sin(a), 0], [math.sin(a),
                                                                        math.cos(a), 0],
                                       [0, 0, 1]], atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(dC[1], np.eye(3), atol=0)
    E = platform.earth_turn(np.array([3600.0 * 24 * 0.0 + 1.0]))[0]
    assert E[1, 0] == pytest.approx(-math.sin(earth.OMEGA_E), rel=1e-9)
    with pytest.raises(ValueError, match="t_to must not precede"):
        platform.body_increments(om, DT, [1.0], [0.5])


def test_strapdown_moments_bad_input():
    with pytest.raises(ValueError, match="omega_ib_b: expected shape"):
        platform.strapdown_moments(np.zeros((5, 2)), DT, np.array([0.0]), T)
    with pytest.raises(ValueError, match="multiples of dt"):
        platform.strapdown_moments(np.zeros((50, 3)), DT, np.array([0.005]), T)
    with pytest.raises(ValueError, match="must be > 0"):
        platform.pulse_weights(0.0, DT)


def test_config_refuses_a_tilt_without_a_gimbal_and_unknown_mounts(paper):
    with pytest.raises(config.ScenarioError, match="tilt_deg"):
        config.load("gravfg/scenarios/liverpool_toulouse.toml", {"gradiometer.tilt_deg": 1.0})
    with pytest.raises(config.ScenarioError, match="'mount' = 'gimbal'"):
        config.load("gravfg/scenarios/liverpool_toulouse.toml", {"gradiometer.mount": "gimbal"})
    for sec in ("pf", "mpf", "smoother"):
        with pytest.raises(config.ScenarioError, match="'platform'"):
            config.load("gravfg/scenarios/liverpool_toulouse.toml", {f"{sec}.platform": "yes"})


def test_simulated_truth_on_the_level_route(paper):
    """On the paper's level route the mounts differ from the ideal by the transport term only.

    Gimballed without tilt: ``|omega_in,h|^2 - |omega_ie,h|^2`` exactly (0.5-0.7 E flying
    south); strapdown with the coordinated bank (-0.07 deg, 1.2 mrad): the same to 0.05 E (the
    bank's ``2 G_ED theta`` with G_ED ~ 4-12 E is 0.03 E, ``(G_EE - G_DD) theta^2`` 0.007 E).
    """
    from gravfg.maps import GravityDatabase
    from gravfg.runs.runner import simulate_flight

    db = GravityDatabase.from_config(paper.map)
    base = {"route.duration_s": 120.0, "world.attitude": "coordinated"}
    s_i = config.load("gravfg/scenarios/liverpool_toulouse.toml", base)
    t_i, _ = simulate_flight(s_i, 0, database=db)
    out = {}
    for mount in ("gimballed", "strapdown"):
        s = config.load("gravfg/scenarios/liverpool_toulouse.toml",
                        {**base, "gradiometer.mount": mount})  # fmt: skip
        truth, _ = simulate_flight(s, 0, database=db)
        out[mount] = (truth.shots.dphi - t_i.shots.dphi) / instrument.phase_scale(s.gradiometer)
    at = np.arange(1, 121)
    lvl = platform.level_rate_term(t_i.lla[at], t_i.v_n[at])
    ie = earth.earth_rate_n(t_i.lla[at, 0])
    expect = lvl - (ie[:, 0] ** 2 + ie[:, 1] ** 2)
    np.testing.assert_allclose(out["gimballed"], expect, atol=1e-4 * EOTVOS)
    assert 0.3 < np.mean(expect) / EOTVOS < 1.0
    np.testing.assert_allclose(out["strapdown"], expect, atol=0.05 * EOTVOS)
    assert np.max(np.abs(out["strapdown"] - expect)) > 1e-3 * EOTVOS  # the bank is felt


def test_bound_of_a_moving_axis(paper):
    """The PCRB with the axis: the ideal's on the level route without tilt, wider with it.

    A strapdown axis on the level route sees the ideal's field (to the transport term and the
    0.07 deg bank, which move dphi by 1e-4 rad) and its gyros' errors are small at 1e-4 rad/s:
    its bound agrees with the ideal's within 1 %; a gimbal's 3.3 deg residual tilt adds its
    variance and widens the smoothing bound.
    """
    from gravfg.analysis.bound import route_bound
    from gravfg.analysis.information import position_information
    from gravfg.maps import GravityDatabase
    from gravfg.runs.runner import simulate_flight

    db = GravityDatabase.from_config(paper.map)
    out = {}
    for mount, tilt in (("ideal", 0.0), ("strapdown", 0.0), ("gimballed", 3.3)):
        s = config.load("gravfg/scenarios/liverpool_toulouse.toml",
                        {"route.duration_s": 1200.0, "gradiometer.mount": mount,
                         "gradiometer.tilt_deg": tilt})  # fmt: skip
        truth, _ = simulate_flight(s, 0, database=db, gradiometer=False)
        out[(mount, tilt)] = route_bound(s, truth, db, world=False)["smoother_rms_m"]
    ideal = out[("ideal", 0.0)]
    assert out[("strapdown", 0.0)] == pytest.approx(ideal, rel=0.01)
    assert out[("gimballed", 3.3)] > 1.1 * ideal  # 117 -> 146 m over 1200 s
    # the one-period table of i(dphi) reproduces the ideal's local grid with no extra noise
    g = np.array([[1e-12, 2e-12], [3e-12, -1e-12]])
    dphi = np.array([0.577, 0.5771])
    a = position_information(g, dphi, paper.gradiometer)
    b = position_information(g, dphi + 6 * math.pi, paper.gradiometer, extra_var=np.zeros(2))
    np.testing.assert_allclose(b, a, rtol=2e-3)


def test_shot_variance_is_the_shots_own_part(paper):
    """The likelihood marginalises one shot's own prediction error: the strapdown's marginal
    rotation variance (not the equivalent white of the static errors it shares), the gimbal's
    one-shot tilt variance (not its correlation's inflation); the rest stays the candidates'."""
    from gravfg.types import SensorData, Shots

    rng = np.random.default_rng(4)
    x = np.concatenate([[math.radians(45.0), 0.0, 3000.0], [70.0, 70.0, 0.0], np.eye(3).ravel()])
    shots = Shots(t=np.arange(2.0, 30.0), s0=np.zeros(28), s1=np.zeros(28),
                  failed=np.zeros(28, bool))  # fmt: skip
    data = SensorData(
        dt=DT, f_ib_b=np.zeros((3200, 3)), omega_ib_b=_turn_rates(3200, rng), t_alt=np.zeros(0),
        alt_h=np.zeros(0), x0=x, shots=shots, x0_sigma=paper.alignment.sigmas,
    )  # fmt: skip
    for mount, tilt in (("strapdown", 0.0), ("gimballed", 3.3), ("gimballed", 0.0)):
        sc = config.load("gravfg/scenarios/liverpool_toulouse.toml",
                         {"gradiometer.mount": mount, "gradiometer.tilt_deg": tilt})  # fmt: skip
        axes = platform.ShotAxes(sc, data)
        for j in (0, 13, 27):
            own = axes.shot_variance(j, x)
            total = axes.candidates(j, x)[3]
            assert 0.0 <= own <= total * (1 + 1e-12)
            if mount == "strapdown":
                assert own == axes.moments.rotation_var_shot[j] > 0.0
            elif tilt > 0.0:
                assert own * axes.moments.tilt_white == pytest.approx(total, rel=1e-12)
            else:
                assert own == total == 0.0
