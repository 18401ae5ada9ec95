"""``mjca filter`` writes, byte for byte, what it wrote before ``mjca.io`` was split (issue 11).

The oracle: digests of the outputs of commit d6f42e1 (the code before the split), taken by
running that commit on the same inputs (tests/output_digest.py says how). The inputs are made
from numpy patterns by ``rosbags`` and ``mcap``, not by mjca. Any change to a message, a schema,
a channel or the metadata changes a digest; a change that is meant (a new field, a new topic)
comes with new digests from a run of the code before it and after it, whose difference is what
was meant.

The digests hold for the dependency versions and the processor they were taken with
(floating-point results of Open3D, numba, Pinocchio and the encoders of trimesh and protobuf may
differ in the last bit elsewhere; numba compiles for the host's instruction set): with other
versions, or on a processor with no digests in ``DIGESTS``, the test is skipped, saying so.
"""

from __future__ import annotations

import importlib.metadata

import pytest

from output_digest import INPUTS, filter_digests

#: name -> sha256 of the output of d6f42e1 (tests/output_digest.py, run by hand on that commit;
#: the controller's outputs left out, as issue 10 changed them on purpose: see CONTROL_OUTPUTS),
#: per processor: numba compiles for the host's instruction set (FMA contraction, AVX-512), and
#: Open3D's and Eigen's kernels dispatch on it, so the last bits of the arithmetic, and with
#: them the digests, follow the processor. Each set is d6f42e1's own output on that processor.
DIGESTS = {
    # an Intel Xeon @ 2.00GHz (sessions 1-8)
    "GenuineIntel": {
        "ros": "a0f44e98e663f994f812c9c2afcee67ca649edbeee263e796ee90fc09142eb16",
        "ros_frame_commands": "97a00af4b8b025c7d2be0a4f44e58482e167131a998c756eb8379aa4266ce261",
        "foxglove": "e8f6e1eb6e10a0a8b862dd9203dda39bcf0a9addbce2bc31686097dd36d2a73a",
    },
    # an AMD EPYC, LLVM's znver3 (session 9, 2026-12-17: d6f42e1 run there as the docstring of
    # tests/output_digest.py says; main 212a248 wrote the same bytes)
    "AuthenticAMD znver3": {
        "ros": "953280732b15dbabe602bf7e67779b1979105925dbc521955c5fd92904d699e9",
        "ros_frame_commands": "70c48dbc107c4d9bd2e4111585632de1d041e23f4bf5b30919bf5542d45fdb3b",
        "foxglove": "a3963b3659aa20ac30e857668384584e9dcf3428b8d416e1d08c3ab61afde580",
    },
}
BEFORE_SPLIT = DIGESTS["GenuineIntel"]


def _processor() -> str:
    """The host's processor as DIGESTS names it: the vendor, and for AMD LLVM's name of the CPU."""
    vendor = ""
    try:
        with open("/proc/cpuinfo") as f:
            vendor = next((line.split(":", 1)[1].strip() for line in f if line.startswith("vendor_id")), "")
    except OSError:
        pass
    if vendor == "AuthenticAMD":
        import llvmlite.binding

        return f"{vendor} {llvmlite.binding.get_host_cpu_name()}"
    return vendor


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
    for digests in DIGESTS.values():
        assert set(digests) == set(INPUTS)


@pytest.mark.skipif(bool(_other_versions()), reason="other versions: " + "; ".join(_other_versions()))
@pytest.mark.skipif(_processor() not in DIGESTS,
                    reason=f"no digests taken on this processor ({_processor()!r}; tests/output_digest.py says how)")
def test_filter_output_is_what_it_was_before_the_split(tmp_path):
    assert filter_digests(tmp_path) == DIGESTS[_processor()]
