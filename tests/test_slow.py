"""Slow tier: the README's claims that CI never checks (``python -m pytest -m slow``).

Every threshold below is grounded in a measurement on this 2-core machine (the tree before the
restructure, 6c4d303, whose numbers the move kept); the measured value is quoted next to each
assertion, with why the tolerance is what it is. Runtimes (measured): the module fixture of
five full flights ~2 min, the whole file ~10-12 min with the three iSAM2 full flights (target
< 1 h).

"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from gravfg import config
from gravfg.analysis import metrics
from gravfg.analysis.bound import route_bound
from gravfg.earth import horizontal_error_ne
from gravfg.estimators.pf import run_pf
from gravfg.estimators.registry import run_estimators
from gravfg.estimators.smoother import run_batch, solve
from gravfg.runs.runner import simulate_flight
from gravfg.sim.trajectory import generate
from gravfg.streams import flight_streams

pytestmark = pytest.mark.slow

N_FLIGHTS = 5  # full flights for the bound ratio and the NEES band (README: 20 flights, 15 min)
ISAM2_FLIGHTS = 3  # full iSAM2 flights (~80 s each)


# ------------------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def scen():
    return config.load("liverpool_toulouse")


def _err(est, truth):
    """North/east error of an estimate against the truth on the estimate's epochs, m."""
    return horizontal_error_ne(est.lla, truth.lla[: est.lla.shape[0]])


def _rms(est, truth) -> float:
    return float(np.sqrt(np.mean(np.sum(_err(est, truth) ** 2, -1))))


def _nees(est, truth) -> np.ndarray:
    """Per-epoch NEES (epoch 0, the perfectly known start, left out)."""
    return metrics.nees(_err(est, truth)[1:], est.cov_ne[1:])


@pytest.fixture(scope="module")
def full_flights(scen, db):
    """Flights 0..4 of the paper's full 11,372 s route: PF and batch smoother.

    Measured: 3 s simulation (truth cached after the first), PF 2.8 s, batch 16-19 s per
    flight; 6 s truth + 3.6 s bound once: ~110 s in all.
    """
    truth = generate(scen.route, scen.ins)
    bound = route_bound(scen, truth, db)
    out = {"truth": truth, "bound": bound, "flights": []}
    for f in range(N_FLIGHTS):
        _, data = simulate_flight(scen, f, db)
        res = run_estimators(scen, data, ["pf", "batch"], db, flight_index=f)
        pf, batch = res["pf"][0], res["batch"][0]
        out["flights"].append(
            {
                "err2": np.sum(_err(batch, truth) ** 2, -1),
                "nees": _nees(batch, truth),
                "sigma2": batch.cov_ne[:, 0, 0] + batch.cov_ne[:, 1, 1],
                "fallback": batch.extra["fallback"],
                "pf_rms": _rms(pf, truth),
                "batch_rms": _rms(batch, truth),
            }
        )
        if f == 0:
            out["data0"] = data  # for the prior-inflation test (one full flight, ~60 MB)
            out["batch0"] = batch
    return out


# --------------------------------------------------- 1. batch within 1.2 x the smoothing bound
@pytest.mark.slow
def test_full_route_batch_within_1p2_of_smoothing_bound(full_flights):
    """README: on the full route the batch smoother's RMS equals the smoothing PCRB (1.00 over
    20 flights; the goal: within 1.5 x; this tier: 1.2 x over 5 flights).

    Measured (flights 0-4, 1 s keyframes): per-flight RMS / bound 1.10, 0.80, 0.87, 0.66, 1.42;
    pooled 1.008; with the default 5 s keyframes pooled 1.006 (191.1 m).
    Per-flight ratios scatter with sd ~0.3 (the error is correlated over tens of minutes, a
    3-h flight holds only a few independent samples), so the pooled 5-flight ratio of an
    efficient smoother has sd ~0.14: 1.2 is ~1.4 sd above 1.0, and the lower limit 0.75
    (a PCRB is a lower bound on the MSE) ~1.8 sd below. The seeds are fixed, so the test is
    deterministic; a 20 % loss of accuracy fails it.

    Tighter, and with little sampling noise: the smoother's own marginal sigma (RMS along
    the route) must equal the bound within 5 % on every flight (measured 0.991-1.012): the
    README's "its own marginal sigma / its bound = 0.99".
    """
    fl = full_flights["flights"]
    b = full_flights["bound"]["smoother_rms_m"]
    assert b == pytest.approx(189.9, rel=0.02)  # README: smoothing bound 190 m
    pooled = float(np.sqrt(np.mean([f["err2"] for f in fl])))
    ratio = pooled / b
    print(f"batch pooled RMS {pooled:.1f} m = {ratio:.3f} x smoothing bound {b:.1f} m")
    assert 0.75 <= ratio <= 1.2
    for k, f in enumerate(fl):
        assert not f["fallback"].any(), k
        s = float(np.sqrt(np.mean(f["sigma2"]))) / b
        assert 0.95 <= s <= 1.05, (k, s)
    # README: batch RMS / PF RMS = 0.25 (target <= 0.5). Measured 0.27 over flights 0-4.
    rb = np.mean([f["batch_rms"] for f in fl]) / np.mean([f["pf_rms"] for f in fl])
    assert rb <= 0.5, rb


