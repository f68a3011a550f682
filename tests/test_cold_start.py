"""Cold start: the initial error's setting, the adaptive PF, the mode diagnostics.

Purpose of each test:

- KLD sampling: Fox's count against the exact chi-square quantile (scipy), the sequential
  count on clouds of known occupancy, resampling to another size without bias;
- the adaptive PF starts with its most particles and comes down to its floor once the cloud
  has converged (a Gaussian position likelihood, where convergence is certain);
- ``[alignment] height_m``: the down axis apart from the horizontal ones, in the sigmas told
  and in the errors drawn;
- the mode diagnostics: the component an estimate sits in, and whether the truth is in it;
- the shipped ``cold_start`` scenario flies (shortened) with the adaptive PF's diagnostics.
"""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from gravfg import config, earth
from gravfg.analysis.evaluation import compare
from gravfg.estimators import modes, pf, resampling
from gravfg.factors import GaussianMixture2D
from gravfg.sim.sensors import aligned_state
from gravfg.types import Estimate


@pytest.mark.parametrize("k", [2, 10, 100, 1000, 10000])
def test_kld_size_matches_the_chi_square_quantile(k):
    """Fox's Wilson-Hilferty form against ``chi2.ppf(q, k - 1) / (2 eps)``.

    Wilson-Hilferty is within 0.5 % of the exact quantile from 10 bins up (1 particle in 200);
    at 2 bins (1 dof) it is 6 % off, an error of 4 particles of a 66-particle count.
    """
    eps, q = 0.05, 0.99
    exact = chi2.ppf(q, k - 1) / (2 * eps)
    got = float(resampling.kld_size(k, eps, q))
    tol = 0.07 if k < 10 else 0.005
    assert abs(got - exact) <= tol * exact + 1.0


def test_kld_count_follows_the_occupied_bins():
    """All bins equally likely: the count is Fox's count for those bins, within its range."""
    rng = np.random.default_rng(1)
    n = 20000
    w = np.full(n, 1.0 / n)
    for n_bins in (1, 50, 200, 500):
        bins = rng.integers(0, n_bins, n)
        got = resampling.kld_count(w, bins, rng, 500, n, 0.05, 0.99)
        want = max(500, float(resampling.kld_size(n_bins, 0.05, 0.99)))
        assert got == pytest.approx(want, rel=0.02), n_bins
    bins = np.arange(n)  # every particle its own bin: more than the most allowed
    assert resampling.kld_count(w, bins, rng, 500, n, 0.05, 0.99) == n
    # the weights decide which bins are drawn: one heavy particle, one bin
    w1 = np.zeros(n)
    w1[7] = 1.0
    assert resampling.kld_count(w1, np.arange(n), rng, 500, n, 0.05, 0.99) == 500


@pytest.mark.parametrize("scheme", sorted(resampling.SCHEMES))
def test_resampling_to_another_size_is_unbiased(scheme):
    """``size = m``: mean copies of particle i equal ``m w_i`` (within 5 standard errors)."""
    rng = np.random.default_rng(4)
    w = rng.random(40) ** 2
    w /= w.sum()
    m, reps = 97, 3000
    counts = np.zeros(40)
    for _ in range(reps):
        idx = resampling.resample(w, rng, scheme, m)
        assert idx.size == m
        counts += np.bincount(idx, minlength=40)
    se = np.sqrt(m * w * (1 - w) / reps) + 1e-3
    assert np.all(np.abs(counts / reps - m * w) < 5 * se)
    with pytest.raises(ValueError, match="size"):
        resampling.resample(w, rng, scheme, 0)


class _GaussianFix:
    """A model whose shots are direct north/east fixes of the truth (sigma 4 km each).

    The particles are corrections ``dX`` of the INS (8 columns, as the PF's); the truth's
    correction is ``(dN, dE) = (3000, -2000)`` m, so the cloud must move there and shrink
    (after n shots to about 4 km / sqrt(n): 230 m after 300).
    """

    n_state = pf.N_STATE

    def __init__(self, spread_m: float):
        self.spread = spread_m

    def initial(self, n, rng, told=None):
        p = np.zeros((n, pf.N_STATE))
        p[:, :2] = rng.standard_normal((n, 2)) * self.spread
        return p

    def predict(self, p, x, dt, noise):
        p[:, :2] += 20.0 * noise[:, :2]

    def loglik(self, p, x, s0, s1):
        d = p[:, :2] + _ins_offset_ne(x) - np.array([3000.0, -2000.0])
        return -0.5 * np.sum(d * d, axis=1) / 4000.0**2


