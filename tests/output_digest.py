"""The inputs and the digest of tests/test_output_identical.py: ``mjca filter`` outputs before and
after the split of ``mjca.io`` (issue 11) must be byte-identical.

The inputs are written by ``rosbags`` and ``mcap`` (tests/recording_fixtures.py) from numpy
patterns: nothing of mjca makes them, so a change to mjca's renderer or writer cannot move them.
The digest covers every record of the output in file order: schemas (id, name, encoding, data),
channels (id, schema, topic, encoding, metadata), messages (channel, sequence, log and publish
time, data bytes) and the metadata record, with the input folder's path replaced by ``<dir>``
(the only value that depends on where the test runs) and ``urdf`` (the installed URDF's path)
left out, and so are the metadata keys issue 18 added (``NEW_METADATA``: the code before the
split wrote none of them). The filter runs check no joint limits (``joint_limit_tolerance``
inf: the code before had no such check, and the scenes' random states go beyond the Panda's). What zstd makes of the chunks is not covered (the chunks' content is).

Run as a script with the code to compare on the path, it prints the digests::

    PYTHONPATH=/tmp/orig:tests .venv/bin/python tests/output_digest.py /tmp/digest-inputs

(``/tmp/orig``: ``git worktree add /tmp/orig d6f42e1``, the commit before the split.)
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import sys
from pathlib import Path

import numpy as np

from recording_fixtures import CAMERA_FRAME, H, W, foxglove_scene, ros_scene, write_bag, write_foxglove

__all__ = ["INPUTS", "NEW_METADATA", "output_digest", "write_inputs"]

#: Metadata keys written since the digests were taken (issue 18), left out of the digest.
NEW_METADATA = ("frames_skipped_first", "damaged_chunks", "joint_limit_tolerance", "reorder_window")

#: name -> the options of the filter run (``mjca.session.filter_recording`` keywords).
INPUTS = {
    "ros": {"rho": 1.1},  # rho beyond the obstacle's distance: forces, arrows, avoidance
    "ros_frame_commands": {"commands": "frame", "robot_meshes": "collision"},
    "foxglove": {"robot_meshes": "none"},
}


def _obstacle_depth(i: int, h: int = H, w: int = W) -> np.ndarray:
    """A plane at 1.4-1.6 m with a nearer block that moves frame by frame (mm, 0 invalid)."""
    v, u = np.mgrid[0:h, 0:w]
    depth = (1400 + 3 * u + 2 * v).astype(np.uint16)
    depth[10:30, 8 + 3 * i : 28 + 3 * i] = 900 + 10 * i
    depth[(u + 2 * v + i) % 11 == 0] = 0
    return depth


def write_inputs(folder: Path) -> dict[str, Path]:
    """The recordings of ``INPUTS`` in ``folder``: name -> the path to give mjca filter."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ros = ros_scene(n_images=8, depth_for=_obstacle_depth, seed=11)
    bag = write_bag(folder / "ros", ros.messages)
    _, messages = foxglove_scene(n_images=6, seed=5)
    fox = write_foxglove(folder / "foxglove.mcap", messages)
    return {"ros": bag, "ros_frame_commands": bag, "foxglove": fox}


def output_digest(path: Path, folder: Path) -> str:
    """sha256 of an MCAP's records (see the module's docstring); ``folder`` is replaced by ``<dir>``."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    h = hashlib.sha256()
    where = str(Path(folder).resolve())
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=False).records:
            if isinstance(record, Schema):
                item = ("schema", record.id, record.name, record.encoding, record.data.hex())
            elif isinstance(record, Channel):
                item = ("channel", record.id, record.schema_id, record.topic, record.message_encoding,
                        sorted(record.metadata.items()))
            elif isinstance(record, Message):
                item = ("message", record.channel_id, record.sequence, record.log_time, record.publish_time,
                        record.data.hex())
            elif isinstance(record, Metadata):
                values = {k: v.replace(where, "<dir>") for k, v in record.metadata.items() if k != "urdf" and k not in NEW_METADATA}
                item = ("metadata", record.name, sorted(values.items()))
            else:
                continue
            h.update(json.dumps(item).encode())
    return h.hexdigest()


def _takes_options() -> bool:
    """Whether this mjca's FilterSession takes ``joint_limit_tolerance`` (the code before the
    split, run by hand, does not)."""
    from mjca.session import FilterSession

    return "joint_limit_tolerance" in inspect.signature(FilterSession).parameters


def filter_digests(folder: Path) -> dict[str, str]:
    """Write the inputs in ``folder``, filter each (what ``mjca filter`` runs), digest each output."""
    import mjca
    from mjca.session import filter_recording

    folder = Path(folder).resolve()
    inputs = write_inputs(folder)
    out = {}
    for name, options in INPUTS.items():
        target = folder / f"{name}.mjca.mcap"
        options = dict(options)
        rho = options.pop("rho", None)
        if rho is not None:
            options["params"] = mjca.PipelineParams(rho=rho)
            options["control_params"] = mjca.ControlParams(rho=rho)
        if _takes_options():
            options["joint_limit_tolerance"] = math.inf
        summary = filter_recording(inputs[name], target, **options)
        if summary.frames == 0:
            raise RuntimeError(f"filter {name}: no frame processed ({summary.frames_skipped})")
        out[name] = output_digest(target, folder)
    return out


if __name__ == "__main__":  # pragma: no cover - the by-hand check against another checkout
    import mjca

    print(f"mjca from {mjca.__file__}", file=sys.stderr)
    for name, digest in filter_digests(Path(sys.argv[1])).items():
        print(f"{name} {digest}")