# ------------------------------------------------------------ 2. NEES band over five flights
@pytest.mark.slow
def test_batch_nees_band_over_five_flights(full_flights):
    """README: batch mean NEES 1.80 over 20 flights, inside the target [1, 4].

    The NEES averaged over N = 5 runs is chi2(2N)/N for a consistent estimator: 95 % band
    [0.649, 4.097]. Epoch errors are correlated over minutes, so the fraction of epochs in the
    band fluctuates widely around 95 %; hence 90 % two-sided, and 99 % below the upper limit
    (over-confidence is what double counting of shots would cause).

    Measured: mean 1.68 (flights 0.90-2.73), 95.9 % of epochs in the band, 100 % below its
    upper limit (1 s keyframes); 5 s keyframes: mean 1.68, 96.0 % in the band.
    """
    fl = full_flights["flights"]
    nees = np.array([f["nees"] for f in fl])
    assert np.isfinite(nees).all()
    assert 1.0 <= nees.mean() <= 4.0, nees.mean()
    for k, n in enumerate(nees):
        assert 0.5 <= n.mean() <= 4.0, (k, n.mean())
    lo, hi = metrics.nees_band(2, N_FLIGHTS, 0.95)
    avg = nees.mean(axis=0)
    inside = np.mean((avg >= lo) & (avg <= hi))
    below = np.mean(avg <= hi)
    print(f"5-flight NEES: mean {nees.mean():.2f}, {100 * inside:.1f} % in [{lo:.3f}, {hi:.3f}]")
    assert below >= 0.99, below
    assert inside >= 0.90, inside


# ----------------------------------------------------- 3. prior inflation and double counting
@pytest.mark.slow
def test_prior_inflation_controls_double_counting(scen, db, full_flights):
    """README: with the PF mixtures at full weight the batch is over-confident (NEES 4.2 on
    flight 0); inflated x10 (default) and x100 it is consistent.

    The priors summarise the very shots the graph also holds: at inflation 1 the horizontal
    information is counted up to twice, so the covariance shrinks up to 2 x and the NEES grows
    up to 2 x over the prior-free limit (x100 is within 1 % of it); x10 adds 10 % of the
    information, so NEES(10) / NEES(100) is at most ~1.1. The solution itself moves little.

    Measured on flight 0 (full route): NEES 4.179 / 2.414 / 2.254 and RMS 219.9 / 209.5 /
    209.2 m at inflation 1 / 10 / 100; ratios NEES(1)/NEES(100) 1.85, NEES(10)/NEES(100) 1.07
    (1 s keyframes); with 5 s keyframes NEES 4.186 / 2.439 / 2.283, RMS 220.1 / 211.0 /
    211.1 m, ratios 1.83 and 1.07.
    (The README's "x10: 1.6" is the 3-flight mean, 1.59; on flight 0 alone it is 2.41.)
    """
    truth = full_flights["truth"]
    data = full_flights["data0"]
    rng = flight_streams(scen.seed, 0)["smoother"]
    nees, rms = {}, {}
    for infl in (1.0, 100.0):
        est = run_batch(scen, data, db, rng, inflation=infl)
        assert not est.extra["fallback"].any()
        nees[infl], rms[infl] = float(_nees(est, truth).mean()), _rms(est, truth)
    default = full_flights["batch0"]  # scenario default: smoother.prior_inflation = 10
    assert scen.smoother.prior_inflation == 10.0
    nees[10.0], rms[10.0] = float(_nees(default, truth).mean()), _rms(default, truth)
    print("inflation -> NEES, RMS:", {k: (round(nees[k], 3), round(rms[k], 1)) for k in nees})
    assert nees[1.0] > 3.5  # over-confident: README 4.2, above the target's 4 once rounded
    assert 1.4 <= nees[1.0] / nees[100.0] <= 2.2
    assert 1.0 <= nees[10.0] / nees[100.0] <= 1.15
    assert 1.0 <= nees[10.0] <= 4.0 and 1.0 <= nees[100.0] <= 4.0
    for infl in (1.0, 100.0):
        assert rms[infl] == pytest.approx(rms[10.0], rel=0.15)


