"""Response encoding: numpy results to JSON-ready Python values (:func:`plain`), and the
per-pixel id matrices of a segmentation as JSON bytes built with numpy
(:func:`json_int_matrix`, :func:`_segment_bytes`), not value by value."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def plain(obj):
    """``obj`` with numpy arrays/scalars turned into Python lists/numbers, for JSON.

    Non-finite floats become None (JSON has no NaN).
    """
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, np.generic):
        return plain(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return obj.name
    return obj


def _to_json(result):
    if hasattr(result, "to_json"):
        result = result.to_json()
    return plain(result)


def json_int_matrix(a) -> bytes:
    """JSON of an ``[H,W]`` integer array as nested lists, ``[[r0c0,r0c1,...],[...]]``, built
    with numpy: each value right-aligned to the widest one's width (JSON allows the spaces),
    so it is one table lookup per value. Stdlib json takes ~0.4-0.8 s for a 2048 x 2048 frame
    here, all of it holding the interpreter lock: no other request, ``/health`` included, is
    answered meanwhile."""
    a = np.asarray(a)
    if a.ndim != 2 or a.size == 0 or a.dtype.kind not in "iu":
        return json.dumps(a.tolist(), separators=(",", ":")).encode()
    h, w = a.shape
    lo, hi = int(a.min()), int(a.max())
    if hi - lo >= 1 << 16:  # a wide range: a lookup table would not pay
        return json.dumps(a.tolist(), separators=(",", ":")).encode()
    words = [str(v) for v in range(lo, hi + 1)]
    width = max(map(len, words))
    # each value as `width` right-aligned characters and a comma
    table = np.frombuffer("".join(x.rjust(width) + "," for x in words).encode(), np.uint8)
    table = table.reshape(len(words), width + 1)
    rows = np.empty((h, w * (width + 1) + 2), np.uint8)
    rows[:, 0] = ord("[")
    rows[:, 1:-1] = table[(a - lo).astype(np.intp)].reshape(h, -1)
    rows[:, -2] = ord("]")  # the last value's comma
    rows[:, -1] = ord(",")  # between rows
    return b"[" + rows.tobytes()[:-1] + b"]"


def _segment_bytes(result) -> bytes:
    """A :class:`~clipfields.memory.SegmentResult` as :class:`SegmentResponse` JSON bytes
    (the id matrices through :func:`json_int_matrix`)."""
    ids = np.asarray(result.labels, dtype=np.int64)
    inst = getattr(result, "instance", None)
    head = json.dumps(
        {
            "labels": list(result.label_names),
            "height": int(ids.shape[0]),
            "width": int(ids.shape[1]),
            "method": getattr(result, "method", None),
        }
    ).encode()
    parts = [head[:-1], b', "ids": ', json_int_matrix(ids), b', "instance": ']
    parts.append(b"null" if inst is None else json_int_matrix(np.asarray(inst, dtype=np.int64)))
    return b"".join(parts) + b"}"
