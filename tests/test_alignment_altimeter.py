"""The alignment error and the barometric altimeter of the realistic world.

References are independent of the code under test: the Gauss-Markov process's analytic
autocovariance ``sigma^2 exp(-|dt| / tau)``, geodesy through pyproj (ECEF) for the position
error, scipy's rotation vectors for the attitude error, and the rotation of a covariance by a
known heading for the smoother's priors.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pyproj import Transformer
from scipy.spatial.transform import Rotation

from gravfg.config import Alignment, Altimeter, load
from gravfg.earth import C_en
from gravfg.sim.sensors import aligned_state, altimeter_errors

T = np.arange(1.0, 3601.0)  # 1 Hz readings over an hour


def test_paper_altimeter_draws_exactly_what_it_always_did():
    """White noise only (the paper): the same numbers as ``noise_m * standard_normal`` of the
    same stream, so the paper's flights do not change."""
    a = Altimeter()
    got = altimeter_errors(a, T, np.random.default_rng(5))
    ref = a.noise_m * np.random.default_rng(5).standard_normal(T.size)
    np.testing.assert_array_equal(got, ref)


def test_gauss_markov_autocovariance_and_bias():
    """Over 3000 flights, the error's covariance at lags 0, tau/2, tau, 3 tau matches
    ``bias^2 + sigma^2 exp(-lag / tau)`` (+ the white variance at lag 0). Tolerance: 5 % of the
    lag-0 variance, about 3 sampling standard errors of a 3000-sample covariance."""
    a = Altimeter(noise_m=1.0, bias_m=4.0, markov_sigma_m=5.0, markov_tau_s=200.0)
    rng = np.random.default_rng(11)
    t = np.arange(1.0, 1001.0)
    e = np.stack([altimeter_errors(a, t, rng) for _ in range(3000)])
    assert abs(e.mean()) < 0.3  # zero mean: 4 m bias / sqrt(3000) = 0.07 m standard error
    var0 = a.noise_m**2 + a.bias_m**2 + a.markov_sigma_m**2
    i = 100
    for lag in (0, 100, 200, 600):
        cov = float(np.mean(e[:, i] * e[:, i + lag]))
        ref = a.bias_m**2 + a.markov_sigma_m**2 * np.exp(-lag / a.markov_tau_s)
        ref += a.noise_m**2 if lag == 0 else 0.0
        assert cov == pytest.approx(ref, abs=0.05 * var0), lag


def test_gauss_markov_uneven_reading_times():
    """The exact discretisation holds for uneven reading intervals: a reading 1000 s after the
    previous one is (nearly) independent of it, one 1 s after is (nearly) the same."""
    a = Altimeter(noise_m=0.0, markov_sigma_m=5.0, markov_tau_s=100.0)
    t = np.array([0.0, 1.0, 1001.0])
    rng = np.random.default_rng(3)
    e = np.stack([altimeter_errors(a, t, rng) for _ in range(4000)])
    c = np.corrcoef(e.T)
    assert c[0, 1] == pytest.approx(np.exp(-0.01), abs=0.01)
    assert abs(c[1, 2]) < 0.05
    assert e.std(axis=0) == pytest.approx(np.full(3, 5.0), rel=0.05)


def _x0():
    s = load("liverpool_toulouse")
    from gravfg.sim.trajectory import generate

    return generate(s.route.__class__(**{**dataclasses.asdict(s.route), "duration_s": 10.0}),
                    s.ins).initial_state  # fmt: skip


def test_no_alignment_error_is_the_truth():
    x0 = _x0()
    np.testing.assert_array_equal(aligned_state(x0, Alignment(), np.random.default_rng(0)), x0)


