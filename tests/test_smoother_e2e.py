"""End to end: a short flight of the paper's scenario through the runner, INS vs PF vs smoother.

The flight is 2400 s rather than 600 s: over the first 600 s the unaided INS is within
~6-45 m (the Table 1 biases have not yet had time to act) and no map-based estimator can beat
it by a margin; by 2400 s the INS has drifted by hundreds of metres. The whole module runs in
about 40 s.
"""

from __future__ import annotations

import numpy as np
import pytest

from gravfg import config
from gravfg.analysis import metrics
from gravfg.maps import default_database
from gravfg.runs.runner import run_flight

DURATION_S = 2400.0


@pytest.fixture(scope="module")
def flight():
    s = config.load("liverpool_toulouse").with_overrides({"route.duration_s": DURATION_S})
    return run_flight(s, 0, ["ins", "pf", "isam2", "batch"], default_database())


def _rms(ds, name):
    e = ds[f"{name}_radial_error_m"].values
    return float(np.sqrt(np.nanmean(e**2)))


def test_smoother_beats_pf_and_ins(flight):
    rms = {e: _rms(flight, e) for e in ("ins", "pf", "isam2", "batch")}
    print("route RMS radial error, m:", {k: round(v, 1) for k, v in rms.items()})
    for e in ("isam2", "batch"):
        assert rms[e] < rms["pf"], (e, rms)
        assert rms[e] < rms["ins"], (e, rms)


def test_filtered_trajectory_is_reported(flight):
    lat = flight["isam2_filtered_lat"].values
    lon = flight["isam2_filtered_lon"].values
    assert np.isfinite(lat).all() and np.isfinite(lon).all()
    assert np.all(flight["isam2_fallback"].values == 0)
    assert np.all(flight["batch_fallback"].values == 0)


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_nees_mostly_within_chi2_band(flight, name):
    nees = flight[f"{name}_nees"].values[1:]  # epoch 0: the perfectly known start
    assert np.isfinite(nees).all()
    lo, hi = metrics.nees_band(2, 1, 0.95)
    inside = np.mean((nees >= lo) & (nees <= hi))
    print(
        f"{name}: mean NEES {nees.mean():.2f}, {100 * inside:.0f} % of epochs in [{lo:.3f}, "
        f"{hi:.2f}], {100 * np.mean(nees <= hi):.0f} % below the upper bound"
    )
    # never over-confident ...
    assert np.mean(nees <= hi) > 0.95
    # ... and most epochs inside the two-sided band
    assert inside > 0.5
