"""A map's stated gradient error (gravfg.maps.accuracy): what the estimators weigh shots by."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from gravfg import config
from gravfg.maps import accuracy, default_database
from gravfg.sim.trajectory import generate
from gravfg.units import MGAL


@pytest.fixture(scope="module")
def route():
    sc = config.load("liverpool_toulouse")
    return generate(sc.route, sc.ins).lla[::60]


def test_the_embedded_map_states_egm2008s_regional_error(route):
    """The embedded degree-2190 grid states the error docs/map_error_model.md derives for the
    route: 4.17 E RMS at 3000 m, half-value distance 4.44 km (the world's egm2008_error)."""
    m = accuracy.stated_gradient_error(default_database(), route)
    assert m.top_degree == 2190
    assert m.rms_E == pytest.approx(4.17, abs=0.01)
    assert m.half_value_km == pytest.approx(4.44, abs=0.01)
    # D = d_half / ln 2: exp(-d_half / D) = 1/2
    assert math.exp(-m.half_value_km * 1e3 / m.markov_distance_m) == pytest.approx(0.5)


def test_a_truncated_map_states_its_omission_from_its_own_degree():
    """Commission confined to 181..N and summing to its RMS^2; omission above N only; a
    degree-1000 map states more error than the full one (more omitted power)."""
    dv = accuracy.egm2008_error_degree_variances(commission_rms_mGal=3.0, top_degree=1000)
    assert dv.commission.sum() == pytest.approx((3.0 * MGAL) ** 2, rel=1e-12)
    assert np.all(dv.commission[dv.n > 1000] == 0) and np.all(dv.omission[dv.n <= 1000] == 0)
    full = accuracy.gradient_error_statistics(3000.0, omission_scale=0.05)
    cut = accuracy.gradient_error_statistics(3000.0, omission_scale=0.05, top_degree=1000)
    assert cut[0] > 1.1 * full[0] and cut[1] > full[1]


def test_map_top_degree_reads_the_grid_attribute():
    layer = SimpleNamespace(attrs={"degree": np.int64(1000)})
    assert accuracy.map_top_degree(SimpleNamespace(layers=[layer])) == 1000
    assert accuracy.map_top_degree(SimpleNamespace(layers=[SimpleNamespace(attrs={})])) == 2190