def test_alignment_error_statistics():
    """The drawn errors, measured independently (pyproj ECEF + the NED rotation for position,
    scipy rotation vectors for attitude), have the declared sigmas (within 4 % for 4000 draws,
    about 2.5 standard errors of a standard deviation)."""
    x0 = _x0()
    cfg = Alignment(draw_error=True, position_m=3.0, velocity_mps=0.05, roll_pitch_urad=30.0,
                    heading_urad=1150.0)  # fmt: skip
    rng = np.random.default_rng(2)
    xs = np.stack([aligned_state(x0, cfg, rng) for _ in range(4000)])
    to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)

    def ecef(x):
        return np.array(to_ecef.transform(np.degrees(x[..., 1]), np.degrees(x[..., 0]), x[..., 2]))

    d_e = (ecef(xs) - ecef(x0)[:, None]).T
    d_n = d_e @ C_en(x0[0], x0[1])  # rows: N, E, D
    np.testing.assert_allclose(d_n.std(axis=0), 3.0, rtol=0.04)
    np.testing.assert_allclose((xs[:, 3:6] - x0[3:6]).std(axis=0), 0.05, rtol=0.04)
    C0 = x0[6:15].reshape(3, 3)
    psi = np.stack([Rotation.from_matrix(x[6:15].reshape(3, 3) @ C0.T).as_rotvec() for x in xs])
    np.testing.assert_allclose(psi.std(axis=0), [30e-6, 30e-6, 1150e-6], rtol=0.04)
    C = xs[:, 6:15].reshape(-1, 3, 3)
    assert np.abs(C @ C.transpose(0, 2, 1) - np.eye(3)).max() < 1e-12  # still rotations


def test_smoother_priors_rotate_into_the_body_frame():
    """Anisotropic NED sigmas become body-frame covariances: heading east, body x is east and
    body y (right wing) is south, so sigma (N, E, D) = (1, 2, 3) m gives body variances
    (4, 1, 9); isotropic sigmas stay exactly diagonal (the paper's priors unchanged)."""
    from gravfg.estimators.smoother.imu_model import prior_covariances

    x0 = np.zeros(15)
    x0[0], x0[1], x0[2] = 0.8, 0.1, 3000.0
    x0[6:15] = Rotation.from_euler("z", 90, degrees=True).as_matrix().ravel()  # C_nb, yaw 90
    sig = {"position": np.array([1.0, 2.0, 3.0]), "velocity": np.full(3, 0.01),
           "attitude": np.array([3e-5, 3e-5, 1e-3])}  # fmt: skip
    c = prior_covariances(x0, sig)
    np.testing.assert_allclose(c["position"], np.diag([4.0, 1.0, 9.0]), atol=1e-12)
    np.testing.assert_allclose(np.diag(c["attitude"]), [9e-10, 9e-10, 1e-6], atol=1e-18)
    np.testing.assert_array_equal(c["velocity_body"], np.diag(np.full(3, 1e-4)))
    np.testing.assert_array_equal(c["velocity_e"], np.diag(np.full(3, 1e-4)))


def test_pf_cloud_covers_a_told_heading_error():
    """The PF's initial attitude spread is at least the heading sigma it is told (1150 urad,
    13 times its own process-noise step); the paper's told sigmas leave its spread unchanged."""
    from gravfg.estimators.pf import ATT, CorrectionModel

    s = load("liverpool_toulouse")
    model = CorrectionModel(s, None)
    told = Alignment(draw_error=True, heading_urad=1150.0).sigmas
    p = model.initial(20000, np.random.default_rng(0), told)
    assert p[:, ATT][:, 2].std() == pytest.approx(1150e-6, rel=0.03)
    paper = model.initial(50, np.random.default_rng(0), s.alignment.sigmas)
    np.testing.assert_array_equal(paper, model.initial(50, np.random.default_rng(0)))


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("alignment.draw_error", 1, "expected true or false"),
        ("alignment.heading_urad", 0.0, "expected a value > 0"),
        ("altimeter.markov_tau_s", 0.0, "expected a value > 0"),
        ("altimeter.bias_m", -1.0, "expected a value >= 0"),
        ("world.imu_gravity", "egm", "expected one of ['normal', 'full']"),
        ("world.attitude", "banked", "expected one of ['wings_level', 'coordinated']"),
        ("map_error.commission_rms_mGal", -1.0, "expected a value in [0.0, 100.0]"),
    ],
)
def test_new_keys_are_validated(key, value, words):
    """Every key of the realistic world is checked like the others: a ScenarioError naming the
    section, the key, the value and what was expected."""
    from gravfg.config import ScenarioError

    sec, k = key.split(".")
    with pytest.raises(ScenarioError) as exc:
        load("liverpool_toulouse", {key: value})
    msg = str(exc.value)
    assert f"[{sec}]" in msg and f"'{k}'" in msg and words in msg, msg
