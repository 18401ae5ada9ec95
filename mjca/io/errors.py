"""The one error type of ``mjca.io`` readers."""

from __future__ import annotations

__all__ = ["RecordingError"]


class RecordingError(ValueError):
    """Bad input to a reader: a file that is not a recording, a topic or field that is missing
    or not understood, a calibration that cannot be found. The message is one line and names
    the file, topic or field."""
