"""IMU preintegration in ECEF: error-free samples chained through the factors give the truth."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gravfg import config, earth
from gravfg.earth import geodesy
from gravfg.estimators.smoother.imu_model import (
    OMEGA_IE_E,
    ImuChain,
    ImuModelError,
    ImuNoise,
    make_params,
    navstate_from_packed,
)
from gravfg.sim import sensors, trajectory
from gravfg.sim.imu import ERROR_FREE_OVERRIDES

ERROR_FREE = ERROR_FREE_OVERRIDES


@pytest.fixture(scope="module")
def flight():
    s = config.load("liverpool_toulouse").with_overrides({"route.duration_s": 1000.0, **ERROR_FREE})
    truth = trajectory.generate(s.route, s.ins)
    data = sensors.simulate(s, truth, 0)
    return s, truth, data


def _noise(s, data):
    """The smoother's noise model, bias priors at normal gravity at the start (as Problem)."""
    return ImuNoise.from_config(s.ins, float(earth.normal_gravity(data.x0[0], data.x0[2])))


def _horizontal_error(states, truth):
    r = np.array([st.position() for st in states])
    lla = earth.ecef_to_lla(r)
    return np.hypot(*geodesy.horizontal_error_ne(lla, truth.lla[: len(states)]).T)


def test_error_free_imu_samples_are_the_truth(flight):
    _, truth, data = flight
    assert np.array_equal(data.f_ib_b, truth.f_ib_b)
    assert np.array_equal(data.omega_ib_b, truth.omega_ib_b)


def test_ecef_preintegration_reproduces_truth_over_1000_s(flight):
    s, truth, data = flight
    chain = ImuChain(data, _noise(s, data), 1.0)
    states = chain.predict(navstate_from_packed(data.x0))
    err = _horizontal_error(states, truth)
    print(f"ECEF chain: horizontal error {err[100]:.3f} m at 100 s, {err[-1]:.3f} m at 1000 s")
    assert err.max() < 1.0
    # the truth's velocity is matched too (ECEF, Earth-relative)
    v_true = np.einsum("ij,j->i", earth.C_en(truth.lla[-1, 0], truth.lla[-1, 1]), truth.v_n[-1])
    assert np.linalg.norm(states[-1].velocity() - v_true) < 0.01


def _flat_chain(data, truth, noise, coriolis: bool, constant_gravity: bool, n: int):
    """The shortcuts: one gravity vector (gravity incl. centrifugal) and/or no Earth rate."""
    st = navstate_from_packed(data.x0)
    r0 = st.position()
    g_const = earth.gravitation_e(r0) + earth.OMEGA_E**2 * np.array([r0[0], r0[1], 0.0])
    out = [st]
    for k in range(n - 1):
        if constant_gravity:
            g = g_const
        else:
            mid = st.position() + 0.5 * st.velocity()
            g = earth.gravitation_e(mid) + earth.OMEGA_E**2 * np.array([mid[0], mid[1], 0.0])
        p = make_params(g, noise)
        if not coriolis:
            p.setOmegaCoriolis(np.zeros(3))
        pim = gtsam.PreintegratedImuMeasurements(p)
        for i in range(k * 100, (k + 1) * 100):
            pim.integrateMeasurement(data.f_ib_b[i], data.omega_ib_b[i], data.dt)
        st = pim.predict(st, gtsam.imuBias.ConstantBias())
        out.append(st)
    return out


def test_flat_frame_shortcuts_visibly_fail(flight):
    s, truth, data = flight
    noise = _noise(s, data)
    n = 601
    const_g = _horizontal_error(_flat_chain(data, truth, noise, True, True, n), truth)
    no_rate = _horizontal_error(_flat_chain(data, truth, noise, False, False, n), truth)
    print(
        f"after 600 s: constant gravity vector {const_g[-1]:.0f} m, "
        f"no Earth rate {no_rate[-1]:.0f} m horizontal error"
    )
    assert const_g[-1] > 1000.0
    assert no_rate[-1] > 1000.0


def test_gtsam_adds_the_centrifugal_term():
    """A body at rest on the rotating Earth measures f = -(gravitation + centrifugal)."""
    r = earth.lla_to_ecef(np.array([np.radians(48.0), np.radians(2.0), 3000.0]))
    grav = earth.gravitation_e(r)
    centrifugal = earth.OMEGA_E**2 * np.array([r[0], r[1], 0.0])
    p = make_params(grav, ImuNoise(1e-4, 1e-6, 1e-4, 1e-7))
    pim = gtsam.PreintegratedImuMeasurements(p)
    # body axes = ECEF axes, rotating with the Earth
    for _ in range(100):
        pim.integrateMeasurement(-(grav + centrifugal), OMEGA_IE_E, 0.01)
    st = pim.predict(gtsam.NavState(gtsam.Rot3(), r, np.zeros(3)), gtsam.imuBias.ConstantBias())
    assert np.linalg.norm(st.position() - r) < 1e-4  # 1.6 cm if centrifugal were missing
    assert np.linalg.norm(st.velocity()) < 1e-4


