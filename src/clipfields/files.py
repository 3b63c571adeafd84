"""Atomic file writes and checksums: how every run, dataset and memory folder is written.

A file is written to a temp file beside it (``.<name>.XXXX.tmp``, the mode a plain ``open()``
would give it), fsynced and renamed onto its name (a folder likewise, :func:`temp_dir_beside`),
so a reader never sees half a file; sha256 digests let a folder's manifest check what it lists.
The bottom of the storage code: it imports nothing of clipfields, so any layer may use it.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import shutil
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file


def _umask_mode() -> int:
    """The mode a plain ``open()`` would give a new file (0o666 less the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and a rename."""
    path = Path(path)
    tmp = None
    try:
        tmp = temp_file_beside(path)
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise


def preallocate(fd: int, offset: int, length: int) -> None:
    """Reserve bytes ``[offset, offset + length)`` of open file ``fd`` on its disk, so that a
    full disk raises ``OSError`` (ENOSPC) here rather than SIGBUS later, when a memory map of
    the file is written: ``os.posix_fallocate``, or where the filesystem cannot
    (EOPNOTSUPP, EINVAL), zeros written in 8 MiB pieces."""
    import errno

    if length <= 0:
        return
    try:
        os.posix_fallocate(fd, offset, length)
        return
    except OSError as e:
        if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise
    piece = bytes(min(length, 8 << 20))
    done = 0
    while done < length:
        n = os.pwrite(fd, piece[: min(len(piece), length - done)], offset + done)
        done += n


def _temp_name(path: Path) -> Path:
    """A fresh temp name ``.<name>.XXXXXXXX.tmp`` beside ``path`` (48 random bits)."""
    return path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"


def temp_file_beside(path: Path) -> str:
    """A new empty temp file ``.<name>.XXXX.tmp`` in ``path``'s folder, with the mode a plain
    ``open()`` would give it, to be renamed onto ``path``. Writers that replace the file
    instead of writing into it (safetensors' ``save_file``) call :func:`fix_mode` after writing.

    The name is chosen before the file is created, so a signal that lands while ``open``
    creates it (the exception is raised as the call returns) removes it again; callers call
    this inside their own ``try`` (``tmp = None`` before it) and remove ``tmp`` on the way out.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        tmp = _temp_name(path)
        try:
            # 0o666 less the umask, as a plain open() gives; O_EXCL: never someone else's file
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return str(tmp)
        except FileExistsError:
            continue
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    raise FileExistsError(f"{path.parent}: no free temp name for {path.name}")


def temp_dir_beside(path: Path) -> Path:
    """A new empty temp folder ``.<name>.XXXX.tmp`` beside ``path``, with the mode a plain
    ``mkdir`` would give it, to be renamed onto ``path``; removed again when a signal lands as
    it is made (see :func:`temp_file_beside`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        tmp = _temp_name(path)
        try:
            os.mkdir(tmp, 0o777)
            return tmp
        except FileExistsError:
            continue
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    raise FileExistsError(f"{path.parent}: no free temp name for {path.name}")


def fix_mode(tmp: str) -> None:
    """Give a file the mode a plain ``open()`` would have given it."""
    os.chmod(tmp, _umask_mode())


def atomic_save_safetensors(path: Path, tensors: dict[str, np.ndarray], metadata=None) -> str:
    """Save numpy arrays as safetensors atomically; returns the file's sha256 hex digest."""
    path = Path(path)
    tmp = None
    try:
        tmp = temp_file_beside(path)
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, tmp, metadata=metadata)
        digest = sha256_file(Path(tmp))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        fix_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise
    return digest


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2) + "\n").encode())


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
