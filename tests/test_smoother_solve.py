"""Smoother pieces: chain marginals, PF priors' rng handling, failure fallback, batch vs online."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import N

from gravfg import config, earth, streams
from gravfg.earth.geodesy import A, horizontal_error_ne
from gravfg.estimators.smoother import (
    Problem,
    SmootherError,
    pf_priors,
    run_batch,
    solve,
    solve_batch,
)
from gravfg.estimators.smoother.graph import nav_arrays
from gravfg.estimators.smoother.priors import split_rng
from gravfg.maps import default_database
from gravfg.sim import sensors, trajectory


@pytest.fixture(scope="module")
def short():
    # 1 s keyframes: the tests below count keyframes in seconds
    s = config.load("liverpool_toulouse").with_overrides(
        {"route.duration_s": 120.0, "smoother.keyframe_interval_s": 1.0}
    )
    db = default_database()
    truth = trajectory.generate(s.route, s.ins)
    data = sensors.simulate(s, truth, 0, database=db, gradiometer=True)
    rng = streams.flight_streams(s.seed, 0)["smoother"]
    pri = pf_priors(s, data, db, rng)
    return s, db, truth, data, pri


def test_rng_is_copied_not_advanced():
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    a, _ = split_rng(rng)
    assert rng.bit_generator.state == before
    a2, _ = split_rng(rng)
    assert a.random() == a2.random()


def test_priors_every_k_seconds(short):
    s, _, _, data, pri = short
    K = s.smoother.prior_interval_s
    assert pri.prior_index == [int(k) for k in np.arange(K, 121, K)]
    assert pri.x_key.shape == (121, 15)
    assert np.isfinite(pri.x_key).all()
    assert all(m.k <= s.smoother.mixture_components for m in pri.mixtures)


def test_chain_marginals_match_isam2(short):
    s, db, _, data, pri = short
    prob = Problem(s, data, db, pri, n_keyframes=40)
    res = solve_batch(prob, prob.initial_values(pri.x_key))
    assert res.converged
    # reference: the same final linear system through ISAM2 (QR) and its marginals
    lin = prob.batch_linear_graph(res.values, (res.r, res.R, res.v))
    graph = gtsam.NonlinearFactorGraph()
    for i in range(lin.size()):
        graph.add(gtsam.LinearContainerFactor(lin.at(i), res.values))
    isam = gtsam.ISAM2(solve.isam2_params())
    isam.update(graph, res.values)
    cov = solve.chain_marginals(solve._eliminate(lin, prob.n, "test"), prob.n)
    for k in (0, 10, 39):
        ref = isam.marginalCovariance(N(k))
        np.testing.assert_allclose(cov[k][3:, 3:], ref[3:6, 3:6], rtol=1e-3, atol=1e-9)


def test_imu_gravity_coupling_matches_numerical_derivative(short):
    s, db, _, data, pri = short
    prob = Problem(s, data, db, pri, n_keyframes=3)
    vals = prob.nav_values(prob.initial_values(pri.x_key))
    r, R, v = nav_arrays(vals, prob.n)
    prob.chain.anchor(r)
    g = prob.batch_graph()
    f = g.at(1)  # IMU factor of interval 0
    C_i, _ = prob.imu_gravity_coupling(r, R)
    W = prob.imu_sqrt_info[0]
    # numerical: move N(0)'s position by d (body frame) and re-anchor gravity only
    num = np.zeros((9, 3))
    e0 = f.unwhitenedError(vals)
    for j in range(3):
        d = np.zeros(3)
        d[j] = 50.0
        r2 = r.copy()
        r2[0] += R[0] @ d
        prob.chain.anchor(r2)
        num[:, j] = (f.unwhitenedError(vals) - e0) / 50.0
    prob.chain.anchor(r)
    np.testing.assert_allclose(W @ num, C_i[0], rtol=2e-3, atol=1e-3 * np.abs(C_i[0]).max())


def test_batch_improves_on_its_initial_pf_solution_and_is_finite(short):
    s, db, truth, data, pri = short
    prob = Problem(s, data, db, pri)
    res = solve_batch(prob, prob.initial_values(pri.x_key))
    assert res.converged and res.cost[-1] < res.cost[0]
    err = horizontal_error_ne(earth.ecef_to_lla(res.r), truth.lla)
    assert np.isfinite(res.cov_ne).all()
    assert np.all(np.linalg.eigvalsh(res.cov_ne[1:]) > 0)
    assert np.sqrt(np.mean(np.sum(err**2, -1))) < 50.0


def test_solver_failure_falls_back_to_pf(short, monkeypatch):
    s, db, _, data, pri = short

    def boom(*a, **k):
        raise SmootherError("batch Gauss-Newton iteration 1: elimination failed: test")

    monkeypatch.setattr("gravfg.estimators.smoother.solve_batch", boom)
    with pytest.warns(UserWarning, match="falling back to the PF"):
        est = run_batch(s, data, db, streams.flight_streams(s.seed, 0)["smoother"])
    assert np.all(est.extra["fallback"] == 1)
    np.testing.assert_array_equal(est.lla, pri.estimate.lla)


def test_bad_inputs_raise_clear_errors(short):
    s, db, _, data, _ = short
    with pytest.raises(ValueError, match="database"):
        run_batch(s, data, None, np.random.default_rng(0))
    with pytest.raises(TypeError, match="rng"):
        split_rng(1)
    with pytest.raises(ValueError, match="prior_interval_s"):
        pf_priors(s, data, db, np.random.default_rng(0), prior_interval_s=1.5)


def test_missing_altimeter_readings_add_no_factor():
    """NaN altimeter readings (as a log may hold) are skipped, not a solver failure."""
    import dataclasses

    from gravfg import config, streams
    from gravfg.estimators.smoother import run_batch
    from gravfg.estimators.smoother.graph import Problem
    from gravfg.maps import default_database
    from gravfg.runs import runner

    s = config.load("liverpool_toulouse").with_overrides({"route.duration_s": 200.0})
    db = default_database()
    _, data = runner.simulate_flight(s, 0, db)
    alt = data.alt_h.copy()
    alt[10:20] = np.nan
    data = dataclasses.replace(data, alt_h=alt)
    prob = Problem(s, data, db)
    assert prob.alt.t.size == np.isfinite(alt).sum()
    est = run_batch(s, data, db, streams.flight_streams(s.seed, 0)["smoother"])
    assert np.all(est.extra["fallback"] == 0)
    assert np.all(np.isfinite(est.lla))


def test_statistical_linearisation_reaches_the_online_factors(short):
    """online_linearisation = "statistical" changes the online solution (the option is wired),
    and with the paper's tens-of-metres sigmas over a map whose features span kilometres it is
    the local linearisation to within 1 m (a 20 m blur changes dg_z/dz by micro-Eotvos)."""
    s, db, _, data, pri = short
    local = solve.solve_online(Problem(s, data, db, pri))
    sv = s.with_overrides({"smoother.online_linearisation": "statistical"})
    stat = solve.solve_online(Problem(sv, data, db, pri))
    d = np.linalg.norm(stat.r_filtered - local.r_filtered, axis=1)
    assert d.max() > 0.0
    assert d.max() < 1.0, d.max()
    assert np.isfinite(stat.cov_filtered).all()


def test_priors_on_sparser_keyframes_are_the_same_priors(short):
    """every(): the online smoother's keyframes every 5 s keep the PF's clouds and states."""
    from gravfg.estimators.smoother.priors import every

    _, _, _, _, pri = short
    sub = every(pri, 5)
    assert sub.prior_index == [k // 5 for k in pri.prior_index]
    np.testing.assert_array_equal(sub.x_key, pri.x_key[::5])
    assert sub.mixtures == pri.mixtures
    with pytest.raises(ValueError, match="multiple of online_keyframe_interval_s"):
        every(pri, 7)


def test_online_keyframes_every_5_s_tie_the_shots_between(short):
    """Keyframes every 5 s, the shots between tied by the preintegrated motion: the same
    trajectory as keyframes every second. Over 120 s the two lag-smoothed estimates differ by
    less than a tenth of their own sigma (the tie's neglected Coriolis is 0.2 m); between
    keyframes the epochs are placed, not held (no 5 s steps of 500 m)."""
    from gravfg.estimators.smoother import run_isam2

    s, db, truth, data, _ = short
    rng = streams.flight_streams(s.seed, 0)["smoother"]
    one = run_isam2(s, data, db, rng)
    s5 = s.with_overrides({"smoother.online_keyframe_interval_s": 5.0})
    five = run_isam2(s5, data, db, rng)
    np.testing.assert_array_equal(five.t, one.t)
    assert np.all(five.extra["fallback"] == 0)
    d = np.hypot(*horizontal_error_ne(five.lla, one.lla).T)
    sig = np.sqrt(np.trace(one.cov_ne, axis1=1, axis2=2))
    assert np.all(d < 0.1 * sig), (d.max(), sig.min())
    err5 = np.hypot(*horizontal_error_ne(five.lla, truth.lla[: five.t.size]).T)
    assert np.abs(np.diff(err5)).max() < 5.0  # 100 m/s flown between epochs, placed to metres
    # updates run at keyframes only
    upd = five.extra["update_ms"]
    assert np.isfinite(upd[::5]).all() and np.isnan(np.delete(upd, np.s_[::5])).all()


def test_online_outputs_reach_the_flight_end_between_keyframes(short):
    """A flight whose end is not a keyframe (123 s at 5 s keyframes): the online smoother still
    reports every 1 Hz epoch, the last three predicted from the last keyframe (123 s is
    whole seconds of IMU data; before, epochs 121-123 were NaN)."""
    from gravfg.estimators.smoother import run_isam2

    s, db, truth, _, _ = short
    s3 = s.with_overrides({"route.duration_s": 123.0})
    tr = trajectory.generate(s3.route, s3.ins)
    data = sensors.simulate(s3, tr, 0, database=db, gradiometer=True)
    est = run_isam2(s3, data, db, streams.flight_streams(s3.seed, 0)["smoother"])
    np.testing.assert_array_equal(est.t, np.arange(124.0))
    assert np.isfinite(est.lla).all() and np.isfinite(est.extra["filtered_lat"]).all()
    err = np.hypot(*horizontal_error_ne(est.lla, tr.lla[:124]).T)
    assert err[-4:].max() < 3.0 * np.sqrt(np.trace(est.cov_ne[-4], axis1=0, axis2=1))


def test_online_robust_kernel_bounds_an_outlier_between_keyframes(short):
    """smoother.robust online: each shot its own keyframe factor under the kernel (a kernel on
    a keyframe's stacked rows would weigh five shots by one norm), the shots between keyframes
    included. Ten gross outliers (s0 moved by 0.3, 300 sigma) at 61-70 s: measured, the plain
    online smoother moves by 0.14 m (a shot's position information is small: a 20 m sigma
    needs hundreds of shots), under Huber by 0.01 m. Bounds: the plain one moves (> 5 cm),
    Huber takes away at least three quarters of it."""
    import dataclasses

    from gravfg.estimators.smoother import run_isam2

    s, db, truth, data, _ = short
    bad = data.shots.s0.copy()
    hit = np.arange(61, 71)  # t = 61..70 s: between and on the 5 s keyframes
    bad[hit] += 0.3
    dirty = dataclasses.replace(data, shots=dataclasses.replace(data.shots, s0=bad))
    rng = streams.flight_streams(s.seed, 0)["smoother"]
    clean = run_isam2(s, data, db, rng)

    def shift(sv):
        est = run_isam2(sv, dirty, db, rng)
        assert np.all(est.extra["fallback"] == 0)
        return np.hypot(*horizontal_error_ne(est.lla, clean.lla).T).max()

    plain = shift(s)
    huber = shift(s.with_overrides({"smoother.robust": "huber"}))
    assert plain > 0.05, plain  # the outliers do reach the plain smoother
    assert huber < 0.25 * plain, (huber, plain)


def test_a_second_online_window_is_a_second_hypothesis(short):
    """Two OnlineWindow instances over one problem share nothing: updating one leaves the
    other empty, and the same keyframe given to both gives the same estimate, bit for bit
    (the bank of hypotheses an online smoother may hold is instances of this part)."""
    s, db, _, data, pri = short
    prob = Problem(s, data, db, pri)
    assembly = solve.KeyframeAssembly(prob)
    windows = [solve.OnlineWindow(prob, 2), solve.OnlineWindow(prob, 2)]
    estimates = []
    for i, w in enumerate(windows):
        vals, motion = w.predict(0)
        speed = float(np.linalg.norm(vals.atVector(gtsam.symbol("v", 0))))
        factors = assembly.factors(0, vals, None, speed, assembly.cov0, True)
        assert not w.update(0, motion, vals, lambda factors=factors: factors)
        if i == 0:
            assert windows[1].window.last == -1 and windows[1].state is None
        estimates.append(w.absorb(0).atPose3(gtsam.symbol("x", 0)).translation())
    np.testing.assert_array_equal(estimates[0], estimates[1])
    assert windows[0].window.isam is not windows[1].window.isam


def test_filtered_marginals_turned_at_the_end_are_those_turned_at_once(rng):
    """With nothing reading them during the flight, the filtered north/east covariances are
    turned from the pose marginals all at once at the end: bit for bit what turning each when
    recorded gives (``horizontal_cov_ne`` of one keyframe), re-recorded keyframes included,
    and the estimates themselves are recorded at once either way."""
    from gtsam.symbol_shorthand import V, X

    from gravfg.estimators.smoother.graph import horizontal_cov_ne

    n = 6
    poses, covs = [], []
    for _ in range(n + 1):
        lla = np.array([[np.radians(rng.uniform(40, 55)), np.radians(rng.uniform(-5, 5)), 3e3]])
        rot = gtsam.Rot3.Expmap(rng.normal(0.0, 1.0, 3))
        poses.append(gtsam.Pose3(rot, earth.lla_to_ecef(lla)[0]))
        a = rng.normal(0.0, 30.0, (6, 6))
        covs.append(a @ a.T)

    class Window:  # the marginal of each keyframe, as a window gives it
        def __init__(self) -> None:
            self.cov = None

        def marginal_covariance(self, key):
            return self.cov

    outs = [solve.OnlineOutputs(n, 0, read_filtered=r) for r in (True, False)]
    window = Window()
    # (keyframe, pose): keyframe 2 recorded again with another pose, whose record counts
    for k, j in [*((k, k) for k in range(n)), (2, n)]:
        est = gtsam.Values()
        est.insert(X(k), poses[j])
        est.insert(V(k), rng.normal(0.0, 100.0, 3))
        window.cov = covs[j]
        for out in outs:
            out.record(k, est, window, smoothed=False)
        if j == k:
            # read at once: the one-keyframe conversion of what was just recorded
            want = horizontal_cov_ne(covs[k][None], outs[0].r_f[k][None], outs[0].R_f[k][None])
            np.testing.assert_array_equal(outs[0].cov_f[k], want[0])
        assert np.isnan(outs[1].cov_f[k]).all()  # not turned yet
    a, b = (out.result() for out in outs)
    for name in ("cov_filtered", "r_filtered", "R_filtered", "v_filtered"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    want = horizontal_cov_ne(covs[n][None], a.r_filtered[2][None], a.R_filtered[2][None])[0]
    np.testing.assert_array_equal(b.cov_filtered[2], want)


def _two_mode(mix, offset_east_m: float, weight: float):
    """The mixture with a second mode ``offset_east_m`` east of its heaviest, of ``weight``."""
    from gravfg.factors import GaussianMixture2D

    i = int(np.argmax(mix.weights))
    mu = np.array([mix.means_ne[i], mix.means_ne[i] + [0.0, offset_east_m]])
    return GaussianMixture2D(np.array([1.0 - weight, weight]), mu,
                             np.array([mix.covs[i]] * 2), mix.origin_lla)  # fmt: skip


def test_the_bank_spawns_a_hypothesis_weighs_it_by_its_evidence_and_drops_it(short):
    """A PF prior given a second mode 60 km east of the first spawns a second window; the
    bank's output is the moment-matched mixture of its hypotheses; the false one, whose
    shots read the map 60 km away, loses its weight and is dropped; with one hypothesis
    allowed nothing is spawned, and the bank ends on the single window's estimate.

    (60 km: in the paper's world a 3 or 20 km offset changes dg_z/dz by about 1 E, and its
    shots' 1e-3 rad phase noise cannot tell that apart in the 60 s this flight has left.)"""
    from gravfg.estimators.smoother import hypotheses as hyp

    s, db, _, data, pri = short
    runs = {}
    for h in (1, 3):
        sh = s.with_overrides({"smoother.online_hypotheses": h})
        prob = Problem(sh, data, db, pri)
        assert prob.prior_k.size >= 1
        j = 0  # the first PF prior after keyframe 0
        while prob.prior_k[j] == 0:
            j += 1
        k_spawn = int(prob.prior_k[j])
        prob.mixtures[j] = _two_mode(prob.mixtures[j], 60000.0, 0.45)
        sm = solve.OnlineSmoother(prob)
        res = sm.run()
        runs[h] = (sm, res, k_spawn)
    sm1, res1, _ = runs[1]
    sm3, res3, k = runs[3]
    assert sm1.spawned == 0 and res1.hypotheses is None
    assert sm3.spawned == 1
    hy = res3.hypotheses
    assert hy["count"][k] == 2
    # the output at the spawn is the mixture of the two (to 1 mm and 1 mm^2)
    r, cov = hyp.mixture_moments(hy["weight"][k, :2], hy["r"][k, :2], hy["cov_ne"][k, :2])
    np.testing.assert_allclose(res3.r_filtered[k], r, rtol=0, atol=1e-3)
    np.testing.assert_allclose(res3.cov_filtered[k], cov, rtol=0, atol=1e-3)
    # the false mode is dropped within the flight, and the estimate ends the single window's
    # (to 1 m: the false hypothesis's weight was never zero)
    assert hy["count"][-1] == 1
    gone = int(np.flatnonzero(hy["count"][k:] == 1)[0])
    assert 0 < gone * sm3.problem.kf < 30.0, f"the false hypothesis lived {gone} keyframes"
    np.testing.assert_allclose(res3.r_filtered[-1], res1.r_filtered[-1], rtol=0, atol=1.0)


def test_the_batch_leaves_a_false_mode_that_the_pf_clouds_left_out_reject(short):
    """The cold start's failure, small: a prior whose cloud holds two modes 6 km apart
    (equal weights) enters under ``smoother.priors = "multimodal"``, the PF's trajectory sits
    on the false one until 90 s, and the start's prior is 10 km wide. The shots cannot tell
    the modes apart in 120 s (the false one costs less), so the batch settles there, 5.6 km
    off; the PF's unimodal cloud at 120 s, left out of the graph, rejects it. The check
    enters that cloud and solves again: the solution is on the track. Under the paper's
    ``"inflated"`` (every prior in) it returns the solution as it is."""
    import dataclasses

    s, db, truth, data, pri = short
    sm = s.with_overrides({"smoother.priors": "multimodal"})
    sig = dict(data.x0_sigma or s.alignment.sigmas)
    sig["position"] = np.array([1.0e4, 1.0e4, 3.0])
    data = dataclasses.replace(data, x0_sigma=sig)
    two = dataclasses.replace(pri, mixtures=[_two_mode(pri.mixtures[0], 6000.0, 0.5)]
                              + list(pri.mixtures[1:]))  # fmt: skip
    x = two.x_key.copy()
    x[:90, 1] += 6000.0 / (A * np.cos(x[0, 0]))
    errs = {}
    for check in (False, True):
        prob = Problem(sm, data, db, two)
        assert prob.prior_k.tolist() == [60]  # the two-mode cloud only
        init = prob.initial_values(x)
        res = solve_batch(prob, init)
        if check:
            assert [two.prior_index[i] for i in solve.rejecting_priors(prob, res)] == [120]
            res = solve.enter_rejecting_priors(prob, init, res)
            assert prob.prior_k.tolist() == [60, 120] and not solve.rejecting_priors(prob, res)
        err = horizontal_error_ne(earth.ecef_to_lla(res.r), truth.lla)
        errs[check] = float(np.sqrt(np.mean(np.sum(err**2, -1))))
    assert errs[False] > 5000.0 and errs[True] < 500.0, errs
    prob = Problem(s.with_overrides({"smoother.priors": "inflated"}), data, db, two)
    init = prob.initial_values(x)
    res = solve_batch(prob, init)
    assert solve.enter_rejecting_priors(prob, init, res) is res
