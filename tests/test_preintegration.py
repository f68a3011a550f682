"""The compiled preintegration and its hand-over against GTSAM's own sample-by-sample PIM.

The reference is :class:`gtsam.PreintegratedImuMeasurements` integrating every 100 Hz sample
(``integrateMeasurement``), on two sample sets: (a) the paper's straight and level flight
(simulated, Table 1 IMU errors) and (b) a manoeuvre built here (a 3 deg/s banked turn, a
climb, white IMU noise). The wrapper exposes no bias Jacobians, so GTSAM's are read from its
own ``predict``: on params without gravity and Earth rate, ``predict`` from the identity state
returns ``[exp(theta), p, v]`` of ``preintegrated() + H_a b_a + H_w b_w`` (TangentPreintegration
corrects linearly in the bias), so finite differences in the bias give ``H_a``, ``H_w`` exactly
up to rounding.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, N, V, X

from gravfg import config, earth
from gravfg.estimators.smoother import imu_model
from gravfg.estimators.smoother.imu_model import (
    ImuChain,
    ImuModelError,
    ImuNoise,
    make_params,
    mid_step_to_start,
    navstate_from_packed,
)
from gravfg.estimators.smoother.preintegration import (
    handed_over_pim,
    preintegrate,
    synthetic_path,
)
from gravfg.sim import sensors, trajectory
from gravfg.types import SensorData

STEPS = 500  # the shipped 5 s keyframes at 100 Hz
DURATION_S = 60.0

#: Rounding tolerances (measured: under 3e-15, 4e-15, 6e-14, 6e-15 and 5e-7 sigma, 1e-12).
#: zeta: 1e-13 of its largest component, i.e. 12 pm on the 122 m a level 5 s integrates.
ZETA_RTOL = 1e-13
#: Covariances: 1e-12 in correlation units, |dP_ij| <= 1e-12 sqrt(P_ii P_jj).
COV_RTOL = 1e-12
#: Bias Jacobians: 1e-11 of each block's largest entry (finite differences in the bias).
H_RTOL = 1e-11
#: Factor errors at zero bias, whitened: 1e-5 of a sigma. The error's position part is a
#: difference of ECEF positions (5e6 m, rounding 1e-9 m) over a sigma of about 1 mm, so
#: rounding alone is about 1e-6 sigma (measured 5e-7 level, 3e-9 turning).
FACTOR_ATOL = 1e-5
#: The state Jacobians (whitened) at zero bias: 1e-10 of their largest entry.
JACOBIAN_RTOL = 1e-10

#: The synthetic path's bias Jacobians differ from the flown path's (module doc, Bias
#: Jacobians). Measured at a 3-sigma Table 1 bias (31.6 micro-g and 0.05 micro-rad/s per
#: axis, all axes at once): the whitened factor error moves by 1.9e-3 sigma level, 3.4e-3
#: sigma turning; the bias Jacobians by 6.5e-4 and 1.2e-3 sigma per bias sigma. The bounds
#: are twice that.
BIAS_SHIFT_SIGMAS = {"level": 0.004, "turn": 0.007}
BIAS_JACOBIAN_SIGMAS = {"level": 0.0013, "turn": 0.0024}


# ------------------------------------------------------------------ sample sets
@pytest.fixture(scope="module")
def level():
    """The paper's level flight, 60 s with Table 1 IMU errors."""
    s = config.load("liverpool_toulouse").with_overrides({"route.duration_s": DURATION_S})
    truth = trajectory.generate(s.route, s.ins)
    data = sensors.simulate(s, truth, 0)
    noise = ImuNoise.from_config(s.ins, float(earth.normal_gravity(data.x0[0], data.x0[2])))
    return data, noise


