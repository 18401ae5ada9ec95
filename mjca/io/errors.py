"""The readers' error, from the one tree of ``mjca.errors`` (kept for ``mjca.io.errors`` imports)."""

from __future__ import annotations

from ..errors import RecordingError

__all__ = ["RecordingError"]
