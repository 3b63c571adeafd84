"""Atomic file writes and checksums: how every run, dataset and memory folder is written.

A file is written to a temp file beside it (``.<name>.XXXX.tmp``, the mode a plain ``open()``
would give it), fsynced and renamed onto its name, so a reader never sees half a file; sha256
digests let a folder's manifest check what it lists. The bottom of the storage code: it imports
nothing of clipfields, so any layer may use it.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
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
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def temp_file_beside(path: Path) -> str:
    """A new empty temp file ``.<name>.XXXX.tmp`` in ``path``'s folder, with the mode a plain
    ``open()`` would give it (``mkstemp`` alone makes it 0600), to be renamed onto ``path``.
    Writers that replace the file instead of writing into it (safetensors' ``save_file``) call
    :func:`fix_mode` after writing."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    os.chmod(tmp, _umask_mode())
    return tmp


def fix_mode(tmp: str) -> None:
    """Give a file the mode a plain ``open()`` would have given it."""
    os.chmod(tmp, _umask_mode())


def atomic_save_safetensors(path: Path, tensors: dict[str, np.ndarray], metadata=None) -> str:
    """Save numpy arrays as safetensors atomically; returns the file's sha256 hex digest."""
    path = Path(path)
    tmp = temp_file_beside(path)
    try:
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, tmp, metadata=metadata)
        digest = sha256_file(Path(tmp))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        fix_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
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