def test_reanchoring_changes_built_factors_gravity(flight):
    s, _, data = flight
    chain = ImuChain(data, _noise(s, data), 1.0, n_keyframes=3)
    f = chain.factor(0)
    r = np.array([navstate_from_packed(data.x0).position()] * 3)
    chain.anchor(r)
    g1 = np.array(
        f.preintegratedMeasurements()
        .predict(gtsam.NavState(), gtsam.imuBias.ConstantBias())
        .velocity()
    )
    chain.anchor(r * 1.01)
    g2 = np.array(
        f.preintegratedMeasurements()
        .predict(gtsam.NavState(), gtsam.imuBias.ConstantBias())
        .velocity()
    )
    assert np.linalg.norm(g1 - g2) > 0.1


def test_bad_keyframe_interval_raises(flight):
    s, _, data = flight
    with pytest.raises(ImuModelError, match="keyframe_interval_s"):
        ImuChain(data, _noise(s, data), 0.015)


# ------------------------------------------------------- one preintegration for both smoothers
SHARED_S = 200.0  # a short flight: the claim is exact equality, not accuracy


@pytest.fixture(scope="module")
def shared_flight():
    from gravfg.maps import default_database
    from gravfg.runs.runner import simulate_flight

    s = config.load("liverpool_toulouse", {"route.duration_s": SHARED_S})
    db = default_database()
    _, data = simulate_flight(s, 0, db)
    return s, db, data


def _run_counting(s, db, data, estimators, monkeypatch):
    """``run_estimators`` outputs of ``estimators`` and how many chains were preintegrated."""
    from gravfg.estimators import registry
    from gravfg.estimators.smoother import imu_model

    calls = []
    real = imu_model.mid_step_to_start  # called once per chain preintegrated

    def counting(*a, **kw):
        calls.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(imu_model, "mid_step_to_start", counting)
    out = registry.run_estimators(s, data, estimators, db, flight_index=0)
    return {k: v[0] for k, v in out.items()}, len(calls)


def _forget_last_runs():
    """A flight run alone: no PF run, priors or chain cached from another."""
    from gravfg.estimators.smoother import imu_model, priors

    for cache in (priors._LAST_RUN, priors._LAST_PRIORS, getattr(imu_model, "_LAST_CHAIN", [])):
        cache.clear()


def _assert_same_estimate(a, b, name):
    assert np.array_equal(a.t, b.t), name
    assert np.array_equal(a.lla, b.lla), name
    assert np.array_equal(a.cov_ne, b.cov_ne, equal_nan=True), name
    timings = ("update_ms", "marginalise_ms")  # wall times, not the computation
    assert sorted(a.extra) == sorted(b.extra), name
    for k in a.extra:
        if k not in timings:
            assert np.array_equal(a.extra[k], b.extra[k], equal_nan=True), (name, k)


def test_default_batch_keyframes_are_the_online_ones():
    """Every shipped scenario's batch runs on the online smoother's keyframes (one shared
    preintegration); 1 s keyframes stay a setting."""
    names = sorted(p.stem for p in config.SCENARIO_DIR.glob("*.toml"))
    assert "liverpool_toulouse_realistic" in names and "cold_start" in names
    for name in names:
        sm = config.load(name).smoother
        assert sm.keyframe_interval_s == sm.online_keyframe_interval_s == 5.0, name
    one = config.load("liverpool_toulouse", {"smoother.keyframe_interval_s": 1.0})
    assert one.smoother.keyframe_interval_s == 1.0


@pytest.mark.parametrize("first,second", [("batch", "isam2"), ("isam2", "batch")])
def test_second_smoother_shares_the_chain_and_is_bit_for_bit_alone(
    shared_flight, monkeypatch, first, second
):
    """The flight's second smoother reuses the first one's preintegrated intervals, whose
    gravity the first left at its own solution, and its output is the same as run alone
    (each smoother sets every interval's gravity before reading it)."""
    from gravfg.estimators.smoother import imu_model

    s, db, data = shared_flight
    _forget_last_runs()
    alone, n_alone = _run_counting(s, db, data, [second], monkeypatch)
    assert n_alone == 1
    _forget_last_runs()
    both, n_both = _run_counting(s, db, data, [first, second], monkeypatch)
    assert n_both == 1, "the second smoother preintegrated its own chain"
    # the first smoother left its gravity in the shared intervals
    assert np.any(imu_model._LAST_CHAIN[0][2][0].n_gravity != 0.0)
    _assert_same_estimate(alone[second], both[second], second)
    _forget_last_runs()


def test_online_keyframes_off_the_batch_ones_are_refused_with_the_way_out():
    """``--set smoother.online_keyframe_interval_s=1`` (valid while the batch's keyframes were
    1 s) is refused naming both settings that would work; with 1 s batch keyframes it runs."""
    import subprocess
    import sys

    argv = [sys.executable, "-m", "gravfg.cli", "validate", "liverpool_toulouse", "--set",
            "smoother.online_keyframe_interval_s=1"]  # fmt: skip
    bad = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2
    assert "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert "key 'online_keyframe_interval_s' = 1.0" in bad.stderr
    assert "online_keyframe_interval_s = 5.0 or keyframe_interval_s = 1.0" in bad.stderr
    one = {"smoother.online_keyframe_interval_s": 1.0, "smoother.keyframe_interval_s": 1.0}
    assert config.load("liverpool_toulouse", one).smoother.online_keyframe_interval_s == 1.0
