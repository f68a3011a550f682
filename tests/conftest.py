import numpy as np
import pytest

from gravfg import config


@pytest.fixture(scope="session")
def paper():
    """The paper's scenario as shipped."""
    return config.load("liverpool_toulouse")


@pytest.fixture(scope="session")
def paper_truth(paper):
    from gravfg.sim import trajectory

    return trajectory.generate(paper.route, paper.ins)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def db():
    """The embedded EGM2008 map (session-wide: a database is never changed once built)."""
    from gravfg.maps import default_database

    return default_database()
