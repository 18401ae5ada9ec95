"""Compiled kernels (numba, ``cache=True``) of the fast frame path (``mjca.fastpath``) and of
the reference functions that share their formulas, one module per stage:

- ``image``: the image pass (metres, flying pixels, deprojection, base frame, crop);
- ``voxel``: the voxel grid; ``knn``: statistical outlier removal;
- ``selffilter``: the collision parts' certain cases; ``neighbours``: the isolated-point stage;
- ``skeleton``: point-segment projection, the nearest point and the capsule test (SPEC 3-4);
- ``payload``: the carried payloads' surfaces (SPEC 10.3);
- ``forces``: eq. (6)'s magnitude, the per-segment contributions and the merge (8).

Each kernel reproduces one step of the reference path (``mjca.camera``, ``mjca.cloud``,
``mjca.selffilter``) with the same floating-point formulas, in the same order where the order
decides the result (a voxel's centroid sums its points in input order, as Open3D does), so
that the two paths agree to rounding; where a formula is used by both paths, both call the
one kernel (``mjca.forces.merge_forces`` and ``repulsion_magnitude``, the reference
self-filter's capsule test). None of them allocates what the caller can hand in: buffers come
from ``mjca.fastpath.FastFrame``, built once. No parallel kernels (numba's thread pools are
not safe beside the callers' own threads): ``FastFrame`` runs two kernels at once in a thread
of its own where it has two threads (the voxel grid beside the image pass, the self-filter and
half of the kNN search beside the other half), each kernel releasing the GIL.

A kernel calls compiled helpers of its own module only: numba's cache checks the source
file of the kernel it loads, not that of the functions it calls, so a helper shared across
modules could be changed without its callers being recompiled.

Compiling every kernel into an empty cache takes about 9 s (once per machine and source
version); later processes load the machine code from numba's cache (``__pycache__`` in this
folder, or numba's user-wide cache where that is not writable; ``NUMBA_CACHE_DIR`` moves it)
in about 0.4 s, on the first use of ``mjca.fastpath``, ``skeleton_distance`` or
``joint_forces``.
"""

#: The options of every kernel here: cached on disk, the GIL released, IEEE arithmetic (the
#: reference's results), no bounds checks.
JIT = dict(cache=True, nogil=True, fastmath=False, boundscheck=False)

# ``mjca._control_kernels`` (the payloads' velocity dampers) imports the payload primitives'
# formulas from here: they are the distance stage's own.
from .payload import _payload_closest, _payload_sd  # noqa: E402,F401
