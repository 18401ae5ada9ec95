"""mjca's errors: one tree, so that a caller (the CLI) can tell bad input from a failure.

Modelled on the ``mcap`` library's ``exceptions.py``: a root class, and a class per kind of
problem under it::

    MjcaError                    anything mjca raises on purpose
    └── InputError               bad user input: a file, option, parameter, scenario,
        │                        intrinsics or robot configuration (also a ValueError)
        ├── RecordingError       a recording that cannot be read as one (a topic, a field)
        └── OutputPathError      an output path that cannot be written

Every message is one line and names the file, key, topic or field at fault. Anything else a
library call raises (a ``ValueError`` of numpy, a bug) is internal: ``mjca`` exits 1 for it
and 2 for an ``InputError``.
"""

from __future__ import annotations

__all__ = ["InputError", "MjcaError", "OutputPathError", "RecordingError"]


class MjcaError(Exception):
    """The root of the errors mjca raises on purpose."""


class InputError(MjcaError, ValueError):
    """Bad input from the user: a file, an option, a parameter, a scenario, the intrinsics or
    a robot configuration. A ``ValueError`` too, so that callers catching that still do."""


class RecordingError(InputError):
    """Bad input to a reader: a file that is not a recording, a topic or field that is missing
    or not understood, a calibration that cannot be found."""


class OutputPathError(InputError):
    """An output path that cannot be written: its folder is missing or read-only, or it is a
    folder itself."""
