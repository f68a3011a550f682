"""Slow tier: the estimators that model the realistic world (``python -m pytest -m slow``).

Four 1800 s flights of ``liverpool_toulouse_realistic`` (alignment error, barometric altimeter
with bias and Gauss-Markov error, full gravity felt by the IMU, EGM2008's own error in the
map, coordinated flight), the estimators with the scenario's models, against the same flights
with the paper's models (README: 20 full flights). The online smoother is checked for what
its sliding window fixed (a valid marginal covariance at every epoch with the error states
in the window, and consistency on these flights), not for its long-flight accuracy, which
misses its targets (README). Three full flights of a second seed check the MPF with and
without the felt gravity disturbance modelled. Runtime ~5 min.
"""

from __future__ import annotations

import numpy as np
import pytest

from gravfg import config
from gravfg.analysis.bound import route_bound
from gravfg.maps import default_database
from gravfg.runs.runner import run_flight
from gravfg.sim.trajectory import generate

pytestmark = pytest.mark.slow

FLIGHTS = 4
PAPER_MODELS = {
    "smoother.altimeter_error": "ignore",
    "smoother.map_error": "ignore",
    "smoother.gravity_disturbance": "ignore",
    "smoother.priors": "inflated",
    "smoother.online_priors": "inflated",
    "smoother.online_linearisation": "local",
    "pf.map_error": "ignore",
    "pf.sigma_vel_mps": 0.05,
}


@pytest.fixture(scope="module")
def realistic():
    return config.load("liverpool_toulouse_realistic", {"route.duration_s": 1800.0})


@pytest.fixture(scope="module")
def flights(realistic):
    db = default_database()
    return [run_flight(realistic, f, ["ins", "pf", "batch", "isam2"], db) for f in range(FLIGHTS)]


def _pooled(flights, name, what):
    v = np.concatenate(
        [ds[f"{name}_{what}"].values[1:] for ds in flights if f"{name}_{what}" in ds]
    )
    return v


def _rms(flights, name):
    return float(np.sqrt(np.nanmean(_pooled(flights, name, "radial_error_m") ** 2)))


def test_the_batch_smoother_is_consistent_in_the_realistic_world(flights):
    """Mean NEES (2 dof) within [1, 4] (the issue's target band is [1.4, 2.8] over 20 full
    flights; four 1800 s flights of strongly correlated epochs scatter it by about a factor
    of two), at most 3 % of epochs outside the estimator's own 99 % ellipse, and no flagged
    epoch on a flight without faults beyond the monitor's false-alarm level (measured: NEES
    1.77, 0 % outside, 0 % flagged)."""
    n = _pooled(flights, "batch", "nees")
    flag = np.nanmean(_pooled(flights, "batch", "integrity_flag"))
    print(f"batch NEES {np.nanmean(n):.2f}, {100 * np.nanmean(n > 9.21):.1f} % outside, "
          f"{100 * flag:.1f} % flagged")  # fmt: skip
    assert np.isfinite(n).mean() > 0.99  # a covariance at every epoch
    assert 1.0 <= np.nanmean(n) <= 4.0
    assert np.nanmean(n > 9.21) <= 0.03
    assert np.nanmean(_pooled(flights, "batch", "integrity_flag")) <= 0.01


def test_the_batch_smoother_does_no_harm_and_nears_its_bound(flights, realistic):
    """RMS over the four flights at most 1.15 x the unaided INS's (measured 507 / 513 m: on 1800 s
    the realistic map adds little to an aligned INS) and within 1.3 x the smoothing bound
    that follows the world (477 m on this route)."""
    ins, batch = _rms(flights, "ins"), _rms(flights, "batch")
    assert batch <= 1.15 * ins
    db = default_database()
    truth = generate(realistic.route, realistic.ins)
    bound = route_bound(realistic, truth, db)
    print(f"batch RMS {batch:.0f} m, INS {ins:.0f} m, bound {bound['smoother_rms_m']:.0f} m")
    assert bound["smoother_rms_m"] > 300.0  # the world's bound, not the paper's (142 m)
    assert batch <= 1.3 * bound["smoother_rms_m"]


