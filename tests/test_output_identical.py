"""``mjca filter`` writes, byte for byte, what it wrote before ``mjca.io`` was split (issue 11).

The oracle: digests of the outputs of commit d6f42e1 (the code before the split), taken by
running that commit on the same inputs (tests/output_digest.py says how). The inputs are made
from numpy patterns by ``rosbags`` and ``mcap``, not by mjca. Any change to a message, a schema,
a channel or the metadata changes a digest; a change that is meant (a new field, a new topic)
comes with new digests from a run of the code before it and after it, whose difference is what
was meant.

The digests hold for the dependency versions they were taken with (floating-point results of
Open3D, numba, Pinocchio and the encoders of trimesh and protobuf may differ in the last bit
elsewhere): with other versions the test is skipped, saying so.
"""

from __future__ import annotations

import importlib.metadata

import pytest

from output_digest import INPUTS, filter_digests

#: name -> sha256 of the output of d6f42e1 (tests/output_digest.py, run by hand on that commit).
BEFORE_SPLIT = {
    "ros": "008b3a3edc65a86774aa1970c7be596b7a71a2b273a9fd5aa5dd80c5f7bf4e04",
    "ros_frame_commands": "bdb78dbb8240bee8e2234c6e84a653867eb3bf8e4905b66a98900aae36d92987",
    "foxglove": "3773630445c79e3a2801c3d5d6c2598f2529dea6603a371dd4ca8bff006de7e7",
}
#: The versions the digests were taken with.
VERSIONS = {
    "numpy": "2.4.6",
    "numba": "0.68.1",
    "open3d-cpu": "0.20.0",
    "pin": "4.1.0",
    "trimesh": "5.2.5",
    "protobuf": "7.37.0",
    "mcap": "1.6.0",
    "foxglove-schemas-protobuf": "0.4.0",
    "scipy": "1.17.1",
    "pycollada": "0.9.3",
    "example-robot-data": "6.0.0",
    "rosbags": "0.11.9",
}


def _other_versions() -> list[str]:
    out = []
    for name, version in VERSIONS.items():
        try:
            have = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            have = "none"
        if have != version:
            out.append(f"{name} {have} (digests taken with {version})")
    return out


def test_the_digests_cover_every_input():
    assert set(BEFORE_SPLIT) == set(INPUTS)


@pytest.mark.skipif(bool(_other_versions()), reason="other versions: " + "; ".join(_other_versions()))
def test_filter_output_is_what_it_was_before_the_split(tmp_path):
    assert filter_digests(tmp_path) == BEFORE_SPLIT
