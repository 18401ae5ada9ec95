import os
import tempfile

import numpy as np
import pytest

import mjca

# The tests (and the mjca processes they start) keep encoded robot models in a folder of their
# own, never in the user's cache.
os.environ["MJCA_CACHE_DIR"] = tempfile.mkdtemp(prefix="mjca-test-cache-")


@pytest.fixture(scope="session")
def panda() -> mjca.Robot:
    return mjca.Robot.load("panda")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
