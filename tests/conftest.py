import numpy as np
import pytest

import mjca


@pytest.fixture(scope="session")
def panda() -> mjca.Robot:
    return mjca.Robot.load("panda")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
