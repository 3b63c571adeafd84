"""The one reader of the JSON files clipfields writes (runs, memories, datasets):
:func:`read_json`, depth-limited (:data:`JSON_MAX_DEPTH`) and safe against FIFOs."""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path

import numpy as np

from clipfields.errors import RunError

#: Deepest nesting of arrays and objects :func:`read_json` accepts (the run, memory and dataset
#: files nest a few levels; a deeper file is damaged or hostile, and Python's parser would
#: recurse into it until a RecursionError).
JSON_MAX_DEPTH = 64
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
_JSON_BRACKETS = re.compile(rb"[^\[\]{}]+")


def json_depth(data: bytes) -> int:
    """The deepest nesting of arrays and objects in JSON text ``data`` (strings skipped), found
    without parsing it (so without recursing)."""
    b = _JSON_BRACKETS.sub(b"", _JSON_STRING.sub(b"", data))
    if not b:
        return 0
    a = np.frombuffer(b, np.uint8)
    step = np.where((a == ord("[")) | (a == ord("{")), 1, -1).astype(np.int32)
    return int(np.cumsum(step).max())


def parse_json(data: bytes, where) -> object:
    """JSON text ``data`` parsed, with nesting up to :data:`JSON_MAX_DEPTH`; any problem is one
    :class:`RunError` naming ``where`` (the file)."""
    depth = json_depth(data)
    if depth > JSON_MAX_DEPTH:
        raise RunError(f"{where}: corrupt JSON (nested {depth} deep; at most {JSON_MAX_DEPTH})")
    try:
        return json.loads(data)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError
        raise RunError(f"{where}: corrupt JSON ({e})") from None


def read_json(path: Path, missing: str = "not a clipfields run folder, or the run never saved"):
    """A run's, memory's or dataset's JSON file, parsed (:func:`parse_json`): the one reader of
    the files clipfields writes. :class:`RunError` naming it when it is missing (``missing``
    says what that means), not a regular file (a FIFO is never opened for reading: it would
    block), unreadable or corrupt."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise RunError(f"{path}: missing ({missing})") from None
    except OSError as e:
        raise RunError(f"{path}: unreadable ({e.strerror or e})") from None
    if not stat.S_ISREG(st.st_mode):
        raise RunError(f"{path}: not a regular file")
    try:
        # O_NONBLOCK: should a FIFO replace the file between the stat and the open, the open
        # returns at once and the fstat below refuses it (a regular file ignores the flag)
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as e:
        raise RunError(f"{path}: unreadable ({e.strerror or e})") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise RunError(f"{path}: not a regular file")
        try:
            data = f.read()
        except OSError as e:
            raise RunError(f"{path}: unreadable ({e.strerror or e})") from None
    return parse_json(data, path)