# -------------------------------------------------------- 4. iSAM2 over full flights (NEES)
@pytest.mark.slow
def test_isam2_full_route_nees_and_bound(scen, db, full_flights):
    """README: iSAM2 lag-smoothed NEES 1.75 and filtered 1.71 (20 flights, target [1, 4]);
    RMS 1.01 x the fixed-lag bound (364 m) and, filtered, 1.01 x the filtering bound (384 m);
    update 99th percentile 10.6 ms (target < 100 ms: a wall-clock target, checked in bench/,
    not here). Three full flights, ~80 s each (README: 77-80 s).

    Measured, flights 0-2 (the ones run here): smoothed RMS 328 / 383 / 324 m, pooled 0.95 x
    the fixed-lag bound; filtered 344 / 412 / 341 m, 0.96 x the filtering bound; NEES 1.38
    smoothed, 1.35 filtered (flights 0-4: 1.04 x, 1.04 x, NEES 1.62 / 1.58). Tolerance
    0.7-1.3 x: three flights of errors correlated over tens of minutes scatter by ~0.15 around
    1 (the batch's 5-flight scatter is 0.14); NEES in the target [1, 4].
    """
    truth = full_flights["truth"]
    bnd = route_bound(scen, truth, db, lag_s=scen.smoother.lag_s)
    e2, e2f, nees, nees_f = [], [], [], []
    for f in range(ISAM2_FLIGHTS):
        _, data = simulate_flight(scen, f, db)
        est = run_estimators(scen, data, ["isam2"], db, flight_index=f)["isam2"][0]
        x = est.extra
        assert not x["fallback"].any(), f
        lla_f = np.column_stack([x["filtered_lat"], x["filtered_lon"], est.lla[:, 2]])
        cov_f = np.empty((lla_f.shape[0], 2, 2))
        cov_f[:, 0, 0], cov_f[:, 1, 1] = x["filtered_cov_nn"], x["filtered_cov_ee"]
        cov_f[:, 0, 1] = cov_f[:, 1, 0] = x["filtered_cov_ne"]
        err, err_f = _err(est, truth), horizontal_error_ne(lla_f, truth.lla)
        e2.append(np.sum(err**2, -1))
        e2f.append(np.sum(err_f**2, -1))
        nees.append(metrics.nees(err[1:], est.cov_ne[1:]))
        nees_f.append(metrics.nees(err_f[1:], cov_f[1:]))
    r = float(np.sqrt(np.mean(e2))) / bnd["fixed_lag_rms_m"]
    rf = float(np.sqrt(np.mean(e2f))) / bnd["filter_rms_m"]
    n, nf = float(np.mean(nees)), float(np.mean(nees_f))
    print(f"iSAM2: RMS/fixed-lag bound {r:.3f}, filtered/filtering {rf:.3f}, NEES {n:.2f}/{nf:.2f}")
    assert 0.7 <= r <= 1.3
    assert 0.7 <= rf <= 1.3
    assert 1.0 <= n <= 4.0 and 1.0 <= nf <= 4.0


# ----------------------------------------------------------------- 5. sparse keyframes
SPARSE_S = 3600.0  # one hour: > half a Schuler period, 60 PF priors; the test is relative


