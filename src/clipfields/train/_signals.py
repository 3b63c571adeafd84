"""Stopping and full disks: SIGINT/SIGTERM recorded between steps (:class:`StopRequest`), the
exceptions a stop raises (:class:`TrainingStopped`, :class:`Terminated`), and telling a full
disk from other write errors (:func:`is_disk_full`).
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path


class TrainingStopped(KeyboardInterrupt):
    """Training stopped by SIGINT/SIGTERM (:class:`StopRequest`): the step it reached and the
    step of the checkpoint the run folder now holds (None: none could be written).

    A :class:`KeyboardInterrupt`, so code that handles Ctrl-C handles it too.
    """

    def __init__(self, signum: int, run_dir: Path, step: int, saved_step: int | None,
                 target: int | None):  # fmt: skip
        super().__init__(signum)
        self.signum, self.run_dir, self.step = signum, Path(run_dir), step
        self.saved_step, self.target = saved_step, target


class Terminated(KeyboardInterrupt):
    """SIGTERM raised as an exception (see :class:`StopRequest` and ``clipfields.commands``),
    so ``finally`` blocks and temp-file cleanup run as for Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class StopRequest:
    """While active (main thread only), SIGINT and SIGTERM do not interrupt training mid-step:
    the first one is recorded in ``signum`` and the training loop stops after the current
    step, writes a checkpoint and raises :class:`TrainingStopped`; a second one interrupts at
    once (:class:`KeyboardInterrupt` / :class:`Terminated`; temp files of a checkpoint being
    written are removed on the way out). Previous handlers are restored on exit."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _handler(self, signum, frame):
        if self.signum is not None:  # asked twice: stop now
            raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)
        self.signum = signum

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def is_disk_full(e: BaseException) -> bool:
    """Whether ``e`` is a full disk (or quota): ``OSError`` ENOSPC/EDQUOT, or safetensors'
    own error for it (it reports I/O errors as ``SafetensorError`` text)."""
    import errno

    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(e)
    return "No space left on device" in text or "StorageFull" in text or "Disk quota" in text


def _warn_unsaved(run_dir: Path, step: int, saved_step: int | None, e: BaseException) -> None:
    import sys

    kept = f"it still holds step {saved_step}" if saved_step is not None else "no checkpoint yet"
    print(
        f"warning: {run_dir}: no space left on device: the checkpoint of step {step} was not "
        f"written ({kept}); training goes on and retries at the next checkpoint and the end",
        file=sys.stderr,
    )
