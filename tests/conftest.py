"""Shared fixtures: paper parameters at small N, a quiet Warp on the CPU."""

import numpy as np
import pytest


@pytest.fixture(scope="session", autouse=True)
def quiet_warp():
    from warp_softarm.runtime import init_warp

    init_warp()
    yield


@pytest.fixture
def paper_params():
    from warp_softarm.model.params import make_params

    return make_params(50)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
