import os
import tempfile

import numpy as np
import pytest
from hypothesis import settings

import mjca

# CI runs the same hypothesis examples every time, and writes no example database into the
# checkout; HYPOTHESIS_PROFILE=explore draws new examples (and keeps the failing ones).
settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# The tests (and the mjca processes they start) keep encoded robot models in a folder of their
# own, never in the user's cache.
os.environ["MJCA_CACHE_DIR"] = tempfile.mkdtemp(prefix="mjca-test-cache-")


@pytest.fixture(scope="session")
def panda() -> mjca.Robot:
    return mjca.Robot.load("panda")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
