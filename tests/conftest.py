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
