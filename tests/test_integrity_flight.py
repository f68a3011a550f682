"""The integrity monitor on a flight: a map fault is detected, not followed."""

from __future__ import annotations

import numpy as np
import pytest

from gravfg import config
from gravfg.maps import default_database
from gravfg.runs import runner


@pytest.mark.parametrize(("bias_E", "flagged"), [(0.0, (0.0, 0.01)), (30.0, (0.8, 1.0))])
def test_a_gradiometer_fault_is_flagged(bias_E, flagged):
    """600 s of the realistic world. Without a fault the batch smoother flags (almost) no
    epoch (alpha = 1e-3 per epoch); with a 30 E bias in every shot (7 sigma of the map's
    stated 4.2 E, a fault no model holds) the map-error state absorbs it and the residuals
    look white, but the state leaves its prior: more than 80 % of the epochs are flagged, the
    first within the first minute (the map-error state, or with the white map model the window
    offset test, sees what the residuals alone do not)."""
    over = {"route.duration_s": 600.0, "map_error.gradiometer_bias_E": bias_E}
    s = config.load("liverpool_toulouse_realistic", over)
    ds = runner.run_flight(s, 0, ["batch"], default_database())
    f = ds["batch_integrity_flag"].values
    assert flagged[0] <= np.nanmean(f) <= flagged[1]
    if bias_E:
        assert np.argmax(f > 0) <= 60
    assert np.all(np.isfinite(ds["batch_integrity_stat"].values[1:]))