def _ins_offset_ne(x):
    """North and east of the packed INS state ``x`` from its start (50 N, 1 E), m."""
    lat0 = math.radians(50.0)
    r_n, r_e = earth.radii(lat0)
    return np.array(
        [(x[0] - lat0) * (r_n + x[2]), (x[1] - math.radians(1.0)) * (r_e + x[2]) * math.cos(lat0)]
    )


def _packed_state():
    x = np.zeros(15)
    x[0], x[1], x[2] = math.radians(50.0), math.radians(1.0), 3000.0
    x[3] = 100.0
    x[6:15] = np.eye(3).ravel()
    return x


def test_adaptive_pf_comes_down_to_its_floor():
    """20,000 particles on a 10 km cloud; a few hundred shots later the paper's 500."""
    rng = np.random.default_rng(2)
    kld = pf.KldRule(n_min=500, n_max=20000, bin_m=500.0, epsilon=0.05, quantile=0.99)
    filt = pf.BootstrapPF(_GaussianFix(10_000.0), 500, rng, gain=0.05, kld=kld)
    assert filt.n == 20000 and filt.p.shape == (20000, pf.N_STATE)
    x = _packed_state()
    counts = []
    for _ in range(300):
        filt.step(x, 1.0, (0.0, 0.0), rng.standard_normal((filt.n, pf.N_STATE)))
        counts.append(filt.n)
        assert filt.p.shape[0] == filt.n == filt.weights.size
    assert max(counts[:3]) > 5000  # the broad cloud keeps many particles
    assert counts[-1] == 500
    # the converged cloud is where the fixes put it (the INS absorbed the fed-back mean)
    est = _ins_offset_ne(x) + filt.weights @ filt.p[:, :2]
    np.testing.assert_allclose(est, [3000.0, -2000.0], atol=800.0)  # 3.5 posterior sigmas


def test_fixed_pf_is_unchanged_by_the_adaptive_code():
    """Without a rule the count stays, and ``size = n`` resampling is the paper's draw."""
    w = np.random.default_rng(0).random(64)
    w /= w.sum()
    for scheme in resampling.SCHEMES:
        a = resampling.resample(w, np.random.default_rng(9), scheme)
        b = resampling.resample(w, np.random.default_rng(9), scheme, 64)
        np.testing.assert_array_equal(a, b)


def test_height_sigma_apart_from_the_horizontal():
    s = config.load("cold_start")
    sig = s.alignment.sigmas["position"]
    np.testing.assert_array_equal(sig, [10_000.0, 10_000.0, 3.0])
    # 0 keeps the old meaning: every axis at position_m
    paper = config.load("liverpool_toulouse")
    assert paper.alignment.height_m == 0.0
    np.testing.assert_array_equal(paper.alignment.sigmas["position"], [1.0, 1.0, 1.0])
    x0 = _packed_state()
    rng = np.random.default_rng(3)
    d = np.array([aligned_state(x0, s.alignment, rng)[:3] - x0[:3] for _ in range(2000)])
    r_n, r_e = earth.radii(x0[0])
    north = d[:, 0] * (r_n + x0[2])
    east = d[:, 1] * (r_e + x0[2]) * math.cos(x0[0])
    # 2000 draws: a sample sigma within 5 % (3.2 standard errors) of the stated one
    assert np.std(north) == pytest.approx(10_000.0, rel=0.05)
    assert np.std(east) == pytest.approx(10_000.0, rel=0.05)
    assert np.std(d[:, 2]) == pytest.approx(3.0, rel=0.05)
    with pytest.raises(config.ScenarioError, match="particles_max"):
        s.with_overrides({"pf.particles_max": 100})


def _two_modes(origin):
    return GaussianMixture2D(
        weights=np.array([0.7, 0.3]),
        means_ne=np.array([[0.0, 0.0], [0.0, 6000.0]]),
        covs=np.array([np.diag([300.0**2, 300.0**2]), np.diag([400.0**2, 200.0**2])]),
        origin_lla=origin,
    )