@pytest.mark.slow
@pytest.mark.parametrize("flight", [0, 1])
def test_sparse_keyframes_keep_the_batch_solution(scen, db, flight):
    """smoother.keyframe_interval_s > 1: shots and altimeter readings between keyframes enter
    through the preintegrated IMU deltas (graph.py; Coriolis over tau neglected: 7 mm at 1 s,
    ~0.7 m at 10 s, against errors of ~100 m), so the information, and with it the solution,
    is the same as with 1 s keyframes; the batch still reports every 1 Hz epoch.

    Measured, 3600 s, flights 0 / 1, kf = 1, 2, 5, 10 s: RMS 110.2, 110.2, 110.0, 111.3 m /
    474.3, 474.3, 474.5, 475.3 m (<= 1.0 % apart); NEES 1.129-1.147 / 3.163-3.222 (<= 1.9 %);
    batch wall 6.1 -> 2.9 s / 4.8 -> 2.9 s (an earlier measurement). The default is 5 s (the
    online smoother's keyframes); the reference here stays 1 s, a keyframe at every shot.
    Tolerances 5 % (RMS) and 10 % (NEES): ~5 x the measured change, still far below the 2 x
    that losing the between-keyframe shots would cost.
    """
    s = scen.with_overrides({"route.duration_s": SPARSE_S})
    truth, data = simulate_flight(s, flight, db)
    s1 = s.with_overrides({"smoother.keyframe_interval_s": 1.0})  # the reference: every shot
    ref = run_estimators(s1, data, ["batch"], db, flight_index=flight)["batch"][0]
    r_ref, n_ref = _rms(ref, truth), float(_nees(ref, truth).mean())
    for kf in (2.0, 5.0, 10.0):
        # (the online smoother's keyframes must be batch keyframes: 10 s suits all three)
        sv = s.with_overrides({"smoother.keyframe_interval_s": kf,
                               "smoother.online_keyframe_interval_s": 10.0})  # fmt: skip
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            est = run_estimators(sv, data, ["batch"], db, flight_index=flight)["batch"][0]
        assert not [w for w in caught if "falling back" in str(w.message)], kf
        np.testing.assert_array_equal(est.t, ref.t)  # still every 1 Hz epoch
        assert not est.extra["fallback"].any(), kf
        print(f"flight {flight} kf {kf:g} s: RMS {_rms(est, truth):.1f} m (1 s: {r_ref:.1f} m), "
              f"NEES {float(_nees(est, truth).mean()):.3f} (1 s: {n_ref:.3f})")  # fmt: skip
        assert _rms(est, truth) == pytest.approx(r_ref, rel=0.05), kf
        assert float(_nees(est, truth).mean()) == pytest.approx(n_ref, rel=0.10), kf


# ------------------------------------------------------------- 6. iSAM2 fallback paths
FALLBACK_S = 600.0


@pytest.fixture(scope="module")
def short_flight(scen, db):
    s = scen.with_overrides({"route.duration_s": FALLBACK_S})
    truth, data = simulate_flight(s, 0, db)
    normal = run_estimators(s, data, ["isam2"], db, flight_index=0)["isam2"][0]
    return s, truth, data, normal


def _smoother_pf(s, data, db):
    """The PF solution the smoothers fall back to: the flight's PF estimator's, on its stream."""
    return run_pf(s, data, db, flight_streams(s.seed, 0)["pf"])


class _FlakySmoother(solve.SlidingWindow):
    """The online solver's window; its update raises on the first attempt at chosen
    keyframes (as GTSAM's IndeterminantLinearSystemException does, a RuntimeError)."""

    fail_at: set = set()
    log: dict = {}

    def add(self, k, factors, values):
        self.log.setdefault("updates", []).append(k)
        if k in self.fail_at and k not in self.log.setdefault("failed", []):
            self.log["failed"].append(k)
            raise RuntimeError(f"injected failure at keyframe {k}")
        return super().add(k, factors, values)


@pytest.mark.slow
def test_isam2_failed_update_is_flagged_and_recovered(short_flight, db, monkeypatch):
    """A failed update keeps the IMU prediction, drops that keyframe's measurements and is
    flagged (fallback = 1 at that epoch only); the rest of the flight is unaffected.

    With keyframes every 5 s (online_keyframe_interval_s) a failed update drops the five
    seconds of measurements it would have added; the epochs of its keyframe's interval are
    flagged. Measured (600 s, failures at keyframes 20 and 50, t = 100 and 250 s): exactly
    those ten epochs flagged, positions within 0.88 m of the unfailed run (RMS 17.5 vs 17.7 m).
    Tolerance 5 m: five seconds without shots cannot move a ~20 m-accurate solution by more
    than the INS drift over 5 s plus the lost information (metres).
    """
    s, truth, data, normal = short_flight
    kf = s.smoother.online_keyframe_interval_s
    _FlakySmoother.fail_at, _FlakySmoother.log = {20, 50}, {}
    monkeypatch.setattr(solve, "SlidingWindow", _FlakySmoother)
    est = run_estimators(s, data, ["isam2"], db, flight_index=0)["isam2"][0]
    monkeypatch.undo()
    # the wrapper was on the solver's path (else this test could not fail)
    assert len(_FlakySmoother.log["updates"]) == int(FALLBACK_S / kf) + 1 + 2
    assert sorted(_FlakySmoother.log["failed"]) == [20, 50]
    flagged = [int(k * kf) + i for k in (20, 50) for i in range(int(kf))]
    assert np.flatnonzero(est.extra["fallback"]).tolist() == flagged
    assert np.isfinite(est.lla).all() and np.isfinite(est.cov_ne[1:]).all()
    dev = np.hypot(*horizontal_error_ne(est.lla, normal.lla).T)
    assert dev.max() < 5.0, dev.max()
    assert _rms(est, truth) == pytest.approx(_rms(normal, truth), rel=0.05)