def _turn_samples(data: SensorData, seed: int = 7) -> SensorData:
    """A 3 deg/s turn banked 30 deg, a climb entered at 0.5 deg/s of pitch, white noise."""
    rng = np.random.default_rng(seed)
    n = data.f_ib_b.shape[0]
    t = np.arange(n) * data.dt
    g = 9.81
    psi_dot = np.radians(3.0)
    bank = np.radians(30.0) * np.minimum(t / 10.0, 1.0)  # rolled in over 10 s
    roll_rate = np.where(t < 10.0, np.radians(3.0), 0.0)
    pitch_rate = np.where((t > 20.0) & (t < 30.0), np.radians(0.5), 0.0)
    w = np.stack([roll_rate, psi_dot * np.sin(bank) + pitch_rate, psi_dot * np.cos(bank)], axis=1)
    f = np.stack(
        [0.3 * np.sin(0.2 * t), 0.05 * np.cos(0.7 * t), -g / np.cos(bank) - 200.0 * pitch_rate],
        axis=1,
    )
    f += rng.normal(scale=1e-3, size=f.shape)  # white noise, far above Table 1's
    w += rng.normal(scale=1e-4, size=w.shape)
    return dataclasses.replace(data, f_ib_b=f, omega_ib_b=w)


@pytest.fixture(scope="module")
def turn(level):
    data, noise = level
    return _turn_samples(data), noise


@pytest.fixture(params=["level", "turn"])
def samples(request):
    data, noise = request.getfixturevalue(request.param)
    return request.param, data, noise


# ------------------------------------------------------------------ GTSAM's reference
def _bare_params(noise: ImuNoise) -> gtsam.PreintegrationParams:
    """The chain's covariances, no gravity, no Earth rate (``predict`` returns ``zeta``)."""
    p = make_params(np.zeros(3), noise)
    p.setOmegaCoriolis(np.zeros(3))
    return p