def test_mode_summary_names_the_component_the_estimate_is_in():
    origin = np.array([math.radians(45.0), math.radians(2.0), 3000.0])
    mix = _two_modes(origin)
    est = earth.ecef_to_lla(mix.to_ecef(np.array([[100.0, 5800.0]]))[0])
    s = modes.summarise(mix, est)
    assert s.n_modes == 2 and s.lead_weight == pytest.approx(0.7)
    # the estimate sits in the light, eastern mode: its mean is 200 m east, 100 m south
    np.testing.assert_allclose(s.offset_ne, [-100.0, 200.0], atol=1.0)
    np.testing.assert_allclose(s.cov_ne, np.diag([400.0**2, 200.0**2]))


def test_in_true_mode_from_the_evaluation():
    """The truth 1 km from the estimate's mode (sigma 300 m): outside; 300 m: inside."""
    origin = np.array([math.radians(45.0), math.radians(2.0), 3000.0])
    mix = _two_modes(origin)
    t = np.arange(3.0)
    est_ne = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    true_ne = np.array([[300.0, 0.0], [1000.0, 0.0], [0.0, 6000.0]])

    def lla(ne):
        return earth.ecef_to_lla(mix.to_ecef(ne))

    est_lla = lla(est_ne)
    log = modes.ModeLog(3)
    for i in range(3):
        log.record(i, modes.summarise(mix, est_lla[i]))

    class _Truth:
        pass

    truth = _Truth()
    truth.t, truth.lla = t, lla(true_ne)
    est = Estimate(t=t, lla=est_lla, cov_ne=None, dgz_dz=None, extra=log.extras())
    ds = compare(truth, {"pf": (est, 0.0)})
    np.testing.assert_array_equal(ds["pf_in_true_mode"].values, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(ds["pf_n_modes"].values, [2.0, 2.0, 2.0])


def test_cold_start_flies_with_the_adaptive_pf():
    """Shortened to 120 s: the PF starts with 20,000 particles and reports its modes."""
    from gravfg.maps import default_database
    from gravfg.runs.runner import run_flight

    s = config.load("cold_start").with_overrides(
        {"route.duration_s": 120.0, "pf.particles_max": 5000}
    )
    ds = run_flight(s, 0, ["ins", "pf"], default_database())
    n = ds["pf_n_particles"].values
    assert n[0] == 5000 and np.all((n >= 500) & (n <= 5000))
    k = ds["pf_n_modes"].values
    at = np.flatnonzero(np.isfinite(k))
    np.testing.assert_array_equal(ds.time.values[at], [30.0, 60.0, 90.0, 120.0])
    assert np.all((k[at] >= 1) & (k[at] <= s.smoother.mixture_components))
    w = ds["pf_lead_mode_weight"].values[at]
    assert np.all((w > 0) & (w <= 1))
    assert set(np.unique(ds["pf_in_true_mode"].values[at])) <= {0.0, 1.0}
    # the INS starts kilometres off: the 10 km per-axis alignment error is drawn
    assert ds["ins_radial_error_m"].values[0] > 1000.0


# --------------------------------------------------------------------- the smoothers' modes
WRONG_EAST_M = 4000.0


@pytest.fixture(scope="module")
def two_modes():
    """A 600 s paper flight told a 10 km initial sigma, with priors whose wrong mode wins first.

    The test builds the priors from the truth (the estimators never see it): every 60 s a
    prior with sigma 300 m; at 60, 120 and 180 s two modes, the wrong one 4 km east of the
    truth with weight 0.8; from 240 s the true one alone. The initial trajectory follows the
    wrong mode for the first 200 s, as a PF that first chose it would hand over, and the INS
    starts there (its initial error is the wrong mode's 4 km).
    """
    from gravfg.estimators.smoother import pf_priors
    from gravfg.maps import default_database
    from gravfg.sim import sensors, trajectory
    from gravfg.strapdown import pack

    s = config.load("liverpool_toulouse").with_overrides(
        {"route.duration_s": 600.0, "alignment.position_m": 10_000.0, "alignment.height_m": 1.0,
         "smoother.keyframe_interval_s": 1.0}  # keyframes counted in seconds below
    )  # fmt: skip
    db = default_database()
    truth = trajectory.generate(s.route, s.ins)
    data = sensors.simulate(s, truth, 0, database=db, gradiometer=True)
    pri = pf_priors(s, data, db, np.random.default_rng(0))
    x_key = np.array(
        [pack(truth.lla[k], truth.v_n[k], truth.C_nb[k]) for k in range(pri.t_key.size)]
    )
    lat = truth.lla[:, 0]
    r_e = earth.radii(lat)[1] + truth.lla[:, 2]
    shift = WRONG_EAST_M / (r_e * np.cos(lat))
    x_key[:200, 1] += shift[:200]
    mixtures = []
    for k in pri.prior_index:
        origin = truth.lla[k]
        cov = np.diag([300.0**2, 300.0**2])
        if k <= 180:
            mix = GaussianMixture2D(
                weights=np.array([0.8, 0.2]), means_ne=np.array([[0.0, WRONG_EAST_M], [0.0, 0.0]]),
                covs=np.array([cov, cov]), origin_lla=origin,
            )  # fmt: skip
        else:
            mix = GaussianMixture2D(np.ones(1), np.zeros((1, 2)), cov[None], origin)
        mixtures.append(mix)
    import dataclasses

    pri = dataclasses.replace(pri, x_key=x_key, mixtures=mixtures, inflation=1.0)
    data = dataclasses.replace(data, x0=x_key[0].copy())  # the INS enters in the wrong mode
    return s, db, truth, data, pri


def test_batch_recovers_from_a_wrong_first_mode(two_modes):
    """Max-mixture priors: the batch solution leaves the wrong mode it was started in.

    Every keyframe ends within 150 m of the truth (the shots and the priors at 300 m; the
    wrong mode is 4 km away), and the component selected at 60-180 s is the true one.
    """
    from gravfg.earth.geodesy import horizontal_error_ne
    from gravfg.estimators.smoother import Problem, solve_batch

    s, db, truth, data, pri = two_modes
    s_mix = s.with_overrides({"smoother.priors": "inflated"})
    res = solve_batch(
        Problem(s_mix, data, db, pri), Problem(s_mix, data, db, pri).initial_values(pri.x_key)
    )
    err = horizontal_error_ne(earth.ecef_to_lla(res.r), truth.lla[: res.r.shape[0]])
    assert np.max(np.hypot(err[:, 0], err[:, 1])) < 150.0
    for k, mix in zip(pri.prior_index, pri.mixtures, strict=True):
        if mix.k == 2:
            ne = mix.to_ne(res.r[k][None])
            assert np.argmax(mix.component_scores(ne)[0]) == 1, k
    # the single-Gaussian ablation of the same priors: 1.6 km wide at 3.2 km east, it pulls the
    # early keyframes east, but the shots and the later priors outweigh it here
    s_gauss = s_mix.with_overrides({"smoother.prior_form": "gaussian"})
    prob = Problem(s_gauss, data, db, pri)
    assert all(m.k == 1 for m in prob.mixtures)
    res_g = solve_batch(prob, prob.initial_values(pri.x_key))
    err_g = horizontal_error_ne(earth.ecef_to_lla(res_g.r), truth.lla[: res_g.r.shape[0]])
    assert np.mean(err_g[60:181, 1]) > np.mean(err[60:181, 1]) + 20.0


def test_moment_matched_prior_keeps_the_mean_and_covariance():
    """The ablation's Gaussian: the mixture's mean and total covariance (law of total variance)."""
    origin = np.array([math.radians(45.0), math.radians(2.0), 3000.0])
    mix = _two_modes(origin)
    g = mix.moment_matched()
    assert g.k == 1
    np.testing.assert_allclose(g.means_ne[0], [0.0, 0.3 * 6000.0])
    var_e = 0.7 * 300.0**2 + 0.3 * 200.0**2 + 0.7 * 0.3 * 6000.0**2
    np.testing.assert_allclose(g.covs[0], np.diag([0.7 * 300.0**2 + 0.3 * 400.0**2, var_e]))


def test_online_smoother_recovers_from_a_wrong_first_mode(two_modes):
    """The online smoother follows the priors' wrong mode at first and leaves it for the true.

    It starts in the wrong mode (the INS enters 4 km east), so the max-mixture selects the
    wrong component at 60-180 s; once the true mode alone is offered (240 s) its filtered
    estimate must be back: within 300 m of the truth over the last 300 s.
    """
    from gravfg.earth.geodesy import horizontal_error_ne
    from gravfg.estimators.smoother import Problem, solve_online

    s, db, truth, data, pri = two_modes
    s_mix = s.with_overrides({"smoother.priors": "inflated"})
    res = solve_online(Problem(s_mix, data, db, pri))
    n = res.r_filtered.shape[0]
    err = horizontal_error_ne(earth.ecef_to_lla(res.r_filtered), truth.lla[:n])
    radial = np.hypot(err[:, 0], err[:, 1])
    assert np.max(radial[300:]) < 300.0


def test_online_restart_follows_a_prior_that_rejects_the_estimate(two_modes):
    """``online_restart``: a prior whose only mode is 4 km from the prediction (sigma 300 m,
    beyond the chi-square 1e-5 point) restarts the window at its keyframe from the PF's state
    and cloud, and the filtered estimate is then at that prior (within 3 sigma); the next,
    true prior (180 s) rejects that in turn and brings it back (within 300 m after). Without
    the setting nothing restarts. The first 200 keyframes; every other prior the truth."""
    import dataclasses

    from gravfg.earth.geodesy import horizontal_error_ne
    from gravfg.estimators.smoother import Problem, solve_online

    s, db, truth, data, pri = two_modes
    k_jump = 120
    mixtures = []
    x_key = np.array([np.r_[truth.lla[k], truth.v_n[k], truth.C_nb[k].ravel()]
                      for k in range(pri.x_key.shape[0])])  # fmt: skip
    for k, mix in zip(pri.prior_index, pri.mixtures, strict=True):
        cov = mix.covs[-1]
        mean = np.array([[0.0, -WRONG_EAST_M]]) if k == k_jump else np.zeros((1, 2))
        mixtures.append(GaussianMixture2D(np.ones(1), mean, cov[None], mix.origin_lla))
    lat, h = truth.lla[k_jump, 0], truth.lla[k_jump, 2]
    x_key[k_jump, 1] -= WRONG_EAST_M / ((earth.radii(lat)[1] + h) * np.cos(lat))
    pri = dataclasses.replace(pri, mixtures=mixtures, x_key=x_key)
    data = dataclasses.replace(data, x0=np.r_[truth.lla[0], truth.v_n[0], truth.C_nb[0].ravel()])
    s_r = s.with_overrides({"smoother.priors": "inflated", "smoother.online_restart": True})
    res = solve_online(Problem(s_r, data, db, pri, n_keyframes=200))
    # (60 s: the first prior below the acquisition sigma, where the told 10 km start ends)
    np.testing.assert_array_equal(np.flatnonzero(res.restarted), [60, k_jump, 180])
    err = horizontal_error_ne(earth.ecef_to_lla(res.r_filtered), truth.lla[:200])
    assert abs(err[k_jump, 1] + WRONG_EAST_M) < 900.0 and abs(err[k_jump, 0]) < 900.0
    assert np.max(np.hypot(err[181:, 0], err[181:, 1])) < 300.0
    res0 = solve_online(Problem(s.with_overrides({"smoother.priors": "inflated"}), data, db, pri,
                                n_keyframes=200))  # fmt: skip
    assert not res0.restarted.any()


def test_online_smoother_follows_the_pf_while_it_acquires(two_modes):
    """``online_restart``: while the PF acquires, the online smoother's output is the PF's.

    The flight is told a 10 km start (above ``ACQUISITION_SIGMA_M``), and its priors at 60,
    120 and 180 s are multi-modal (0.8 on a mode 4 km east, 0.2 on the true one): until the
    first unimodal prior (240 s) every filtered and smoothed output is the PF's estimate and
    covariance, to rounding, and flagged ``acquiring``. At 240 s the window starts from that
    prior (restarted there, and nowhere else), within 3 of its 300 m sigmas, and the later
    true priors hold it within 300 m over the last 300 s. The same flight without the setting
    stays in the wrong mode at 60-180 s (the test above)."""
    from gravfg.earth.geodesy import horizontal_error_ne
    from gravfg.estimators.smoother import Problem, solve_online

    s, db, truth, data, pri = two_modes
    s_r = s.with_overrides({"smoother.priors": "inflated", "smoother.online_restart": True})
    res = solve_online(Problem(s_r, data, db, pri))
    np.testing.assert_array_equal(np.flatnonzero(res.acquiring), np.arange(240))
    np.testing.assert_array_equal(np.flatnonzero(res.restarted), [240])
    pf_r = earth.lla_to_ecef(pri.estimate.lla[:240])
    for r, cov in ((res.r_filtered, res.cov_filtered), (res.r_smoothed, res.cov_smoothed)):
        np.testing.assert_allclose(r[:240], pf_r, rtol=0, atol=1e-6)  # m
        np.testing.assert_allclose(cov[:240], pri.estimate.cov_ne[:240], rtol=1e-12)
    n = res.r_filtered.shape[0]
    err = horizontal_error_ne(earth.ecef_to_lla(res.r_filtered), truth.lla[:n])
    assert np.hypot(*err[240]) < 900.0
    assert np.max(np.hypot(err[300:, 0], err[300:, 1])) < 300.0
    assert np.all(np.isfinite(res.r_smoothed)) and np.all(np.isfinite(res.cov_smoothed))


def test_local_level_prior_coupling_matches_the_frame_rotation():
    """The smoothers' initial prior: a position error rotates ECEF attitude by the navigation
    frame's rotation (finite differences of C_en, independent of the closed form; to 1e-6 of
    the coupling), and the square-root information inverts to the coupled covariance (its
    correlations to 1e-9)."""
    from scipy.spatial.transform import Rotation

    from gravfg.estimators.smoother.imu_model import prior_covariances

    x0 = _packed_state()
    x0[6:15] = Rotation.from_euler("z", 37.0, degrees=True).as_matrix().ravel()
    sig = {"position": np.array([1e4, 1e4, 3.0]), "velocity": np.full(3, 0.5),
           "attitude": np.array([5e-5, 5e-5, 1.5e-3])}  # fmt: skip
    c = prior_covariances(x0, sig)
    C_nb = x0[6:15].reshape(3, 3)
    lat, lon, h = x0[:3]
    r_n, r_e = earth.radii(lat)
    T = np.zeros((3, 2))
    for j, (dlat, dlon) in enumerate(
        [(1.0 / (r_n + h), 0.0), (0.0, 1.0 / ((r_e + h) * math.cos(lat)))]
    ):
        d = Rotation.from_matrix(earth.C_en(lat, lon).T @ earth.C_en(lat + dlat, lon + dlon))
        T[:, j] = d.as_rotvec()  # NED rotation of the frame per metre north / east
    # covariance of body attitude with body position = C_nb^T T Sigma_pn C_nb (horizontal)
    sig_pn = np.diag([1e8, 1e8])
    got = c["pose"][0:3, 3:6] @ C_nb.T  # back to NED position columns
    want = C_nb.T @ T @ sig_pn
    # 1e-6 of the coupling: the finite difference's second-order terms (1 m steps on 6.4e6 m)
    np.testing.assert_allclose(got[:, :2], want, rtol=1e-6, atol=1e-6 * np.abs(want).max())
    W = c["navstate_sqrt_info"]
    d = 1.0 / np.sqrt(np.diag(c["navstate"]))  # compare correlations: the scales span 1e17
    got_corr = d[:, None] * np.linalg.inv(W.T @ W) * d
    np.testing.assert_allclose(got_corr, d[:, None] * c["navstate"] * d, atol=1e-9)


@pytest.mark.slow
def test_the_batch_leaves_the_false_mode_of_seed_2_flight_7():
    """The flight that found it (docs/modelling.md, PF priors in the smoother): the batch
    settled 10-17 km off for the whole hour, 16.5 km RMS, NEES 391, ending 15.2 km off;
    with the PF's rejecting clouds entered, 2.7 km, NEES 5.7, ending 5.0 km off (the PF
    4.8 km)."""
    from gravfg.maps import default_database
    from gravfg.runs.runner import run_flight

    s = config.load("cold_start", {"seed": 2})
    ds = run_flight(s, 7, ["batch"], default_database())
    r = ds["batch_radial_error_m"].values
    assert np.sqrt(np.mean(r**2)) < 4000.0
    assert np.nanmean(ds["batch_nees"].values) < 10.0
    assert r[-1] < 7000.0
