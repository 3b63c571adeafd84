"""One writer per folder: :func:`writer_lock`, an advisory lock file (``.clipfields.lock``) that
a training, a build or an update holds on the folder it writes, so that a second process
writing the same folder is refused with one clear error instead of both running and the last
writer winning.

The lock is ``flock`` on the lock file (released by the kernel when the process dies, even by
SIGKILL: a stale lock file never blocks anyone). It is re-entrant within a process (an update
holds its run folder while the training it runs takes the same lock), and the file is removed
on release, checked by inode so that two processes never both think they hold it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import threading
from collections.abc import Iterator
from pathlib import Path

from clipfields.errors import ClipFieldsError

#: The lock file inside a locked folder.
LOCK_FILE = ".clipfields.lock"

_held: dict[str, int] = {}  # realpath of a locked folder -> how many holders in this process
_guard = threading.Lock()


class FolderBusyError(ClipFieldsError):
    """Another process is writing the folder (it holds its :data:`LOCK_FILE`)."""


def _holder(path: Path) -> str:
    """Who holds the lock and what it does, as its lock file says (``"PID\nWHAT"``)."""
    try:
        pid, _, what = path.read_text().partition("\n")
    except (OSError, UnicodeDecodeError):
        pid, what = "", ""
    who = f"process {pid.strip()}" if pid.strip().isdigit() else "another process"
    return f"{who} is already {what.strip() or 'writing it'}"


@contextlib.contextmanager
def writer_lock(folder: str | Path, what: str = "writing it") -> Iterator[Path]:
    """Hold ``folder``'s writer lock (created with the folder when missing) while the block
    runs; yields the folder.

    Args:
        folder: the run or dataset folder written.
        what: what this holder does (written into the lock file, for the message a refused
            second writer gets).

    Raises:
        FolderBusyError: another process holds the lock: ``"{folder}: process N is already
        {its what}; wait for it to finish or choose another folder"``.
    """
    folder = Path(folder)
    made = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    key = os.path.realpath(folder)
    with _guard:
        if key in _held:
            _held[key] += 1
            reentered = True
        else:
            reentered = False
    if reentered:
        try:
            yield folder
        finally:
            with _guard:
                _held[key] -= 1
        return
    path = folder / LOCK_FILE
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderBusyError(
                f"{folder}: {_holder(path)}; wait for it to finish or choose another folder"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:  # released and removed by its holder as we opened it
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n{what}\n".encode())
        with _guard:
            _held[key] = 1
        try:
            yield folder
        finally:
            with _guard:
                del _held[key]
            with contextlib.suppress(OSError):
                path.unlink()
    finally:
        os.close(fd)  # (releases the lock)
        if made:  # nothing was written into the folder made for the lock: it goes again
            with contextlib.suppress(OSError):
                folder.rmdir()
