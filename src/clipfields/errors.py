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


class DiskFullError(ClipFieldsError):
    """No space left on the device (or quota) for a file being written: raised before any
    byte of it is mapped (the space is reserved up front), with its temp file removed."""


class StoreNotCachedWarning(UserWarning):
    """A run's feature store could not be written to its cache (no space left on the device):
    it is computed in RAM for this process, which goes on answering (the server, the viewer,
    a Python program). ``reason`` is the :class:`DiskFullError`'s message. The one-shot
    commands (``query``, ``localize``, ``segment``, ``goto``) end with it as their ``error:``
    line instead: each call would compute the whole store again."""

    def __init__(self, message: str, reason: str = ""):
        super().__init__(message)
        self.reason = reason or message


def bad_option(name: str, value, want: str):
    """Raise the one-line :class:`ClipFieldsError` for a bad configuration value, naming its
    Python field (``"TrainConfig.steps"``). The library never names command-line flags; the
    CLI rewrites field names into the flags the user typed (``clipfields.cli.translate``)."""
    raise ClipFieldsError(f"{name} must be {want}, got {value!r}")


def check_int(name: str, value, lo: int, hi: int) -> None:
    """:func:`bad_option` unless ``value`` is an integer (not a bool) in ``[lo, hi]``."""
    import numbers

    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not lo <= value <= hi:
        bad_option(name, value, f"an integer in [{lo}, {hi}]")