@pytest.mark.slow
def test_isam2_first_update_failure_falls_back_to_pf(short_flight, db, monkeypatch):
    """Nothing to recover from when the very first update fails: SmootherError inside,
    caught by run_isam2, the whole flight is the PF's, flagged, with a warning."""
    s, _, data, _ = short_flight
    _FlakySmoother.fail_at, _FlakySmoother.log = {0}, {}
    monkeypatch.setattr(solve, "SlidingWindow", _FlakySmoother)
    with pytest.warns(UserWarning, match="first update failed"):
        est = run_estimators(s, data, ["isam2"], db, flight_index=0)["isam2"][0]
    monkeypatch.undo()
    assert _FlakySmoother.log["failed"] == [0]
    assert np.all(est.extra["fallback"] == 1)
    np.testing.assert_array_equal(est.lla, _smoother_pf(s, data, db).lla)


# ------------------------------------------------ 7. PF resampling and feedback choices
@pytest.fixture(scope="module")
def pf_variants(scen, db):
    """Flights 0 and 1, full route: INS, and the PF with every resampling scheme and every
    feedback choice (7 PF runs x 2.8 s per flight; ~45 s in all)."""
    truth = generate(scen.route, scen.ins)
    out = {}
    for f in (0, 1):
        _, data = simulate_flight(scen, f, db)
        ins = run_estimators(scen, data, ["ins"], db, flight_index=f)["ins"][0]
        out[f, "ins"] = (_rms(ins, truth), None, None)
        for key, vals in (
            ("pf.resampling", ("systematic", "stratified", "multinomial", "residual")),
            ("pf.feedback", ("position", "position_velocity", "all")),
        ):
            for v in vals:
                sv = scen.with_overrides({key: v})
                est = run_estimators(sv, data, ["pf"], db, flight_index=f)["pf"][0]
                out[f, v] = (_rms(est, truth), float(_nees(est, truth).mean()), est)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("scheme", ["stratified", "multinomial", "residual"])
@pytest.mark.parametrize("flight", [0, 1])
def test_pf_resampling_schemes_full_route(pf_variants, scheme, flight):
    """pf.resampling: every scheme is unbiased (tests/test_pf.py), so inside a full PF run
    they must give the same accuracy as the default (systematic) up to the filter's own Monte
    Carlo scatter, and keep the PF's gain over the INS.

    Measured (full route, flights 0 / 1): RMS systematic 700 / 637 m, stratified 654 / 719,
    multinomial 722 / 687, residual 701 / 701 m (0.93-1.13 x systematic); INS 2055 / 2993 m;
    NEES 0.30-0.43 (over-dispersed, as the README says: 0.46); ~30 resamplings per flight.
    Tolerances: 0.75-1.33 x systematic (~2.5 x the measured scatter), <= 0.5 x INS, NEES < 2.
    """
    ref_rms, _, ref = pf_variants[flight, "systematic"]
    rms, nees, est = pf_variants[flight, scheme]
    ins_rms = pf_variants[flight, "ins"][0]
    assert not np.array_equal(est.lla, ref.lla)  # the option reached the filter
    assert est.extra["resampled"].sum() > 0
    assert 0.75 <= rms / ref_rms <= 1.33, (rms, ref_rms)
    assert rms <= 0.5 * ins_rms, (rms, ins_rms)
    assert nees < 2.0


@pytest.mark.slow
@pytest.mark.parametrize("flight", [0, 1])
def test_pf_feedback_choices_full_route(pf_variants, flight):
    """pf.feedback (README, "Modelling choices"): feeding back position only is as good as the
    default position_velocity; feeding back the attitude corrections too ("all") tilts the INS
    by a random walk: 34 km against 0.55 km route-averaged (README, two flights).

    Measured RMS (full route, flights 0 / 1): position 551 / 823 m, position_velocity 700 /
    637 m, all 44.7 / 44.2 km. Tolerances: position 0.6-1.6 x default and <= 0.5 x INS; all
    > 10 km and > 10 x default (measured ~65 x).
    """
    default = pf_variants[flight, "position_velocity"][0]
    pos = pf_variants[flight, "position"][0]
    allfb = pf_variants[flight, "all"][0]
    ins_rms = pf_variants[flight, "ins"][0]
    assert 0.6 <= pos / default <= 1.6, (pos, default)
    assert pos <= 0.5 * ins_rms
    assert allfb > 10e3 and allfb > 10 * default, (allfb, default)