def _samples(data: SensorData) -> tuple[np.ndarray, np.ndarray]:
    m = (data.f_ib_b.shape[0] // STEPS) * STEPS
    w = np.asarray(data.omega_ib_b[:m], float)
    return mid_step_to_start(np.asarray(data.f_ib_b[:m], float), w, data.dt), w


def _reference_pim(params, f, w, dt, k: int) -> gtsam.PreintegratedImuMeasurements:
    pim = gtsam.PreintegratedImuMeasurements(params)
    for i in range(k * STEPS, (k + 1) * STEPS):
        pim.integrateMeasurement(f[i], w[i], dt)
    return pim


def _gtsam_jacobians(pim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``zeta``, ``H_a``, ``H_w`` of a PIM on :func:`_bare_params`, from GTSAM's ``predict``."""

    def zeta(b):
        st = pim.predict(gtsam.NavState(), gtsam.imuBias.ConstantBias(b[:3], b[3:]))
        return np.r_[gtsam.Rot3.Logmap(st.attitude()), st.position(), st.velocity()]

    z0 = zeta(np.zeros(6))
    h = np.empty((9, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1.0 if j < 3 else 1e-3  # exact: linear in b (|theta| stays below pi)
        h[:, j] = (zeta(e) - z0) / e[j]
    return z0, h[:, :3], h[:, 3:]


def _rel(a, b) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def _cov_rel(a, b) -> float:
    s = np.sqrt(np.diag(b))
    return float(np.max(np.abs(a - b) / np.outer(s, s)))


@pytest.fixture(scope="module")
def compiled():
    """``preintegrate`` and the references per sample set, computed once."""
    out = {}

    def get(name, data, noise):
        if name not in out:
            f, w = _samples(data)
            p = _bare_params(noise)
            pre = preintegrate(
                f,
                w,
                data.dt,
                STEPS,
                p.getAccelerometerCovariance(),
                p.getGyroscopeCovariance(),
                p.getIntegrationCovariance(),
            )
            refs = [_reference_pim(p, f, w, data.dt, k) for k in range(pre.cov.shape[0])]
            out[name] = (p, pre, refs)
        return out[name]

    return get


# ------------------------------------------------------------------ the compiled kernel
def test_compiled_preintegration_is_gtsams_to_rounding(samples, compiled):
    name, data, noise = samples
    _, pre, refs = compiled(name, data, noise)
    worst = np.zeros(4)
    for k, ref in enumerate(refs):
        z, ha, hw = _gtsam_jacobians(ref)
        assert np.allclose(z, ref.preintegrated(), rtol=0, atol=1e-13 * np.max(np.abs(z)))
        e = [
            _rel(pre.preintegrated[k], ref.preintegrated()),
            _cov_rel(pre.cov[k], ref.preintMeasCov()),
            _rel(pre.h_acc[k], ha),
            _rel(pre.h_gyro[k], hw),
        ]
        worst = np.maximum(worst, e)
    print(f"{name}: zeta, cov, H_a, H_w", " ".join(f"{e:.1e}" for e in worst))
    assert worst[0] < ZETA_RTOL
    assert worst[1] < COV_RTOL
    assert worst[2] < H_RTOL and worst[3] < H_RTOL


def test_the_turn_is_a_manoeuvre(turn, compiled):
    """Sample set (b) rotates (15 deg per interval in the turn), unlike the level flight."""
    data, noise = turn
    _, pre, _ = compiled("turn", data, noise)
    assert np.degrees(np.max(np.linalg.norm(pre.preintegrated[:, :3], axis=1))) > 14.0


def test_handed_over_pim_lands_on_zeta(samples, compiled):
    name, data, noise = samples
    p, pre, refs = compiled(name, data, noise)
    acc, omega, dts = synthetic_path(pre, STEPS * data.dt)
    assert dts.size <= 26 and dts.sum() == pytest.approx(STEPS * data.dt, rel=1e-15)
    worst = 0.0
    for k, ref in enumerate(refs):
        pim = handed_over_pim(p, acc[k], omega[k], dts)
        assert pim.deltaTij() == pytest.approx(ref.deltaTij(), rel=1e-14)
        worst = max(worst, _rel(pim.preintegrated(), ref.preintegrated()))
    print(f"{name}: handed-over zeta {worst:.1e}")
    assert worst < ZETA_RTOL


# ------------------------------------------------------------------ the chain's factors
def _chain_and_refs(data, noise):
    """The chain and, on the *same* params objects, GTSAM's sample-by-sample PIMs."""
    imu_model._LAST_CHAIN.clear()
    chain = ImuChain(data, noise, STEPS * data.dt)
    f, w = _samples(data)
    refs = [_reference_pim(chain.params[k], f, w, data.dt, k) for k in range(chain.n - 1)]
    r0 = navstate_from_packed(data.x0).position()
    chain.anchor(np.array([r0] * chain.n))
    return chain, refs


def _values(chain, refs, k: int, bias: gtsam.imuBias.ConstantBias, seed: int = 3):
    """States at ``k``, ``k + 1``: the reference prediction, perturbed by about a sigma."""
    rng = np.random.default_rng(seed + k)
    st0 = gtsam.NavState(
        gtsam.Rot3.Ypr(0.3, 0.02, -0.01), np.array([4.2e6, 1.6e5, 4.8e6]), np.r_[150.0, 20.0, 1.0]
    )
    st1 = refs[k].predict(st0, bias)
    sig = np.sqrt(np.diag(refs[k].preintMeasCov()))
    st1 = st1.retract(rng.normal(size=9) * sig)
    vals = gtsam.Values()
    vals.insert(X(k), st0.pose())
    vals.insert(V(k), st0.velocity())
    vals.insert(X(k + 1), st1.pose())
    vals.insert(V(k + 1), st1.velocity())
    vals.insert(N(k), st0)
    vals.insert(N(k + 1), st1)
    vals.insert(B(k), bias)
    return vals


def _pairs(chain, refs, k):
    """(chain's factor, GTSAM's factor, state-key count) for ImuFactor and ImuFactor2."""
    return [
        (chain.factor(k), gtsam.ImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), refs[k]), 4),
        (chain.navstate_factor(k), gtsam.ImuFactor2(N(k), N(k + 1), B(k), refs[k]), 2),
    ]


def _whitened(fac, vals):
    """Whitened error and Jacobian blocks (per key) of a factor at ``vals``."""
    jf = fac.linearize(vals)
    a = jf.jacobian()[0]
    b = jf.jacobian()[1]
    return b, a


def _bias(noise: ImuNoise, scale: float) -> gtsam.imuBias.ConstantBias:
    return gtsam.imuBias.ConstantBias(scale * noise.accel_bias_sigma, scale * noise.gyro_bias_sigma)


@pytest.fixture(scope="module")
def chains():
    out = {}

    def get(name, data, noise):
        if name not in out:
            out[name] = _chain_and_refs(data, noise)
        return out[name]

    yield get
    imu_model._LAST_CHAIN.clear()


def test_noise_model_is_the_exact_covariance(samples, chains):
    """Each factor's noise model is the one GTSAM gives the sample-by-sample PIM's factor
    (GTSAM 4.3: ``residualCovariance()``, ``preintMeasCov()`` carried to the error's
    coordinates and the rotating frame), not the synthetic path's."""
    name, data, noise = samples
    chain, refs = chains(name, data, noise)
    worst = 0.0
    for k in range(chain.n - 1):
        rc = refs[k].residualCovariance()
        synthetic = gtsam.ImuFactor2(N(k), N(k + 1), B(k), chain.pims[k]).noiseModel()
        assert _cov_rel(synthetic.covariance(), rc) > 1e3 * COV_RTOL  # it would differ
        for fac, ref, _ in _pairs(chain, refs, k):
            assert _cov_rel(ref.noiseModel().covariance(), rc) < COV_RTOL
            worst = max(worst, _cov_rel(fac.noiseModel().covariance(), rc))
    print(f"{name}: noise model vs GTSAM's factor's {worst:.1e} (correlation units)")
    assert worst < COV_RTOL


def test_factors_at_zero_bias_are_gtsams_to_rounding(samples, chains):
    """Error and every Jacobian, whitened: the state ones and, at zero bias, the bias ones
    too only within the synthetic path's bias-Jacobian difference (next test)."""
    name, data, noise = samples
    chain, refs = chains(name, data, noise)
    worst_err = worst_state = 0.0
    for k in range(chain.n - 1):
        vals = _values(chain, refs, k, gtsam.imuBias.ConstantBias())
        for fac, ref, n_state in _pairs(chain, refs, k):
            assert type(fac) is type(ref)
            assert fac.keys() == ref.keys()
            e1, a1 = _whitened(fac, vals)
            e0, a0 = _whitened(ref, vals)
            assert np.max(np.abs(e0)) > 0.1  # the states are off the prediction
            worst_err = max(worst_err, np.max(np.abs(e1 - e0)))
            cols = a0.shape[1] - 6  # the bias block is the last 6 columns
            assert cols == 18 and len(fac.keys()) == n_state + 1
            worst_state = max(worst_state, _rel(a1[:, :cols], a0[:, :cols]))
    print(f"{name}: whitened error {worst_err:.1e} sigma, state Jacobians {worst_state:.1e}")
    assert worst_err < FACTOR_ATOL
    assert worst_state < JACOBIAN_RTOL


def test_factors_at_a_3_sigma_bias_within_the_stated_bound(samples, chains):
    """At a 3-sigma Table 1 bias (both sensors, every axis) the error moves by the synthetic
    path's bias-Jacobian difference times the bias: within :data:`BIAS_SHIFT_SIGMAS`."""
    name, data, noise = samples
    chain, refs = chains(name, data, noise)
    bias = _bias(noise, 3.0)
    worst_err = worst_bias_jac = 0.0
    for k in range(chain.n - 1):
        vals = _values(chain, refs, k, bias)
        for fac, ref, _ in _pairs(chain, refs, k):
            e1, a1 = _whitened(fac, vals)
            e0, a0 = _whitened(ref, vals)
            worst_err = max(worst_err, np.max(np.abs(e1 - e0)))
            # the bias block's change over the bias is the error's: per sigma of each bias
            sig = np.r_[noise.accel_bias_sigma, noise.gyro_bias_sigma]
            worst_bias_jac = max(worst_bias_jac, np.max(np.abs((a1[:, -6:] - a0[:, -6:]) * sig)))
    print(
        f"{name}: at 3 sigma bias whitened error {worst_err:.2e} sigma, bias Jacobian "
        f"{worst_bias_jac:.2e} sigma per bias sigma"
    )
    assert worst_err < BIAS_SHIFT_SIGMAS[name]
    assert worst_bias_jac < BIAS_JACOBIAN_SIGMAS[name]


def test_anchoring_moves_the_built_factors_gravity_as_gtsams(level, chains):
    """A factor built, then re-anchored: its error changes exactly as that of GTSAM's
    sample-by-sample factor on the same params object."""
    data, noise = level
    chain, refs = chains("level", data, noise)
    k = 3
    vals = _values(chain, refs, k, gtsam.imuBias.ConstantBias())
    pairs = _pairs(chain, refs, k)
    before = [(f.unwhitenedError(vals), r.unwhitenedError(vals)) for f, r, _ in pairs]
    r0 = navstate_from_packed(data.x0).position()
    chain.anchor(np.array([r0 * 1.001] * chain.n))  # 6 km up: gravity 2 mm/s^2 weaker
    assert np.linalg.norm(chain.params[k].n_gravity - earth.gravitation_e(r0 * 1.001)) == 0.0
    after = [(f.unwhitenedError(vals), r.unwhitenedError(vals)) for f, r, _ in pairs]
    for (f0, r0_), (f1, r1) in zip(before, after, strict=True):
        d_ref = r1 - r0_
        assert np.max(np.abs(d_ref[3:])) > 1e-3  # metres and m/s: the anchoring is visible
        assert np.allclose(f1 - f0, d_ref, rtol=1e-9, atol=1e-10)
    chain.anchor(np.array([r0] * chain.n))


def test_chain_shares_its_intervals_and_noise_models(level):
    data, noise = level
    imu_model._LAST_CHAIN.clear()
    a = ImuChain(data, noise, STEPS * data.dt)
    b = ImuChain(data, noise, STEPS * data.dt, n_keyframes=5)
    assert b.pims[0] is a.pims[0] and b.params[3] is a.params[3]
    assert b.noise_models[2] is a.noise_models[2] and len(b.noise_models) == 4
    imu_model._LAST_CHAIN.clear()


# ------------------------------------------------------------------ bad input
def _ok():
    rng = np.random.default_rng(0)
    return rng.normal(size=(200, 3)), rng.normal(size=(200, 3)) * 1e-2, np.eye(3) * 1e-6


@pytest.mark.parametrize(
    "change,match",
    [
        ({"f_b": np.zeros((200, 2))}, r"f_b \(200, 2\)"),
        ({"omega_b": np.zeros((100, 3))}, r"omega_b \(100, 3\)"),
        ({"steps": 300}, "steps = 300: expected a divisor of the 200 samples"),
        ({"steps": 0}, "steps = 0"),
        ({"dt": 0.0}, r"dt = 0.0: expected a sample interval > 0 s"),
        ({"dt": -0.01}, "dt = -0.01"),
        ({"dt": float("nan")}, "dt = nan"),
        ({"knots": 3}, "knots = 3: expected a divisor of steps = 100"),
        ({"gyro_cov": np.eye(2)}, r"gyro_cov has shape \(2, 2\)"),
        ({"accel_cov": np.full((3, 3), np.inf)}, "accel_cov: non-finite"),
        ({"f_b": "nan"}, r"f_b: non-finite sample at index 17"),
        ({"omega_b": "inf"}, r"omega_b: non-finite sample at index 17"),
    ],
)
def test_bad_input_is_refused_naming_what(change, match):
    f, w, q = _ok()
    kw = {"f_b": f, "omega_b": w, "dt": 0.01, "steps": 100, "accel_cov": q, "gyro_cov": q,
          "integration_cov": q}  # fmt: skip
    for key in ("f_b", "omega_b"):
        if isinstance(change.get(key), str):
            bad = kw[key].copy()
            bad[17, 1] = float(change.pop(key))
            kw[key] = bad
    kw.update(change)
    with pytest.raises(ValueError, match=match):
        preintegrate(**kw)


def test_synthetic_path_refuses_a_bad_interval(level, compiled):
    data, noise = level
    _, pre, _ = compiled("level", data, noise)
    for bad in (0.0, -5.0, float("nan")):
        with pytest.raises(ValueError, match="interval"):
            synthetic_path(pre, bad)


def test_handed_over_pim_refuses_mismatched_steps(level):
    _, noise = level
    p = _bare_params(noise)
    with pytest.raises(ValueError, match=r"acc \(3, 3\), omega \(4, 3\), dts \(4,\)"):
        handed_over_pim(p, np.zeros((3, 3)), np.zeros((4, 3)), np.ones(4))


def test_chain_refuses_non_finite_samples(level):
    data, noise = level
    f = data.f_ib_b.copy()
    f[1234, 2] = np.nan
    bad = dataclasses.replace(data, f_ib_b=f)
    imu_model._LAST_CHAIN.clear()
    with pytest.raises(ImuModelError, match="non-finite IMU samples"):
        ImuChain(bad, noise, STEPS * data.dt)