@pytest.mark.parametrize("name", ["isam2", "isam2_filtered"])
def test_the_online_smoother_has_valid_consistent_marginals_there(flights, name):
    """With the altimeter's error states in the window, GTSAM's fixed-lag smoother gave a
    marginal at < 1 % of a full flight's epochs (wrong by orders of magnitude before it threw);
    the sliding window gives one at every epoch. Mean NEES within [1, 4] and at most 5 % of
    epochs outside the 99 % ellipse on these short flights (correlated epochs: the band is
    wide), and RMS at most 1.15 x the INS's (on 1800 s the map adds little to an aligned INS)."""
    n = _pooled(flights, name, "nees")
    print(f"{name} NEES {np.nanmean(n):.2f}, {100 * np.nanmean(n > 9.21):.1f} % outside, "
          f"RMS {_rms(flights, name):.0f} m (INS {_rms(flights, 'ins'):.0f} m)")  # fmt: skip
    assert np.isfinite(n).mean() > 0.99
    assert 1.0 <= np.nanmean(n) <= 4.0
    assert np.nanmean(n > 9.21) <= 0.05
    assert _rms(flights, name) <= 1.15 * _rms(flights, "ins")


def test_the_papers_models_are_confidently_wrong_there(realistic):
    """The same two flights with the paper's models: mean batch NEES above 10 (measured 138),
    the failure this issue is about, so the test above is not passed by an easy world."""
    s = realistic.with_overrides(PAPER_MODELS)
    db = default_database()
    ds = [run_flight(s, f, ["batch"], db) for f in range(2)]
    print(f"paper's models: batch NEES {np.nanmean(_pooled(ds, 'batch', 'nees')):.1f}")
    assert np.nanmean(_pooled(ds, "batch", "nees")) > 10.0


MPF_SEED = 2  # not the README's seed


@pytest.fixture(scope="module")
def mpf_flights():
    """Three full flights of the realistic scenario on a second seed: the INS and the MPF as
    shipped (the felt gravity disturbance as an accelerometer-bias walk) and without that walk."""
    full = config.load("liverpool_toulouse_realistic", {"seed": MPF_SEED})
    bare = full.with_overrides({"mpf.gravity_disturbance": "ignore"})
    db = default_database()
    return [
        (run_flight(full, f, ["ins", "mpf"], db), run_flight(bare, f, ["mpf"], db))
        for f in range(3)
    ]


def test_the_realistic_mpf_is_consistent_with_the_felt_disturbance_modelled(mpf_flights):
    """The MPF holds one Kalman filter over velocity and attitude per particle; the gravity
    disturbance the world's accelerometers feel (about 20 mGal, correlated over 100 km) is an
    acceleration that filter does not expect, unless it is modelled as the smoothers model it.
    Modelled: mean NEES in [0.7, 2.8], at most 3 % outside its own 99 % ellipse and an RMS
    below 0.7 x the unaided INS's; without the walk it is confidently wrong (NEES above 4).
    Measured on these three flights: 1640 m, NEES 1.03, 0.0 % outside; without the walk 3493 m,
    NEES 9.84; INS 4083 m. The NEES band is wider below than the filters' [1.0, 2.8] over 20
    flights: three flights scatter the mean (20 full flights of this seed: NEES 1.30; of the
    README's: 1.50; without the walk 9.5 and 10.6, docs/results.md)."""
    with_walk = [a for a, _ in mpf_flights]
    without = [b for _, b in mpf_flights]
    n_with = _pooled(with_walk, "mpf", "nees")
    n_without = _pooled(without, "mpf", "nees")
    ins, mpf, bare = _rms(with_walk, "ins"), _rms(with_walk, "mpf"), _rms(without, "mpf")
    print(f"MPF RMS {mpf:.0f} m NEES {np.nanmean(n_with):.2f} "
          f"({100 * np.nanmean(n_with > 9.21):.1f} % outside); without the walk {bare:.0f} m "
          f"NEES {np.nanmean(n_without):.2f}; INS {ins:.0f} m")  # fmt: skip
    assert 0.7 <= np.nanmean(n_with) <= 2.8
    assert np.nanmean(n_with > 9.21) <= 0.03
    assert mpf <= 0.7 * ins
    assert np.nanmean(n_without) > 4.0
