"""Issue 12 review fixes: one source for each constant and rule, no silent fallbacks or shims.

Each test fails on the code before its fix (the item's name is in the test's name).
"""

from __future__ import annotations

import numpy as np
import pytest

from gravfg import config

SHORT = {"route.duration_s": 120, "pf.particles": 50}


@pytest.fixture(scope="module")
def db():
    from gravfg.maps import default_database

    return default_database()


@pytest.fixture(scope="module")
def short():
    return config.load("liverpool_toulouse", SHORT)


@pytest.fixture(scope="module")
def sim(short, db):
    from gravfg.runs.runner import simulate_flight

    return simulate_flight(short, 0, db)


# ------------------------------------------------------------------ A2
def test_A2_pf_prior_inflation_defaults_to_the_scenario(short, db, sim):
    """The PF mixture priors' covariance inflation (the double-counting guard) has one source,
    ``smoother.prior_inflation``: pf_priors without an explicit inflation uses the scenario's
    value, not a module constant."""
    from gravfg.estimators.smoother import priors

    _, data = sim
    s = short.with_overrides({"smoother.prior_inflation": 3.0})
    assert priors.pf_priors(s, data, db, np.random.default_rng(0)).inflation == 3.0
    assert not hasattr(priors, "PRIOR_INFLATION")
