import os
import subprocess
import sys
import tempfile
from pathlib import Path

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


def pytest_configure(config):
    """Under pytest-xdist, compile numba's kernels once, before the workers start.

    On a fresh checkout numba's on-disk cache is empty, and a cold compile of the kernels a
    simulation uses costs about 100 CPU s (`mjca simulate` of the tiny scenario: 120 s of CPU
    cold, 6 s warm, measured 2026-12-17 at load 15). Without this, each worker and each mjca
    process the first tests start (Dask workers, the experiments' pool) compiled the same
    kernels at once. A failure here is left to the tests to show."""
    if not getattr(config.option, "numprocesses", None) or hasattr(config, "workerinput"):
        return
    from test_cli import TINY

    with tempfile.TemporaryDirectory(prefix="mjca-warm-") as folder:
        scenario = Path(folder) / "tiny.toml"
        scenario.write_text(TINY)
        mjca_bin = Path(sys.executable).parent / "mjca"
        subprocess.run([str(mjca_bin), "simulate", str(scenario), "-o", str(Path(folder) / "tiny.mcap"), "-q"],
                       cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=900, check=False)
