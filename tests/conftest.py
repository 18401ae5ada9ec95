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


# The files whose tests take longest (the simulated paper experiments, the Dask sweeps, the
# progress and CLI runs in subprocesses, the trimesh oracles) are handed out first, so that
# under `make test` (pytest-xdist, whole files to a worker) no worker is left with one of them
# while the others have finished. Within a file the order stays as written.
LONG_FILES = ("test_sim_loop.py", "test_sweep.py", "test_cli_progress.py", "test_cli.py", "test_selffilter.py",
              "test_examples.py", "test_payload_distance.py", "test_sim_speed_equivalence.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))
