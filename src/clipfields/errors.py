"""User-facing errors.

Every problem caused by the user's input (a bad path, a malformed file, a non-rigid pose, an
empty vocabulary...) raises :class:`ClipFieldsError` or a subclass. The CLI prints its message
on one line and exits non-zero without a traceback; anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations

from pathlib import Path


class ClipFieldsError(Exception):
    """An error caused by the user's input, with a message that says what to fix."""

    exit_code = 2


class CaptureError(ClipFieldsError):
    """A problem with a capture: names the file and, where known, the frame.

    Args:
        problem: what is wrong, e.g. ``"rotation is not orthonormal (|R^T R - I| = 0.3)"``.
        path: the offending file or folder.
        frame: the frame index (position in the capture) if the problem is in one frame.
    """

    def __init__(self, problem: str, path: str | Path | None = None, frame: int | None = None):
        self.problem = problem
        self.path = None if path is None else str(path)
        self.frame = frame
        parts = []
        if self.path:
            parts.append(self.path)
        if frame is not None:
            parts.append(f"frame {frame}")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {problem}" if prefix else problem)


class DatasetError(ClipFieldsError):
    """A problem with a labelled point dataset folder."""


class RunError(ClipFieldsError):
    """A problem with a run folder (missing/truncated weights, incompatible version...)."""
